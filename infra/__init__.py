"""Deployment material: Dask cluster specs (:mod:`infra.clusters`, ``infra/dask/*.yaml``),
the worker image (``infra/Dockerfile.worker``) and Prefect deployments (``infra/prefect``)."""
