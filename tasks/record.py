"""The calibration record: what planetcal writes for every camera it tries (DESIGN.md).

One flat row per (camera, run). ``status`` is ``accepted``, ``rejected`` (gates said
no; ``reason`` lists why) or ``failed`` (a stage raised; ``reason`` is the error).
Units: pixels for intrinsics, metres for positions, degrees for angles.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

Status = Literal["accepted", "rejected", "failed"]


@dataclass
class CalibrationRecord:
    camera_id: str
    run_id: str
    status: Status
    reason: str = ""
    site_id: str | None = None
    width: int | None = None
    height: int | None = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    k1: float | None = None
    k2: float | None = None
    p1: float | None = None
    p2: float | None = None
    # cam_from_ecef: quaternion (w, x, y, z) and translation (metres).
    qw: float | None = None
    qx: float | None = None
    qy: float | None = None
    qz: float | None = None
    tx: float | None = None
    ty: float | None = None
    tz: float | None = None
    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    heading_deg: float | None = None
    tilt_deg: float | None = None
    roll_deg: float | None = None
    # Road plane in the site's ENU frame: n . p + d = 0, n unit, pointing up.
    plane_nx: float | None = None
    plane_ny: float | None = None
    plane_nz: float | None = None
    plane_d: float | None = None
    enu_origin_lat: float | None = None
    enu_origin_lon: float | None = None
    enu_origin_alt: float | None = None
    camera_height_m: float | None = None
    # Row-major 3x3: undistorted pixels (centres at +0.5) -> ENU metres on the road plane.
    ground_homography: list[float] | None = None
    num_inliers: int | None = None
    inlier_ratio: float | None = None
    reprojection_error_px: float | None = None
    matched_views: int | None = None
    gps_residual_m: float | None = None
    focal_sigma_px: float | None = None
    position_sigma_m: float | None = None
    imagery_ids: list[str] = field(default_factory=list)
    imagery_dates: list[str] = field(default_factory=list)
    software_version: str = ""
    config_hash: str = ""
    frame_sha256: str | None = None
    created_at: str | None = None
    # Honest 1-sigma uncertainty (calibrated on the benchmark worlds' truth):
    # ``position_sigma_m`` includes the site's GPS placement and scale error;
    # ``position_sigma_local_m`` is the camera's within the site model alone. Appended last:
    # the catalog's calibrations columns follow this order.
    position_sigma_local_m: float | None = None
    rotation_sigma_deg: float | None = None
    principal_point_sigma_px: float | None = None
    # What the ground-derived fields (plane, camera height, homography) come from: "plane"
    # (the site's road plane) or "none" (the site found no road plane: they are empty and
    # ``ground_reason`` says why); None for a record without a localization.
    ground_model: str | None = None
    ground_reason: str | None = None

    def to_row(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_row(), indent=2, sort_keys=False)

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> CalibrationRecord:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in row.items() if k in names})


RECORD_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(CalibrationRecord))


def pose_from_record(rec: CalibrationRecord) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(R_cam_from_ecef (3, 3), t (3,)) of a record; ValueError if it has no pose."""
    q = [rec.qw, rec.qx, rec.qy, rec.qz]
    t = [rec.tx, rec.ty, rec.tz]
    if any(v is None for v in q + t):
        raise ValueError(f"record of camera {rec.camera_id!r} has no pose")
    w, x, y, z = (float(v or 0) for v in q)
    R = Rotation.from_quat([x, y, z, w]).as_matrix()
    return R, np.array([float(v or 0) for v in t])


def quat_wxyz_from_matrix(R: NDArray[np.float64]) -> list[float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    if w < 0:  # one hemisphere, so equal rotations have equal quaternions
        w, x, y, z = -w, -x, -y, -z
    return [float(w), float(x), float(y), float(z)]
