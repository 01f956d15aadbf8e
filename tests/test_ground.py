"""The ground module: pixels <-> road <-> WGS84, distances, areas, horizon, homography and
the distance uncertainty, on records of known cameras."""

from __future__ import annotations

import numpy as np
import pytest
from ground_fixtures import make_record

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.ground.homography import ground_points_from_record
from planetcal.tasks.ground.measure import (
    AboveHorizonError,
    OutsideFrameError,
    check_in_frame,
    ground_distance,
    ground_to_pixel,
    horizon_line,
    image_to_ground_homography,
    pixel_to_ground,
    pixel_to_wgs84,
    road_area,
    road_distances,
    wgs84_to_pixel,
)
from planetcal.tasks.ground.uncertainty import distance_estimates

PINHOLE = CameraIntrinsics(960, 540, 500.0, 500.0, 480.0, 270.0)
ROAD_PIXELS = np.array([[100.0, 500.0], [480.0, 400.0], [900.0, 520.0], [300.0, 300.0]])


def down_record(**kw):
    """A pinhole 10 m above the road at the ENU origin looking straight down."""
    return make_record(cam=PINHOLE, heading_deg=0.0, tilt_deg=90.0, roll_deg=0.0,
                       centre_enu=(0.0, 0.0, 10.0), **kw)  # fmt: skip


def test_pixel_ground_pixel_round_trip_with_distortion():
    rec = make_record(plane=((0.01, -0.02, 1.0), 0.3))
    p = pixel_to_ground(rec, ROAD_PIXELS)
    n = np.array([0.01, -0.02, 1.0]) / np.linalg.norm([0.01, -0.02, 1.0])
    np.testing.assert_allclose(p @ n + 0.3 / np.linalg.norm([0.01, -0.02, 1.0]), 0, atol=1e-9)
    np.testing.assert_allclose(ground_to_pixel(rec, p), ROAD_PIXELS, atol=1e-6)
    # The old entry point gives the same points.
    np.testing.assert_allclose(ground_points_from_record(rec, ROAD_PIXELS), p)


def test_downward_camera_distance_and_area_are_exact():
    rec = down_record()
    # 100 px at f = 500 px from 10 m is 2 m.
    assert ground_distance(rec, (480, 270), (580, 270)) == pytest.approx(2.0, abs=1e-6)
    np.testing.assert_allclose(road_distances(rec, [[480, 270], [580, 270], [580, 370]]),
                               [2.0, 2.0], atol=1e-6)  # fmt: skip
    square = [[480, 270], [580, 270], [580, 370], [480, 370]]
    assert road_area(rec, square) == pytest.approx(4.0, abs=1e-6)
    assert road_area(rec, square[::-1]) == pytest.approx(4.0, abs=1e-6)
    with pytest.raises(ValueError, match="3 or more"):
        road_area(rec, square[:2])


def test_horizon_line_is_where_far_road_points_land():
    rec = make_record(cam=PINHOLE, heading_deg=75.0, tilt_deg=12.0, roll_deg=4.0)
    line = horizon_line(rec)
    assert line[0] ** 2 + line[1] ** 2 == pytest.approx(1.0)
    # Road points far away along the view project onto the line (pinhole: undistorted
    # pixels are the frame's own).
    az = np.radians(75.0 + np.array([-20.0, 0.0, 20.0]))
    far = np.c_[1e6 * np.sin(az), 1e6 * np.cos(az), np.zeros(3)]
    uv = ground_to_pixel(rec, far)
    np.testing.assert_allclose(np.c_[uv, np.ones(3)] @ line, 0.0, atol=0.05)
    # Positive on the road side, negative above.
    assert np.c_[ROAD_PIXELS[:3], np.ones(3)] @ line == pytest.approx(
        np.abs(np.c_[ROAD_PIXELS[:3], np.ones(3)] @ line)
    )
    v_h = -(line[0] * 480 + line[2]) / line[1]
    assert np.array([480, v_h - 5, 1.0]) @ line < 0


