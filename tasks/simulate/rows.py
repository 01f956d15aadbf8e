"""Rows of buildings along a block's road-facing sides, for the sites unlike the default
ones: facades of either family (:data:`planetcal.tasks.simulate.config.FACADE_FAMILIES`),
a row of one repeated facade module (``facade_repeat``), and the corner block of a
symmetric crossroads, mirror-symmetric about its diagonal.

A row is first drawn as a plan (where each building stands, its size and its textures)
and then turned into meshes on any side of a block, so that one plan can stand on two
sides. Everything is in the site frame (roads along x and y, z up, road at z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.simulate import facades
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.mesh import Mesh, box_faces, quad
from planetcal.tasks.simulate.plain_facades import plain_facade

# Side walls are seen obliquely and from afar: drawn this much coarser than the fronts.
_SIDE_TEXEL_FACTOR = 2.5


class TextureSink(Protocol):
    """What takes a site's textures (a :class:`planetcal.tasks.simulate.scene.Site`)."""

    def add_texture(self, img: NDArray[np.uint8], texel_m: float) -> int: ...


@dataclass(frozen=True)
class RowBuilding:
    """One building of a row: it starts ``a0`` metres along the row and spans ``width``
    along it, ``depth`` away from the road, ``height`` up; texture indices of its
    road-facing wall, its other walls and its roof."""

    a0: float
    width: float
    height: float
    depth: float
    front: int
    back: int
    roof: int


def wall_image(
    cfg: SynthConfig, width_m: float, height_m: float, rng: np.random.Generator, main: bool
) -> tuple[NDArray[np.uint8], float]:
    """A wall texture of the config's facade family and its texel size (metres): the
    road-facing wall (``main``) in full detail, the others coarser."""
    texel = cfg.texel_m if main else cfg.texel_m * _SIDE_TEXEL_FACTOR
    if cfg.facade_family == "plain":
        return plain_facade(width_m, height_m, rng, texel_m=texel), texel
    img = facades.facade(
        width_m,
        height_m,
        rng,
        texel_m=texel,
        shops=main and rng.random() < 0.8,
        detail=1.0 if main else 0.3,
    )
    return img, texel


def _building(
    sink: TextureSink,
    a0: float,
    width: float,
    height: float,
    depth: float,
    cfg: SynthConfig,
    rng: np.random.Generator,
) -> RowBuilding:
    img, texel = wall_image(cfg, width, height, rng, True)
    front = sink.add_texture(img, texel)
    img, texel = wall_image(cfg, depth, height, rng, False)
    back = sink.add_texture(img, texel)
    roof = sink.add_texture(facades.roof((64, 64), rng), max(width, depth) / 64)
    return RowBuilding(a0, width, height, depth, front, back, roof)


