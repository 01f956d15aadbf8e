"""``planetcal run``, ``planetcal serve`` and ``planetcal demo``: the recalibration flow
for people.

Exit codes: 0 ok, 1 the run finished but some cameras failed (or catalog rows were bad),
2 bad options or input that cannot be read.
"""

from __future__ import annotations

import json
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

from planetcal.flows.cli_options import (
    EXIT_FAILURE,
    OutputFormat,
    check_features,
    config_option,
    emit_json,
    emit_rows,
    fail,
    features_option,
    format_option,
    given,
    overrides_or_exit,
    resolve_or_exit,
    set_option,
    stderr,
    stdout,
    store_option,
)
from planetcal.flows.task_runner import set_cluster_env
from planetcal.tasks.config_file import CALIBRATION_SECTIONS, Overrides, RunOptions
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

DEMO_QUERY = (
    "SELECT camera_id, status, round(fx, 1) AS fx, round(heading_deg, 1) AS heading, "
    "round(tilt_deg, 1) AS tilt, round(camera_height_m, 2) AS height_m, num_inliers "
    "FROM calibrations WHERE run_id = '{run_id}' ORDER BY camera_id"
)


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
    """A rich progress display (on stderr) fed by the flow's ``PROGRESS_LISTENERS``."""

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


def summary_rows(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """The run summary as (what, value) rows."""
    counts = summary["counts"]
    rows: list[tuple[str, Any]] = [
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
    rows += [(f"due: {why}", n) for why, n in summary.get("due_reasons", {}).items()]
    rows += list(summary.get("failure_reasons", {}).items())
    return [{"what": k, "value": v} for k, v in rows]


def summary_table(summary: dict[str, Any]) -> Table:
    """The run summary as a rich table."""
    t = Table(title=f"run {summary['run_id']}", show_header=True)
    t.add_column("what")
    t.add_column("value", justify="right")
    for row in summary_rows(summary):
        t.add_row(str(row["what"]), str(row["value"]))
    return t


def _print_summary(summary: dict[str, Any], fmt: OutputFormat) -> None:
    if fmt is OutputFormat.table:
        stdout().print(summary_table(summary))
        stdout().print(f"run folder: {summary['run_dir']}  (log: run.log, config: config.toml)")
    elif fmt is OutputFormat.json:
        emit_json(summary)
    else:
        emit_rows(summary_rows(summary), fmt)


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
    view = _ProgressView(stderr()) if progress else None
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
    """Refuse a catalog that is missing or cannot be read (a CSV file, say) before Prefect
    and Dask start, so that the error is the only line."""
    from planetcal.catalog.cameras import CatalogFileError, read_cameras

    if "://" not in catalog and not Path(catalog).expanduser().is_file():
        fail(f"camera catalog {catalog!r} does not exist (give a Parquet file or URL)")
    try:
        read_cameras(catalog)
    except CatalogFileError as e:
        fail(str(e))


def _check_outputs(db: Path, store: str | None) -> None:
    """Refuse a ``--db`` or ``--store`` that cannot be written before anything starts."""
    from planetcal.catalog.db import CatalogDBError, open_catalog
    from planetcal.tasks.pipeline.store import ArtifactStore, StoreError, default_store_url

    if db.exists():
        try:
            open_catalog(db).close()
        except CatalogDBError as e:
            fail(str(e))
    elif not db.parent.is_dir() and db.parent.exists():
        fail(f"--db {db}: {db.parent} is not a folder")
    try:
        ArtifactStore(store if store else default_store_url())
    except StoreError as e:
        fail(str(e))


def _check_scheduler(address: str, timeout_s: float = 10.0) -> None:
    """Refuse a ``--dask-address`` nothing answers at, naming it (Dask's own error is a
    long traceback after a long wait)."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in ("tcp", "tls") or not parts.hostname or not parts.port:
        fail(f"--dask-address {address!r} is not a scheduler address like tcp://HOST:8786")
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=timeout_s).close()
    except OSError as e:
        fail(
            f"cannot reach the Dask scheduler at {address}: {e.strerror or e}; start it, or "
            "leave --dask-address out for a local cluster"
        )


# The run section's keys of the options `run` and `serve` share, by parameter name.
_RUN_KEYS = {
    "all_cameras": "run.all_cameras",
    "max_age_days": "run.max_age_days",
    "retry_after_hours": "run.retry_after_hours",
    "retries": "run.site_retries",
    "offline": "run.offline",
    "resume": "run.resume",
}


def _option_pairs(ctx: typer.Context, features: str | None, providers: str | None) -> list[Any]:
    """The options given on the command line as config overrides (key, value)."""
    pairs: list[tuple[str, Any]] = [
        (key, ctx.params[name])
        for name, key in _RUN_KEYS.items()
        if name in ctx.params and given(ctx, name)
    ]
    if providers:
        pairs.append(("run.providers", [p.strip() for p in providers.split(",") if p.strip()]))
    if features is not None:
        check_features(features)
        pairs.append(("reconstruction.features.name", features))
    return pairs


def flow_params(
    catalog: str,
    db: Path,
    store: str | None,
    options: RunOptions,
    preset: str | None,
    overrides: Overrides,
) -> dict[str, Any]:
    """The recalibrate flow's parameters (JSON-able): the run section as parameters, the
    calibration sections' overrides as ``config``."""
    return {
        "catalog": catalog,
        "db": str(db),
        "store": store,
        "all_cameras": options.all_cameras,
        "max_age_days": options.max_age_days,
        "retry_after_hours": options.retry_after_hours,
        "max_gap_m": options.max_gap_m,
        "site_retries": options.site_retries,
        "retry_delay_s": options.retry_delay_s,
        "reconstruction_preset": preset,
        "default_providers": list(options.providers) or None,
        "offline": options.offline,
        "reconstruct_timeout_s": options.reconstruct_timeout_s,
        "localize_timeout_s": options.localize_timeout_s,
        "site_timeout_s": options.site_timeout_s,
        "resume": options.resume,
        "config": overrides.for_sections(CALIBRATION_SECTIONS).to_doc(),
    }


def _store(store: str | None, out: str | None) -> str | None:
    if out is not None:
        if store is not None:
            fail("give --store only (--out is its old name)")
        log.warning("run --out is deprecated: use --store (the store every command shares)")
        return out
    return store


CATALOG_HELP = "Parquet camera catalog (path or fsspec URL)."
DB_HELP = "DuckDB results catalog (created when missing)."
PRESET_HELP = "Reconstruction preset: default, paper, fast or small."
PROVIDERS_HELP = "Default imagery providers of cameras that name none (comma list)."
DUE_HELP = "Only cameras due for these reasons (repeat): view-changed, stale, frame-changed, ..."


def due_kinds_or_exit(kinds: list[str]) -> list[str] | None:
    """The ``--due`` kinds, checked (None: every reason)."""
    from planetcal.flows.due import DUE_KINDS

    bad = [k for k in kinds if k not in DUE_KINDS]
    if bad:
        fail(f"--due {bad[0]!r} is not a due reason; use one of {', '.join(DUE_KINDS)}")
    return list(kinds) or None


def run_command(
    ctx: typer.Context,
    catalog: str = typer.Option(..., "--catalog", help=CATALOG_HELP),
    db: Path = typer.Option(..., "--db", help=DB_HELP),
    store: str | None = store_option(),
    out: str | None = typer.Option(None, "--out", hidden=True, help="Old name of --store."),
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
    due: list[str] = typer.Option([], "--due", help=DUE_HELP),
    dry_run: bool = typer.Option(False, "--dry-run", help="Show the plan and cost; run nothing."),
    max_age_days: float = typer.Option(90.0, help="Recalibrate accepted cameras older than this."),
    retry_after_hours: float = typer.Option(
        24.0, help="Wait before retrying a failed camera (doubles per failure)."
    ),
    retries: int = typer.Option(1, "--retries", min=0, help="Retries of a failing site task."),
    preset: str | None = typer.Option(None, "--preset", help=PRESET_HELP),
    features: str | None = features_option(),
    providers: str | None = typer.Option(None, "--providers", help=PROVIDERS_HELP),
    offline: bool = typer.Option(False, "--offline", help="Imagery from the cache only."),
    resume: bool = typer.Option(
        True, "--resume/--no-resume", help="Finish an interrupted run first."
    ),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
    config: Path | None = config_option(),
    sets: list[str] = set_option(),
    fmt: OutputFormat = format_option(),
) -> None:
    """Recalibrate the cameras that are due, on Dask, and ingest into the DuckDB catalog.

    The run folder STORE/runs/RUN_ID holds config.toml (the resolved configuration).
    """
    from planetcal.catalog.cameras import CatalogFileError

    if dask_address and cluster:
        fail("give either --dask-address or --cluster, not both")
    store = _store(store, out)
    overrides = overrides_or_exit(config, sets, _option_pairs(ctx, features, providers))
    sections = resolve_or_exit(RunOptions(), overrides, preset)
    options: RunOptions = sections["run"]
    _check_catalog(catalog)
    if dry_run:
        _dry_run(catalog, workers, options, fmt)
        return
    from planetcal.catalog.db import CatalogDBError
    from planetcal.catalog.run_state import run_lock
    from planetcal.flows.reaper import RunInterrupted, ensure_reaper
    from planetcal.tasks.pipeline.store import StoreError

    params = flow_params(catalog, db, store, options, preset, overrides)
    params["due_only"] = due_kinds_or_exit(due)
    try:
        # Taken here as well as in the flow (and before the database is opened), so that a
        # second run at the same instant is one line.
        with run_lock(db):
            _check_outputs(db, store)
            if dask_address:
                _check_scheduler(dask_address)
            ensure_reaper()
            summary = run_flow(params, workers, threads, dask_address, cluster, not no_progress)
    except RunInterrupted as e:
        fail(f"run {e}; it is marked interrupted: run the same command again to resume it",
             128 + e.signum)  # fmt: skip
    except (CatalogFileError, CatalogDBError, StoreError, ValueError) as e:
        fail(" ".join(str(e).split()))
    except OSError as e:  # a full disk or a lost mount mid-run: the run resumes once fixed
        fail(f"run stopped: {e}; fix it and run the same command again to resume the run")
    _print_summary(summary, fmt)
    if summary["counts"].get("failed") or summary["bad_rows"]:
        raise typer.Exit(EXIT_FAILURE)


def _dry_run(catalog: str, workers: int | None, options: RunOptions, fmt: OutputFormat) -> None:
    from planetcal.catalog.cameras import CatalogFileError, read_cameras
    from planetcal.flows.cli_catalog_lists import print_plan
    from planetcal.tasks.pipeline.plan import PlanConfig, plan_run

    try:
        cat = read_cameras(catalog)
    except CatalogFileError as e:
        fail(str(e))
    kw: dict[str, Any] = {"max_gap_m": options.max_gap_m}
    if workers:
        kw["workers"] = tuple(sorted({workers, 100, 1000}))
    if options.providers:
        kw["default_providers"] = options.providers
    print_plan(plan_run(cat.rows, PlanConfig(**kw)), fmt)
    if cat.errors:
        stderr().print(f"{len(cat.errors)} bad catalog row(s) would be skipped")


def serve_command(
    ctx: typer.Context,
    catalog: str = typer.Option(..., "--catalog", help=CATALOG_HELP),
    db: Path = typer.Option(..., "--db", help=DB_HELP),
    store: str | None = store_option(),
    cron: str = typer.Option("0 3 * * *", "--cron", help="Schedule (cron, UTC)."),
    name: str = typer.Option("planetcal-nightly", "--name", help="Deployment name."),
    workers: int | None = typer.Option(None, "--workers", min=1, help="Local Dask workers."),
    threads: int = typer.Option(1, "--threads", min=1, help="Threads per local worker."),
    dask_address: str | None = typer.Option(None, "--dask-address", help="Dask scheduler."),
    cluster: str | None = typer.Option(None, "--cluster", help="Cluster spec name or YAML."),
    all_cameras: bool = typer.Option(False, "--all", help="Every enabled camera, each run."),
    max_age_days: float = typer.Option(90.0, help="Recalibrate accepted cameras older than this."),
    retry_after_hours: float = typer.Option(24.0, help="Wait before retrying a failed camera."),
    retries: int = typer.Option(1, "--retries", min=0, help="Retries of a failing site task."),
    preset: str | None = typer.Option(None, "--preset", help=PRESET_HELP),
    features: str | None = features_option(),
    providers: str | None = typer.Option(None, "--providers", help=PROVIDERS_HELP),
    config: Path | None = config_option(),
    sets: list[str] = set_option(),
) -> None:
    """Serve the recalibrate flow on a cron schedule (Prefect serve; blocks).

    Needs a Prefect server: set PREFECT_API_URL (e.g. http://127.0.0.1:4200/api after
    `prefect server start`); its UI shows the runs.
    """
    from prefect.schedules import Cron
    from prefect.settings import PREFECT_API_URL

    if dask_address and cluster:
        fail("give either --dask-address or --cluster, not both")
    try:
        Cron(cron)
    except ValueError as e:
        fail(f"--cron {cron!r} is not a valid cron expression: {e}")
    overrides = overrides_or_exit(config, sets, _option_pairs(ctx, features, providers))
    sections = resolve_or_exit(RunOptions(), overrides, preset)
    options: RunOptions = sections["run"]
    if not PREFECT_API_URL.value():
        # Prefect's ephemeral API lives only while one flow runs: a schedule on it never fires.
        fail(
            "serve needs a Prefect server to schedule on: start one (`prefect server start`) "
            "and set PREFECT_API_URL=http://127.0.0.1:4200/api"
        )
    _check_catalog(catalog)
    _check_outputs(db, store)
    if dask_address:
        _check_scheduler(dask_address)
    set_cluster_env(workers, threads, dask_address, cluster)
    from planetcal.flows.recalibrate import recalibrate

    params = flow_params(catalog, db.resolve(), store, options, preset, overrides)
    stdout().print(f"serving {name!r} on cron {cron!r} (Ctrl-C to stop)")
    recalibrate.serve(name=name, cron=cron, parameters=params)


def demo_command(
    out: Path = typer.Option(Path("build/demo"), "--out", help="Demo folder (recreated)."),
    preset: str = typer.Option("tiny", "--preset", help="Synthetic world preset."),
    sites: int = typer.Option(2, "--sites", min=1, help="Synthetic sites (2 cameras each)."),
    seed: int = typer.Option(7, "--seed", help="Random seed of the synthetic world."),
    workers: int = typer.Option(2, "--workers", min=1, help="Local Dask worker processes."),
    keep: bool = typer.Option(False, "--keep", help="Keep an existing world and catalog."),
    features: str | None = features_option(),
    config: Path | None = config_option(),
    sets: list[str] = set_option(),
    fmt: OutputFormat = format_option(),
) -> None:
    """Synthetic catalog -> recalibrate on a local Dask cluster -> evaluation + SQL.

    The demo folder holds the world, the results catalog, store/ and config.toml.
    """
    check_features(features)
    pairs = [("reconstruction.features.name", features)] if features else []
    overrides = overrides_or_exit(config, sets, pairs)
    demo_run = RunOptions(all_cameras=True, resume=False)
    sections = resolve_or_exit(demo_run, overrides, "small")
    out = out.resolve()
    world = out / "world"
    db = out / "catalog.duckdb"
    if not keep and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    table_out = fmt is OutputFormat.table
    if not (world / "cameras.parquet").exists():
        from planetcal.tasks.simulate import generate_world, preset_config

        try:
            synth_cfg = preset_config(preset, seed=seed, n_sites=sites)
        except ValueError as e:
            fail(str(e))
        stderr().print(f"generating synthetic world {preset!r} ({sites} sites, seed {seed}) ...")
        generate_world(synth_cfg, world)
    t_gen = time.perf_counter() - t0
    params = flow_params(
        str(world / "cameras.parquet"), db, str(out / "store"), sections["run"], "small",
        overrides,
    )  # fmt: skip
    summary = run_flow(params, workers, 1, None, None, progress=True)
    shutil.copyfile(Path(summary["run_dir"]) / "config.toml", out / "config.toml")
    from planetcal.tasks.evaluate.metrics import evaluate, records_from_db

    report = evaluate(world / "ground_truth.json", records_from_db(db, summary["run_id"]))
    report.write_json(out / "evaluation.json")
    md = report.to_markdown(f"Demo accuracy ({preset}, seed {seed})")
    (out / "evaluation.md").write_text(md)
    from planetcal.catalog.db import query

    sql = DEMO_QUERY.format(run_id=summary["run_id"])
    rows = query(db, sql).to_pylist()
    (out / "demo_summary.json").write_text(
        json.dumps({"generate_s": t_gen, **summary}, indent=2, default=str)
    )
    if not table_out:
        doc = {"summary": summary, "evaluation": report.summary, "calibrations": rows}
        emit_rows(rows, fmt, json_doc=doc)
        return
    stdout().print(summary_table(summary))
    # Plain Markdown: the table has 16 columns, too wide to lay out in most terminals.
    typer.echo(md)
    typer.echo(f'planetcal query --db {db} "{sql}"')
    emit_rows(rows, fmt)
    stdout().print(
        f"demo folder {out}: world/, {db.name}, store/, config.toml, evaluation.md; "
        f'try: planetcal query --db {db} "SELECT status, count(*) FROM calibrations GROUP BY 1"'
    )


def register(app: typer.Typer) -> None:
    """Add ``run``, ``serve`` and ``demo`` to ``app``."""
    app.command("run")(run_command)
    app.command("serve")(serve_command)
    app.command("demo")(demo_command)
