"""Calibration records as OpenCV-compatible files (``camera_matrix``, ``dist_coeffs``).

Pixel convention: planetcal (like COLMAP) puts pixel centres at +0.5, so a centred
principal point is ``width / 2``. OpenCV addresses pixel centres by integers, so the
exported ``camera_matrix`` has ``cx - 0.5`` and ``cy - 0.5`` (``CameraIntrinsics.K_opencv``);
fx, fy and the distortion coefficients are unchanged. Such a file can be read by
``cv2.FileStorage`` (YAML) or any JSON reader, and used directly with ``cv2.undistort``,
``cv2.projectPoints`` and ``cv2.solvePnP``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.record import CalibrationRecord

PIXEL_CONVENTION_NOTE = (
    "camera_matrix uses OpenCV's pixel convention (pixel centres on integers): "
    "cx, cy are planetcal's values minus 0.5"
)


def intrinsics_from_record(rec: CalibrationRecord) -> CameraIntrinsics:
    """The record's OpenCV camera; ValueError if the record carries no calibration."""
    vals = [rec.width, rec.height, rec.fx, rec.fy, rec.cx, rec.cy]
    if any(v is None for v in vals):
        raise ValueError(
            f"record of camera {rec.camera_id!r} (status {rec.status}) has no intrinsics"
        )
    return CameraIntrinsics(
        int(rec.width or 0), int(rec.height or 0), float(rec.fx or 0), float(rec.fy or 0),
        float(rec.cx or 0), float(rec.cy or 0), float(rec.k1 or 0), float(rec.k2 or 0),
        float(rec.p1 or 0), float(rec.p2 or 0),
    )  # fmt: skip


def opencv_dict(rec: CalibrationRecord) -> dict[str, Any]:
    """JSON-ready dict: image size, camera_matrix (3x3 rows), dist_coeffs [k1, k2, p1, p2]."""
    cam = intrinsics_from_record(rec)
    return {
        "camera_id": rec.camera_id,
        "run_id": rec.run_id,
        "status": rec.status,
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_matrix": cam.K_opencv.tolist(),
        "dist_coeffs": cam.dist_coeffs.tolist(),
        "distortion_model": "opencv k1 k2 p1 p2",
        "pixel_convention": PIXEL_CONVENTION_NOTE,
    }


def _yaml_matrix(name: str, m: np.ndarray) -> str:
    m = np.atleast_2d(m)
    data = ", ".join(repr(float(v)) for v in m.ravel())
    return (
        f"{name}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n"
        f"   dt: d\n   data: [ {data} ]\n"
    )


def write_opencv_yaml(rec: CalibrationRecord, path: Path) -> Path:
    """Write a ``cv2.FileStorage``-readable YAML file; returns ``path``."""
    cam = intrinsics_from_record(rec)
    text = (
        "%YAML:1.0\n---\n"
        f'camera_id: "{rec.camera_id}"\n'
        f"image_width: {cam.width}\n"
        f"image_height: {cam.height}\n"
        + _yaml_matrix("camera_matrix", cam.K_opencv)
        + _yaml_matrix("dist_coeffs", cam.dist_coeffs.reshape(1, 4))
        + f'pixel_convention: "{PIXEL_CONVENTION_NOTE}"\n'
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def write_opencv_json(rec: CalibrationRecord, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(opencv_dict(rec), indent=2))
    return path
