"""One camera's view check on a worker: fetch, compare, derive, recognise a preset.

Workers never open DuckDB: :func:`watch_cameras` writes ``view_checks`` rows (and, for a
camera back at a preset, a copy of that earlier calibration as the current one) as
Parquet parts under the watch run's folder, for one ingest by the flow.

Reference frames live in the artifact store by content, ``frames/sha256/ab/<sha>``
(:func:`reference_frame_key`; the site job keeps every calibrated frame there). A camera
whose reference frame is not kept falls back to its catalog file when that file still has
the calibration's digest (a local still), else its check is ``unknown``.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.config import file_sha256
from planetcal.tasks.imagery.frame_checks import FrameError
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.store import ArtifactStore
from planetcal.tasks.record import CalibrationRecord
from planetcal.tasks.watch.config import WatchConfig
from planetcal.tasks.watch.derive import derived_pose
from planetcal.tasks.watch.presets import intrinsics_of, match_preset
from planetcal.tasks.watch.view_check import (
    ViewCheck,
    ViewFeatures,
    compare_views,
    frame_check_outcome,
    view_features,
)

log = get_logger(__name__)


@dataclass(frozen=True)
class WatchTask:
    """One camera to check: its frame URI, its current accepted calibration, its earlier
    accepted calibrations of other views (newest first), its last fetch's digest."""

    camera_id: str
    image_uri: str
    current: CalibrationRecord
    earlier: tuple[CalibrationRecord, ...] = ()
    previous_sha256: str | None = None


def reference_frame_key(sha256: str) -> str:
    """The store key of a calibration's frame, by its sha256."""
    return f"frames/sha256/{sha256[:2]}/{sha256}"


def _decode(data: bytes) -> NDArray[np.uint8] | None:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else np.asarray(img, np.uint8)


def reference_frame(
    store: ArtifactStore, rec: CalibrationRecord, fallback_uri: str | None = None
) -> NDArray[np.uint8] | None:
    """The frame (H, W, 3) BGR a calibration was made from, or None when it is not kept."""
    sha = rec.frame_sha256
    if not sha:
        return None
    key = reference_frame_key(sha)
    if store.exists(key):
        return _decode(store.read_bytes(key))
    if fallback_uri and "://" not in fallback_uri:
        p = Path(fallback_uri)
        if p.is_file() and file_sha256(p) == sha:
            data = p.read_bytes()
            store.write_bytes(key, data)
            return _decode(data)
    return None


def check_camera(
    task: WatchTask, store: ArtifactStore, run_id: str, cfg: WatchConfig, work: Path
) -> tuple[dict[str, Any], CalibrationRecord | None]:
    """The camera's ``view_checks`` row, and the earlier calibration made current again
    when its view is back (a copy under ``run_id``), else None."""
    from planetcal.tasks.imagery.frames import fetch_frame

    t_cpu = time.process_time()
    rec = task.current
    row: dict[str, Any] = {
        "run_id": run_id, "camera_id": task.camera_id, "checked_at": datetime.now(UTC),
        "reference_run_id": rec.run_id, "reference_frame_sha256": rec.frame_sha256,
    }  # fmt: skip
    restored: CalibrationRecord | None = None
    try:
        fr = fetch_frame(task.image_uri, work / f"{task.camera_id}.jpg", cfg.frame,
                         task.previous_sha256)  # fmt: skip
        row["frame_sha256"] = fr.sha256
        img = cv2.imread(str(fr.path), cv2.IMREAD_COLOR)
        check = _compare(task, store, img, cfg, row)
        if check.outcome == "moved":
            restored = _restore_preset(task, store, img, cfg, run_id, row)
    except FrameError as err:
        check = frame_check_outcome(err)
    row.update({k: v for k, v in check.to_row().items() if k != "R_cur_from_ref"})
    row["cpu_s"] = time.process_time() - t_cpu
    return row, restored


def _compare(
    task: WatchTask, store: ArtifactStore, img: Any, cfg: WatchConfig, row: dict[str, Any]
) -> ViewCheck:
    rec = task.current
    if img is None:
        return ViewCheck("offline", "the frame cannot be decoded")
    ref_img = reference_frame(store, rec, task.image_uri)
    if ref_img is None:
        return ViewCheck("unknown", f"reference frame of calibration {rec.run_id} is not kept")
    intr = intrinsics_of(rec)
    check = compare_views(view_features(ref_img, intr, cfg), view_features(img, intr, cfg), cfg)
    R = check.rotation_matrix()
    same_zoom = check.zoom_ratio is not None and abs(check.zoom_ratio - 1.0) < cfg.zoom_limit
    if check.outcome == "moved" and R is not None and same_zoom:
        try:
            row.update(derived_pose(rec, R))
        except ValueError as e:  # a calibration without a pose: nothing to derive
            log.info("camera %s: no derived pose: %s", task.camera_id, e)
    return check


def _restore_preset(
    task: WatchTask,
    store: ArtifactStore,
    img: Any,
    cfg: WatchConfig,
    run_id: str,
    row: dict[str, Any],
) -> CalibrationRecord | None:
    def features(rec: CalibrationRecord) -> ViewFeatures | None:
        ref = reference_frame(store, rec)
        return None if ref is None else view_features(ref, intrinsics_of(rec), cfg)

    earlier = [r for r in task.earlier if r.frame_sha256 != task.current.frame_sha256]
    if not earlier:
        return None
    match = match_preset(view_features(img, intrinsics_of(task.current), cfg), earlier,
                         features, cfg)  # fmt: skip
    if match is None:
        return None
    old = match.record
    row["preset_run_id"] = old.run_id
    log.info("camera %s: back at the view of calibration %s", task.camera_id, old.run_id)
    return replace(
        old,
        run_id=run_id,
        reason=f"preset: the view of calibration {old.run_id} again "
        f"({match.check.rotation_deg or 0.0:.3f} deg from its frame)",
        created_at=datetime.now(UTC).isoformat(),
    )


def watch_cameras(
    tasks: list[WatchTask], store: ArtifactStore, run_id: str, run_dir: str, part: str,
    cfg: WatchConfig | None = None,
) -> dict[str, str]:  # fmt: skip
    """Check ``tasks`` and write their rows as parts named ``part`` under ``run_dir``;
    returns camera id -> outcome (``preset`` for a camera whose earlier view is current
    again)."""
    from planetcal.catalog.parts import write_part

    cfg = cfg or WatchConfig()
    rows, restored = [], []
    with tempfile.TemporaryDirectory(prefix="planetcal-watch-") as tmp:
        for t in tasks:
            try:
                row, rec = check_camera(t, store, run_id, cfg, Path(tmp))
            except (OSError, ValueError, cv2.error) as e:
                row = {"run_id": run_id, "camera_id": t.camera_id, "checked_at": datetime.now(UTC),
                       "outcome": "unknown", "reason": f"check failed: {e}"}  # fmt: skip
                rec = None
            rows.append(row)
            if rec is not None:
                restored.append(rec)
    write_part(run_dir, "view_checks", rows, part)
    if restored:
        write_part(run_dir, "calibrations", restored, part)
    back = {r.camera_id for r in restored}
    return {r["camera_id"]: "preset" if r["camera_id"] in back else r["outcome"] for r in rows}