def test_pixels_above_the_horizon_are_refused_by_name():
    rec = make_record(cam=PINHOLE, tilt_deg=10.0, roll_deg=0.0)
    with pytest.raises(AboveHorizonError, match=r"\(480, 20\)") as info:
        pixel_to_ground(rec, [[480.0, 400.0], [480.0, 20.0]])
    np.testing.assert_array_equal(info.value.pixels, [[480.0, 20.0]])
    assert isinstance(info.value, ValueError)
    p = pixel_to_ground(rec, [[480.0, 400.0], [480.0, 20.0]], allow_misses=True)
    assert np.isfinite(p[0]).all() and np.isnan(p[1]).all()
    with pytest.raises(AboveHorizonError):
        ground_distance(rec, (480, 400), (480, 20))


def test_points_behind_the_camera_have_no_pixel():
    rec = make_record()
    uv = ground_to_pixel(
        rec, [[3.0 - 20 * np.sin(np.radians(30)), -2.0 - 20 * np.cos(np.radians(30)), 0.0]]
    )
    assert np.isnan(uv).all()


def test_homography_is_the_records_and_maps_undistorted_pixels():
    rec = make_record(plane=((0.01, -0.02, 1.0), 0.3))
    H = image_to_ground_homography(rec)
    np.testing.assert_allclose(H, np.reshape(rec.ground_homography, (3, 3)), atol=1e-12)
    from planetcal.tasks.export.opencv import intrinsics_from_record

    und = intrinsics_from_record(rec).undistort_pixels(ROAD_PIXELS)
    en = (H @ np.c_[und, np.ones(len(und))].T).T
    np.testing.assert_allclose(en[:, :2] / en[:, 2:], pixel_to_ground(rec, ROAD_PIXELS)[:, :2],
                               atol=1e-6)  # fmt: skip


def test_wgs84_round_trip():
    rec = make_record()
    lla = pixel_to_wgs84(rec, ROAD_PIXELS)
    assert np.all(np.abs(lla[:, 0] - 40.4433) < 1e-3) and np.all(np.abs(lla[:, 1] + 79.9436) < 1e-3)
    np.testing.assert_allclose(wgs84_to_pixel(rec, lla), ROAD_PIXELS, atol=1e-4)
    np.testing.assert_allclose(wgs84_to_pixel(rec, lla[:, :2]), ROAD_PIXELS, atol=1e-3)


def test_pixels_outside_the_frame():
    rec = make_record()
    with pytest.raises(OutsideFrameError, match=r"\(961, 10\)"):
        check_in_frame(rec, [[10, 10], [961, 10]])
    with pytest.raises(ValueError, match="shape"):
        check_in_frame(rec, [1, 2, 3])


def test_distance_uncertainty_follows_the_sigmas():
    # Down-looking: d = 100 px * h / f, so sigma_d / d = sigma_h / h (+) sigma_f / f.
    rec = down_record(focal_sigma_px=10.0, position_sigma_m=0.2)
    (est,) = distance_estimates(rec, [[480, 270], [580, 270]], samples=4000, seed=1)
    assert est.distance_m == pytest.approx(2.0)
    expected = 2.0 * np.hypot(0.2 / 10.0, 10.0 / 500.0)
    assert est.geometry_sigma_m == pytest.approx(expected, rel=0.1)
    assert est.scale_sigma_m is None and est.sigma_m == est.geometry_sigma_m
    # Seeded: the same figure again.
    (again,) = distance_estimates(rec, [[480, 270], [580, 270]], samples=4000, seed=1)
    assert again == est


def test_scale_sigma_adds_in_quadrature():
    rec = down_record(focal_sigma_px=None, position_sigma_m=None)
    object.__setattr__(rec, "site_scale_rel_sigma", 0.02)
    (est,) = distance_estimates(rec, [[480, 270], [580, 270]])
    assert est.scale_sigma_m == pytest.approx(0.04) and est.geometry_sigma_m is None
    assert est.sigma_m == pytest.approx(0.04)
    bare = down_record(focal_sigma_px=None, position_sigma_m=None)
    assert distance_estimates(bare, [[480, 270], [580, 270]])[0].sigma_m is None
