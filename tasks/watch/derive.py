"""A derived pose: the old calibration turned by the frame-to-frame rotation.

A camera that only panned or tilted (same zoom) keeps its centre and intrinsics; its new
orientation is ``R_cam_new_from_ecef = R_cur_from_ref @ R_cam_from_ecef``. The pose is
*derived*, not accepted: the rotation is measured under the pure-rotation model, and a
PTZ head's pivot sits a few centimetres off the optical centre, so the derived pose is
the best estimate until the next full calibration (the camera stays due, reason
``view changed``), never a replacement of it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.geo import EnuFrame, heading_tilt_roll_from_world_from_cam
from planetcal.tasks.record import CalibrationRecord, pose_from_record, quat_wxyz_from_matrix

F64 = NDArray[np.float64]


def derived_pose(rec: CalibrationRecord, R_cur_from_ref: F64) -> dict[str, Any]:
    """The view check row's pose columns (``derived_q{w,x,y,z}``, ``derived_t{x,y,z}``
    metres, ``derived_{heading,tilt,roll}_deg``) of calibration ``rec`` turned by
    ``R_cur_from_ref`` (3, 3)."""
    R, t = pose_from_record(rec)
    centre = -R.T @ t
    R_new = np.asarray(R_cur_from_ref, np.float64) @ R
    t_new = -R_new @ centre
    qw, qx, qy, qz = quat_wxyz_from_matrix(R_new)
    out: dict[str, Any] = {
        "derived_qw": qw, "derived_qx": qx, "derived_qy": qy, "derived_qz": qz,
        "derived_tx": float(t_new[0]), "derived_ty": float(t_new[1]),
        "derived_tz": float(t_new[2]),
    }  # fmt: skip
    if rec.lat is not None and rec.lon is not None:
        frame = EnuFrame(float(rec.lat), float(rec.lon), float(rec.alt or 0.0))
        R_cam_from_enu = R_new @ frame.ecef_from_enu_rotation
        h, tl, r = heading_tilt_roll_from_world_from_cam(R_cam_from_enu.T)
        out.update(derived_heading_deg=h, derived_tilt_deg=tl, derived_roll_deg=r)
    return out
