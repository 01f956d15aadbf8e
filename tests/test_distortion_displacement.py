"""Distortion scored as displacement (issue 33): the estimated against the true distortion
map over the frame, in pixels, beside the paper's % of the coefficients."""

from __future__ import annotations

import numpy as np
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.evaluate.metrics import (
    distortion_displacement_px,
    evaluate,
    markdown_table,
)
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.localization.result import LocalizationResult
from planetcal.tasks.pipeline.calibrate import build_record
from planetcal.tasks.record import quat_wxyz_from_matrix

FRAME = EnuFrame(40.4433, -79.9436, 260.0)
# A 1000 x 600 frame, f = 1000 px, centred: the corner (0, 0) is at x = -0.5, y = -0.3.
PINHOLE = CameraIntrinsics(1000, 600, 1000.0, 1000.0, 500.0, 300.0)


def corner_shift_px(k1: float) -> float:
    """How far (px) undistorting moves the corner pixel (0, 0) of PINHOLE with ``k1``,
    by hand: its distorted radius r_d = |(-0.5, -0.3)| is r (1 + k1 r^2) of the
    undistorted radius r, the real root of k1 r^3 + r - r_d = 0 near r_d, and the pixel
    moves radially by f (r - r_d)."""
    r_d = float(np.hypot(0.5, 0.3))
    roots = np.roots([k1, 0.0, 1.0, -r_d])
    r = min((z.real for z in roots if abs(z.imag) < 1e-12), key=lambda z: abs(z - r_d))
    return 1000.0 * abs(r - r_d)


def test_identical_models_give_zero_pixels():
    cam = PINHOLE.with_(k1=-0.21, k2=0.05, p1=0.001, p2=-0.0008)
    rms, worst = distortion_displacement_px(cam, cam)
    assert rms == 0.0 and worst == 0.0


def test_a_k1_change_moves_the_corner_by_the_hand_computed_pixels():
    est = PINHOLE.with_(k1=0.1)
    shift = corner_shift_px(0.1)
    assert 18.0 < shift < 20.0  # r_d 0.583 -> r 0.564: about 19 px
    rms, worst = distortion_displacement_px(est, PINHOLE)
    # The corners, where a radial map moves most, are on the grid.
    assert worst == pytest.approx(shift, rel=1e-9)
    # The frame's mean is below its corners' and well above zero.
    assert rms is not None and 0.2 * shift < rms < worst
    # Symmetric in which model is the estimate, for the same coefficients apart.
    assert distortion_displacement_px(PINHOLE, est)[1] == pytest.approx(shift, rel=1e-9)
    # The RMS is an area mean: a finer grid changes it little.
    fine, _ = distortion_displacement_px(est, PINHOLE, samples=256)
    assert rms == pytest.approx(fine, rel=0.01)


def test_pixels_beyond_a_fold_over_are_left_out():
    folded = PINHOLE.with_(k1=-0.9)  # no undistorted ray for the outer part of the frame
    assert not folded.is_monotonic_in_frame()
    rms, worst = distortion_displacement_px(folded, PINHOLE)
    assert rms is not None and worst is not None and np.isfinite(worst)


def _record_and_truth(est: CameraIntrinsics, true: CameraIntrinsics):
    R = world_from_cam_rotation(0.0, 30.0, 0.0).T
    t = -R @ np.array([0.0, 0.0, 8.0])
    res = LocalizationResult(
        ok=True, width=est.width, height=est.height, intrinsics=est, R_cam_from_enu=R,
        t_cam_from_enu=t, num_inliers=500, num_correspondences=600, inlier_ratio=500 / 600,
        reprojection_error_px=0.7, matched_views=5, focal_sigma_px=0.5, position_sigma_m=0.02,
    )  # fmt: skip

    class Site:
        frame = FRAME
        plane = (np.array([0.0, 0.0, 1.0]), 0.0)
        status = "ok"

    rec = build_record("cam0", "r1", res, Site(), "accepted", [])
    R_e, t_e = FRAME.cam_from_ecef(R, t)
    gt = {
        "cameras": [
            {
                "camera_id": "cam0",
                "site_id": "s0",
                "intrinsics": true.to_dict(),
                "cam_from_ecef": {"qvec_wxyz": quat_wxyz_from_matrix(R_e), "t": t_e.tolist()},
                "marker_pairs": [],
            }
        ]
    }
    return rec, gt


def test_the_evaluation_reports_it_per_camera_and_in_the_summary_table():
    true = PINHOLE.with_(k1=-0.2, p1=1e-4)
    est = true.with_(k1=-0.1, p1=2e-4)  # p1 100 % off: a percentage that says nothing
    rec, gt = _record_and_truth(est, true)
    report = evaluate(gt, [rec])
    cam = report.to_dict()["cameras"][0]
    want = distortion_displacement_px(est, true)
    assert (cam["distortion_rms_px"], cam["distortion_max_px"]) == want
    assert cam["pct_error"]["p1"] == pytest.approx(100.0)  # the paper's % stays
    s = report.summary
    assert s["distortion_rms_px"]["mean"] == pytest.approx(want[0])
    assert s["distortion_max_px"]["max"] == pytest.approx(want[1])
    md = markdown_table({"run": s}).splitlines()
    head = [c.strip() for c in md[0].strip("|").split("|")]
    row = [c.strip() for c in md[2].strip("|").split("|")]
    assert len(head) == len(row) == md[1].count("---")
    assert row[head.index("lens RMS px")] == f"{want[0]:.2f}"
    assert row[head.index("lens max px")] == f"{want[1]:.2f}"
    assert row[head.index("p1 %")] == "100.00"
