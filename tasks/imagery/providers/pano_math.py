"""Pixel work the panorama providers share: tile stitching, cube to equirectangular,
levelling. Conventions are :mod:`planetcal.tasks.geo`'s: the panorama frame has ``x`` right, ``y``
down, ``z`` along the centre column; equirectangular pixel centres at +0.5.

Cube faces (as Bing Streetside serves them, and as ``cubemap`` records store them) are
named by where they look in the panorama frame, each seen from inside the cube:

========  =============  ===================  ===================
face      looks along    image right (+u)     image down (+v)
========  =============  ===================  ===================
front     +z (heading)   +x                   +y
right     +x             -z                   +y
back      -z             -x                   +y
left      -x             +z                   +y
up        -y             +x                   +z (bottom edge meets front)
down      +y             +x                   -z (top edge meets front)
========  =============  ===================  ===================
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.geo import equirect_from_ray, ray_from_equirect
from planetcal.tasks.imagery.panorama import CUBE_FACES, pano_from_cube_face

Image = NDArray[np.uint8]

# One definition of the faces' orientation for the adapters and for cutting views.
FACES: tuple[str, ...] = CUBE_FACES


def face_axes(face: str) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(d, r, u) unit vectors (3,) of a cube face in the panorama frame: where it looks, its
    image right and its image down (the columns of
    :func:`planetcal.tasks.imagery.panorama.pano_from_cube_face`)."""
    R = pano_from_cube_face(face)
    return R[:, 2].copy(), R[:, 0].copy(), R[:, 1].copy()


def ray_from_cube_face(face: str, uv: NDArray[np.float64], size: int) -> NDArray[np.float64]:
    """Pixels (N, 2) of an S x S face (centres at +0.5) -> rays (N, 3), panorama frame."""
    d, r, u = face_axes(face)
    a = 2.0 * uv[:, 0:1] / size - 1.0
    b = 2.0 * uv[:, 1:2] / size - 1.0
    rays = d[None, :] + a * r[None, :] + b * u[None, :]
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def stitch_tiles(
    tiles: Mapping[tuple[int, int], Image], tile_w: int, tile_h: int, out_w: int, out_h: int
) -> Image:
    """Place tiles keyed (col, row) on a grid and crop to out_w x out_h (H, W, 3)."""
    cols = max(c for c, _ in tiles) + 1
    rows = max(r for _, r in tiles) + 1
    canvas = np.zeros((rows * tile_h, cols * tile_w, 3), np.uint8)
    for (c, r), t in tiles.items():
        th, tw = min(t.shape[0], tile_h), min(t.shape[1], tile_w)
        canvas[r * tile_h : r * tile_h + th, c * tile_w : c * tile_w + tw] = t[:th, :tw, :3]
    return canvas[:out_h, :out_w].copy()


def _output_rays(width: int, height: int) -> NDArray[np.float64]:
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return ray_from_equirect(np.stack([u.ravel(), v.ravel()], axis=1), width, height)


def cube_to_equirect(faces: Mapping[str, Image], width: int | None = None) -> Image:
    """Six S x S faces (H, W, 3 uint8, named as in :data:`FACES`) -> equirectangular
    (W/2, W, 3), default W = 4 S. Bilinear; samples stay inside their face."""
    size = faces["front"].shape[0]
    for f in FACES:
        if faces[f].shape[:2] != (size, size):
            raise ValueError(f"cube face {f!r} is {faces[f].shape[:2]}, expected {size}x{size}")
    width = width or 4 * size
    height = width // 2
    rays = _output_rays(width, height)
    dots = np.stack([rays @ face_axes(f)[0] for f in FACES], axis=1)  # (N, 6)
    which = np.argmax(dots, axis=1)
    map_x = np.empty(len(rays), np.float32)
    map_y = np.empty(len(rays), np.float32)
    for i, f in enumerate(FACES):
        sel = which == i
        d, r, u = face_axes(f)
        ray = rays[sel]
        t = ray @ d
        a = (ray @ r) / t
        b = (ray @ u) / t
        # Continuous face coordinates, kept half a pixel inside the face so that bilinear
        # sampling never reads the neighbouring face in the atlas.
        fu = np.clip((a + 1.0) * 0.5 * size, 0.5, size - 0.5)
        fv = np.clip((b + 1.0) * 0.5 * size, 0.5, size - 0.5)
        map_x[sel] = i * size + fu - 0.5  # cv2.remap addresses pixel centres by integers
        map_y[sel] = fv - 0.5
    atlas = np.concatenate([faces[f][:, :, :3] for f in FACES], axis=1)
    out = cv2.remap(
        atlas,
        map_x.reshape(height, width),
        map_y.reshape(height, width),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.ascontiguousarray(out)


def level_equirect(img: Image, pitch_deg: float, roll_deg: float) -> Image:
    """Resample a panorama taken with (pitch up +, roll) so that it is level.

    With ``world_from_pano = world_from_pano_rotation(h, p, r)`` (:mod:`planetcal.tasks.geo`), the
    levelled panorama has ``world_from_pano_rotation(h, 0, 0)``: same heading, so only the
    rotation ``pano_from_level = Rz(-roll) Rx(-pitch)`` (independent of the heading) is
    applied.
    """
    if abs(pitch_deg) < 1e-9 and abs(roll_deg) < 1e-9:
        return img
    from planetcal.tasks.geo import world_from_pano_rotation

    h, w = img.shape[:2]
    R_world_from_pano = world_from_pano_rotation(0.0, pitch_deg, roll_deg)
    R_world_from_level = world_from_pano_rotation(0.0, 0.0, 0.0)
    R_pano_from_level = R_world_from_pano.T @ R_world_from_level
    rays = _output_rays(w, h) @ R_pano_from_level.T
    uv = equirect_from_ray(rays, w, h)
    map_x = (uv[:, 0] - 0.5).astype(np.float32).reshape(h, w)
    map_y = (uv[:, 1] - 0.5).astype(np.float32).reshape(h, w)
    out = cv2.remap(img, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return np.ascontiguousarray(out)


def decode_jpeg(data: bytes) -> Image:
    """Bytes -> (H, W, 3) uint8 BGR (already validated by the HTTP layer)."""
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise ValueError("image bytes do not decode")
    return np.asarray(arr, dtype=np.uint8)


def encode_jpeg(img: Image, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
