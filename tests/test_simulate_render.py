"""Renderer correctness: a known 3D point lands where the camera model says it does, in
equirectangular panoramas and in distorted OpenCV camera frames (issue 3, item 7)."""

from __future__ import annotations

import numpy as np
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import equirect_from_ray, world_from_cam_rotation, world_from_pano_rotation
from planetcal.tasks.simulate.mesh import Texture, disc
from planetcal.tasks.simulate.render import Lighting, Renderer, render_camera, render_panorama

# A dark world: black sky, no sun; only the white marker discs are lit (by the ambient term).
DARK = Lighting(
    sun_intensity=0.0,
    ambient_rgb=(1.0, 1.0, 1.0),
    zenith_rgb=(0.0, 0.0, 0.0),
    horizon_rgb=(0.0, 0.0, 0.0),
    exposure=1.0,
    cloudiness=0.0,
    shadows=False,
)


def _white() -> Texture:
    return Texture(np.full((4, 4, 3), 255, np.uint8), 0.01)


def _radii_for(centre: np.ndarray, points: np.ndarray, project, radius_px: float) -> np.ndarray:
    """World radii giving each disc about ``radius_px`` pixels in the image.

    Sized in the image, not in angle: an oblique or strongly distorted view magnifies a
    disc, and the centroid of a large projected disc sits off its centre's projection by
    a geometric amount growing with its squared size (not a renderer error)."""
    radii = []
    for p in points:
        ray = (p - centre) / np.linalg.norm(p - centre)
        a = np.cross(ray, [0.0, 0.0, 1.0])
        a /= np.linalg.norm(a)
        b = np.cross(ray, a)
        eps = 1e-3
        uv0 = project(p[None])[0]
        scale = np.mean(
            [np.linalg.norm(project((p + eps * v)[None])[0] - uv0) / eps for v in (a, b)]
        )
        radii.append(radius_px / scale)
    return np.array(radii)


def _discs(centre: np.ndarray, points: np.ndarray, radii: np.ndarray) -> Renderer:
    meshes = [disc(p, centre - p, float(r), 0) for p, r in zip(points, radii, strict=True)]
    return Renderer(meshes, [_white()])


def _centroid(img: np.ndarray, uv: np.ndarray, half: int = 14) -> np.ndarray:
    """Intensity centroid (pixel-centre convention) in a window around ``uv``."""
    u0, v0 = int(uv[0]) - half, int(uv[1]) - half
    win = img[v0 : v0 + 2 * half, u0 : u0 + 2 * half].sum(axis=2).astype(np.float64)
    assert win.sum() > 0, f"no marker rendered near {uv}"
    # Nothing may spill past the window: the marker is entirely inside it.
    assert win[0].sum() == win[-1].sum() == win[:, 0].sum() == win[:, -1].sum() == 0
    vv, uu = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    w = win / win.sum()
    return np.array([u0 + (uu * w).sum() + 0.5, v0 + (vv * w).sum() + 0.5])


def test_panorama_marker_lands_on_equirect_projection() -> None:
    width, height = 1024, 512
    centre = np.array([3.0, -2.0, 2.5])
    heading = 37.0
    R_world_from_pano = world_from_pano_rotation(heading)
    # Directions in the panorama frame (azimuth, elevation) spread around the sphere.
    az = np.radians([-150.0, -60.0, 10.0, 95.0, 172.0, 0.0])
    el = np.radians([-30.0, 10.0, 25.0, -10.0, 40.0, -55.0])
    d_pano = np.stack([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)], axis=1)
    dist = np.array([9.0, 14.0, 7.5, 11.0, 10.0, 6.0])
    points = centre + (d_pano @ R_world_from_pano.T) * dist[:, None]
    radii = _radii_for(
        centre,
        points,
        lambda p: equirect_from_ray((p - centre) @ R_world_from_pano, width, height),
        2.5,
    )
    rend = _discs(centre, points, radii)
    img = render_panorama(rend, centre, R_world_from_pano, width, DARK)
    assert img.shape == (height, width, 3)
    expected = equirect_from_ray((points - centre) @ R_world_from_pano, width, height)
    for uv in expected:
        err = np.linalg.norm(_centroid(img, uv) - uv)
        assert err < 0.5, f"marker at {uv} rendered {err:.3f} px away"


