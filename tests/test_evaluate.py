"""Evaluation math on hand-built cases, records, homography and the OpenCV export."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.evaluate.metrics import (
    evaluate,
    markdown_table,
    records_from_dir,
    rotation_error_deg,
)
from planetcal.tasks.export.opencv import opencv_dict, write_opencv_yaml
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.ground.homography import ground_points
from planetcal.tasks.localization.result import LocalizationResult
from planetcal.tasks.pipeline.calibrate import build_record, write_record
from planetcal.tasks.record import quat_wxyz_from_matrix

FRAME = EnuFrame(40.4433, -79.9436, 260.0)


@dataclass
class PlaneSite:
    """Just the site facts a record needs: its ENU frame and road plane."""

    frame: EnuFrame
    plane: tuple[np.ndarray, float]
    status: str = "ok"


def down_camera(height_m: float = 10.0):
    """A pinhole 10 m above the road at the ENU origin looking straight down (tilt 90)."""
    cam = CameraIntrinsics(960, 540, 500.0, 500.0, 480.0, 270.0)
    R = world_from_cam_rotation(0.0, 90.0, 0.0).T  # cam_from_enu
    c = np.array([0.0, 0.0, height_m])
    return cam, R, -R @ c


def gt_entry(cam, R, t, pairs):
    R_e, t_e = FRAME.cam_from_ecef(R, t)
    return {
        "camera_id": "cam0",
        "site_id": "s0",
        "intrinsics": cam.to_dict(),
        "cam_from_enu": {"R": R.tolist(), "t": t.tolist()},
        "cam_from_ecef": {"qvec_wxyz": quat_wxyz_from_matrix(R_e), "t": t_e.tolist()},
        "marker_pairs": pairs,
    }


def result_for(cam, R, t) -> LocalizationResult:
    return LocalizationResult(
        ok=True, width=cam.width, height=cam.height, intrinsics=cam, R_cam_from_enu=R,
        t_cam_from_enu=t, num_inliers=500, num_correspondences=600, inlier_ratio=500 / 600,
        reprojection_error_px=0.7, matched_views=5, focal_sigma_px=0.5, position_sigma_m=0.02,
    )  # fmt: skip


def test_ground_points_of_a_downward_camera():
    cam, R, t = down_camera()
    p = ground_points(cam, R, t, np.array([0, 0, 1.0]), 0.0, np.array([[480, 270], [580, 270]]))
    # 100 px at f = 500 px from 10 m is 2 m, along the camera's x axis (east at heading 0).
    np.testing.assert_allclose(p[0], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(p[1], [2.0, 0, 0], atol=1e-9)
    # A pixel above the horizon of a level camera never reaches the road.
    cam2 = cam
    R2 = world_from_cam_rotation(0.0, 0.0, 0.0).T
    t2 = -R2 @ np.array([0, 0, 10.0])
    miss = ground_points(cam2, R2, t2, np.array([0, 0, 1.0]), 0.0, np.array([[480, 100]]))
    assert np.isnan(miss).all()


def test_evaluate_hand_built_case_exact_and_biased():
    cam, R, t = down_camera()
    pair = {"a_px": [480, 270], "b_px": [580, 270], "a_enu": [0, 0, 0], "b_enu": [2, 0, 0],
            "distance_m": 2.0}  # fmt: skip
    gt = {"cameras": [gt_entry(cam, R, t, [pair])]}
    site = PlaneSite(FRAME, (np.array([0, 0, 1.0]), 0.0))
    rec = build_record("cam0", "r1", result_for(cam, R, t), site, "accepted", [])
    rep = evaluate(gt, [rec])
    s = rep.summary
    assert s["num_accepted"] == 1 and s["fraction_localized"] == 1.0
    for k in ("fx", "fy", "cx", "cy"):
        assert s["intrinsics_mean_pct_error"][k] == pytest.approx(0.0, abs=1e-9)
    # True distortion is zero: no percentage exists, only absolute errors.
    assert s["intrinsics_mean_pct_error"]["k1"] is None
    assert s["intrinsics_mean_abs_error"]["k1"] == 0.0
    assert s["distance_pct_error"]["max"] == pytest.approx(0.0, abs=1e-6)
    assert s["rotation_error_deg"]["max"] == pytest.approx(0.0, abs=1e-5)
    assert s["position_error_m"]["max"] == pytest.approx(0.0, abs=1e-6)

    # Estimate: fx 1 % high, the plane 1 m lower (camera height 11 m) -> d_hat = 2.2 m,
    # error |2.2 - 2| / 2.2 = 9.0909 % (the paper's, relative to the estimate).
    cam_b = cam.with_(fx=505.0)
    site_b = PlaneSite(FRAME, (np.array([0, 0, 1.0]), 1.0))
    rec_b = build_record("cam0", "r2", result_for(cam_b, R, t), site_b, "accepted", [])
    s = evaluate(gt, [rec_b]).summary
    assert s["intrinsics_mean_pct_error"]["fx"] == pytest.approx(1.0)
    assert s["intrinsics_mean_pct_error"]["fy"] == pytest.approx(0.0)
    # The pair lies along the camera x axis, so fx scales it: 100 px / 505 px * 11 m.
    d_hat = 100.0 / 505.0 * 11.0
    assert s["distance_pct_error"]["median"] == pytest.approx(100 * abs(d_hat - 2) / d_hat)
    assert s["distance_pct_error_vs_true"]["median"] == pytest.approx(100 * abs(d_hat - 2) / 2)


def test_rejected_and_missing_cameras_count_against_coverage():
    cam, R, t = down_camera()
    gt = {"cameras": [gt_entry(cam, R, t, []), {**gt_entry(cam, R, t, []), "camera_id": "cam1"}]}
    site = PlaneSite(FRAME, (np.array([0, 0, 1.0]), 0.0))
    rec = build_record("cam0", "r1", result_for(cam.with_(fx=600.0), R, t), site, "rejected",
                       ["inliers: 3 < 40"])  # fmt: skip
    s = evaluate(gt, [rec]).summary
    assert s["num_accepted"] == 0 and s["num_localized"] == 1
    assert s["fraction_accepted"] == 0.0 and s["fraction_localized"] == 0.5
    assert s["num_evaluated"] == 0 and s["intrinsics_mean_pct_error"]["fx"] is None
    s2 = evaluate(gt, [rec], include_rejected=True).summary
    assert s2["intrinsics_mean_pct_error"]["fx"] == pytest.approx(20.0)


def test_record_geometry_homography_and_roundtrip(tmp_path):
    cam = CameraIntrinsics(960, 540, 700.0, 702.0, 485.0, 265.0, -0.2, 0.05, 0.001, -0.001)
    R = world_from_cam_rotation(123.0, 20.0, 1.0).T
    c = np.array([3.0, -2.0, 8.0])
    t = -R @ c
    plane = (np.array([0.01, -0.02, 1.0]), 0.3)
    site = PlaneSite(FRAME, plane)
    rec = build_record("camX", "r1", result_for(cam, R, t), site, "accepted", [], "abc")
    assert rec.heading_deg == pytest.approx(123.0) and rec.tilt_deg == pytest.approx(20.0)
    assert rec.roll_deg == pytest.approx(1.0)
    n = plane[0] / np.linalg.norm(plane[0])
    assert rec.camera_height_m == pytest.approx(n @ c + 0.3 / np.linalg.norm(plane[0]))
    lat, lon, alt = FRAME.wgs84_from_enu(c)[0]
    assert (rec.lat, rec.lon, rec.alt) == pytest.approx((lat, lon, alt))
    # Homography from undistorted pixels lands on the same ground points as ray casting.
    uv = np.array([[100.0, 500.0], [480.0, 400.0], [900.0, 520.0]])
    hits = ground_points(cam, R, t, n, float(rec.plane_d), uv)
    und = cam.undistort_pixels(uv)
    H = np.array(rec.ground_homography).reshape(3, 3)
    en = (H @ np.c_[und, np.ones(3)].T).T
    en = en[:, :2] / en[:, 2:]
    np.testing.assert_allclose(en, hits[:, :2], atol=1e-6)
    # JSON round trip through a folder of records.
    write_record(rec, tmp_path)
    back = records_from_dir(tmp_path)
    assert (
        len(back) == 1
        and back[0].fx == rec.fx
        and back[0].ground_homography == rec.ground_homography
    )
    # Rotation error against itself via the stored quaternion.
    from planetcal.tasks.record import pose_from_record

    R_e, _ = pose_from_record(back[0])
    assert rotation_error_deg(R_e, FRAME.cam_from_ecef(R, t)[0]) < 1e-6


def test_opencv_export_uses_integer_pixel_centres(tmp_path):
    import cv2

    cam = CameraIntrinsics(960, 540, 700.0, 702.0, 485.0, 265.0, -0.2, 0.05, 0.001, -0.001)
    R = world_from_cam_rotation(10.0, 20.0, 0.0).T
    rec = build_record("camY", "r1", result_for(cam, R, -R @ np.array([0, 0, 8.0])),
                       PlaneSite(FRAME, (np.array([0, 0, 1.0]), 0.0)), "accepted", [])  # fmt: skip
    d = opencv_dict(rec)
    assert d["camera_matrix"][0][2] == 484.5 and d["camera_matrix"][1][2] == 264.5
    assert d["dist_coeffs"] == [-0.2, 0.05, 0.001, -0.001]
    path = write_opencv_yaml(rec, tmp_path / "camY.yaml")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    dist = fs.getNode("dist_coeffs").mat()
    fs.release()
    np.testing.assert_allclose(K, cam.K_opencv)
    # cv2.projectPoints with the exported file agrees with our model after the -0.5 shift.
    p = np.array([[1.0, -0.5, 6.0], [-2.0, 1.0, 9.0]])
    ours, _ = cam.project(p)
    theirs, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(theirs.reshape(-1, 2) + 0.5, ours, atol=1e-9)
    json.dumps(d)


def test_markdown_table_has_a_row_per_run():
    md = markdown_table({"a": {"num_accepted": 2, "num_cameras": 2}, "b": {}})
    assert md.count("\n") == 4 and "| a | 2/2 |" in md


def test_failed_record_has_no_calibration():
    from planetcal.tasks.export.opencv import intrinsics_from_record
    from planetcal.tasks.pipeline.calibrate import failed_record

    rec = failed_record("c", "r", "cannot read frame x.jpg")
    assert rec.status == "failed" and rec.fx is None and rec.qw is None
    with pytest.raises(ValueError, match="no intrinsics"):
        intrinsics_from_record(rec)


def test_rejected_camera_in_a_catalog_is_rejected_not_missing(tmp_path):
    from ground_fixtures import make_catalog, make_record

    from planetcal.tasks.evaluate.metrics import records_from_db

    cam, R, t = down_camera()
    gt = {"cameras": [{**gt_entry(cam, R, t, []), "camera_id": c} for c in ("a", "r", "m")]}
    older = make_record("a", "run0", created_at="2026-11-01T00:00:00+00:00")
    recs = [older, make_record("a", "run1", status="rejected"),
            make_record("r", "run1", status="rejected")]  # fmt: skip
    db, _ = make_catalog(tmp_path, recs, with_site=False)
    by_id = {c.camera_id: c for c in evaluate(gt, records_from_db(db)).cameras}
    # "a": its latest accepted record wins over a newer rejected one, as latest_calibrations.
    assert by_id["a"].status == "accepted" and by_id["a"].localized
    assert (by_id["r"].status, by_id["r"].reason) == ("rejected", "inliers: 12 < 40")
    assert (by_id["m"].status, by_id["m"].reason) == ("missing", "no record")
