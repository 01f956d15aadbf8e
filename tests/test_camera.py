"""The OpenCV camera model against cv2.projectPoints, exactly."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from planetcal.tasks.camera import CameraIntrinsics

CAMERAS = [
    CameraIntrinsics(1280, 720, 900.0, 905.0, 650.0, 355.0, -0.3, 0.1, 0.001, -0.001),
    CameraIntrinsics(1920, 1080, 1400.0, 1400.0, 940.0, 560.0, 0.05, -0.1, -0.002, 0.002),
    CameraIntrinsics(640, 480, 500.0, 500.0, 320.0, 240.0),
]


@pytest.mark.parametrize("cam", CAMERAS)
def test_project_matches_opencv_with_half_pixel_shift(cam):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(200, 3)) * [3.0, 2.0, 0.5] + [0.0, 0.0, 12.0]
    uv, valid = cam.project(p)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K_opencv, cam.dist_coeffs)
    assert valid.all()
    assert np.abs(uv - (ref.reshape(-1, 2) + 0.5)).max() < 1e-9


@pytest.mark.parametrize("cam", CAMERAS)
def test_ray_from_pixel_inverts_project(cam):
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [cam.width, cam.height], size=(300, 2))
    rays = cam.ray_from_pixel(uv)
    assert np.isfinite(rays).all()
    back, valid = cam.project(rays * 7.0)
    assert valid.all() and np.abs(back - uv).max() < 1e-6


def test_undistort_matches_opencv():
    cam = CAMERAS[0]
    rng = np.random.default_rng(3)
    uv = rng.uniform([0, 0], [cam.width, cam.height], size=(100, 2))
    ours = cam.undistort_pixels(uv)
    ref = cv2.undistortPoints(
        (uv - 0.5).reshape(-1, 1, 2),
        cam.K_opencv,
        cam.dist_coeffs,
        P=cam.K_opencv,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12),
    ).reshape(-1, 2)
    assert np.abs(ours - (ref + 0.5)).max() < 1e-3


def test_points_behind_or_beyond_fold_over_are_invalid():
    cam = CameraIntrinsics(1920, 1080, 800.0, 800.0, 960.0, 540.0, -0.4, 0.0)
    _, valid = cam.project([[0, 0, -5.0], [0.1, 0.0, 5.0], [20.0, 0.0, 1.0]])
    assert valid.tolist() == [False, True, False]


def test_monotonic_in_frame():
    assert CAMERAS[0].is_monotonic_in_frame()
    # Strong barrel distortion with a wide field: the corners have no undistorted ray.
    assert not CameraIntrinsics(
        1920, 1080, 1500.0, 1500.0, 960.0, 540.0, -0.4
    ).is_monotonic_in_frame()


def test_from_fov_and_validation():
    cam = CameraIntrinsics.from_fov(1000, 500, 90.0)
    assert cam.fx == pytest.approx(500.0) and cam.hfov_deg == pytest.approx(90.0)
    with pytest.raises(ValueError, match="field of view"):
        CameraIntrinsics.from_fov(1000, 500, 180.0)
    with pytest.raises(ValueError, match="focal"):
        CameraIntrinsics(100, 100, -1.0, 1.0, 50.0, 50.0)
    with pytest.raises(ValueError, match="finite"):
        CameraIntrinsics(100, 100, float("nan"), 1.0, 50.0, 50.0)
