"""Derived poses (issue 32): the old calibration turned by the measured frame-to-frame
rotation reprojects the ground as the moved truth camera sees it."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.geo import EnuFrame, heading_tilt_roll_from_world_from_cam
from planetcal.tasks.record import CalibrationRecord
from planetcal.tasks.simulate.cameras import CameraTruth
from planetcal.tasks.simulate.view_sequence import CameraPanoramas, make_view, rotation_of
from planetcal.tasks.watch.config import WatchConfig
from planetcal.tasks.watch.derive import derived_pose
from planetcal.tasks.watch.view_check import check_view, view_features

FRAME = EnuFrame(-1.2921, 36.8219, 1650.0)


@pytest.fixture(scope="module")
def camera() -> CameraPanoramas:
    from planetcal.tasks.simulate import preset_config
    from planetcal.tasks.simulate.view_sequence import camera_panoramas

    return camera_panoramas(preset_config("tiny", seed=0), 1, width=2048)[0]


def calibration_of(cam: CameraTruth) -> CalibrationRecord:
    """An accepted record of the truth camera, its site frame taken as ENU at FRAME."""
    R_cam_from_enu = cam.R_world_from_cam.T
    R, t = FRAME.cam_from_ecef(R_cam_from_enu, -R_cam_from_enu @ cam.centre)
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    i = cam.intrinsics
    return CalibrationRecord(
        cam.camera_id, "cal-1", "accepted", width=i.width, height=i.height, fx=i.fx,
        fy=i.fy, cx=i.cx, cy=i.cy, k1=i.k1, k2=i.k2, p1=i.p1, p2=i.p2, qw=w, qx=x, qy=y,
        qz=z, tx=float(t[0]), ty=float(t[1]), tz=float(t[2]), lat=FRAME.lat_deg,
        lon=FRAME.lon_deg, alt=1650.0,
    )  # fmt: skip


def ground_points(cam: CameraTruth, R_cam_from_world: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points (N, 3) of the site's ground plane z = 0 (site ENU metres) that the camera
    with orientation ``R_cam_from_world`` sees on a grid of its pixels, within 200 m."""
    i = cam.intrinsics
    u, v = np.meshgrid(np.linspace(0.05, 0.95, 12) * i.width, np.linspace(0.05, 0.95, 9) * i.height)
    rays = R_cam_from_world.T @ i.ray_from_pixel(np.stack([u.ravel(), v.ravel()], 1)).T
    s = -cam.centre[2] / rays[2]
    ok = np.isfinite(s) & (s > 0) & (s < 200.0)
    return np.asarray(cam.centre[:, None] + s[ok] * rays[:, ok]).T


def pixels_of(rec: dict[str, float], cam: CameraTruth, p_enu: NDArray[np.float64]):  # type: ignore[no-untyped-def]
    """Pixels (N, 2) of site points (N, 3) under a derived pose's ``derived_*`` columns."""
    q = [rec["derived_qx"], rec["derived_qy"], rec["derived_qz"], rec["derived_qw"]]
    R = Rotation.from_quat(q).as_matrix()
    t = np.array([rec["derived_tx"], rec["derived_ty"], rec["derived_tz"]])
    p_ecef = FRAME.ecef_from_enu(p_enu)
    uv, ok = cam.intrinsics.project(p_ecef @ R.T + t)
    assert ok.all()
    return uv


def truth_pixels(cam: CameraTruth, R_cam_from_world: NDArray[np.float64], p: NDArray[np.float64]):  # type: ignore[no-untyped-def]
    uv, ok = cam.intrinsics.project((p - cam.centre) @ R_cam_from_world.T)
    assert ok.all()
    return uv


def test_exact_rotation_gives_the_moved_camera(camera: CameraPanoramas) -> None:
    cam = camera.camera
    R_move = rotation_of(7.0, -3.0, 0.5)
    row = derived_pose(calibration_of(cam), R_move)
    R_moved = R_move @ cam.R_world_from_cam.T
    p = ground_points(cam, R_moved)
    assert len(p) > 20
    err = np.linalg.norm(pixels_of(row, cam, p) - truth_pixels(cam, R_moved, p), axis=1)
    assert err.max() < 1e-4
    h, t, r = heading_tilt_roll_from_world_from_cam(R_moved.T)
    assert (row["derived_heading_deg"], row["derived_tilt_deg"], row["derived_roll_deg"]) == (
        pytest.approx(h, abs=1e-6),
        pytest.approx(t, abs=1e-6),
        pytest.approx(r, abs=1e-6),
    )


def test_pose_without_position_is_refused(camera: CameraPanoramas) -> None:
    rec = CalibrationRecord(camera.camera.camera_id, "cal-1", "accepted")
    with pytest.raises(ValueError, match="no pose"):
        derived_pose(rec, np.eye(3))


@pytest.mark.parametrize(("pan", "tilt"), [(0.5, 0.0), (3.0, -1.5), (-12.0, 4.0)])
def test_measured_rotation_derives_pose_within_a_tenth_degree(
    camera: CameraPanoramas, pan: float, tilt: float
) -> None:
    cam = camera.camera
    cfg = WatchConfig()
    ref = view_features(make_view(camera, np.eye(3), 1.0, np.random.default_rng(0)).image,
                        cam.intrinsics, cfg)  # fmt: skip
    R_move = rotation_of(pan, tilt)
    view = make_view(camera, R_move, 1.0, np.random.default_rng(1))
    check = check_view(ref, view.image, cam.intrinsics, cfg)
    assert check.outcome == "moved"
    R_est = check.rotation_matrix()
    assert R_est is not None
    row = derived_pose(calibration_of(cam), R_est)

    R_moved = R_move @ cam.R_world_from_cam.T
    R_derived_enu = (
        Rotation.from_quat([row["derived_qx"], row["derived_qy"], row["derived_qz"],
                            row["derived_qw"]]).as_matrix()
        @ FRAME.ecef_from_enu_rotation
    )  # fmt: skip
    angle_err = np.degrees(Rotation.from_matrix(R_derived_enu @ R_moved.T).magnitude())
    assert angle_err < 0.1
    # 0.1 deg at the camera's focal length, as pixels: the reprojection bound it implies.
    bound_px = cam.intrinsics.fx * np.tan(np.radians(0.1))
    p = ground_points(cam, R_moved)
    err = np.linalg.norm(pixels_of(row, cam, p) - truth_pixels(cam, R_moved, p), axis=1)
    assert np.median(err) < bound_px and err.max() < 2 * bound_px
