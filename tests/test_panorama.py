"""Panorama cutting: exact rays through panorama and views, rig constancy, cube faces."""

from __future__ import annotations

import numpy as np
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import ray_from_equirect, world_from_pano_rotation
from planetcal.tasks.imagery.panorama import (
    CUBE_FACES,
    PRESETS,
    PanoramaCutConfig,
    base_equirect_grid,
    cut_cubemap,
    cut_equirectangular,
    direct_equirect_maps,
    equirect_view_maps,
    pano_from_cube_face,
    pano_from_view_rotations,
    split_view_name,
    view_name,
    view_rays,
)


def _ray_field_pano(height: int) -> np.ndarray:
    """A float32 panorama (H, 2H, 3) whose pixels hold their own unit ray (panorama frame)."""
    w = 2 * height
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(height) + 0.5)
    rays = ray_from_equirect(np.stack([u.ravel(), v.ravel()], 1), w, height)
    return rays.reshape(height, w, 3).astype(np.float32)


def _px_error(view, sampled: np.ndarray) -> np.ndarray:
    """Angle between the sampled ray and the view's own ray, in view pixels (H, W)."""
    expected = view_rays(view.intrinsics) @ view.pano_from_view.T
    got = sampled / np.linalg.norm(sampled, axis=-1, keepdims=True)
    cos = np.clip(np.sum(expected * got, axis=-1), -1.0, 1.0)
    return np.arccos(cos) * view.intrinsics.fx


# Levelled panoramas (pitch = roll = 0) take the cached, shifted grid; the others the
# direct ray-by-ray path. Both must meet the same budget.
@pytest.mark.parametrize(
    ("heading", "pitch", "roll", "view_pitch"),
    [
        (0.0, 0.0, 0.0, 0.0),
        (123.4, 0.0, 0.0, 0.0),
        (301.7, 0.0, 0.0, 12.0),
        (123.4, 2.0, -1.5, 0.0),
    ],
)
def test_equirect_cut_rays_match_to_a_tenth_of_a_pixel(heading, pitch, roll, view_pitch):
    pano = _ray_field_pano(512)
    cfg = PanoramaCutConfig(num_views=12, width=160, height=120, pitch_deg=view_pitch)
    views = cut_equirectangular(pano, cfg, heading, pitch, roll)
    assert len(views) == 12
    for view in views:
        err = _px_error(view, view.image.astype(np.float64))
        assert err.max() < 0.1, (view.index, err.max())
        assert view.valid.all()


@pytest.mark.parametrize(("heading", "pitch", "roll"), [(77.0, 1.0, -0.5), (77.0, 0.0, 0.0)])
def test_world_direction_lands_on_the_same_pixel_in_panorama_and_view(heading, pitch, roll):
    """A known ENU direction: its equirectangular pixel and its view pixel see the same ray."""
    pano = _ray_field_pano(512)
    cfg = PanoramaCutConfig(num_views=12, width=200, height=200)
    views = cut_equirectangular(pano, cfg, heading, pitch, roll)
    d_in_world = np.array([0.3, 0.9, -0.1])
    d_in_world /= np.linalg.norm(d_in_world)
    # View whose axis is closest; project the direction into it.
    best = max(views, key=lambda v: float(v.world_from_view[:, 2] @ d_in_world))
    d_in_view = best.world_from_view.T @ d_in_world
    uv, ok = best.intrinsics.project(d_in_view[None])
    assert ok[0]
    # Sample the view at that continuous pixel (bilinear on centres at +0.5).
    x, y = uv[0] - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    ax, ay = x - x0, y - y0
    im = best.image.astype(np.float64)
    s = (
        im[y0, x0] * (1 - ax) * (1 - ay)
        + im[y0, x0 + 1] * ax * (1 - ay)
        + im[y0 + 1, x0] * (1 - ax) * ay
        + im[y0 + 1, x0 + 1] * ax * ay
    )
    d_in_pano = world_from_pano_rotation(heading, pitch, roll).T @ d_in_world
    ang = np.arccos(np.clip(s @ d_in_pano / np.linalg.norm(s), -1, 1))
    assert ang * best.intrinsics.fx < 0.1


@pytest.mark.parametrize("interpolation", ["linear", "cubic"])
def test_cached_grids_equal_the_direct_computation(interpolation: str) -> None:
    """The shifted, cached grid of a levelled panorama gives the maps and the views the
    ray-by-ray computation gives, for any heading, across the seam, for every view."""
    rng = np.random.default_rng(3)
    pano = rng.integers(0, 256, (256, 512, 3), dtype=np.uint8)
    cfg = PanoramaCutConfig(
        num_views=7, width=96, height=80, hfov_deg=75.0, pitch_deg=-5.0, interpolation=interpolation
    )
    base_equirect_grid.cache_clear()
    for heading in (0.0, 13.37, 180.0, 359.99, -42.0, 725.0):
        for j, pano_from_view in enumerate(pano_from_view_rotations(cfg, heading)):
            dx, dy = direct_equirect_maps(512, 256, cfg.intrinsics, pano_from_view)
            cx, cy = equirect_view_maps(512, 256, cfg, cfg.view_azimuth_deg(j) - heading)
            assert cx.dtype == cy.dtype == np.float32
            assert cx.min() >= -0.5 and cx.max() < 512 - 0.5
            dxy = np.abs(dx.astype(np.float64) - cx)
            dxy = np.minimum(dxy, 512 - dxy)  # the seam: -0.5 + e and W - 0.5 - e are neighbours
            assert dxy.max() < 1e-3 and np.abs(dy - cy).max() < 1e-3
        cached = cut_equirectangular(pano, cfg, heading)
        direct = cut_equirectangular(pano, cfg, heading, use_cache=False)
        for a, b in zip(cached, direct, strict=True):
            np.testing.assert_array_equal(a.pano_from_view, b.pano_from_view)
            np.testing.assert_array_equal(a.world_from_view, b.world_from_view)
            # uint8 views: the maps differ by < 1e-3 px, which can flip a rounding by one.
            assert np.abs(a.image.astype(int) - b.image.astype(int)).max() <= 1
    # One grid for the panorama size and view config, whatever the heading.
    assert base_equirect_grid.cache_info().currsize == 1
    with pytest.raises(ValueError, match="read-only"):
        base_equirect_grid(512, 256, 96, 80, 75.0, -5.0)[0][0, 0] = 0.0


