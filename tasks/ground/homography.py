"""The road plane seen through a calibrated camera: pixel rays onto the plane, and the
image-to-ground homography stored in every calibration record.

Frames: ``R_cam_from_enu``/``t_cam_from_enu`` map site ENU metres to the OpenCV camera
frame; the plane is ``n . p + d = 0`` in ENU; pixel centres sit at +0.5.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics

FloatArray = NDArray[np.float64]


def ground_points(
    cam: CameraIntrinsics,
    R_cam_from_enu: FloatArray,
    t_cam_from_enu: FloatArray,
    plane_normal: FloatArray,
    plane_d: float,
    uv: FloatArray,
) -> FloatArray:
    """Intersect the rays of distorted pixels (N, 2) with the plane n.p + d = 0 (ENU).

    Returns (N, 3) ENU metres; NaN rows where a pixel has no ray (outside the distortion's
    valid range) or its ray misses the plane (parallel or behind the camera).
    """
    rays_cam = cam.ray_from_pixel(uv)  # (N, 3), NaN where no undistorted preimage
    rays = rays_cam @ R_cam_from_enu  # = (R^T rays^T)^T: directions in ENU
    c = -R_cam_from_enu.T @ t_cam_from_enu
    n = np.asarray(plane_normal, dtype=np.float64)
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -(n @ c + plane_d) / denom
    bad = ~np.isfinite(lam) | (lam <= 0)
    p = c[None, :] + lam[:, None] * rays
    p[bad] = np.nan
    return np.asarray(p)


def ground_homography(
    cam: CameraIntrinsics,
    R_cam_from_enu: FloatArray,
    t_cam_from_enu: FloatArray,
    plane_normal: FloatArray,
    plane_d: float,
) -> FloatArray:
    """3x3 H with [E, N, 1] ~ H [u, v, 1] for UNDISTORTED pixels (centres at +0.5) of
    points on the road plane; the up coordinate follows from the plane equation,
    U = -(nx E + ny N + d) / nz."""
    n = np.asarray(plane_normal, dtype=np.float64)
    if abs(n[2]) < 1e-6:
        raise ValueError("road plane is vertical; no ground homography")
    # Plane points p = A [E, N, 1].
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-n[0] / n[2], -n[1] / n[2], -plane_d / n[2]]])
    M = R_cam_from_enu @ A
    M[:, 2] += t_cam_from_enu
    img_from_ground = cam.K @ M
    H = np.linalg.inv(img_from_ground)
    return np.asarray(H / H[2, 2])


def camera_on_road(rec: Any) -> tuple[CameraIntrinsics, FloatArray, FloatArray, FloatArray, float]:
    """(intrinsics, R_cam_from_enu (3, 3), t_cam_from_enu (3,), plane normal (3,), plane d)
    of a calibration record, in the record's site ENU frame.

    Raises ValueError naming the camera when the record has no intrinsics, pose or road plane.
    """
    from planetcal.tasks.geo import EnuFrame
    from planetcal.tasks.record import pose_from_record

    needed = ("width", "height", "fx", "fy", "cx", "cy", "plane_nx", "plane_ny", "plane_nz")
    missing = [k for k in needed if getattr(rec, k, None) is None]
    if missing or rec.enu_origin_lat is None or rec.plane_d is None:
        raise ValueError(
            f"calibration of camera {rec.camera_id!r} has no {', '.join(missing) or 'ENU origin'}: "
            "only a calibration with intrinsics, pose and road plane measures on the ground"
        )
    intr = CameraIntrinsics(
        int(rec.width), int(rec.height), float(rec.fx), float(rec.fy), float(rec.cx),
        float(rec.cy), float(rec.k1 or 0.0), float(rec.k2 or 0.0), float(rec.p1 or 0.0),
        float(rec.p2 or 0.0),
    )  # fmt: skip
    R_ecef, t_ecef = pose_from_record(rec)
    frame = EnuFrame(rec.enu_origin_lat, rec.enu_origin_lon, rec.enu_origin_alt or 0.0)
    R, t = frame.cam_from_enu(R_ecef, t_ecef)
    normal = np.array([rec.plane_nx, rec.plane_ny, rec.plane_nz], dtype=np.float64)
    return intr, np.asarray(R), np.asarray(t), normal, float(rec.plane_d)


def ground_points_from_record(rec: Any, uv: FloatArray) -> FloatArray:
    """Road points (N, 3), site ENU metres, of distorted pixels ``uv`` (N, 2) of a record's
    frame; NaN rows where a pixel's ray misses the road (above the horizon)."""
    intr, R, t, normal, d = camera_on_road(rec)
    return ground_points(intr, R, t, normal, d, np.asarray(uv, dtype=np.float64).reshape(-1, 2))
