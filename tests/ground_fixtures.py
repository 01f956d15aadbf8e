"""Synthetic calibration records, site models and catalogs for the ground, export and
measure tests (``from ground_fixtures import ...``).

A record is built from a known camera (intrinsics, heading/tilt/roll, centre in a site's
ENU frame) over a known road plane, exactly as the pipeline writes it; a catalog holds
it through a real run folder, per-site marker and ingest; a site model folder holds a
real pycolmap reconstruction in the site's ENU frame.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.ground.homography import ground_homography
from planetcal.tasks.record import CalibrationRecord, quat_wxyz_from_matrix

FRAME = EnuFrame(40.4433, -79.9436, 260.0)
DISTORTED = CameraIntrinsics(960, 540, 700.0, 702.0, 485.0, 265.0, -0.2, 0.05, 0.001, -0.001)


def make_record(
    camera_id: str = "cam0",
    run_id: str = "run1",
    status: str = "accepted",
    cam: CameraIntrinsics = DISTORTED,
    heading_deg: float = 30.0,
    tilt_deg: float = 20.0,
    roll_deg: float = 1.0,
    centre_enu: tuple[float, float, float] = (3.0, -2.0, 8.0),
    plane: tuple[tuple[float, float, float], float] = ((0.0, 0.0, 1.0), 0.0),
    frame: EnuFrame = FRAME,
    **kw: Any,
) -> CalibrationRecord:
    """A record of a camera at ``centre_enu`` (site ENU metres) looking along heading,
    tilt, roll (degrees) over the plane ``n . p + d = 0``."""
    R = world_from_cam_rotation(heading_deg, tilt_deg, roll_deg).T  # cam_from_enu
    c = np.asarray(centre_enu, dtype=np.float64)
    t = -R @ c
    n = np.asarray(plane[0], dtype=np.float64)
    norm = float(np.linalg.norm(n))
    n, d = n / norm, plane[1] / norm
    R_e, t_e = frame.cam_from_ecef(R, t)
    q = quat_wxyz_from_matrix(R_e)
    lat, lon, alt = frame.wgs84_from_enu(c)[0]
    H = ground_homography(cam, R, t, n, d)
    base: dict[str, Any] = dict(
        reason="" if status == "accepted" else "inliers: 12 < 40",
        site_id="site0", width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy,
        cx=cam.cx, cy=cam.cy, k1=cam.k1, k2=cam.k2, p1=cam.p1, p2=cam.p2,
        qw=q[0], qx=q[1], qy=q[2], qz=q[3], tx=t_e[0], ty=t_e[1], tz=t_e[2],
        lat=lat, lon=lon, alt=alt, heading_deg=heading_deg, tilt_deg=tilt_deg,
        roll_deg=roll_deg, plane_nx=n[0], plane_ny=n[1], plane_nz=n[2], plane_d=d,
        enu_origin_lat=frame.lat_deg, enu_origin_lon=frame.lon_deg,
        enu_origin_alt=frame.alt_m, camera_height_m=float(n @ c + d),
        ground_homography=[float(v) for v in H.ravel()], num_inliers=400,
        inlier_ratio=0.8, reprojection_error_px=0.7, matched_views=5,
        focal_sigma_px=2.0, position_sigma_m=0.05, created_at="2026-12-01T12:00:00+00:00",
    )  # fmt: skip
    base.update(kw)
    return CalibrationRecord(camera_id=camera_id, run_id=run_id, status=status, **base)  # type: ignore[arg-type]


def write_site_model(site_dir: Path, frame: EnuFrame = FRAME, n_points: int = 60) -> Path:
    """A site model folder (site.json + sparse/) whose reconstruction, in ENU metres,
    holds one panorama view and ``n_points`` road and facade points it observes."""
    import pycolmap

    rng = np.random.default_rng(7)
    pts = np.c_[rng.uniform(0, 25, n_points), rng.uniform(-5, 20, n_points),
                rng.uniform(0, 6, n_points)]  # fmt: skip
    pts[: n_points // 2, 2] = 0.0  # half of them on the road
    rec = pycolmap.Reconstruction()
    view = CameraIntrinsics.from_fov(640, 480, 90.0)
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=640, height=480,
                        params=[view.fx, view.fy, view.cx, view.cy], camera_id=1)
    )  # fmt: skip
    R = world_from_cam_rotation(40.0, 10.0, 0.0).T
    t = -R @ np.array([0.0, -10.0, 2.5])
    rec.add_image_with_trivial_frame(
        pycolmap.Image(name="pano0/view00.jpg", camera_id=1, image_id=1),
        pycolmap.Rigid3d(np.hstack([R, t.reshape(3, 1)])),
    )
    for p in pts:
        rec.add_point3D(p, pycolmap.Track(), np.array([128, 128, 128], np.uint8))
    sparse = Path(site_dir) / "sparse"
    sparse.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(sparse))
    doc = {
        "status": "ok", "reason": "",
        "origin": {"lat": frame.lat_deg, "lon": frame.lon_deg, "alt": frame.alt_m},
        "plane_enu": {"normal": [0.0, 0.0, 1.0], "d": 0.0}, "stats": {}, "views": {},
    }  # fmt: skip
    (Path(site_dir) / "site.json").write_text(json.dumps(doc))
    return Path(site_dir)


def make_catalog(
    tmp: Path, records: list[CalibrationRecord], with_site: bool = True
) -> tuple[Path, Path]:
    """(db, store): a store with each run's folder, its site markers (naming a site model
    written with :func:`write_site_model`) and parts, ingested into ``tmp/catalog.duckdb``."""
    from planetcal.catalog.db import ingest_run
    from planetcal.catalog.parts import write_part

    store = tmp / "store"
    db = tmp / "catalog.duckdb"
    key = "sites/0123456789abcdef01234567"
    if with_site:
        write_site_model(store / key)
    for run_id in sorted({r.run_id for r in records}):
        run_dir = store / "runs" / run_id
        recs = [r for r in records if r.run_id == run_id]
        for site_id in sorted({str(r.site_id) for r in recs}):
            write_part(run_dir, "calibrations", [r for r in recs if str(r.site_id) == site_id],
                       site_id)  # fmt: skip
            marker = run_dir / "sites" / f"{site_id}.json"
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text(json.dumps({"site_id": site_id, "run_id": run_id,
                                          "site_model_key": key, "cameras": []}))  # fmt: skip
        ingest_run(db, run_dir, {"run_id": run_id, "run_dir": str(run_dir), "status": "done"})
    return db, store
