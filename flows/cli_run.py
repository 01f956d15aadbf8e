"""``planetcal run``, ``planetcal serve`` and ``planetcal demo``: the recalibration flow
for people.

Exit codes: 0 ok, 1 the run finished but some cameras failed (or catalog rows were bad),
2 bad options or input that cannot be read.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

# Read by flows.recalibrate when it builds the flow's default task runner, so that runs
# started by `planetcal serve` (in child processes) use the same cluster options.
ENV_ADDRESS = "PLANETCAL_DASK_ADDRESS"
ENV_WORKERS = "PLANETCAL_DASK_WORKERS"
ENV_THREADS = "PLANETCAL_DASK_THREADS"
ENV_CLUSTER = "PLANETCAL_DASK_CLUSTER"

DEMO_QUERY = (
    "SELECT camera_id, status, round(fx, 1) AS fx, round(heading_deg, 1) AS heading, "
    "round(tilt_deg, 1) AS tilt, round(camera_height_m, 2) AS height_m, num_inliers "
    "FROM calibrations WHERE run_id = '{run_id}' ORDER BY camera_id"
)


def _out() -> Console:
    return Console(highlight=False)


def _err() -> Console:
    return Console(stderr=True, highlight=False)


def _fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    _err().print(f"[red]error:[/red] {message}")
    return typer.Exit(code)


def _fmt_s(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


class _ProgressView:
    """A rich progress display fed by :data:`flows.recalibrate.PROGRESS_LISTENERS`."""

    def __init__(self, console: Console) -> None:
        self.progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[detail]}"),
            TimeElapsedColumn(),
            console=console,
            transient=False,
        )
        self.sites: TaskID | None = None
        self.cams: TaskID | None = None

    def __call__(self, p: Any) -> None:
        if self.sites is None:
            self.sites = self.progress.add_task("sites", total=p.sites_total, detail="")
            self.cams = self.progress.add_task("cameras", total=p.cameras_total, detail="")
        assert self.cams is not None
        c = p.counts
        remaining = p.cameras_total - p.cameras_done
        self.progress.update(self.sites, completed=p.sites_done, detail="")
        self.progress.update(
            self.cams,
            completed=p.cameras_done,
            detail=(
                f"accepted {c.get('accepted', 0)}  rejected {c.get('rejected', 0)}  "
                f"failed {c.get('failed', 0)}  remaining {remaining}  ETA {_fmt_s(p.eta_s)}"
            ),
        )


def summary_table(summary: dict[str, Any]) -> Table:
    """The run summary as a rich table."""
    t = Table(title=f"run {summary['run_id']}", show_header=True)
    t.add_column("what")
    t.add_column("value", justify="right")
    counts = summary["counts"]
    rows = [
        ("cameras in catalog", summary["cameras_in_catalog"]),
        ("bad catalog rows", summary["bad_rows"]),
        ("cameras due", summary["cameras_due"]),
        ("sites", summary["sites"]),
        ("accepted", counts.get("accepted", 0)),
        ("rejected", counts.get("rejected", 0)),
        ("failed", counts.get("failed", 0)),
        ("site models built", summary["site_models_built"]),
        ("site models from cache", summary["site_models_cached"]),
        ("calibrations from cache", summary.get("calibrations_cached", 0)),
        ("sites reused (resumed run)", summary["sites_reused"]),
        ("time", _fmt_s(summary["seconds"])),
        ("cameras / hour", f"{summary['cameras_per_hour']:.0f}"),
    ]
    for k, v in rows:
        t.add_row(k, str(v))
    for why, n in summary.get("due_reasons", {}).items():
        t.add_row(f"due: {why}", str(n))
    for why, n in summary.get("failure_reasons", {}).items():
        t.add_row(f"[dim]{why}[/dim]", str(n))
    return t


def _set_cluster_env(
    workers: int | None, threads: int, address: str | None, cluster: str | None
) -> None:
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


def run_flow(
    params: dict[str, Any],
    workers: int | None,
    threads: int,
    address: str | None,
    cluster: str | None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the recalibrate flow with the given task runner options; returns its summary."""
    from planetcal.flows import recalibrate as rc

    runner = rc.make_task_runner(workers, threads, address, cluster)
    view = _ProgressView(_out()) if progress else None
    if view is not None:
        rc.PROGRESS_LISTENERS.append(view)
    try:
        flow = rc.recalibrate.with_options(task_runner=runner)
        if view is not None:
            with view.progress:
                return flow(**params)  # type: ignore[no-any-return]
        return flow(**params)  # type: ignore[no-any-return]
    finally:
        if view is not None:
            rc.PROGRESS_LISTENERS.remove(view)


def _check_catalog(catalog: str) -> None:
    """Refuse a local catalog path that does not exist before starting Prefect and Dask."""
    if "://" not in catalog and not Path(catalog).expanduser().is_file():
        raise _fail(f"camera catalog {catalog!r} does not exist (give a Parquet file or URL)")


