"""Ground tracks: each tracked box's ground contact point lifted onto the road plane
through the calibration (undistort -> ray -> plane, :mod:`planetcal.tasks.ground.measure`)
and smoothed.

The contact point is the midpoint of the box's bottom edge. For a vehicle on the road the
lowest point of its image is the bottom of the side of its footprint nearest the camera,
so this point lies on the road (its lift has no height error) and stays the same part of
the vehicle from frame to frame; it is not the footprint's centre, which would need the
vehicle's size. Speeds come from the smoothed track's derivative, which a constant offset
along the vehicle does not change.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.signal import savgol_filter

from planetcal.tasks.ground.measure import pixel_to_ground

FloatArray = NDArray[np.float64]


def contact_pixels(xyxy: FloatArray) -> FloatArray:
    """(N, 2) distorted pixels: midpoints of the bottom edges of boxes ``xyxy`` (N, 4)."""
    b = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    return np.column_stack([(b[:, 0] + b[:, 2]) / 2.0, b[:, 3]])


@dataclass(frozen=True)
class GroundTrack:
    """One vehicle's smoothed track on the road, on consecutive frames.

    ``frames`` (T,) indices, ``t_s`` (T,) seconds, ``uv`` (T, 2) contact pixels (observed,
    or interpolated over frames the tracker bridged), ``enu`` (T, 3) smoothed road points,
    site ENU metres, ``vel_en`` (T, 2) m/s, ``observed`` (T,) True where detected.
    """

    track_id: int
    frames: NDArray[np.int64]
    t_s: FloatArray
    uv: FloatArray
    enu: FloatArray
    vel_en: FloatArray
    observed: NDArray[np.bool_]

    @property
    def speed_mps(self) -> FloatArray:
        return np.asarray(np.linalg.norm(self.vel_en, axis=1))

    @property
    def travel_m(self) -> float:
        """Straight-line distance (metres) from the first to the last point."""
        return float(np.linalg.norm(self.enu[-1, :2] - self.enu[0, :2]))


def _odd_window(n_wanted: int, n: int, order: int) -> int:
    w = min(n_wanted, n if n % 2 else n - 1)
    w = w if w % 2 else w - 1
    return w if w > order else 0


def ground_track(
    rec: Any,
    track_id: int,
    frames: NDArray[np.int64],
    uv: FloatArray,
    fps: float,
    window_s: float,
    order: int = 2,
) -> GroundTrack | None:
    """The smoothed ground track of one tracker track: contact pixels ``uv`` (N, 2) on
    ``frames`` (N,) (increasing), interpolated in the image over missing frames, lifted
    to the road and smoothed with a Savitzky-Golay filter of ``window_s`` seconds (its
    first derivative is the velocity). None when fewer than ``order + 2`` points meet the
    road (a track on or above the horizon)."""
    frames = np.asarray(frames, dtype=np.int64)
    order_ix = np.argsort(frames, kind="stable")
    frames, uv = frames[order_ix], np.asarray(uv, dtype=np.float64)[order_ix]
    full = np.arange(frames[0], frames[-1] + 1, dtype=np.int64)
    observed = np.isin(full, frames)
    uv_full = np.column_stack(
        [np.interp(full, frames, uv[:, 0]), np.interp(full, frames, uv[:, 1])]
    )
    pts = pixel_to_ground(rec, uv_full, allow_misses=True)
    ok = np.isfinite(pts).all(axis=1)
    if ok.sum() < order + 2:
        return None
    # Keep the longest run of frames that meet the road; a track is not bridged over misses.
    idx = np.flatnonzero(ok)
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.r_[0, breaks + 1]
    ends = np.r_[breaks + 1, len(idx)]
    k = int(np.argmax(ends - starts))
    sel = idx[starts[k] : ends[k]]
    if len(sel) < order + 2:
        return None
    full, observed, uv_full, pts = full[sel], observed[sel], uv_full[sel], pts[sel]
    w = _odd_window(int(round(window_s * fps)) | 1, len(sel), order)
    if w:
        enu = savgol_filter(pts, w, order, axis=0, mode="interp")
        vel = savgol_filter(pts[:, :2], w, order, deriv=1, delta=1.0 / fps, axis=0, mode="interp")
    else:
        enu = pts
        vel = np.gradient(pts[:, :2], 1.0 / fps, axis=0)
    return GroundTrack(
        int(track_id), full, full / fps, uv_full, np.asarray(enu), np.asarray(vel), observed
    )
