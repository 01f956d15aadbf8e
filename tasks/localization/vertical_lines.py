"""Vertical lines in a frame: a cue to the camera's tilt, roll and principal point that
needs no 3D point.

A traffic camera sees mostly the road, and from points on one plane the principal point,
the tilt and the focal length trade off against one another (the true intrinsics fit the
worst synthcutc cameras' inliers within 0.1-0.2 px RMS of a camera 2-3 deg off). Poles,
building edges and window frames are vertical in the world, so their images pass through
the vanishing point of the ENU up direction, ``K R_cam_from_enu (0, 0, 1)``, wherever
they stand: a cue the model's points do not give. On the estimated synthcutc cameras the
segments vertical under the truth scatter by 0.4-0.5 deg about that vanishing point on
the worst cameras against 0.1-0.2 deg on good ones, and by about 0.05 deg under the truth.

Segments are found by OpenCV's line segment detector; one is taken for vertical when the
current camera puts it within a few tenths of a degree of the vanishing point (chosen
again as the camera improves). Each adds one residual: the distance in frame pixels of
its (undistorted) end points from the line through its midpoint and the vanishing point.

Shapes: ``segments`` (S, 2, 2) end points in distorted pixels (centres at +0.5, as
:mod:`planetcal.tasks.geo`); ``params`` the 14-vector of
:data:`planetcal.tasks.localization.projection.PARAM_NAMES`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics

FloatArray = NDArray[np.float64]

_UP_ENU = np.array([0.0, 0.0, 1.0])


def detect_segments(image: NDArray[np.uint8], min_length_frac: float) -> FloatArray:
    """Straight segments (S, 2, 2) of an (H, W, 3) RGB or (H, W) grey frame at least
    ``min_length_frac`` of its width long, in distorted pixels with centres at +0.5."""
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    found = cv2.createLineSegmentDetector().detect(grey)[0]
    if found is None:
        return np.zeros((0, 2, 2))
    segs = found.reshape(-1, 2, 2).astype(np.float64) + 0.5
    length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
    return segs[length >= min_length_frac * grey.shape[1]]


def _undistorted_ends(params: FloatArray, segments: FloatArray) -> FloatArray:
    """End points (S, 2, 2) in normalized undistorted coordinates (NaN beyond the lens's
    monotonic radius); they depend on ``params[:8]``, the intrinsics, alone."""
    # The frame's size does not enter the undistortion; NaN where the lens folds over or
    # 8 Newton steps do not converge (they do within 5 for synthcutc's k1 -0.34 lens; the
    # joint refinement evaluates this some 1,000 times, and 30 steps took 4x as long).
    cam = CameraIntrinsics(1, 1, *(float(x) for x in params[:8]))
    xy = cam.normalized_from_pixel(segments.reshape(-1, 2))
    return cam.undistort(xy, iterations=8).reshape(-1, 2, 2)


def _offsets(
    params: FloatArray, segments: FloatArray, ends: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Per segment: the signed distance (normalized units) of its first end point from the
    line through its midpoint and the vertical vanishing point, and its half length (NaN
    for a segment with an end point beyond the lens's monotonic radius). ``ends``: the
    segments' :func:`_undistorted_ends` under ``params``, when known."""
    if ends is None:
        ends = _undistorted_ends(params, segments)
    a, b = ends[:, 0], ends[:, 1]
    m = 0.5 * (a + b)
    v = Rotation.from_rotvec(params[8:11]).as_matrix() @ _UP_ENU  # homogeneous VP
    # Line through [m, 1] and v: l = [m, 1] x v.
    lx = m[:, 1] * v[2] - v[1]
    ly = v[0] - m[:, 0] * v[2]
    lz = m[:, 0] * v[1] - m[:, 1] * v[0]
    norm = np.maximum(np.hypot(lx, ly), 1e-12)
    dist = (lx * a[:, 0] + ly * a[:, 1] + lz) / norm
    half = 0.5 * np.linalg.norm(b - a, axis=1)
    return dist, half


def angles_deg(params: FloatArray, segments: FloatArray) -> FloatArray:
    """Angle (S,) in degrees between each undistorted segment and the direction from its
    midpoint to the vertical vanishing point of the camera ``params``."""
    if len(segments) == 0:
        return np.zeros(0)
    dist, half = _offsets(params, segments)
    return np.degrees(np.arcsin(np.clip(np.abs(dist) / np.maximum(half, 1e-12), 0.0, 1.0)))


def residuals_px(params: FloatArray, segments: FloatArray, sigma_px: float) -> FloatArray:
    """One residual (S,) per segment: its end points' distance in pixels (at the frame's
    focal length) from the line through its midpoint and the vertical vanishing point,
    over ``sigma_px``."""
    return SegmentResiduals(segments, sigma_px)(params)


class SegmentResiduals:
    """:func:`residuals_px` of one set of segments, for a solver that evaluates it many
    times: the undistorted end points are kept for the last few intrinsics.

    The joint refinement's finite differences move the pose in 6 of every 14 evaluations,
    and those leave the undistortion (80 % of an evaluation's time) as it was.
    """

    _KEEP = 16  # more than one pass of finite differences asks for

    def __init__(self, segments: FloatArray, sigma_px: float) -> None:
        self.segments = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
        self.sigma_px = sigma_px
        self._ends: dict[bytes, FloatArray] = {}

    def __call__(self, params: FloatArray) -> FloatArray:
        if len(self.segments) == 0:
            return np.zeros(0)
        key = np.asarray(params[:8], dtype=np.float64).tobytes()
        ends = self._ends.get(key)
        if ends is None:
            ends = _undistorted_ends(params, self.segments)
            if len(self._ends) >= self._KEEP:
                del self._ends[next(iter(self._ends))]
            self._ends[key] = ends
        dist, _ = _offsets(params, self.segments, ends)
        f = 0.5 * (params[0] + params[1])
        # A segment the lens cannot undistort (a trial step past the fold-over) weighs
        # nothing.
        return np.nan_to_num(f * dist / self.sigma_px, nan=0.0)


def select_vertical(params: FloatArray, segments: FloatArray, max_angle_deg: float) -> FloatArray:
    """The segments (K, 2, 2) within ``max_angle_deg`` of the camera's vertical vanishing
    point that lie in the frame's lens where it is monotonic (finite undistortion)."""
    if len(segments) == 0:
        return segments
    ang = angles_deg(params, segments)
    keep = np.isfinite(ang) & (ang <= max_angle_deg)
    return segments[keep]
