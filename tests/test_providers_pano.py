"""Cube faces -> equirectangular, levelling and tile stitching (planetcal.tasks.geo conventions)."""

from __future__ import annotations

import numpy as np
import pytest
from test_providers_support import render_equirect, render_face

from planetcal.tasks.geo import equirect_from_ray, world_from_pano_rotation
from planetcal.tasks.imagery.providers.pano_math import (
    FACES,
    cube_to_equirect,
    face_axes,
    level_equirect,
    stitch_tiles,
)


def test_face_axes_are_right_handed_views_from_inside() -> None:
    for f in FACES:
        d, r, u = face_axes(f)
        # Seen from inside, image right x image down = viewing direction (like a camera).
        assert np.allclose(np.cross(r, u), d), f


def test_front_face_centre_is_the_panorama_centre_column() -> None:
    d, _, _ = face_axes("front")
    uv = equirect_from_ray(d[None, :], 400, 200)[0]
    assert uv == pytest.approx([200.0, 100.0])
    d, _, _ = face_axes("right")
    # Azimuth increases to the right: the right face is a quarter turn right of centre.
    assert equirect_from_ray(d[None, :], 400, 200)[0] == pytest.approx([300.0, 100.0])
    d, _, _ = face_axes("up")
    assert equirect_from_ray(d[None, :], 400, 200)[0][1] == pytest.approx(0.0)


def test_cube_to_equirect_matches_the_world() -> None:
    size = 64
    faces = {f: render_face(f, size) for f in FACES}
    pano = cube_to_equirect(faces)
    assert pano.shape == (2 * size, 4 * size, 3)
    truth = render_equirect(4 * size)
    err = np.abs(pano.astype(int) - truth.astype(int))
    assert np.median(err) <= 1.0 and np.percentile(err, 99) <= 6
    # A face swapped in the wrong place is caught.
    bad = dict(faces, left=faces["right"], right=faces["left"])
    bad_err = np.abs(cube_to_equirect(bad).astype(int) - truth.astype(int)).max(axis=2)
    assert (bad_err > 20).mean() > 0.2


@pytest.mark.parametrize(("pitch", "roll"), [(5.0, 0.0), (0.0, -4.0), (3.0, 2.0)])
def test_level_equirect_removes_pitch_and_roll(pitch: float, roll: float) -> None:
    w = 256
    R_level_from_pano = world_from_pano_rotation(0.0, 0.0, 0.0).T @ world_from_pano_rotation(
        0.0, pitch, roll
    )
    tilted = render_equirect(w, R_level_from_pano)
    truth = render_equirect(w)
    before = np.abs(tilted.astype(int) - truth.astype(int))
    after = np.abs(level_equirect(tilted, pitch, roll).astype(int) - truth.astype(int))
    rows = slice(w // 16, w // 2 - w // 16)  # away from the poles' singular rows
    assert np.median(after[rows]) <= 1.0 and np.percentile(after[rows], 99) <= 4
    assert np.median(before[rows]) > 2.0
    assert level_equirect(truth, 0.0, 0.0) is truth


def test_stitch_tiles_crops_partial_tiles() -> None:
    tiles = {(c, r): np.full((4, 4, 3), 10 * c + r, np.uint8) for c in range(3) for r in range(2)}
    out = stitch_tiles(tiles, 4, 4, 10, 6)
    assert out.shape == (6, 10, 3)
    assert out[0, 0, 0] == 0 and out[5, 9, 0] == 21 and out[0, 5, 0] == 10
