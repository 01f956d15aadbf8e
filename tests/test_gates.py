"""Each quality gate on its own: thresholds and reasons."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.localization.gates import (
    GateConfig,
    apply_gates,
    camera_height_above_plane,
    distance_from_prior_m,
)
from planetcal.tasks.localization.result import LocalizationResult

ORIGIN = EnuFrame(48.85, 2.35, 40.0)


@dataclass
class PlaneSite:
    frame: EnuFrame = ORIGIN
    plane: tuple[np.ndarray, float] | None = (np.array([0.0, 0.0, 1.0]), 0.0)
    status: str = "ok"
    reason: str = ""


def good_result(**changes) -> LocalizationResult:
    cam = CameraIntrinsics(1000, 600, 700.0, 700.0, 500.0, 300.0, -0.2, 0.05)
    R = world_from_cam_rotation(30.0, 15.0, 0.0).T
    c = np.array([1.0, 2.0, 6.0])
    res = LocalizationResult(
        ok=True, width=1000, height=600, intrinsics=cam, R_cam_from_enu=R, t_cam_from_enu=-R @ c,
        num_keypoints=2000, num_correspondences=800, num_inliers=600, inlier_ratio=0.75,
        reprojection_error_px=0.8, matched_views=6, focal_sigma_px=1.0, position_sigma_m=0.05,
        refined=True, viewpoint_change_deg=25.0,
    )  # fmt: skip
    for k, v in changes.items():
        setattr(res, k, v)
    return res


def test_good_result_accepted():
    assert apply_gates(good_result(), PlaneSite()) == ("accepted", [])
    assert camera_height_above_plane(good_result(), PlaneSite()) == pytest.approx(6.0)


@pytest.mark.parametrize(
    ("changes", "prefix"),
    [
        ({"num_inliers": 12}, "inliers: 12 < 40"),
        ({"inlier_ratio": 0.05}, "inlier_ratio: "),
        ({"reprojection_error_px": 4.0}, "reprojection_error: "),
        ({"matched_views": 2}, "matched_views: 2 < 3"),
        ({"num_keypoints": 30}, "keypoints: 30 < 100"),
        ({"focal_sigma_px": 70.0}, "focal_sigma: "),
        ({"position_sigma_m": 5.0}, "position_sigma: "),
        ({"reprojection_error_px": float("nan")}, "reprojection_error: "),
    ],
)
def test_each_quality_figure_has_its_gate(changes, prefix):
    status, reasons = apply_gates(good_result(**changes), PlaneSite())
    assert status == "rejected"
    assert len(reasons) == 1 and reasons[0].startswith(prefix), reasons


def test_focal_outside_plausible_fov():
    tele = good_result(intrinsics=CameraIntrinsics(1000, 600, 5000.0, 5000.0, 500.0, 300.0))
    status, reasons = apply_gates(tele, PlaneSite())
    assert status == "rejected" and reasons[0].startswith("focal: horizontal FoV 11.4 deg")
    fish = good_result(intrinsics=CameraIntrinsics(1000, 600, 100.0, 100.0, 500.0, 300.0))
    assert apply_gates(fish, PlaneSite())[1][0].startswith("focal: horizontal FoV 157.4 deg")


def test_distortion_that_folds_over_inside_the_frame():
    cam = CameraIntrinsics(1000, 600, 500.0, 500.0, 500.0, 300.0, k1=-0.6, k2=0.0)
    assert not cam.is_monotonic_in_frame()
    status, reasons = apply_gates(good_result(intrinsics=cam), PlaneSite())
    assert status == "rejected" and reasons == [
        "distortion: folds over inside the frame (k1=-0.6000, k2=0.0000)"
    ]


def test_principal_point_far_from_the_centre():
    cam = CameraIntrinsics(1000, 600, 700.0, 700.0, 500.0, 380.0)  # cy 13 % off
    status, reasons = apply_gates(good_result(intrinsics=cam), PlaneSite())
    assert status == "rejected" and reasons == [
        "principal_point: (500, 380) px is 13.3 % of the frame from its centre > 10 %"
    ]
    near = CameraIntrinsics(1000, 600, 700.0, 700.0, 560.0, 330.0)  # 6 % and 5 % off
    assert apply_gates(good_result(intrinsics=near), PlaneSite()) == ("accepted", [])


def test_pixels_far_from_square():
    # Measured on synthcutc: a wrong camera accepted with fx 1143 and fy 1001 px (12.5 %).
    cam = CameraIntrinsics(1280, 720, 1143.0, 1000.6, 616.0, 354.0)
    status, reasons = apply_gates(good_result(intrinsics=cam), PlaneSite())
    assert status == "rejected" and len(reasons) == 1
    assert reasons[0].startswith("aspect: fy/fx = 0.875, more than 2 % from square pixels")
    assert "GateConfig.max_aspect_deviation" in reasons[0]
    near = CameraIntrinsics(1280, 720, 1000.0, 1014.0, 640.0, 360.0)  # 1.4 %: a right one
    assert apply_gates(good_result(intrinsics=near), PlaneSite()) == ("accepted", [])
    # Analog video digitised at 10:11 passes once the user says so.
    ntsc = CameraIntrinsics(720, 480, 600.0, 600.0 * 11 / 10, 360.0, 240.0)
    assert apply_gates(good_result(intrinsics=ntsc), PlaneSite())[0] == "rejected"
    assert apply_gates(
        good_result(intrinsics=ntsc), PlaneSite(), GateConfig(max_aspect_deviation=0.12)
    ) == ("accepted", [])


def test_camera_below_the_road_plane():
    status, reasons = apply_gates(good_result(), PlaneSite(plane=(np.array([0, 0, 1.0]), -8.0)))
    assert status == "rejected" and reasons[0].startswith("height_above_road: -2.00 m")
    status, reasons = apply_gates(good_result(), PlaneSite(plane=None))
    assert reasons == ["road_plane: the site model has no road plane"]


def test_position_against_catalog_location():
    near = ORIGIN.wgs84_from_enu([10.0, 5.0, 0.0])[0]
    res = good_result(prior_latlon=(near[0], near[1]))
    assert distance_from_prior_m(res, PlaneSite()) == pytest.approx(np.hypot(9.0, 3.0), abs=1e-3)
    assert apply_gates(res, PlaneSite())[0] == "accepted"
    far = ORIGIN.wgs84_from_enu([60.0, 0.0, 0.0])[0]
    status, reasons = apply_gates(good_result(prior_latlon=(far[0], far[1])), PlaneSite())
    assert status == "rejected" and reasons[0].startswith("position: 59.0 m")
    # The radius is configurable.
    assert apply_gates(good_result(prior_latlon=(far[0], far[1])), PlaneSite(),
                       GateConfig(search_radius_m=100.0))[0] == "accepted"  # fmt: skip


def test_site_model_status_and_failed_localization():
    status, reasons = apply_gates(good_result(), PlaneSite(status="rejected", reason="3 panoramas"))
    assert status == "rejected" and reasons == ["site_model: status 'rejected' 3 panoramas"]
    bad = LocalizationResult(ok=False, reason="only 3 2D-3D correspondences (need 12)",
                             num_keypoints=500)  # fmt: skip
    status, reasons = apply_gates(bad, PlaneSite())
    assert status == "rejected"
    assert reasons == [
        "inliers: 0 < 40",
        "localization: only 3 2D-3D correspondences (need 12)",
        "matched_views: 0 < 3",
    ]


def test_each_new_gate_has_its_reason():
    status, reasons = apply_gates(good_result(refined=False), PlaneSite())
    assert status == "rejected" and len(reasons) == 1 and reasons[0].startswith("refinement: ")
    status, reasons = apply_gates(good_result(viewpoint_change_deg=150.0), PlaneSite())
    assert reasons == [
        "viewpoint: inliers seen by the site's views from 150 deg away > 90 deg "
        "(facing the wrong way?)"
    ]
    # Not measured (no site views): no verdict either way.
    assert apply_gates(good_result(viewpoint_change_deg=float("nan")), PlaneSite())[0] == (
        "accepted"
    )
    bent = CameraIntrinsics(1000, 600, 700.0, 700.0, 500.0, 300.0, -0.2, 0.05, 0.009, 0.0)
    assert apply_gates(good_result(intrinsics=bent), PlaneSite())[1] == [
        "distortion: implausible for a traffic camera (|p1|=0.0090 > 0.006)"
    ]


def test_reprojection_per_width_threshold():
    # 1.6 px per 1,000 px of width: a right camera at 1.22 passes, a wrong one at 1.95 not.
    wide = CameraIntrinsics(1920, 1080, 1300.0, 1300.0, 960.0, 540.0, -0.2, 0.05)
    right = good_result(intrinsics=wide, width=1920, height=1080, reprojection_error_px=1.22 * 1.92)
    assert apply_gates(right, PlaneSite())[0] == "accepted"
    wrong = good_result(intrinsics=wide, width=1920, height=1080, reprojection_error_px=1.95 * 1.92)
    status, reasons = apply_gates(wrong, PlaneSite())
    assert reasons == ["reprojection_error: 3.74 px > 3.07 px"]


def test_wide_field_of_view_only_with_fisheye_distortion():
    fov_130 = 1000 / (2 * np.tan(np.radians(65.0)))
    rectilinear = CameraIntrinsics(1000, 600, fov_130, fov_130, 500.0, 300.0, -0.1, 0.01)
    status, reasons = apply_gates(good_result(intrinsics=rectilinear), PlaneSite())
    assert reasons[0].startswith("focal: horizontal FoV 130.0 deg outside [20.0, 120.0]")
    fisheye = CameraIntrinsics(1000, 600, fov_130, fov_130, 500.0, 300.0, -0.55, 0.2)
    assert fisheye.is_monotonic_in_frame()
    assert apply_gates(good_result(intrinsics=fisheye), PlaneSite()) == ("accepted", [])
