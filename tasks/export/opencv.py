"""Calibration records as OpenCV-compatible files (``camera_matrix``, ``dist_coeffs``).

Pixel convention: planetcal (like COLMAP) puts pixel centres at +0.5, so a centred
principal point is ``width / 2``. OpenCV addresses pixel centres by integers, so the
exported ``camera_matrix`` has ``cx - 0.5`` and ``cy - 0.5`` (``CameraIntrinsics.K_opencv``);
fx, fy and the distortion coefficients are unchanged. Such a file can be read by
``cv2.FileStorage`` (YAML) or any JSON reader, and used directly with ``cv2.undistort``,
``cv2.projectPoints`` and ``cv2.solvePnP``.

Where the record has a pose, the file also carries it in the site's local ENU frame (the
frame the road plane is written in): ``enu_origin`` (lat, lon degrees, alt metres WGS84),
``R_cam_from_enu`` (3x3), ``t_cam_from_enu`` (3x1 metres) and ``rvec_cam_from_enu``
(Rodrigues, 3x1), so ``cv2.projectPoints(p_in_enu, rvec, t, camera_matrix, dist_coeffs)``
gives OpenCV pixels; ``road_plane_enu`` (1x4: nx, ny, nz, d with n . p + d = 0, n up) and,
where known, ``focal_sigma_px`` and ``position_sigma_m``. :func:`record_from_opencv` reads
either file back into a record that measures on the road like the original.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.record import CalibrationRecord, pose_from_record, quat_wxyz_from_matrix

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


def _geometry(rec: CalibrationRecord) -> dict[str, Any]:
    """The pose in ENU, the ENU origin, the road plane and the sigmas of ``rec`` (JSON-ready);
    empty where the record has no pose, origin or plane."""
    origin = (rec.enu_origin_lat, rec.enu_origin_lon, rec.enu_origin_alt)
    plane = (rec.plane_nx, rec.plane_ny, rec.plane_nz, rec.plane_d)
    if any(v is None for v in (*origin, *plane, rec.qw, rec.tx)):
        return {}
    frame = EnuFrame(float(origin[0] or 0), float(origin[1] or 0), float(origin[2] or 0))
    R, t = frame.cam_from_enu(*pose_from_record(rec))
    out: dict[str, Any] = {
        "enu_origin": [float(v or 0) for v in origin],
        "R_cam_from_enu": R.tolist(),
        "t_cam_from_enu": t.tolist(),
        "rvec_cam_from_enu": cv2.Rodrigues(R)[0].ravel().tolist(),
        "road_plane_enu": [float(v or 0) for v in plane],
    }
    for name in ("focal_sigma_px", "position_sigma_m"):
        if getattr(rec, name) is not None:
            out[name] = float(getattr(rec, name))
    return out


def opencv_dict(rec: CalibrationRecord) -> dict[str, Any]:
    """JSON-ready dict: image size, camera_matrix (3x3 rows), dist_coeffs [k1, k2, p1, p2],
    and the pose, origin and road plane of :func:`_geometry` where the record has them."""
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
        **_geometry(rec),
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
    geo = _geometry(rec)
    text = (
        "%YAML:1.0\n---\n"
        f'camera_id: "{rec.camera_id}"\n'
        f'run_id: "{rec.run_id}"\n'
        f'status: "{rec.status}"\n'
        f"image_width: {cam.width}\n"
        f"image_height: {cam.height}\n"
        + _yaml_matrix("camera_matrix", cam.K_opencv)
        + _yaml_matrix("dist_coeffs", cam.dist_coeffs.reshape(1, 4))
        + f'pixel_convention: "{PIXEL_CONVENTION_NOTE}"\n'
    )
    if geo:
        text += _yaml_matrix("enu_origin", np.array(geo["enu_origin"]).reshape(1, 3))
        text += _yaml_matrix("R_cam_from_enu", np.array(geo["R_cam_from_enu"]))
        text += _yaml_matrix("t_cam_from_enu", np.array(geo["t_cam_from_enu"]).reshape(3, 1))
        text += _yaml_matrix("rvec_cam_from_enu", np.array(geo["rvec_cam_from_enu"]).reshape(3, 1))
        text += _yaml_matrix("road_plane_enu", np.array(geo["road_plane_enu"]).reshape(1, 4))
        for name in ("focal_sigma_px", "position_sigma_m"):
            if name in geo:
                text += f"{name}: {geo[name]!r}\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def write_opencv_json(rec: CalibrationRecord, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(opencv_dict(rec), indent=2))
    return path


def _read_yaml(path: Path) -> dict[str, Any]:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise ValueError(f"--opencv {path} cannot be read as an OpenCV YAML file")
    try:
        out: dict[str, Any] = {}
        for key in fs.root().keys():  # noqa: SIM118 - a FileNode, not a dict
            node = fs.getNode(key)
            if node.isString():
                out[key] = node.string()
            elif node.isReal() or node.isInt():
                out[key] = node.real()
            else:
                m = node.mat()
                if m is not None:
                    out[key] = m.tolist()
        return out
    finally:
        fs.release()


def record_from_opencv(path: Path) -> CalibrationRecord:
    """The accepted calibration record of an exported ``.opencv.yaml`` or ``.opencv.json``
    (planetcal's pixel convention restored). ValueError naming the file and what is missing:
    a file without the pose and road plane (an export of an older planetcal) cannot
    measure on the road."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--opencv {path} does not exist; write one with `planetcal export "
                         "--format opencv`")  # fmt: skip
    if path.suffix.lower() == ".json":
        try:
            doc: dict[str, Any] = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"--opencv {path} is not JSON: {e}") from None
    else:
        doc = _read_yaml(path)
    need = ("camera_matrix", "dist_coeffs", "image_width", "image_height")
    missing = [k for k in need if k not in doc]
    if missing:
        raise ValueError(f"--opencv {path} lacks {', '.join(missing)}: not a planetcal export")
    geo = ("enu_origin", "R_cam_from_enu", "t_cam_from_enu", "road_plane_enu")
    if any(k not in doc for k in geo):
        raise ValueError(f"--opencv {path} has no pose and road plane; export it again with "
                         "this planetcal (`planetcal export --format opencv`)")  # fmt: skip
    K = np.asarray(doc["camera_matrix"], dtype=np.float64).reshape(3, 3)
    dist = np.asarray(doc["dist_coeffs"], dtype=np.float64).ravel()
    lat, lon, alt = (float(v) for v in np.asarray(doc["enu_origin"]).ravel())
    frame = EnuFrame(lat, lon, alt)
    R_enu = np.asarray(doc["R_cam_from_enu"], dtype=np.float64).reshape(3, 3)
    t_enu = np.asarray(doc["t_cam_from_enu"], dtype=np.float64).ravel()
    R, t = frame.cam_from_ecef(R_enu, t_enu)
    q = quat_wxyz_from_matrix(R)
    nx, ny, nz, d = (float(v) for v in np.asarray(doc["road_plane_enu"]).ravel())
    centre = -R_enu.T @ t_enu
    lla = frame.wgs84_from_enu(centre[None])[0]

    def opt(name: str) -> float | None:
        return float(doc[name]) if doc.get(name) is not None else None

    return CalibrationRecord(
        camera_id=str(doc.get("camera_id") or path.name.split(".")[0]),
        run_id=str(doc.get("run_id") or f"opencv:{path.name}"), status="accepted",
        width=int(doc["image_width"]), height=int(doc["image_height"]),
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]) + 0.5, cy=float(K[1, 2]) + 0.5,
        k1=float(dist[0]), k2=float(dist[1]), p1=float(dist[2]), p2=float(dist[3]),
        qw=q[0], qx=q[1], qy=q[2], qz=q[3], tx=float(t[0]), ty=float(t[1]), tz=float(t[2]),
        lat=float(lla[0]), lon=float(lla[1]), alt=float(lla[2]),
        plane_nx=nx, plane_ny=ny, plane_nz=nz, plane_d=d,
        enu_origin_lat=lat, enu_origin_lon=lon, enu_origin_alt=alt,
        camera_height_m=float(np.array([nx, ny, nz]) @ centre + d),
        focal_sigma_px=opt("focal_sigma_px"), position_sigma_m=opt("position_sigma_m"),
    )  # fmt: skip