def test_distorted_camera_marker_lands_on_projection() -> None:
    intr = CameraIntrinsics(
        640, 360, 330.0, 331.5, 331.0, 174.5, k1=-0.32, k2=0.09, p1=0.0012, p2=-0.0009
    )
    assert intr.is_monotonic_in_frame()
    centre = np.array([-4.0, 6.0, 8.0])
    R_world_from_cam = world_from_cam_rotation(120.0, 30.0, 1.5)
    # Targets across the frame, including near the corners where distortion is strongest.
    targets = np.array(
        [[24.0, 22.0], [612.0, 336.0], [320.0, 180.0], [60.0, 330.0], [590.0, 30.0], [200.0, 90.0]]
    )
    rays_cam = intr.ray_from_pixel(targets)
    assert np.isfinite(rays_cam).all()
    dist = np.array([8.0, 12.0, 20.0, 9.0, 10.0, 15.0])
    points = centre + (rays_cam @ R_world_from_cam.T) * dist[:, None]
    radii = _radii_for(
        centre, points, lambda p: intr.project((p - centre) @ R_world_from_cam)[0], 2.5
    )
    rend = _discs(centre, points, radii)
    img = render_camera(rend, intr, R_world_from_cam, centre, DARK)
    assert img.shape == (360, 640, 3)
    expected, valid = intr.project((points - centre) @ R_world_from_cam)
    assert valid.all()
    np.testing.assert_allclose(expected, targets, atol=1e-6)
    for uv in expected:
        err = np.linalg.norm(_centroid(img, uv, half=12) - uv)
        assert err < 0.5, f"marker at {uv} rendered {err:.3f} px away"


def test_distortion_changes_where_a_point_lands() -> None:
    """The same point renders elsewhere without distortion: the test above would fail if the
    renderer ignored the distortion model."""
    intr = CameraIntrinsics(640, 360, 330.0, 331.5, 331.0, 174.5, k1=-0.32, k2=0.09)
    pinhole = intr.with_(k1=0.0, k2=0.0)
    centre = np.zeros(3)
    R = world_from_cam_rotation(0.0, 0.0, 0.0)
    p = centre + (intr.ray_from_pixel([[130.0, 90.0]]) @ R.T)[0] * 10.0
    rend = _discs(centre, p[None], np.array([10.0 * 3.5 / intr.fx]))
    img = render_camera(rend, pinhole, R, centre, DARK)
    uv_pin, _ = pinhole.project(((p - centre) @ R)[None])
    assert np.linalg.norm(uv_pin[0] - [130.0, 90.0]) > 10.0
    assert np.linalg.norm(_centroid(img, uv_pin[0]) - uv_pin[0]) < 0.5


def test_renderer_rejects_empty_scene() -> None:
    with pytest.raises(ValueError, match="at least one mesh"):
        Renderer([], [])


def test_fast_ray_paths_match_the_camera_models() -> None:
    """The renderer's fast paths (separable equirect grid, few-step undistortion) give the
    same rays as planetcal.tasks.geo and planetcal.tasks.camera."""
    from planetcal.tasks.geo import ray_from_equirect
    from planetcal.tasks.simulate.render import CameraRays, PanoramaRays

    R = world_from_pano_rotation(211.0, 3.0, -2.0)
    pr = PanoramaRays(R, 256)
    idx = np.arange(256 * 128)
    uv = np.stack([(idx % 256) + 0.5, (idx // 256) + 0.5], axis=1)
    np.testing.assert_allclose(
        pr.grid(0, len(idx)), ray_from_equirect(uv, 256, 128) @ R.T, atol=1e-12
    )
    intr = CameraIntrinsics(
        320, 180, 170.0, 171.0, 163.0, 88.0, k1=-0.38, k2=0.12, p1=0.002, p2=-0.002
    )
    assert intr.is_monotonic_in_frame()
    Rc = world_from_cam_rotation(10.0, 35.0, 2.0)
    cr = CameraRays(intr, Rc)
    idx = np.arange(320 * 180)
    uv = np.stack([(idx % 320) + 0.5, (idx // 320) + 0.5], axis=1)
    np.testing.assert_allclose(cr.grid(0, len(idx)), intr.ray_from_pixel(uv) @ Rc.T, atol=1e-9)
