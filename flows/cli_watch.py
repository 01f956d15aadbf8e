"""``planetcal watch``: cheap, frequent view checks of the calibrated cameras."""

from __future__ import annotations

import re
import time
from pathlib import Path

import typer

from planetcal.flows.cli_options import emit_json, fail, stdout, store_option
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400}


def seconds_of(every: str) -> float:
    """``90s``, ``15m``, ``2h``, ``1d`` -> seconds; ValueError for anything else."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([smhd])\s*", every)
    if not m or float(m.group(1)) <= 0:
        raise ValueError(f"--every {every!r} is not a duration such as 90s, 15m, 2h or 1d")
    return float(m.group(1)) * _UNITS[m.group(2)]


def watch_command(
    catalog: str = typer.Option(..., "--catalog", help="Parquet camera catalog."),
    db: Path = typer.Option(..., "--db", help="DuckDB results catalog (with calibrations)."),
    store: str | None = store_option(),
    every: str | None = typer.Option(None, "--every", help="Repeat at this interval (15m)."),
    workers: int | None = typer.Option(None, "--workers", min=1, help="Local Dask workers."),
    dask_address: str | None = typer.Option(None, "--dask-address", help="Dask scheduler."),
    as_json: bool = typer.Option(False, "--json", help="Print each summary as JSON."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Show the cameras and cost; check none."),
) -> None:
    """Check each calibrated camera's view against its calibration's reference frame.

    Outcomes go to the view_checks table; `planetcal run --due view-changed` then
    recalibrates only the cameras that moved.
    """
    from planetcal.catalog.cameras import CatalogFileError
    from planetcal.catalog.db import CatalogDBError

    try:
        period = seconds_of(every) if every else None
    except ValueError as e:
        fail(str(e))
    if "://" not in catalog and not Path(catalog).is_file():
        fail(f"camera catalog {catalog!r} does not exist (give a Parquet file or URL)")
    if not db.is_file():
        fail(f"catalog database {db} does not exist: calibrate first with `planetcal run`")
    from planetcal.flows import watch as wf
    from planetcal.flows.task_runner import make_task_runner

    if dry_run:
        try:
            n = len(wf.watch_tasks(catalog, str(db.resolve())))
        except (CatalogFileError, CatalogDBError, ValueError) as e:
            fail(str(e))
        _print_plan(n, workers, period, as_json)
        return

    runner = make_task_runner(workers, 1, dask_address, None)
    while True:
        t0 = time.monotonic()
        try:
            summary = wf.watch.with_options(task_runner=runner)(catalog, str(db), store)
        except (CatalogFileError, CatalogDBError, ValueError) as e:
            fail(str(e))
        if as_json:
            emit_json(summary)
        else:
            counts = ", ".join(f"{k} {v}" for k, v in sorted(summary["counts"].items()))
            stdout().print(f"{summary['run_id']}: {summary['cameras']} cameras: {counts or '-'}")
        if period is None:
            return
        time.sleep(max(0.0, period - (time.monotonic() - t0)))


def _print_plan(n: int, workers: int | None, period: float | None, as_json: bool) -> None:
    """The dry run's plan: cameras to check and their CPU cost, from the benchmark's
    CPU-s per check (:data:`planetcal.tasks.watch.config.CPU_S_PER_CHECK`)."""
    import os

    from planetcal.tasks.watch.config import CPU_S_PER_CHECK

    cores = workers or os.cpu_count() or 1
    cpu_s = n * CPU_S_PER_CHECK
    plan = {"cameras": n, "cpu_s_per_check": CPU_S_PER_CHECK, "cpu_s": cpu_s,
            "cores": cores, "wall_s": cpu_s / cores, "every_s": period}  # fmt: skip
    if as_json:
        emit_json(plan)
        return
    line = (f"{n} calibrated cameras to check: about {cpu_s / 60:.1f} CPU-min "
            f"({CPU_S_PER_CHECK} CPU-s each at 1280x720), {cpu_s / cores / 60:.1f} min "
            f"on {cores} cores")  # fmt: skip
    if period is not None and cpu_s / cores > period:
        line += f"; longer than --every ({period / 60:.0f} min): add workers"
    stdout().print(line)


def register(app: typer.Typer) -> None:
    """Add ``watch`` to ``app``."""
    app.command("watch")(watch_command)
