"""The ``watch`` Prefect flow: for every calibrated camera, is its view still the one its
calibration was made in? (:mod:`planetcal.tasks.watch`)

1. reads the camera catalog and, from the DuckDB catalog (read-only, in the flow process),
   each camera's current accepted calibration, its earlier ones (PTZ presets) and the
   digest of its last checked frame (frozen check);
2. fans the cameras out in chunks over Dask; each chunk writes ``view_checks`` parts
   (and calibrations made current again by a preset) under ``STORE/watch/RUN_ID``;
3. ingests the run's parts in one transaction, like ``run``.

``planetcal run --due view-changed`` then recalibrates only the cameras that moved.
"""

from __future__ import annotations

import os
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow, task

from planetcal.catalog.cameras import read_cameras
from planetcal.flows.task_runner import default_task_runner
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.store import ArtifactStore, default_store_url
from planetcal.tasks.record import CalibrationRecord
from planetcal.tasks.watch.check_camera import WatchTask, watch_cameras
from planetcal.tasks.watch.config import WatchConfig

log = get_logger(__name__)

ACCEPTED_SQL = """
SELECT * FROM calibrations WHERE status = 'accepted' ORDER BY camera_id, created_at DESC
"""
PREVIOUS_SQL = "SELECT camera_id, frame_sha256 FROM latest_view_checks"


def watch_tasks(catalog: str, db: str) -> list[WatchTask]:
    """One task per enabled camera of ``catalog`` that has an accepted calibration in
    ``db`` (newest first; the newest is current, the others are preset candidates)."""
    from planetcal.catalog.db import query
    from planetcal.flows.due import camera_task

    cat = read_cameras(catalog)
    if not Path(db).exists():
        return []
    accepted: dict[str, list[CalibrationRecord]] = {}
    for r in query(db, ACCEPTED_SQL).to_pylist():
        if r.get("created_at") is not None:
            r["created_at"] = r["created_at"].isoformat()
        accepted.setdefault(r["camera_id"], []).append(CalibrationRecord.from_row(r))
    previous = {r["camera_id"]: r["frame_sha256"] for r in query(db, PREVIOUS_SQL).to_pylist()}
    out = []
    for row in cat.rows:
        recs = accepted.get(row.camera_id)
        if not row.enabled or not recs:
            continue
        # Earlier calibrations of one view repeat; the newest of each frame is enough.
        seen, earlier = {recs[0].frame_sha256}, []
        for rec in recs[1:]:
            if rec.frame_sha256 not in seen:
                seen.add(rec.frame_sha256)
                earlier.append(rec)
        uri = camera_task(cat, row).image_uri
        out.append(WatchTask(row.camera_id, uri, recs[0], tuple(earlier),
                             previous.get(row.camera_id)))  # fmt: skip
    return out


@task(retries=1, retry_delay_seconds=5)
def check_chunk(
    tasks: list[WatchTask], store_url: str, run_id: str, run_dir: str, part: str
) -> dict[str, str]:
    """One chunk's checks on a worker: parts written, outcomes returned."""
    return watch_cameras(tasks, ArtifactStore(store_url), run_id, run_dir, part, WatchConfig())


@flow(name="watch", task_runner=default_task_runner())  # type: ignore[arg-type]
def watch(catalog: str, db: str, store: str | None = None, chunk_size: int = 20) -> dict[str, Any]:
    """Check every calibrated camera of ``catalog`` against ``db`` and ingest the results;
    returns the summary (run id, outcome counts, cameras per outcome)."""
    from planetcal.catalog.db import ingest_run

    db = str(Path(db).expanduser().resolve())
    cat_uri = catalog if "://" in catalog else str(Path(catalog).expanduser().resolve())
    art = ArtifactStore(store if store else default_store_url())
    started = datetime.now(UTC)
    run_id = "watch-" + started.strftime("%Y%m%dT%H%M%S%fZ")
    local = art.local_path(f"watch/{run_id}")
    run_dir = local if local is not None else art.cache_dir / "watch" / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    tasks = watch_tasks(cat_uri, db)
    chunks = [tasks[i : i + chunk_size] for i in range(0, len(tasks), chunk_size)]
    futures = [
        check_chunk.submit(c, art.url, run_id, os.fspath(run_dir), f"chunk-{k:05d}")
        for k, c in enumerate(chunks)
    ]
    outcomes: dict[str, str] = {}
    for f in futures:
        outcomes.update(f.result())
    row = {"run_id": run_id, "status": "watch", "started_at": started,
           "finished_at": datetime.now(UTC), "catalog_uri": cat_uri,
           "run_dir": os.fspath(run_dir)}  # fmt: skip
    ingest_run(db, run_dir, row)
    counts = dict(Counter(outcomes.values()))
    log.info("watch %s: %d cameras checked: %s", run_id, len(outcomes),
             ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "none")  # fmt: skip
    return {"run_id": run_id, "cameras": len(outcomes), "counts": counts,
            "moved": sorted(c for c, o in outcomes.items() if o == "moved")}  # fmt: skip
