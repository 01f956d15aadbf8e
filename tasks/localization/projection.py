"""The frame camera's parameter vector and its projection: the OpenCV model as arrays.

The localization refines one 14-vector per frame, :data:`PARAM_NAMES`: the OpenCV
intrinsics ``fx fy cx cy k1 k2 p1 p2`` (pixels, centres at +0.5 as
:mod:`planetcal.tasks.geo`), the rotation vector of ``R_cam_from_enu`` (radians) and
``t_cam_from_enu`` (metres). Projection here and in :class:`CameraIntrinsics` agree exactly.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics

FloatArray = NDArray[np.float64]

# Order of the refined parameter vector.
PARAM_NAMES: tuple[str, ...] = (
    "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "rx", "ry", "rz", "tx", "ty", "tz",
)  # fmt: skip
# Index of each parameter in the vector.
PARAM_INDEX: dict[str, int] = {n: i for i, n in enumerate(PARAM_NAMES)}


def project_params(params: FloatArray, p_in_enu: FloatArray) -> FloatArray:
    """Project ENU points (N, 3) with a full parameter vector (14,) (see PARAM_NAMES) to
    distorted pixels (N, 2); the OpenCV model exactly as :class:`CameraIntrinsics`."""
    fx, fy, cx, cy, k1, k2, p1, p2 = params[:8]
    R = Rotation.from_rotvec(params[8:11]).as_matrix()
    pc = p_in_enu @ R.T + params[11:14]
    z = np.where(np.abs(pc[:, 2]) < 1e-9, 1e-9, pc[:, 2])
    x, y = pc[:, 0] / z, pc[:, 1] / z
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([fx * xd + cx, fy * yd + cy], axis=-1)


def params_from_camera(cam: CameraIntrinsics, R: FloatArray, t: FloatArray) -> FloatArray:
    """The 14-vector of :data:`PARAM_NAMES` of a camera and its pose R (3, 3), t (3,)."""
    rv = Rotation.from_matrix(R).as_rotvec()
    return np.array([*cam.colmap_params, *rv, *np.asarray(t, dtype=np.float64).ravel()])


def camera_from_params(
    params: FloatArray, width: int, height: int
) -> tuple[CameraIntrinsics, FloatArray, FloatArray]:
    """The camera and pose (R (3, 3), t (3,)) of a 14-vector; ValueError if invalid."""
    cam = CameraIntrinsics.from_colmap_params(width, height, params[:8])
    R = Rotation.from_rotvec(params[8:11]).as_matrix()
    return cam, R, params[11:14].copy()
