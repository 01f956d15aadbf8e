"""PTZ presets: is the current view one the camera was calibrated in before?

A camera that cycles presets returns to views it had. When the current frame, read with
the intrinsics of an earlier accepted calibration, shows no rotation or zoom against that
calibration's reference frame (within ``preset_rotation_deg`` and ``zoom_limit``), that
calibration holds again and becomes current without recalibrating. Reading the frame with
each candidate's own intrinsics is what lets a zoomed preset match: with the current
calibration's focal length a return to a 1.6x preset would measure as a 1.6x zoom.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.record import CalibrationRecord
from planetcal.tasks.watch.config import WatchConfig
from planetcal.tasks.watch.view_check import (
    ViewCheck,
    ViewFeatures,
    compare_views,
    with_intrinsics,
)


def intrinsics_of(rec: CalibrationRecord) -> CameraIntrinsics:
    """The calibration's OpenCV intrinsics; ValueError when it has none."""
    vals = [rec.width, rec.height, rec.fx, rec.fy, rec.cx, rec.cy]
    if any(v is None for v in vals):
        raise ValueError(f"calibration {rec.run_id} of {rec.camera_id} has no intrinsics")
    return CameraIntrinsics(
        int(rec.width or 0), int(rec.height or 0), float(rec.fx or 0), float(rec.fy or 0),
        float(rec.cx or 0), float(rec.cy or 0), float(rec.k1 or 0), float(rec.k2 or 0),
        float(rec.p1 or 0), float(rec.p2 or 0),
    )  # fmt: skip


@dataclass(frozen=True)
class PresetMatch:
    """The earlier calibration the current view matches, and the check against it."""

    record: CalibrationRecord
    check: ViewCheck


def match_preset(
    current: ViewFeatures,
    earlier: Sequence[CalibrationRecord],
    reference_features: Callable[[CalibrationRecord], ViewFeatures | None],
    cfg: WatchConfig,
) -> PresetMatch | None:
    """The first of ``earlier`` (newest first) whose reference view the current one is,
    or None. ``current``: the current frame's features (under any intrinsics: they are
    read again with each candidate's); ``reference_features`` gives a calibration's
    reference frame features (None when its frame is not kept)."""
    for rec in earlier:
        ref = reference_features(rec)
        if ref is None:
            continue
        check = compare_views(ref, with_intrinsics(current, intrinsics_of(rec)), cfg)
        if (
            check.outcome == "unchanged"
            and check.rotation_deg is not None
            and check.rotation_deg < cfg.preset_rotation_deg
        ):
            return PresetMatch(rec, check)
    return None
