"""Textured triangle meshes for the synthetic world, and their mipmapped textures."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass
class Texture:
    """An sRGB texture with its mip pyramid. ``texel_m``: metres per texel at level 0."""

    image: NDArray[np.uint8]
    texel_m: float
    levels: list[NDArray[np.uint8]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.levels:
            lv = [np.ascontiguousarray(self.image, dtype=np.uint8)]
            while min(lv[-1].shape[:2]) > 4 and len(lv) < 12:
                h, w = lv[-1].shape[:2]
                lv.append(
                    np.asarray(
                        cv2.resize(
                            lv[-1], (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA
                        ),
                        np.uint8,
                    )
                )
            self.levels = lv


@dataclass
class Mesh:
    """Triangles with per-corner texture coordinates.

    vertices (V, 3) ENU metres; triangles (T, 3) vertex indices; uvs (T, 3, 2) texture
    coordinates in [0, 1] (u right, v down the image) of each triangle corner;
    texture: index into the scene's texture list; kind: 'road', 'sidewalk', 'kerb',
    'building', 'car', 'person', 'pole', 'tree', 'sign', 'marker'.
    """

    vertices: F64
    triangles: NDArray[np.int64]
    uvs: F64
    texture: int
    kind: str
    dynamic: bool = False

    def transformed(self, R: F64, t: F64) -> Mesh:
        return Mesh(
            self.vertices @ R.T + t, self.triangles, self.uvs, self.texture, self.kind, self.dynamic
        )


def quad(
    p0: F64,
    p1: F64,
    p2: F64,
    p3: F64,
    texture: int,
    kind: str,
    dynamic: bool = False,
    uv: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0),
) -> Mesh:
    """A quad with corners p0 (texture top-left), p1 (top-right), p2 (bottom-right), p3."""
    u0, v0, u1, v1 = uv
    verts = np.array([p0, p1, p2, p3], np.float64)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    uvc = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], np.float64)
    return Mesh(verts, tris, uvc[tris], texture, kind, dynamic)


def box_faces(
    x0: float, y0: float, z0: float, x1: float, y1: float, z1: float
) -> dict[str, tuple[F64, F64, F64, F64]]:
    """The corners of an axis-aligned box's faces, each (top-left, top-right, bottom-right,
    bottom-left) as seen from outside, for walls; 'top' seen from above."""
    P = np.array
    return {
        "south": (P([x0, y0, z1]), P([x1, y0, z1]), P([x1, y0, z0]), P([x0, y0, z0])),
        "east": (P([x1, y0, z1]), P([x1, y1, z1]), P([x1, y1, z0]), P([x1, y0, z0])),
        "north": (P([x1, y1, z1]), P([x0, y1, z1]), P([x0, y1, z0]), P([x1, y1, z0])),
        "west": (P([x0, y1, z1]), P([x0, y0, z1]), P([x0, y0, z0]), P([x0, y1, z0])),
        "top": (P([x0, y1, z1]), P([x1, y1, z1]), P([x1, y0, z1]), P([x0, y0, z1])),
    }


def box(
    x0: float,
    y0: float,
    z0: float,
    x1: float,
    y1: float,
    z1: float,
    texture: int,
    kind: str,
    dynamic: bool = False,
    faces: tuple[str, ...] = ("south", "east", "north", "west", "top"),
) -> Mesh:
    """A box as one mesh, every face showing the whole texture."""
    fs = box_faces(x0, y0, z0, x1, y1, z1)
    return merge([quad(*fs[f], texture=texture, kind=kind, dynamic=dynamic) for f in faces])


def merge(meshes: list[Mesh]) -> Mesh:
    """Concatenate meshes sharing one texture and kind."""
    verts, tris, uvs = [], [], []
    off = 0
    for m in meshes:
        verts.append(m.vertices)
        tris.append(m.triangles + off)
        uvs.append(m.uvs)
        off += len(m.vertices)
    return Mesh(
        np.concatenate(verts),
        np.concatenate(tris),
        np.concatenate(uvs),
        meshes[0].texture,
        meshes[0].kind,
        meshes[0].dynamic,
    )


def disc(
    centre: F64, normal: F64, radius: float, texture: int, kind: str = "marker", segments: int = 48
) -> Mesh:
    """A flat disc (fan of triangles) facing ``normal``."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = centre + radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
    verts = np.concatenate([np.asarray(centre, float)[None], ring])
    tris = np.array([[0, 1 + i, 1 + (i + 1) % segments] for i in range(segments)], np.int64)
    uvs = np.full((segments, 3, 2), 0.5)
    return Mesh(verts, tris, uvs, texture, kind)


def crown(centre: F64, radius: F64, texture: int, rng: np.random.Generator) -> Mesh:
    """A lumpy low-poly tree crown (an icosphere-like UV sphere with jittered radius)."""
    n_lat, n_lon = 7, 12
    verts = []
    for i in range(n_lat + 1):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            r = 1.0 + (0.0 if i in (0, n_lat) else rng.uniform(-0.18, 0.18))
            verts.append([r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)])
    v = np.asarray(verts) * np.asarray(radius) + np.asarray(centre)
    tris = []
    uvs = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            u0, u1 = j / n_lon, (j + 1) / n_lon
            w0, w1 = i / n_lat, (i + 1) / n_lat
            tris += [[a, b, d], [a, d, c]]
            uvs += [[[u0, w0], [u1, w0], [u1, w1]], [[u0, w0], [u1, w1], [u0, w1]]]
    return Mesh(v, np.asarray(tris, np.int64), np.asarray(uvs, float), texture, "tree")
