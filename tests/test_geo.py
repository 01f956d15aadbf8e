"""Conventions module: round trips to millimetres and the axis conventions, exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planetcal.tasks import geo


@settings(max_examples=60, deadline=None)
@given(
    lat=st.floats(-89.0, 89.0, allow_subnormal=False),
    lon=st.floats(-179.9, 179.9, allow_subnormal=False),
    alt=st.floats(-100.0, 5000.0, allow_subnormal=False),
    east=st.floats(-500.0, 500.0, allow_subnormal=False),
    north=st.floats(-500.0, 500.0, allow_subnormal=False),
    up=st.floats(-50.0, 50.0, allow_subnormal=False),
)
def test_enu_wgs84_ecef_round_trip_to_millimetres(lat, lon, alt, east, north, up):
    frame = geo.EnuFrame(lat, lon, alt)
    p_in_enu = np.array([[east, north, up]])
    llh = frame.wgs84_from_enu(p_in_enu)
    back = frame.enu_from_wgs84(llh[:, 0], llh[:, 1], llh[:, 2])
    assert np.abs(back - p_in_enu).max() < 1e-3
    p_in_ecef = frame.ecef_from_enu(p_in_enu)
    assert np.abs(frame.enu_from_ecef(p_in_ecef) - p_in_enu).max() < 1e-3
    assert np.abs(geo.wgs84_from_ecef(geo.ecef_from_wgs84(*llh[0]))[0, 2] - llh[0, 2]) < 1e-3


def test_enu_axes_point_east_north_up():
    frame = geo.EnuFrame(48.8566, 2.3522, 35.0)
    # 1e-4 degrees of latitude is about 11.1 m north; of longitude about 7.3 m east here.
    p = frame.enu_from_wgs84([48.8567], [2.3522], [35.0])[0]
    assert p[1] == pytest.approx(11.12, abs=0.02) and abs(p[0]) < 1e-3
    p = frame.enu_from_wgs84([48.8566], [2.3523], [35.0])[0]
    assert p[0] == pytest.approx(7.32, abs=0.02) and abs(p[1]) < 1e-3
    p = frame.enu_from_wgs84([48.8566], [2.3522], [45.0])[0]
    assert p[2] == pytest.approx(10.0, abs=1e-6)
    R = frame.ecef_from_enu_rotation
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    d = frame.ecef_from_enu([[0, 0, 1.0]])[0] - frame.origin_in_ecef
    assert np.allclose(d, R[:, 2], atol=1e-6)


def test_pose_in_ecef_round_trip():
    frame = geo.EnuFrame(-33.86, 151.21, 20.0)
    R_world_from_cam = geo.world_from_cam_rotation(120.0, 25.0, -3.0)
    c_in_enu = np.array([5.0, -7.0, 9.0])
    R = R_world_from_cam.T
    t = -R @ c_in_enu
    R_e, t_e = frame.cam_from_ecef(R, t)
    c_in_ecef = frame.ecef_from_enu([c_in_enu])[0]
    assert np.allclose(R_e @ c_in_ecef + t_e, 0.0, atol=1e-6)
    R_back, t_back = frame.cam_from_enu(R_e, t_e)
    assert np.allclose(R_back, R, atol=1e-12) and np.allclose(t_back, t, atol=1e-6)


@pytest.mark.parametrize(
    ("heading", "expected_axis"),
    [(0.0, [0, 1, 0]), (90.0, [1, 0, 0]), (180.0, [0, -1, 0]), (270.0, [-1, 0, 0])],
)
def test_heading_is_clockwise_from_north(heading, expected_axis):
    R = geo.world_from_cam_rotation(heading, 0.0, 0.0)
    assert np.allclose(R[:, 2], expected_axis, atol=1e-12)
    # Image "down" is world down for a level camera.
    assert np.allclose(R[:, 1], [0, 0, -1], atol=1e-12)


def test_tilt_looks_down_and_roll_lowers_the_right_side():
    R = geo.world_from_cam_rotation(0.0, 30.0, 0.0)
    assert R[2, 2] == pytest.approx(-0.5)  # optical axis 30 degrees below the horizon
    R = geo.world_from_cam_rotation(0.0, 0.0, 10.0)
    assert R[2, 0] < 0  # camera x axis (image right) points below the horizon


@settings(max_examples=100, deadline=None)
@given(
    heading=st.floats(0.0, 359.9, allow_subnormal=False),
    tilt=st.floats(-80.0, 80.0, allow_subnormal=False),
    roll=st.floats(-60.0, 60.0, allow_subnormal=False),
)
def test_heading_tilt_roll_round_trip(heading, tilt, roll):
    R = geo.world_from_cam_rotation(heading, tilt, roll)
    h, t, r = geo.heading_tilt_roll_from_world_from_cam(R)
    assert np.allclose(geo.world_from_cam_rotation(h, t, r), R, atol=1e-9)


def test_equirect_centre_column_and_horizon():
    W, H = 4096, 2048
    rays = geo.ray_from_equirect([[W / 2, H / 2], [W * 0.75, H / 2], [W / 2, 0.0]], W, H)
    assert np.allclose(rays[0], [0, 0, 1], atol=1e-12)  # centre column, horizon = forward
    assert np.allclose(rays[1], [1, 0, 0], atol=1e-12)  # azimuth increases to the right
    assert np.allclose(rays[2], [0, -1, 0], atol=1e-12)  # top row is straight up


@settings(max_examples=50, deadline=None)
@given(
    u=st.floats(0.0, 4095.99, allow_subnormal=False),
    v=st.floats(0.5, 2047.5, allow_subnormal=False),
)
def test_equirect_pixel_ray_round_trip(u, v):
    uv = np.array([[u, v]])
    back = geo.equirect_from_ray(geo.ray_from_equirect(uv, 4096, 2048), 4096, 2048)
    du = (back[0, 0] - u + 2048) % 4096 - 2048
    assert abs(du) < 1e-6 and abs(back[0, 1] - v) < 1e-6


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="lat"):
        geo.EnuFrame(95.0, 0.0)
    with pytest.raises(ValueError, match="shape"):
        geo.EnuFrame(0.0, 0.0).enu_from_ecef(np.zeros((3, 2)))


def test_haversine_matches_enu_distance():
    frame = geo.EnuFrame(40.0, -75.0, 0.0)
    llh = frame.wgs84_from_enu([[30.0, 40.0, 0.0]])[0]
    d = geo.haversine_m(40.0, -75.0, llh[0], llh[1])
    assert float(d) == pytest.approx(50.0, rel=3e-3)
