"""``planetcal traffic measure``: vehicles in a calibrated camera's video tracked on the
road plane, their speeds at virtual speed traps and an activity heatmap.

The calibration comes from a results catalog (``--db`` with ``--camera``: the camera's
latest accepted calibration), from a record file (``--record``, as ``planetcal
calibrate --out`` writes it) or from an exported OpenCV file (``--opencv``, as ``planetcal
export --format opencv`` writes it: intrinsics, pose in ENU and road plane). Exit codes: 0 measured, 1 the calibration is not accepted,
2 bad input (unknown camera, unreadable video, a trap that cannot be placed).
"""

from __future__ import annotations

from pathlib import Path

import typer

from planetcal.flows.cli_measure import load_record
from planetcal.flows.cli_options import (
    EXIT_FAILURE,
    EXIT_OK,
    OutputFormat,
    emit_rows,
    fail,
    format_option,
)
from planetcal.tasks.traffic.traps import TRAP_HELP

traffic_app = typer.Typer(help="Traffic: tracks on the road, speed traps, heatmaps.",
                          no_args_is_help=True)  # fmt: skip


@traffic_app.command("measure")
def measure_cmd(
    video: str = typer.Option(..., "--video", help="Video file, HLS/stream URL or frames folder."),
    out: Path = typer.Option(..., "--out", help="Folder for tracks, crossings and heatmaps."),
    camera: str | None = typer.Option(None, "--camera", help="Camera id in the catalog."),
    db: Path | None = typer.Option(None, "--db", help="Results catalog (planetcal run --db)."),
    record: Path | None = typer.Option(None, "--record", help="A record JSON instead of --db."),
    opencv: Path | None = typer.Option(
        None, "--opencv", help="An exported .opencv.yaml/.json (planetcal export) instead of --db."
    ),
    trap: list[str] = typer.Option(["auto"], "--trap", help=TRAP_HELP),
    fps: float | None = typer.Option(None, "--fps", help="Frame rate of a frames folder."),
    max_frames: int | None = typer.Option(None, "--max-frames", min=1, help="Stop after N."),
    fmt: OutputFormat = format_option(),
) -> None:
    """Detect and track vehicles, lift them onto the road plane, and print the speed-trap
    crossings; writes tracks.parquet, crossings.parquet and the heatmap files to --out."""
    from dataclasses import replace

    from planetcal.tasks.traffic.config import TrafficConfig
    from planetcal.tasks.traffic.measure import crossing_rows, measure_traffic

    try:
        if opencv is not None:
            from planetcal.tasks.export.opencv import record_from_opencv

            if db is not None or record is not None:
                raise ValueError("give one of --db, --record or --opencv")
            rec = record_from_opencv(opencv)
        else:
            rec = load_record(camera, db, record, None)
    except ValueError as e:
        fail(str(e))
    if rec.status != "accepted":
        fail(f"camera {rec.camera_id!r}: its calibration (run {rec.run_id}) is {rec.status}"
             f" ({rec.reason}); calibrate it first", EXIT_FAILURE)  # fmt: skip
    cfg = replace(TrafficConfig(), fps=fps, max_frames=max_frames)
    try:
        result = measure_traffic(video, rec, out, cfg, trap)
    except ValueError as e:
        fail(str(e))
    rows = [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}
            for r in crossing_rows(result.camera_id, result.crossings)]  # fmt: skip
    title = (f"{result.camera_id}: {len(rows)} crossings in {result.duration_s:.1f} s of video "
             f"({len(result.tracks)} tracks, {result.real_time_factor:.1f}x real time)")  # fmt: skip
    emit_rows(rows, fmt, title=title, json_doc={"camera_id": result.camera_id,
              "crossings": rows, "files": {k: str(v) for k, v in result.files.items()}})  # fmt: skip
    raise typer.Exit(EXIT_OK)


@traffic_app.command("run")
def run_cmd(
    catalog: str = typer.Option(..., "--catalog", help="Camera catalog (Parquet or CSV)."),
    db: Path = typer.Option(..., "--db", help="DuckDB results catalog (with calibrations)."),
    duration: float = typer.Option(60.0, "--duration", min=0.04, help="Seconds per camera."),
    period: float = typer.Option(900.0, "--period", min=1.0, help="Counts period (seconds)."),
    trap: list[str] = typer.Option(["auto"], "--trap", help=TRAP_HELP),
    runs_dir: Path | None = typer.Option(None, "--runs-dir", help="Run folders (DB's runs/)."),
    resume: str | None = typer.Option(None, "--resume", help="Resume this run id."),
    workers: int | None = typer.Option(None, "--workers", min=1, help="Local Dask workers."),
    dask_address: str | None = typer.Option(None, "--dask-address", help="Dask scheduler."),
    fmt: OutputFormat = format_option(),
) -> None:
    """Measure every calibrated camera's traffic for --duration seconds over Dask and
    ingest the crossings and per-period counts into --db (tables traffic_crossings,
    traffic_counts). Cameras without an accepted calibration are skipped with that reason."""
    from planetcal.catalog.cameras import CatalogFileError
    from planetcal.catalog.db import CatalogDBError
    from planetcal.flows import traffic as tf
    from planetcal.flows.task_runner import make_task_runner

    if "://" not in catalog and not Path(catalog).is_file():
        fail(f"--catalog {catalog} does not exist (a Parquet or CSV camera catalog)")
    if not db.is_file():
        fail(f"--db {db} does not exist: calibrate first with `planetcal run --db`")
    runner = make_task_runner(workers, 1, dask_address, None)
    try:
        summary = tf.traffic.with_options(task_runner=runner)(
            catalog, str(db), duration, str(runs_dir) if runs_dir else None, period,
            tuple(trap), resume,
        )  # fmt: skip
    except (CatalogFileError, CatalogDBError, ValueError) as e:
        fail(str(e))
    rows = summary["cameras"]
    title = f"{summary['run_id']}: {len(rows)} cameras, ingested {summary['counts']}"
    emit_rows(rows, fmt, title=title, json_doc=summary)
    failed = any(r["status"] == "failed" for r in rows)
    raise typer.Exit(EXIT_FAILURE if failed else EXIT_OK)


def register(app: typer.Typer) -> None:
    app.add_typer(traffic_app, name="traffic")
