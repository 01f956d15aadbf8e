"""The ``traffic`` Prefect flow: camera catalog -> latest accepted calibrations -> one
traffic measurement per camera over Dask -> Parquet parts -> one ingest into DuckDB.

One run:

1. reads the camera catalog (bad rows are logged and skipped) and, from the DuckDB catalog
   (opened read-only, here in the flow, never by a worker), each camera's latest accepted
   calibration; a camera without one is skipped with that reason;
2. submits one task per camera to the task runner (a Dask ``LocalCluster`` by default):
   it measures ``duration_s`` seconds of the camera's video (the ``video_uri`` tag of its
   catalog row, else its ``image_uri``, which for a live camera is the stream) and writes
   its ``traffic_crossings`` and ``traffic_counts`` parts and a ``done.json`` into the run
   folder; a camera whose measurement raises is recorded failed with the reason, and the
   other cameras go on;
3. ingests the run's parts in ONE transaction (:func:`planetcal.catalog.db.ingest_run`).

The run folder is ``runs_dir/<run_id>/`` (``parts/``, ``cameras/<camera_id>/`` with the
measurement's files, ``cameras.json`` with every camera's outcome). Resuming a run
(``resume_run_id``) skips the cameras whose ``done.json`` is there.
"""

from __future__ import annotations

import json
import time
import traceback
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE

from planetcal.catalog.cameras import CameraRow, read_cameras
from planetcal.flows.runs import new_run_id
from planetcal.flows.task_runner import default_task_runner
from planetcal.tasks.record import CalibrationRecord

LATEST_SQL = "SELECT * FROM latest_calibrations"


@dataclass(frozen=True)
class CameraOutcome:
    """One camera of a traffic run: ``status`` measured, skipped or failed, and why."""

    camera_id: str
    status: str
    reason: str = ""
    crossings: int = 0
    duration_s: float = 0.0
    real_time_factor: float | None = None


def video_source(row: CameraRow) -> str:
    """The camera's video: its ``video_uri`` tag, else its ``image_uri``."""
    return row.tags.get("video_uri") or row.image_uri


def latest_calibrations(db: Path) -> dict[str, CalibrationRecord]:
    """Each camera's latest accepted calibration in the catalog ``db`` (read-only)."""
    from planetcal.catalog.db import query

    table = query(db, LATEST_SQL)
    return {str(r["camera_id"]): CalibrationRecord.from_row(r) for r in table.to_pylist()}


def measure_camera(
    row: CameraRow, rec: CalibrationRecord, run_dir: Path, run_id: str, duration_s: float,
    period_s: float, traps: tuple[str, ...] = ("auto",),
) -> CameraOutcome:  # fmt: skip
    """Measure one camera into ``run_dir`` and write its parts; a failure is an outcome."""
    from planetcal.tasks.traffic.catalog import write_traffic_parts
    from planetcal.tasks.traffic.config import TrafficConfig
    from planetcal.tasks.traffic.measure import measure_traffic

    out = run_dir / "cameras" / row.camera_id
    start = datetime.now(UTC)
    source = video_source(row)
    try:
        cfg = replace(TrafficConfig(), duration_s=duration_s)
        res = measure_traffic(source, rec, out, cfg, traps)
        write_traffic_parts(run_dir, run_id, row.camera_id, res.crossings, start, period_s,
                            res.duration_s, [t.trap_id for t in res.traps], rec.run_id,
                            source)  # fmt: skip
    except Exception as exc:  # noqa: BLE001 - one camera's failure must not stop the run
        reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        out.mkdir(parents=True, exist_ok=True)
        (out / "error.txt").write_text(traceback.format_exc())
        return CameraOutcome(row.camera_id, "failed", reason)
    outcome = CameraOutcome(row.camera_id, "measured", "", len(res.crossings), res.duration_s,
                            res.real_time_factor)  # fmt: skip
    (out / "done.json").write_text(json.dumps(asdict(outcome)))
    return outcome


@task(name="traffic-camera", cache_policy=NO_CACHE, task_run_name="traffic-{row.camera_id}")
def traffic_camera(
    row: CameraRow, rec: CalibrationRecord, run_dir: Path, run_id: str, duration_s: float,
    period_s: float, traps: tuple[str, ...],
) -> CameraOutcome:  # fmt: skip
    return measure_camera(row, rec, run_dir, run_id, duration_s, period_s, traps)


@flow(name="traffic", task_runner=default_task_runner(), log_prints=False)
def traffic(
    catalog: str, db: str, duration_s: float = 60.0, runs_dir: str | None = None,
    period_s: float = 900.0, traps: tuple[str, ...] = ("auto",),
    resume_run_id: str | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Measure the traffic of every camera of ``catalog`` with an accepted calibration in
    ``db`` for ``duration_s`` seconds and ingest the crossings and counts into ``db``.
    Returns the run's summary (run_id, run_dir, per-camera outcomes, ingest counts)."""
    from planetcal.catalog.db import ingest_run

    log = get_run_logger()
    dbp = Path(db)
    if not dbp.is_file():
        raise ValueError(f"--db {db} does not exist; calibrate first with `planetcal run --db`")
    run_id = resume_run_id or new_run_id()
    run_dir = Path(runs_dir or dbp.parent / "runs") / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    started = datetime.now(UTC)
    cams = read_cameras(catalog)
    for e in cams.errors:
        log.warning("camera catalog row %d (%s) skipped: %s", e.row, e.camera_id, e.reason)
    recs = latest_calibrations(dbp)
    outcomes: list[CameraOutcome] = []
    futures = []
    for row in cams.rows:
        done = run_dir / "cameras" / row.camera_id / "done.json"
        if not row.enabled:
            outcomes.append(CameraOutcome(row.camera_id, "skipped", "disabled in the catalog"))
        elif row.camera_id not in recs:
            outcomes.append(CameraOutcome(row.camera_id, "skipped", "no accepted calibration"))
        elif done.is_file():
            outcomes.append(CameraOutcome(**json.loads(done.read_text())))
        else:
            futures.append(traffic_camera.submit(row, recs[row.camera_id], run_dir, run_id,
                                                 duration_s, period_s, tuple(traps)))  # fmt: skip
    t0 = time.perf_counter()
    for f in futures:
        try:
            outcomes.append(f.result())
        except Exception as exc:  # noqa: BLE001 - a lost worker fails its camera only
            log.error("a traffic task failed: %s", exc)
            outcomes.append(CameraOutcome("?", "failed", f"{type(exc).__name__}: {exc}"))
    for o in outcomes:
        log.info("camera %s: %s %s", o.camera_id, o.status, o.reason)
    (run_dir / "cameras.json").write_text(json.dumps([asdict(o) for o in outcomes], indent=1))
    failed = any(o.status == "failed" for o in outcomes)
    row_ = {"run_id": run_id, "status": "finished_with_failures" if failed else "finished",
            "started_at": started, "finished_at": datetime.now(UTC), "catalog_uri": catalog,
            "run_dir": str(run_dir),
            "config_json": json.dumps({"flow": "traffic", "duration_s": duration_s,
                                       "period_s": period_s, "traps": list(traps)})}  # fmt: skip
    res = ingest_run(dbp, run_dir, row_)
    log.info("traffic run %s: %d cameras in %.1f s, ingested %s", run_id, len(outcomes),
             time.perf_counter() - t0, res.rows)  # fmt: skip
    return {"run_id": run_id, "run_dir": str(run_dir), "cameras": [asdict(o) for o in outcomes],
            "counts": res.rows}  # fmt: skip
