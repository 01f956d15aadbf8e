"""The recalibrate flow's Dask task runner, and the Prefect API its workers report to.

A run fans out over an existing scheduler (``tcp://host:8786``), a cluster spec from
:mod:`planetcal.infra.clusters` (Kubernetes, dask-gateway, SLURM) or a ``LocalCluster``.
Without options the flow reads them from the ``PLANETCAL_DASK_*`` variables, which is how
``planetcal serve`` and the Prefect deployment pass them to runs in other processes.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

from prefect_dask import DaskTaskRunner

from planetcal.tasks.settings import settings

# The variables :func:`default_task_runner` reads (``planetcal serve`` sets them).
ENV_ADDRESS = "PLANETCAL_DASK_ADDRESS"
ENV_WORKERS = "PLANETCAL_DASK_WORKERS"
ENV_THREADS = "PLANETCAL_DASK_THREADS"
ENV_CLUSTER = "PLANETCAL_DASK_CLUSTER"


def make_task_runner(
    workers: int | None = None,
    threads: int = 1,
    address: str | None = None,
    cluster: str | None = None,
) -> DaskTaskRunner:
    """The Dask task runner: an existing scheduler at ``address`` (``tcp://host:8786``), a
    cluster spec from :mod:`planetcal.infra.clusters` (a YAML file or a spec name), or a
    ``LocalCluster`` with ``workers`` processes of ``threads`` threads."""
    if address:
        return DaskTaskRunner(address=address)
    if cluster:
        from planetcal.infra.clusters import load_spec

        return load_spec(cluster).task_runner()
    n = workers if workers else max(1, (os.cpu_count() or 2) // max(threads, 1))
    return DaskTaskRunner(
        cluster_kwargs={
            "n_workers": n,
            "threads_per_worker": threads,
            "processes": True,
            "dashboard_address": ":0",
        }
    )


def default_task_runner() -> DaskTaskRunner:
    """The flow's task runner when none is given: from ``PLANETCAL_DASK_ADDRESS`` /
    ``PLANETCAL_DASK_CLUSTER`` / ``PLANETCAL_DASK_WORKERS`` / ``PLANETCAL_DASK_THREADS``
    (what ``planetcal serve`` and the Prefect deployment set), else a LocalCluster."""
    env = settings()
    return make_task_runner(
        workers=int(env.dask_workers) if env.dask_workers else None,
        threads=int(env.dask_threads or 1),
        address=env.dask_address or None,
        cluster=env.dask_cluster or None,
    )


def set_cluster_env(
    workers: int | None, threads: int, address: str | None, cluster: str | None
) -> None:
    """Put the cluster options where :func:`default_task_runner` finds them (the
    environment of this process and of the flow runs it starts)."""
    for k, v in (
        (ENV_ADDRESS, address),
        (ENV_WORKERS, str(workers) if workers else None),
        (ENV_THREADS, str(threads)),
        (ENV_CLUSTER, cluster),
    ):
        if v:
            os.environ[k] = v
        else:
            os.environ.pop(k, None)


@contextlib.contextmanager
def share_ephemeral_api() -> Iterator[None]:
    """Point task runs on Dask workers at this process's Prefect API.

    Without PREFECT_API_URL, Prefect runs an ephemeral API server in the flow's process;
    worker processes would each start their own (tens of seconds each, all writing one
    SQLite file). Task runs take their settings from the flow's settings context, so the
    ephemeral server's URL is put there for the time of the fan-out.
    """
    from prefect.settings import PREFECT_API_URL, temporary_settings

    if PREFECT_API_URL.value():
        yield
        return
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    if not server.running:
        yield
        return
    with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
        yield
