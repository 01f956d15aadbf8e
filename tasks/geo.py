"""Coordinate frames and conventions, written down once for the whole project.

Frames
------
* **WGS84**: latitude, longitude in degrees, altitude in metres above the WGS84
  ellipsoid (EPSG:4979). What people read and write.
* **ECEF**: earth-centred, earth-fixed metres (EPSG:4978). How poses are stored.
* **ENU**: a local east-north-up frame in metres, tangent at a site's anchor
  point. Every computation of a site happens here. ``x`` east, ``y`` north, ``z`` up.

Cameras
-------
* Camera axes are OpenCV's and COLMAP's: ``x`` right, ``y`` down, ``z`` forward
  along the optical axis.
* Pixel coordinates are continuous with the image's top-left *corner* at
  ``(0, 0)``: the centre of the pixel in column ``i``, row ``j`` is at
  ``(i + 0.5, j + 0.5)`` (COLMAP's convention). A centred principal point is
  ``cx = width / 2``. OpenCV functions that address pixel centres by integers
  (``cv2.remap``, array indexing) need ``-0.5``.
* Transforms are named ``b_from_a``: ``p_in_b = R_b_from_a @ p_in_a + t``.
* **heading** is the compass azimuth of the optical axis in degrees, clockwise
  from north; **tilt** the angle of the optical axis below the horizon
  (positive looking down); **roll** the rotation about the optical axis,
  positive when the image's right side goes down (clockwise seen from behind).

Panoramas
---------
* Equirectangular, width = 2 x height. Column ``u`` (continuous, as above) has
  azimuth ``heading + (u / W - 0.5) * 360`` degrees: the centre column looks
  along the panorama's heading and azimuth increases to the right (Mapillary's
  and Google's convention). Row ``v`` has elevation ``(0.5 - v / H) * 180``.
* The **panorama frame** has camera-like axes: ``z`` along the centre column's
  direction at the horizon, ``x`` to its right, ``y`` down. A levelled panorama
  with heading ``h`` has ``world_from_pano = world_from_cam_rotation(h, 0, 0)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pyproj
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

UP_IN_ENU: FloatArray = np.array([0.0, 0.0, 1.0])

_ECEF_FROM_WGS84 = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
_WGS84_FROM_ECEF = pyproj.Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)


def _as_points(a: ArrayLike, dim: int = 3) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"expected an array of shape (N, {dim}), got {np.shape(a)}")
    return arr


def ecef_from_wgs84(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> FloatArray:
    """WGS84 (degrees, metres above the ellipsoid) -> ECEF metres, shape (N, 3)."""
    lat = np.atleast_1d(np.asarray(lat_deg, dtype=np.float64))
    lon = np.atleast_1d(np.asarray(lon_deg, dtype=np.float64))
    alt = np.broadcast_to(np.atleast_1d(np.asarray(alt_m, dtype=np.float64)), lat.shape)
    x, y, z = _ECEF_FROM_WGS84.transform(lon, lat, alt)
    return np.stack([x, y, z], axis=-1)


def wgs84_from_ecef(p_in_ecef: ArrayLike) -> FloatArray:
    """ECEF metres (N, 3) -> (N, 3) columns lat_deg, lon_deg, alt_m."""
    p = _as_points(p_in_ecef)
    lon, lat, alt = _WGS84_FROM_ECEF.transform(p[:, 0], p[:, 1], p[:, 2])
    return np.stack([lat, lon, alt], axis=-1)


def ecef_from_enu_rotation(lat_deg: float, lon_deg: float) -> FloatArray:
    """Rotation (3, 3) whose columns are east, north, up at (lat, lon), in ECEF axes."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    east = [-sl, cl, 0.0]
    north = [-sp * cl, -sp * sl, cp]
    up = [cp * cl, cp * sl, sp]
    return np.array([east, north, up], dtype=np.float64).T


