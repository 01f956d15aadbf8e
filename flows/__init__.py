"""Orchestration: Prefect flows, deployments and the ``planetcal`` CLI."""