def row_plan(
    sink: TextureSink,
    a_lo: float,
    a_hi: float,
    depth: float,
    cfg: SynthConfig,
    rng: np.random.Generator,
) -> list[RowBuilding]:
    """The buildings of a row from ``a_lo`` to ``a_hi`` (metres along it), ``depth`` deep:
    with ``cfg.facade_repeat`` one facade module (6-10 m wide, one height, one set of
    textures) repeated to fill the row; else buildings 7-20 m wide, each its own."""
    if a_hi - a_lo < 3.0:
        return []
    if cfg.facade_repeat:
        module = float(rng.uniform(6.0, 10.0))
        n = max(1, int((a_hi - a_lo) // module))
        module = (a_hi - a_lo) / n  # the modules fill the row exactly
        height = float(rng.uniform(*cfg.building_height_m))
        first = _building(sink, a_lo, module, height, depth, cfg, rng)
        return [
            RowBuilding(
                a_lo + k * module, module, height, depth, first.front, first.back, first.roof
            )
            for k in range(n)
        ]
    plan: list[RowBuilding] = []
    a = a_lo
    while a < a_hi - 3.0:
        bw = min(float(rng.uniform(7, 20)), a_hi - a)
        if a_hi - (a + bw) < 4:
            bw = a_hi - a
        height = float(rng.uniform(*cfg.building_height_m))
        d = depth * float(rng.uniform(0.8, 1.0))
        plan.append(_building(sink, a, bw, height, d, cfg, rng))
        a += bw
    return plan


_ROAD_FACE = {"S": "south", "N": "north", "W": "west", "E": "east"}


def row_meshes(plan: list[RowBuilding], side: str, line: float) -> list[Mesh]:
    """Meshes (site frame) of ``plan`` standing on ``side`` ('S', 'N', 'W' or 'E': the
    side of its block that faces the road) with its facades on the line ``y = line``
    ('S', 'N') or ``x = line`` ('W', 'E'), extending away from the road."""
    inward = 1.0 if side in "SW" else -1.0
    meshes: list[Mesh] = []
    for b in plan:
        lo, hi = sorted((line, line + inward * b.depth))
        if side in "SN":
            faces = box_faces(b.a0, lo, 0.0, b.a0 + b.width, hi, b.height)
        else:
            faces = box_faces(lo, b.a0, 0.0, hi, b.a0 + b.width, b.height)
        for name, corners in faces.items():
            tex = b.roof if name == "top" else b.front if name == _ROAD_FACE[side] else b.back
            meshes.append(quad(*corners, texture=tex, kind="building"))
    return meshes


def block_rows(
    sink: TextureSink,
    block: tuple[float, float, float, float, str],
    sw: float,
    cfg: SynthConfig,
    rng: np.random.Generator,
) -> list[Mesh]:
    """The buildings (site-frame meshes) of a sidewalk block ``(x0, x1, y0, y1, sides)``
    with sidewalks ``sw`` metres wide; rows along E/W sides start beyond the S/N rows so
    that they do not overlap."""
    x0, x1, y0, y1, sides = block
    depth = float(rng.uniform(9, 14))
    meshes: list[Mesh] = []
    for side in sides:
        if side in "SN":
            a_lo, a_hi = x0 + (sw if "W" in sides else 0), x1 - (sw if "E" in sides else 0)
            line = y0 + sw if side == "S" else y1 - sw
        else:
            a_lo = y0 + (sw + depth if "S" in sides else 0)
            a_hi = y1 - (sw + depth if "N" in sides else 0)
            line = x0 + sw if side == "W" else x1 - sw
        meshes += row_meshes(row_plan(sink, a_lo, a_hi, depth, cfg, rng), side, line)
    return meshes


def symmetric_corner(
    sink: TextureSink,
    block: tuple[float, float, float, float],
    sw: float,
    cfg: SynthConfig,
    rng: np.random.Generator,
) -> list[Mesh]:
    """The buildings (site-frame meshes) of a crossroads' corner block ``(x0, x1, y0, y1)``
    with ``x0 == y0`` and ``x1 == y1`` (facing the roads on its S and W sides): a square
    corner building and one row plan standing on both sides, so that the layout and the
    facades are mirror-symmetric about the block's diagonal ``x = y``."""
    x0, x1, y0, y1 = block
    if not (np.isclose(x0, y0) and np.isclose(x1, y1)):
        raise ValueError(f"a symmetric corner needs a square block, got {block}")
    depth = float(rng.uniform(9, 14))
    c = x0 + sw  # the facade lines of both rows
    plan = row_plan(sink, c + depth, x1, depth, cfg, rng)
    height = plan[0].height if plan else float(rng.uniform(*cfg.building_height_m))
    corner = _building(sink, c, depth, height, depth, cfg, rng)
    faces = box_faces(c, c, 0.0, c + depth, c + depth, height)
    meshes = [
        quad(
            *corners,
            texture=corner.roof
            if name == "top"
            else corner.front
            if name in ("south", "west")
            else corner.back,
            kind="building",
        )
        for name, corners in faces.items()
    ]
    return meshes + row_meshes(plan, "S", c) + row_meshes(plan, "W", c)
