"""Measuring on the road through a calibration record: pixels to road points (site ENU
metres, WGS84) and back, distances and areas on the road, the horizon line.

The one implementation of pixel <-> road geometry; evaluation, inspection, exports, the
notebooks and the ``measure`` command call it. Conventions are :mod:`planetcal.tasks.geo`'s:
pixels are continuous with centres at +0.5; "distorted" pixels are those of the camera's
own frame, "undistorted" those of the same camera without distortion (same K). The road
plane is ``n . p + d = 0`` in the site's ENU frame with ``n`` pointing up.

``rec`` is anything with :class:`planetcal.tasks.record.CalibrationRecord`'s fields.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.ground.homography import camera_on_road, ground_homography, ground_points

FloatArray = NDArray[np.float64]


class AboveHorizonError(ValueError):
    """Pixels whose rays do not meet the road in front of the camera (at or above the
    horizon, or outside the distortion's valid range); ``pixels`` (M, 2) holds them."""

    def __init__(self, message: str, pixels: FloatArray) -> None:
        super().__init__(message)
        self.pixels = pixels


class NoRoadPlaneError(ValueError):
    """A calibration without a road plane (its site model found none, or the record lacks
    the plane's fields): it has intrinsics and pose, but nothing can be measured on the
    road through it."""


_PLANE_FIELDS = ("plane_nx", "plane_ny", "plane_nz", "plane_d")


def check_has_road_plane(rec: Any) -> None:
    """:class:`NoRoadPlaneError` naming the camera, the reason and the fix when ``rec`` has
    intrinsics and a pose but no road plane; measurement, traffic, overlays and exports
    all call this first. A record without intrinsics or pose is left to the caller."""
    if any(getattr(rec, k, None) is None for k in ("width", "height", "fx", "qw", "tx")):
        return
    missing = [k for k in _PLANE_FIELDS if getattr(rec, k, None) is None]
    if getattr(rec, "ground_model", None) != "none" and not missing:
        return
    why = getattr(rec, "ground_reason", None) or f"it has no {', '.join(missing)}"
    raise NoRoadPlaneError(
        f"calibration of camera {getattr(rec, 'camera_id', '?')!r} has no road plane ({why}): "
        "its intrinsics and pose hold, but measuring on the road needs a site model with a "
        "road plane; recalibrate with imagery that sees more of the road"
    )


class OutsideFrameError(ValueError):
    """Pixels outside the frame ``[0, width] x [0, height]``; ``pixels`` (M, 2) holds them."""

    def __init__(self, message: str, pixels: FloatArray) -> None:
        super().__init__(message)
        self.pixels = pixels


def _fmt_px(uv: FloatArray, limit: int = 5) -> str:
    shown = ", ".join(f"({u:g}, {v:g})" for u, v in uv[:limit])
    return shown + (f" and {len(uv) - limit} more" if len(uv) > limit else "")


def as_pixels(uv: ArrayLike) -> FloatArray:
    """Pixels as a float (N, 2) array; ValueError for any other shape or non-finite values."""
    a = np.asarray(uv, dtype=np.float64)
    if a.ndim == 1 and a.size == 2:
        a = a.reshape(1, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"pixels must be (N, 2) (u, v) pairs, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("pixels must be finite numbers")
    return a


@dataclass(frozen=True)
class RoadView:
    """A calibrated camera over its road plane, in the site's ENU frame.

    ``R_cam_from_enu`` (3, 3) and ``t_cam_from_enu`` (3,) metres map ENU to the OpenCV
    camera frame; ``normal`` (3,) unit, up; ``d`` metres; ``frame`` the site ENU frame.
    """

    camera_id: str
    intrinsics: CameraIntrinsics
    R_cam_from_enu: FloatArray
    t_cam_from_enu: FloatArray
    normal: FloatArray
    d: float
    frame: EnuFrame

    @classmethod
    def from_record(cls, rec: Any) -> RoadView:
        """ValueError naming the camera when the record has no intrinsics or pose, and
        :class:`NoRoadPlaneError` when it has no road plane."""
        check_has_road_plane(rec)
        intr, R, t, n, d = camera_on_road(rec)
        norm = float(np.linalg.norm(n))
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError(f"calibration of camera {rec.camera_id!r} has a degenerate road plane")
        frame = EnuFrame(
            float(rec.enu_origin_lat), float(rec.enu_origin_lon), float(rec.enu_origin_alt or 0.0)
        )
        return cls(str(rec.camera_id), intr, R, t, n / norm, d / norm, frame)

    @cached_property
    def centre_in_enu(self) -> FloatArray:
        """The camera centre (3,), ENU metres."""
        return np.asarray(-self.R_cam_from_enu.T @ self.t_cam_from_enu)

    @property
    def height_above_road_m(self) -> float:
        return float(self.normal @ self.centre_in_enu + self.d)

    def ground_points(self, uv: FloatArray) -> FloatArray:
        """Road points (N, 3), ENU metres, of distorted pixels (N, 2); NaN rows for misses."""
        return ground_points(
            self.intrinsics, self.R_cam_from_enu, self.t_cam_from_enu, self.normal, self.d, uv
        )

    def pixels_of(self, p_in_enu: FloatArray) -> FloatArray:
        """Distorted pixels (N, 2) of ENU points (N, 3); NaN rows for points behind the
        camera or beyond the distortion's monotonic range (fold-over ghosts)."""
        p_cam = p_in_enu @ self.R_cam_from_enu.T + self.t_cam_from_enu
        uv, valid = self.intrinsics.project(p_cam)
        uv[~valid] = np.nan
        return uv

    def horizon(self) -> FloatArray:
        """(a, b, c), a^2 + b^2 = 1, of the road plane's vanishing line in undistorted
        pixels: ``a u + b v + c = 0`` on it, > 0 on the road side (below the horizon)."""
        n_cam = self.R_cam_from_enu @ self.normal
        line = -np.linalg.inv(self.intrinsics.K).T @ n_cam
        ab = float(np.hypot(line[0], line[1]))
        if ab < 1e-12:
            # Looking straight down or up: the vanishing line is at infinity.
            return np.array([0.0, 0.0, float(np.sign(line[2]) or 1.0)])
        return np.asarray(line / ab)

    def homography(self) -> FloatArray:
        """3x3 H, [E, N, 1] ~ H [u, v, 1] for undistorted pixels of road points."""
        return ground_homography(
            self.intrinsics, self.R_cam_from_enu, self.t_cam_from_enu, self.normal, self.d
        )


def road_view(rec: Any) -> RoadView:
    """The record's :class:`RoadView` (ValueError naming the camera if it cannot measure)."""
    return RoadView.from_record(rec)


def pixels_outside_frame(rec: Any, uv: ArrayLike) -> NDArray[np.bool_]:
    """(N,) True for pixels outside the frame ``[0, width] x [0, height]``."""
    p = as_pixels(uv)
    w, h = float(rec.width), float(rec.height)
    return np.asarray((p[:, 0] < 0) | (p[:, 0] > w) | (p[:, 1] < 0) | (p[:, 1] > h))


def check_in_frame(rec: Any, uv: ArrayLike) -> FloatArray:
    """The pixels (N, 2), or :class:`OutsideFrameError` naming those outside the frame."""
    p = as_pixels(uv)
    out = pixels_outside_frame(rec, p)
    if out.any():
        raise OutsideFrameError(
            f"camera {rec.camera_id!r}: pixel(s) {_fmt_px(p[out])} outside the "
            f"{rec.width}x{rec.height} frame (u in [0, {rec.width}], v in [0, {rec.height}])",
            p[out],
        )
    return p


def pixel_to_ground(rec: Any, uv: ArrayLike, *, allow_misses: bool = False) -> FloatArray:
    """Road points (N, 3), site ENU metres, of distorted pixels ``uv`` (N, 2).

    Each pixel is undistorted, cast as a ray from the camera centre and intersected with
    the road plane. Raises :class:`AboveHorizonError` naming the pixels whose ray does not
    meet the road in front of the camera, unless ``allow_misses`` (then their rows are NaN).
    """
    p = as_pixels(uv)
    pts = road_view(rec).ground_points(p)
    miss = ~np.isfinite(pts).all(axis=1)
    if miss.any() and not allow_misses:
        raise AboveHorizonError(
            f"camera {rec.camera_id!r}: pixel(s) {_fmt_px(p[miss])} at or above the horizon "
            "(their rays do not meet the road): pick pixels on the road, below the horizon",
            p[miss],
        )
    return pts


def pixel_to_wgs84(rec: Any, uv: ArrayLike, *, allow_misses: bool = False) -> FloatArray:
    """(N, 3) latitude, longitude (degrees) and ellipsoidal altitude (metres) of the road
    points of distorted pixels ``uv`` (N, 2); raises as :func:`pixel_to_ground`."""
    pts = pixel_to_ground(rec, uv, allow_misses=allow_misses)
    out = np.full_like(pts, np.nan)
    ok = np.isfinite(pts).all(axis=1)
    if ok.any():
        out[ok] = road_view(rec).frame.wgs84_from_enu(pts[ok])
    return out


def ground_to_pixel(rec: Any, xyz: ArrayLike) -> FloatArray:
    """Distorted pixels (N, 2) of site ENU points ``xyz`` (N, 3) metres; NaN rows for
    points behind the camera or beyond the distortion's valid range."""
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return road_view(rec).pixels_of(p)


def wgs84_to_pixel(rec: Any, lat_lon_alt: ArrayLike) -> FloatArray:
    """Distorted pixels (N, 2) of WGS84 points (N, 3): degrees, degrees, metres; an (N, 2)
    input (lat, lon) is put on the road plane. NaN rows as :func:`ground_to_pixel`."""
    a = np.atleast_2d(np.asarray(lat_lon_alt, dtype=np.float64))
    view = road_view(rec)
    if a.shape[1] == 2:
        # The altitude of the road under (lat, lon), by one correction from the origin's:
        # east/north of a point move with its altitude (the vertical turns over the site).
        alt = np.full(len(a), view.frame.alt_m)
        enu = view.frame.enu_from_wgs84(a[:, 0], a[:, 1], alt)
        alt += road_height(view, enu[:, :2]) - enu[:, 2]
        enu = view.frame.enu_from_wgs84(a[:, 0], a[:, 1], alt)
        enu[:, 2] = road_height(view, enu[:, :2])
    elif a.shape[1] == 3:
        enu = view.frame.enu_from_wgs84(a[:, 0], a[:, 1], a[:, 2])
    else:
        raise ValueError(f"WGS84 points must be (N, 2) lat, lon or (N, 3) with alt, got {a.shape}")
    return view.pixels_of(enu)


def road_height(view: RoadView, en: FloatArray) -> FloatArray:
    """Up coordinate (N,) metres of the road plane under east/north points (N, 2)."""
    n = view.normal
    if abs(n[2]) < 1e-9:
        raise ValueError(f"camera {view.camera_id!r}: road plane is vertical")
    return np.asarray(-(en @ n[:2] + view.d) / n[2])


def horizon_line(rec: Any) -> FloatArray:
    """(3,) ``(a, b, c)`` with ``a u + b v + c = 0`` on the horizon of the road plane, in
    UNDISTORTED pixels (centres at +0.5), ``a^2 + b^2 = 1``; positive below the horizon
    (on the road's side). A camera looking straight down gives ``(0, 0, 1)``."""
    return road_view(rec).horizon()


def image_to_ground_homography(rec: Any) -> FloatArray:
    """(3, 3) H with ``[E, N, 1] ~ H [u, v, 1]`` for UNDISTORTED pixels of road points
    (ENU metres): the ``ground_homography`` the record stores, from its geometry."""
    return road_view(rec).homography()


def road_distances(rec: Any, uv: ArrayLike) -> FloatArray:
    """(N - 1,) metres between the road points of consecutive pixels of ``uv`` (N, 2);
    raises :class:`AboveHorizonError` as :func:`pixel_to_ground`."""
    pts = pixel_to_ground(rec, uv)
    return np.asarray(np.linalg.norm(np.diff(pts, axis=0), axis=1))


def ground_distance(rec: Any, a: ArrayLike, b: ArrayLike) -> float:
    """Metres on the road between the points of pixels ``a`` and ``b`` (each (u, v))."""
    return float(road_distances(rec, np.array([a, b], dtype=np.float64).reshape(2, 2))[0])


def polygon_area_on_plane(pts: FloatArray, normal: FloatArray) -> float:
    """Area (m^2) of a simple polygon with vertices ``pts`` (N, 3) on a plane of unit
    ``normal`` (3,), in vertex order (either orientation)."""
    if len(pts) < 3:
        return 0.0
    c = pts - pts.mean(axis=0)
    cross = np.cross(c, np.roll(c, -1, axis=0)).sum(axis=0)
    return float(abs(cross @ normal) / 2.0)


def road_area(rec: Any, uv: ArrayLike) -> float:
    """Area (m^2) on the road of the polygon whose vertices are distorted pixels ``uv``
    (N >= 3, in order around it); its edges are straight on the road, not in the frame."""
    p = as_pixels(uv)
    if len(p) < 3:
        raise ValueError(f"an area needs 3 or more pixels, got {len(p)}")
    return polygon_area_on_plane(pixel_to_ground(rec, p), road_view(rec).normal)
