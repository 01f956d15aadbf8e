"""Deployment material: Dask cluster specs (:mod:`planetcal.infra.clusters`, ``infra/dask/*.yaml``),
the worker image (``infra/Dockerfile.worker``) and Prefect deployments (``infra/prefect``)."""