@dataclass(frozen=True)
class EnuFrame:
    """A local east-north-up frame anchored at a WGS84 point (degrees, metres)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0) or not (-180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"ENU origin out of range: lat={self.lat_deg}, lon={self.lon_deg}")
        if not np.isfinite([self.lat_deg, self.lon_deg, self.alt_m]).all():
            raise ValueError("ENU origin must be finite")

    @cached_property
    def _enu_from_ecef_pipeline(self) -> pyproj.Transformer:
        pipeline = (
            "+proj=topocentric +ellps=WGS84 "
            f"+lat_0={self.lat_deg!r} +lon_0={self.lon_deg!r} +h_0={self.alt_m!r}"
        )
        return pyproj.Transformer.from_pipeline(pipeline)

    @property
    def origin_in_ecef(self) -> FloatArray:
        """The anchor point in ECEF metres, shape (3,)."""
        return ecef_from_wgs84(self.lat_deg, self.lon_deg, self.alt_m)[0]

    @property
    def ecef_from_enu_rotation(self) -> FloatArray:
        """Rotation (3, 3) taking ENU axes to ECEF axes at the anchor."""
        return ecef_from_enu_rotation(self.lat_deg, self.lon_deg)

    def enu_from_wgs84(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike
    ) -> FloatArray:
        """WGS84 -> ENU metres, shape (N, 3)."""
        return self.enu_from_ecef(ecef_from_wgs84(lat_deg, lon_deg, alt_m))

    def wgs84_from_enu(self, p_in_enu: ArrayLike) -> FloatArray:
        """ENU metres (N, 3) -> (N, 3) columns lat_deg, lon_deg, alt_m."""
        return wgs84_from_ecef(self.ecef_from_enu(p_in_enu))

    def enu_from_ecef(self, p_in_ecef: ArrayLike) -> FloatArray:
        """ECEF metres (N, 3) -> ENU metres (N, 3)."""
        p = _as_points(p_in_ecef)
        e, n, u = self._enu_from_ecef_pipeline.transform(p[:, 0], p[:, 1], p[:, 2])
        return np.stack([e, n, u], axis=-1)

    def ecef_from_enu(self, p_in_enu: ArrayLike) -> FloatArray:
        """ENU metres (N, 3) -> ECEF metres (N, 3)."""
        p = _as_points(p_in_enu)
        x, y, z = self._enu_from_ecef_pipeline.transform(
            p[:, 0], p[:, 1], p[:, 2], direction=pyproj.enums.TransformDirection.INVERSE
        )
        return np.stack([x, y, z], axis=-1)

    def cam_from_ecef(
        self, R_cam_from_enu: ArrayLike, t_cam_from_enu: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Re-express a pose ``cam_from_enu`` (R (3,3), t (3,)) as ``cam_from_ecef``."""
        R = np.asarray(R_cam_from_enu, dtype=np.float64)
        t = np.asarray(t_cam_from_enu, dtype=np.float64).reshape(3)
        R_enu_from_ecef = self.ecef_from_enu_rotation.T
        R_out = R @ R_enu_from_ecef
        t_out = t - R_out @ self.origin_in_ecef
        return R_out, t_out

    def cam_from_enu(
        self, R_cam_from_ecef: ArrayLike, t_cam_from_ecef: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Inverse of :meth:`cam_from_ecef`."""
        R = np.asarray(R_cam_from_ecef, dtype=np.float64)
        t = np.asarray(t_cam_from_ecef, dtype=np.float64).reshape(3)
        R_out = R @ self.ecef_from_enu_rotation
        t_out = t + R @ self.origin_in_ecef
        return R_out, t_out


# --- rotations ------------------------------------------------------------------


def rot_x(angle_rad: float) -> FloatArray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> FloatArray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> FloatArray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Camera looking north, level: x_cam -> east, y_cam -> down, z_cam -> north.
_ENU_FROM_CAM_NORTH_LEVEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def world_from_cam_rotation(heading_deg: float, tilt_deg: float, roll_deg: float) -> FloatArray:
    """Rotation (3, 3) ENU <- camera for a heading, tilt (down +) and roll, degrees."""
    return (
        rot_z(-np.radians(heading_deg))
        @ _ENU_FROM_CAM_NORTH_LEVEL
        @ rot_x(-np.radians(tilt_deg))
        @ rot_z(np.radians(roll_deg))
    )


def heading_tilt_roll_from_world_from_cam(
    R_world_from_cam: ArrayLike,
) -> tuple[float, float, float]:
    """Inverse of :func:`world_from_cam_rotation`: (heading in [0, 360), tilt, roll) in degrees."""
    R = _ENU_FROM_CAM_NORTH_LEVEL.T @ np.asarray(R_world_from_cam, dtype=np.float64)
    # R = Rz'(-h) Rx(-t) Rz(r) where Rz' is a rotation about the base frame's -y axis (up).
    # Base frame axes: x east, y down(-up), z north; world up = -y_base.
    z_axis = R[:, 2]  # optical axis in base coords
    x_axis = R[:, 0]
    tilt = np.degrees(np.arcsin(np.clip(z_axis[1], -1.0, 1.0)))
    heading = np.degrees(np.arctan2(z_axis[0], z_axis[2])) % 360.0
    # Roll: angle of the camera's x axis below the horizontal right vector.
    R_ht = (
        _ENU_FROM_CAM_NORTH_LEVEL.T
        @ rot_z(-np.radians(heading))
        @ _ENU_FROM_CAM_NORTH_LEVEL
        @ rot_x(-np.radians(tilt))
    )
    x_in_ht = R_ht.T @ x_axis
    roll = np.degrees(np.arctan2(x_in_ht[1], x_in_ht[0]))
    return float(heading), float(tilt), float(roll)


def world_from_pano_rotation(
    heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> FloatArray:
    """Rotation ENU <- panorama frame; provider pitch is positive up (tilt = -pitch)."""
    return world_from_cam_rotation(heading_deg, -pitch_deg, roll_deg)


# --- equirectangular panoramas --------------------------------------------------


def ray_from_equirect(uv: ArrayLike, width: int, height: int) -> FloatArray:
    """Pixels (N, 2) of a W x H equirectangular image -> unit rays (N, 3) in the panorama frame."""
    p = _as_points(uv, 2)
    az = (p[:, 0] / width - 0.5) * 2.0 * np.pi
    el = (0.5 - p[:, 1] / height) * np.pi
    ce = np.cos(el)
    return np.stack([ce * np.sin(az), -np.sin(el), ce * np.cos(az)], axis=-1)


def equirect_from_ray(rays: ArrayLike, width: int, height: int) -> FloatArray:
    """Rays (N, 3) in the panorama frame (any length) -> pixels (N, 2), u in [0, W)."""
    d = _as_points(rays)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    az = np.arctan2(d[:, 0], d[:, 2])
    el = np.arcsin(np.clip(-d[:, 1], -1.0, 1.0))
    u = (az / (2.0 * np.pi) + 0.5) * width
    v = (0.5 - el / np.pi) * height
    return np.stack([np.mod(u, width), v], axis=-1)


def haversine_m(
    lat1: ArrayLike, lon1: ArrayLike, lat2: ArrayLike, lon2: ArrayLike
) -> NDArray[np.float64]:
    """Great-circle distance in metres on a sphere of the WGS84 mean radius (for search radii)."""
    r = 6_371_008.8
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp = p2 - p1
    dl = np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return np.asarray(2 * r * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0))), dtype=np.float64)