def test_tilted_ring_views_see_their_rays_and_share_the_cached_grid_path() -> None:
    """The second ring (``down_views`` at ``down_pitch_deg``): its views follow the level
    ring's, look down at the configured pitch between the level ring's yaws, see the rays
    they claim to a tenth of a pixel, and the cached path equals the ray-by-ray one."""
    pano = _ray_field_pano(512)
    cfg = PanoramaCutConfig(num_views=6, width=120, height=120, down_views=4, down_pitch_deg=-40.0)
    assert cfg.views_per_panorama == 10
    for heading, pitch, roll in ((33.0, 0.0, 0.0), (201.0, 1.5, -1.0)):
        views = cut_equirectangular(pano, cfg, heading, pitch, roll)
        assert len(views) == 10
        for view in views:
            err = _px_error(view, view.image.astype(np.float64))
            assert err.max() < 0.1, (view.index, err.max())
    level = cut_equirectangular(pano, cfg, 33.0)
    for j in range(6, 10):
        axis = level[j].world_from_view[:, 2]
        assert np.degrees(np.arcsin(axis[2])) == pytest.approx(-40.0, abs=1e-9)
        azimuth = np.degrees(np.arctan2(axis[0], axis[1])) % 360.0
        assert azimuth == pytest.approx(90.0 * (j - 6 + 0.5), abs=1e-9)
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (256, 512, 3), dtype=np.uint8)
    cached = cut_equirectangular(img, cfg, 77.0)
    direct = cut_equirectangular(img, cfg, 77.0, use_cache=False)
    for a, b in zip(cached, direct, strict=True):
        assert np.abs(a.image.astype(int) - b.image.astype(int)).max() <= 1
    with pytest.raises(ValueError, match="down_pitch_deg"):
        PanoramaCutConfig(down_views=4, down_pitch_deg=10.0)


def test_views_are_levelled_and_north_based_and_the_rig_is_constant():
    cfg = PanoramaCutConfig(num_views=12, width=64, height=64)
    pano = np.zeros((64, 128, 3), np.uint8)
    a = cut_equirectangular(pano, cfg, heading_deg=10.0)
    b = cut_equirectangular(pano, cfg, heading_deg=250.0, pitch_deg=3.0, roll_deg=2.0)
    for va, vb in zip(a, b, strict=True):
        # Same world orientation: yaw 0 is north, whatever the heading.
        np.testing.assert_allclose(va.world_from_view, vb.world_from_view, atol=1e-12)
        # y (image down) is world down: levelled views.
        np.testing.assert_allclose(va.world_from_view[:, 1], [0, 0, -1], atol=1e-12)
        # Rig-relative rotation view0 <- view j is the same for both panoramas.
        np.testing.assert_allclose(
            a[0].pano_from_view.T @ va.pano_from_view,
            b[0].pano_from_view.T @ vb.pano_from_view,
            atol=1e-12,
        )
    np.testing.assert_allclose(a[3].world_from_view[:, 2], [1, 0, 0], atol=1e-12)  # east


def test_cube_faces_give_the_same_views():
    size = 256
    face_intr = CameraIntrinsics.from_fov(size, size, 90.0)
    rays = view_rays(face_intr)
    faces = {f: (rays @ pano_from_cube_face(f).T).astype(np.float32) for f in CUBE_FACES}
    cfg = PanoramaCutConfig(num_views=8, width=120, height=120, pitch_deg=10.0)
    views = cut_cubemap(faces, cfg, heading_deg=40.0)
    for view in views:
        err = _px_error(view, view.image.astype(np.float64))
        # Linear interpolation is exact inside faces; clamping at a face seam costs at most
        # half a face pixel there, so judge the bulk and bound the seam.
        assert np.percentile(err, 99) < 0.1
        assert err.max() < 0.6
        assert view.valid.all()


def test_bad_panoramas_are_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="not 2:1"):
        cut_equirectangular(np.zeros((100, 150, 3), np.uint8), PRESETS["small"])
    with pytest.raises(ValueError, match="square"):
        cut_cubemap({"front": np.zeros((10, 12, 3), np.uint8)}, PRESETS["small"])


def test_paper_preset_and_names():
    intr = PRESETS["paper"].intrinsics
    assert (intr.width, intr.height) == (1920, 1080)
    assert intr.fx == pytest.approx(960.0)
    assert intr.cx == 960.0 and intr.cy == 540.0
    assert split_view_name(view_name(7, "abc.jpg")) == (7, "abc.jpg")
    assert split_view_name("photo/x.jpg") == (None, "x.jpg")