def _params(
    catalog: str,
    db: Path,
    out: str | None,
    all_cameras: bool,
    max_age_days: float,
    retry_after_hours: float,
    retries: int,
    preset: str | None,
    providers: str | None,
    offline: bool,
    resume: bool,
) -> dict[str, Any]:
    return {
        "catalog": catalog,
        "db": str(db),
        "store": out,
        "all_cameras": all_cameras,
        "max_age_days": max_age_days,
        "retry_after_hours": retry_after_hours,
        "site_retries": retries,
        "reconstruction_preset": preset,
        "default_providers": [p.strip() for p in providers.split(",")] if providers else None,
        "offline": offline,
        "resume": resume,
    }


CATALOG_HELP = "Parquet camera catalog (path or fsspec URL)."
DB_HELP = "DuckDB results catalog (created when missing)."
OUT_HELP = "Artifact store: folder or fsspec URL (s3://...). Default: <db>.store/ beside --db."


def run_command(
    catalog: str = typer.Option(..., "--catalog", help=CATALOG_HELP),
    db: Path = typer.Option(..., "--db", help=DB_HELP),
    out: str | None = typer.Option(None, "--out", help=OUT_HELP),
    workers: int | None = typer.Option(
        None, "--workers", min=1, help="Local Dask worker processes (default: CPUs / threads)."
    ),
    threads: int = typer.Option(1, "--threads", min=1, help="Threads per local worker."),
    dask_address: str | None = typer.Option(
        None, "--dask-address", help="Existing Dask scheduler, e.g. tcp://10.0.0.5:8786."
    ),
    cluster: str | None = typer.Option(
        None, "--cluster", help="Cluster spec: infra/dask/<name>.yaml name or a YAML path."
    ),
    all_cameras: bool = typer.Option(False, "--all", help="Recalibrate every enabled camera."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Show the plan and cost; run nothing."),
    max_age_days: float = typer.Option(90.0, help="Recalibrate accepted cameras older than this."),
    retry_after_hours: float = typer.Option(
        24.0, help="Wait before retrying a failed camera (doubles per failure)."
    ),
    retries: int = typer.Option(1, "--retries", min=0, help="Retries of a failing site task."),
    preset: str | None = typer.Option(None, "--preset", help="Reconstruction preset."),
    providers: str | None = typer.Option(
        None, "--providers", help="Default providers for cameras naming none (comma list)."
    ),
    offline: bool = typer.Option(False, "--offline", help="Imagery from the cache only."),
    resume: bool = typer.Option(
        True, "--resume/--no-resume", help="Finish an interrupted run first."
    ),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
) -> None:
    """Recalibrate the cameras that are due, on Dask, and ingest into the DuckDB catalog."""
    from planetcal.catalog.cameras import CatalogFileError

    if dask_address and cluster:
        raise _fail("give either --dask-address or --cluster, not both")
    _check_catalog(catalog)
    if dry_run:
        _dry_run(catalog, workers, providers)
        return
    params = _params(
        catalog, db, out, all_cameras, max_age_days, retry_after_hours, retries, preset,
        providers, offline, resume,
    )  # fmt: skip
    try:
        summary = run_flow(params, workers, threads, dask_address, cluster, not no_progress)
    except (CatalogFileError, ValueError) as e:
        raise _fail(str(e)) from e
    _out().print(summary_table(summary))
    _out().print(f"run folder: {summary['run_dir']}  (log: run.log)")
    if summary["counts"].get("failed") or summary["bad_rows"]:
        raise typer.Exit(EXIT_FAILURE)


def _dry_run(catalog: str, workers: int | None, providers: str | None) -> None:
    from planetcal.catalog.cameras import CatalogFileError, read_cameras

    try:
        from planetcal.tasks.pipeline.plan import PlanConfig, plan_run, render_plan
    except ImportError as e:
        raise _fail(f"the dry-run planner (tasks.plan) is not available: {e}") from e
    try:
        cat = read_cameras(catalog)
    except CatalogFileError as e:
        raise _fail(str(e)) from e
    kw: dict[str, Any] = {}
    if workers:
        kw["workers"] = tuple(sorted({workers, 100, 1000}))
    if providers:
        kw["default_providers"] = tuple(p.strip() for p in providers.split(","))
    from rich.markdown import Markdown

    _out().print(Markdown(render_plan(plan_run(cat.rows, PlanConfig(**kw)))))
    if cat.errors:
        _out().print(f"{len(cat.errors)} bad catalog row(s) would be skipped")


def serve_command(
    catalog: str = typer.Option(..., "--catalog", help=CATALOG_HELP),
    db: Path = typer.Option(..., "--db", help=DB_HELP),
    out: str | None = typer.Option(None, "--out", help=OUT_HELP),
    cron: str = typer.Option("0 3 * * *", "--cron", help="Schedule (cron, UTC)."),
    name: str = typer.Option("planetcal-nightly", "--name", help="Deployment name."),
    workers: int | None = typer.Option(None, "--workers", min=1),
    threads: int = typer.Option(1, "--threads", min=1),
    dask_address: str | None = typer.Option(None, "--dask-address"),
    cluster: str | None = typer.Option(None, "--cluster"),
    all_cameras: bool = typer.Option(False, "--all"),
    max_age_days: float = typer.Option(90.0),
    retry_after_hours: float = typer.Option(24.0),
    retries: int = typer.Option(1, "--retries", min=0),
    preset: str | None = typer.Option(None, "--preset"),
    providers: str | None = typer.Option(None, "--providers"),
) -> None:
    """Serve the recalibrate flow on a cron schedule (Prefect ``serve``; blocks).

    Without PREFECT_API_URL the runs go to Prefect's ephemeral API; point PREFECT_API_URL at
    a Prefect server to see them in its UI.
    """
    from prefect.schedules import Cron

    if dask_address and cluster:
        raise _fail("give either --dask-address or --cluster, not both")
    try:
        Cron(cron)
    except ValueError as e:
        raise _fail(f"--cron {cron!r} is not a valid cron expression: {e}") from e
    _set_cluster_env(workers, threads, dask_address, cluster)
    from planetcal.flows.recalibrate import recalibrate

    params = _params(
        catalog, db.resolve(), out, all_cameras, max_age_days, retry_after_hours, retries,
        preset, providers, False, True,
    )  # fmt: skip
    _out().print(f"serving {name!r} on cron {cron!r} (Ctrl-C to stop)")
    recalibrate.serve(name=name, cron=cron, parameters=params)


def demo_command(
    out: Path = typer.Option(Path("build/demo"), "--out", help="Demo folder (recreated)."),
    preset: str = typer.Option("tiny", "--preset", help="Synthetic world preset."),
    sites: int = typer.Option(2, "--sites", min=1, help="Synthetic sites (2 cameras each)."),
    seed: int = typer.Option(7, "--seed"),
    workers: int = typer.Option(2, "--workers", min=1),
    keep: bool = typer.Option(False, "--keep", help="Keep an existing world and catalog."),
) -> None:
    """Synthetic catalog -> recalibrate on a local Dask cluster -> evaluation + SQL."""
    out = out.resolve()
    world = out / "world"
    db = out / "planetcal.catalog.duckdb"
    if not keep and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not (world / "cameras.parquet").exists():
        try:
            from planetcal.tasks.simulate import generate_world, preset_config
        except ImportError as e:
            raise _fail(f"the synthetic world generator is not available: {e}") from e
        try:
            synth_cfg = preset_config(preset, seed=seed, n_sites=sites)
        except ValueError as e:
            raise _fail(str(e)) from e
        _out().print(f"generating synthetic world {preset!r} ({sites} sites, seed {seed}) ...")
        generate_world(synth_cfg, world)
    t_gen = time.perf_counter() - t0
    params = _params(
        str(world / "cameras.parquet"), db, str(out / "store"), True, 90.0, 24.0, 1,
        "small", None, False, False,
    )  # fmt: skip
    summary = run_flow(params, workers, 1, None, None, progress=True)
    _out().print(summary_table(summary))
    from planetcal.tasks.evaluate.metrics import evaluate, records_from_db

    report = evaluate(world / "ground_truth.json", records_from_db(db, summary["run_id"]))
    report.write_json(out / "evaluation.json")
    md = report.to_markdown(f"Demo accuracy ({preset}, seed {seed})")
    (out / "evaluation.md").write_text(md)
    # Plain Markdown: the table has 16 columns, too wide to lay out in most terminals.
    typer.echo(md)
    from planetcal.catalog.db import query

    sql = DEMO_QUERY.format(run_id=summary["run_id"])
    table = query(db, sql)
    typer.echo(f'planetcal query --db {db} "{sql}"')
    t = Table()
    for name in table.column_names:
        t.add_column(name)
    for row in table.to_pylist():
        t.add_row(*("" if v is None else str(v) for v in row.values()))
    _out().print(t)
    (out / "demo_summary.json").write_text(
        json.dumps({"generate_s": t_gen, **summary}, indent=2, default=str)
    )
    _out().print(
        f"demo folder {out}: world/, catalog.duckdb, store/, evaluation.md; "
        f'try: planetcal query --db {db} "SELECT status, count(*) FROM calibrations GROUP BY 1"'
    )


def register(app: typer.Typer) -> None:
    """Add ``run``, ``serve`` and ``demo`` to ``app``."""
    app.command("run")(run_command)
    app.command("serve")(serve_command)
    app.command("demo")(demo_command)
