"""Procedural street sites: roads with markings, sidewalks, buildings, street furniture,
parked and moving vehicles, pedestrians.

Geometry is built in a site frame (roads along its x and y axes, the junction at the
origin, z up, road surface at z = 0; the road layout is :mod:`.roads`) and then turned
into ENU by ``Site.enu_from_site``: the site's yaw about the vertical, and its slope where
the config asks for one, so the road plane is ``z = 0`` in the site frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.geo import rot_z
from planetcal.tasks.simulate import facades, rows
from planetcal.tasks.simulate import textures as tx
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.mesh import Mesh, Texture, box, box_faces, crown, quad
from planetcal.tasks.simulate.roads import Road, blocks_for, markings, road_texture, roads_for

F64 = NDArray[np.float64]

KERB_M = 0.15


@dataclass
class Site:
    """A site's static content. ``enu_from_site`` (3, 3) is a rotation about z, times the
    site's slope (a rotation about a horizontal axis) where the config asks for one: the
    site frame's z is the road plane's normal, its origin on the road."""

    site_id: str
    kind: str
    roads: list[Road]
    half_extent: float
    enu_from_site: F64
    meshes: list[Mesh] = field(default_factory=list)
    textures: list[Texture] = field(default_factory=list)
    # Road-marking corner points (K, 3) ENU, all on the road plane z = 0.
    marker_points: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    # Rectangles (site frame) where cars may drive: (road, lane centre offset, direction).
    lanes: list[tuple[Road, float, int]] = field(default_factory=list)
    sidewalk_boxes: list[tuple[float, float, float, float]] = field(default_factory=list)
    # Straight streets: the mid-block pedestrian crossing, (centre along x, half-length of
    # its marked zone, stop lines included) in site metres; None elsewhere.
    crossing: tuple[float, float] | None = None

    def to_enu(self, p_in_site: F64) -> F64:
        return np.asarray(p_in_site, float) @ self.enu_from_site.T

    def add_texture(self, img: NDArray[np.uint8], texel_m: float) -> int:
        self.textures.append(Texture(img, texel_m))
        return len(self.textures) - 1

    def add(self, mesh: Mesh) -> None:
        self.meshes.append(mesh.transformed(self.enu_from_site, np.zeros(3)))


def slope_rotation(slope_rad: float, downhill_azimuth_rad: float) -> F64:
    """Rotation (3, 3) that tilts the level plane by ``slope_rad`` so that it falls toward
    compass azimuth ``downhill_azimuth_rad`` (ENU: x east, y north); the up axis goes to
    the tilted plane's normal, which leans toward the downhill side."""
    axis = np.array([-np.cos(downhill_azimuth_rad), np.sin(downhill_azimuth_rad), 0.0])
    # Rodrigues about the horizontal axis perpendicular to the downhill direction.
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(slope_rad) * K + (1 - np.cos(slope_rad)) * (K @ K)


def build_site(site_id: str, kind: str, cfg: SynthConfig, rng: np.random.Generator) -> Site:
    """Generate a site's static geometry and textures (ENU; road plane z = 0 in the site
    frame, which is ENU turned about the vertical and, with a slope, tilted)."""
    E = cfg.site_half_extent_m
    wa = float(rng.uniform(*cfg.road_width_m))
    wb = float(rng.uniform(*cfg.road_width_m))
    if kind == "crossroads":
        wb = wa  # four alike arms (drawn all the same, so the other kinds keep their stream)
    yaw = float(rng.uniform(0, 360))
    roads = roads_for(kind, wa, wb, E)
    enu_from_site = rot_z(np.radians(yaw))
    if cfg.site_slope_deg[1] > 0.0:
        # Drawn only when asked for, so that level worlds keep their random stream.
        slope = np.radians(float(rng.uniform(*cfg.site_slope_deg)))
        downhill = float(rng.uniform(0.0, 2.0 * np.pi))
        enu_from_site = slope_rotation(slope, downhill) @ enu_from_site
    site = Site(site_id, kind, roads, E, enu_from_site)
    texel = cfg.texel_m
    tone = float(rng.uniform(55, 85))
    polys, corners, lanes, site.crossing = markings(roads, kind, wa, wb, rng)
    site.lanes = lanes
    pts = np.array(corners) if corners else np.zeros((0, 2))
    site.marker_points = site.to_enu(np.concatenate([pts, np.zeros((len(pts), 1))], axis=1))
    # Road strips, each with its own asphalt and the markings painted in.
    for road in roads:
        img, (x0, x1, y0, y1) = road_texture(road, polys, texel, rng, tone)
        t = site.add_texture(img, texel)
        site.add(
            quad(
                np.array([x0, y1, 0.0]),
                np.array([x1, y1, 0.0]),
                np.array([x1, y0, 0.0]),
                np.array([x0, y0, 0.0]),
                t,
                "road",
            )
        )
    # Far ground beyond the site, slightly below the road so it never fights with it.
    far = 400.0
    t = site.add_texture(tx.asphalt((512, 512), rng, tone * 0.9), 2 * far / 512)
    site.add(
        quad(
            np.array([-far, far, -0.03]),
            np.array([far, far, -0.03]),
            np.array([far, -far, -0.03]),
            np.array([-far, -far, -0.03]),
            t,
            "road",
        )
    )
    # Sidewalk blocks with kerbs, then buildings set back from the kerb.
    sw = float(rng.uniform(*cfg.sidewalk_width_m))
    kerb_t = site.add_texture(tx.concrete((16, 512), rng, 150), 0.1)
    for x0, x1, y0, y1, sides in blocks_for(kind, wa, wb, E):
        tex_img = tx.pavers((int((y1 - y0) / 0.03), int((x1 - x0) / 0.03)), rng, 0.03)
        t = site.add_texture(tex_img, 0.03)
        f = box_faces(x0, y0, 0.0, x1, y1, KERB_M)
        site.add(quad(*f["top"], texture=t, kind="sidewalk"))
        for face in ("south", "east", "north", "west"):
            site.add(quad(*f[face], texture=kerb_t, kind="kerb"))
        site.sidewalk_boxes.append((x0, x1, y0, y1))
        if kind != "crossroads":
            _buildings(site, x0, x1, y0, y1, sides, sw, cfg, rng)
            _furniture(site, x0, x1, y0, y1, sides, sw, rng)
    if kind == "crossroads":
        _crossroads_corners(site, blocks_for(kind, wa, wb, E)[0], sw, cfg, rng)
    _parked_cars(site, cfg, rng)
    return site


def _crossroads_corners(
    site: Site,
    block: tuple[float, float, float, float, str],
    sw: float,
    cfg: SynthConfig,
    rng: np.random.Generator,
) -> None:
    """Buildings and street furniture of a symmetric crossroads: one corner block drawn
    (``block``, the one at x > 0, y > 0, mirror-symmetric about its diagonal) and turned by
    0, 90, 180 and 270 degrees onto the four corners, so the four arms look alike."""
    x0, x1, y0, y1, sides = block
    proto = Site(site.site_id, site.kind, site.roads, site.half_extent, np.eye(3))
    proto.textures = site.textures  # shared: the copies use the same texture indices
    proto.meshes = rows.symmetric_corner(proto, (x0, x1, y0, y1), sw, cfg, rng)
    _furniture(proto, x0, x1, y0, y1, sides, sw, rng)
    for k in range(4):
        R = rot_z(k * np.pi / 2)
        for mesh in proto.meshes:
            site.add(mesh.transformed(R, np.zeros(3)))


def _buildings(
    site: Site,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    sides: str,
    sw: float,
    cfg: SynthConfig,
    rng: np.random.Generator,
) -> None:
    if cfg.facade_repeat or cfg.facade_family != "procedural":
        for mesh in rows.block_rows(site, (x0, x1, y0, y1, sides), sw, cfg, rng):
            site.add(mesh)
        return
    depth = float(rng.uniform(9, 14))
    texel = cfg.texel_m
    for side in sides:
        # Row of buildings along this side: (along axis range, facade line, depth direction).
        if side in "SN":
            a_lo, a_hi = x0 + (sw if "W" in sides else 0), x1 - (sw if "E" in sides else 0)
            line = y0 + sw if side == "S" else y1 - sw
            inward = 1.0 if side == "S" else -1.0
        else:
            # Rows along E/W sides start beyond the S/N rows so they do not overlap.
            a_lo = y0 + (sw + depth if "S" in sides else 0)
            a_hi = y1 - (sw + depth if "N" in sides else 0)
            line = x0 + sw if side == "W" else x1 - sw
            inward = 1.0 if side == "W" else -1.0
        a = a_lo
        while a < a_hi - 3.0:
            bw = min(float(rng.uniform(7, 20)), a_hi - a)
            if a_hi - (a + bw) < 4:
                bw = a_hi - a
            bh = float(rng.uniform(*cfg.building_height_m))
            d = depth * float(rng.uniform(0.8, 1.0))
            if side in "SN":
                bx0, bx1 = a, a + bw
                by0, by1 = sorted((line, line + inward * d))
                road_face = "south" if side == "S" else "north"
            else:
                by0, by1 = a, a + bw
                bx0, bx1 = sorted((line, line + inward * d))
                road_face = "west" if side == "W" else "east"
            _building(site, bx0, by0, bx1, by1, bh, road_face, texel, rng)
            a += bw + (float(rng.uniform(1.5, 3.5)) if rng.random() < 0.15 else 0.0)


def _building(
    site: Site,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    h: float,
    road_face: str,
    texel: float,
    rng: np.random.Generator,
) -> None:
    faces = box_faces(x0, y0, 0.0, x1, y1, h)
    for name, corners in faces.items():
        if name == "top":
            t = site.add_texture(facades.roof((64, 64), rng), max(x1 - x0, y1 - y0) / 64)
        else:
            width = float(np.linalg.norm(corners[1] - corners[0]))
            main = name == road_face
            tt = texel if main else texel * 2.5
            img = facades.facade(
                width,
                h,
                rng,
                texel_m=tt,
                shops=main and rng.random() < 0.8,
                detail=1.0 if main else 0.3,
            )
            t = site.add_texture(img, tt)
        site.add(quad(*corners, texture=t, kind="building"))


def _furniture(
    site: Site,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    sides: str,
    sw: float,
    rng: np.random.Generator,
) -> None:
    pole_t = site.add_texture(tx.painted_metal((32, 8), rng), 0.05)
    for side in sides:
        # Positions along the kerb of this side.
        if side in "SN":
            lo, hi = x0 + 1, x1 - 1
            off = y0 + 0.6 if side == "S" else y1 - 0.6
        else:
            lo, hi = y0 + 1, y1 - 1
            off = x0 + 0.6 if side == "W" else x1 - 0.6
        a = lo + float(rng.uniform(0, 8))
        while a < hi:
            px, py = (a, off) if side in "SN" else (off, a)
            r = rng.random()
            if r < 0.35:  # street light
                hgt = float(rng.uniform(6, 8))
                site.add(
                    box(px - 0.08, py - 0.08, KERB_M, px + 0.08, py + 0.08, hgt, pole_t, "pole")
                )
            elif r < 0.6 and sw >= 3.0:  # tree
                bt = site.add_texture(tx.bark((32, 16), rng), 0.05)
                th = float(rng.uniform(2.2, 3.2))
                site.add(
                    box(px - 0.15, py - 0.15, KERB_M, px + 0.15, py + 0.15, th + 1.0, bt, "tree")
                )
                ft = site.add_texture(tx.foliage((128, 256), rng), 0.04)
                rad = float(rng.uniform(1.4, 2.4))
                site.add(
                    crown(
                        np.array([px, py, th + rad * 0.8]),
                        np.array([rad, rad, rad * 0.85]),
                        ft,
                        rng,
                    )
                )
            elif r < 0.85:  # sign on a short pole
                site.add(
                    box(px - 0.04, py - 0.04, KERB_M, px + 0.04, py + 0.04, 2.6, pole_t, "pole")
                )
                st = site.add_texture(tx.sign_plate(rng), 0.7 / 96)
                n = np.array([0, 1, 0]) if side in "SN" else np.array([1, 0, 0])
                tdir = np.array([1, 0, 0]) if side in "SN" else np.array([0, 1, 0])
                c = np.array([px, py, 2.6])
                site.add(
                    quad(
                        c - 0.35 * tdir + [0, 0, 0.35] + 0.05 * n,
                        c + 0.35 * tdir + [0, 0, 0.35] + 0.05 * n,
                        c + 0.35 * tdir - [0, 0, 0.35] + 0.05 * n,
                        c - 0.35 * tdir - [0, 0, 0.35] + 0.05 * n,
                        st,
                        "sign",
                    )
                )
            else:  # bollards / bin
                bt = site.add_texture(tx.painted_metal((16, 16), rng), 0.05)
                site.add(box(px - 0.25, py - 0.25, KERB_M, px + 0.25, py + 0.25, 1.0, bt, "pole"))
            a += float(rng.uniform(6, 16))


def _car(
    site_or_textures: Site,
    cx: float,
    cy: float,
    heading_rad: float,
    rng: np.random.Generator,
    dynamic: bool,
) -> list[Mesh]:
    """A car (body + cabin) centred at (cx, cy) in the site frame, facing ``heading_rad``
    (angle from +x). Returns site-frame meshes."""
    body = tx.car_body(rng)
    cabin = tx.car_cabin(rng, body)
    tb = site_or_textures.add_texture(body, 0.03)
    tc = site_or_textures.add_texture(cabin, 0.03)
    L, W = float(rng.uniform(3.9, 4.8)), float(rng.uniform(1.7, 1.9))
    hb = float(rng.uniform(0.9, 1.05))
    hc = hb + float(rng.uniform(0.4, 0.55))
    meshes = [
        box(-L / 2, -W / 2, 0.05, L / 2, W / 2, hb, tb, "car", dynamic),
        box(-L * 0.28, -W / 2 + 0.08, hb, L * 0.22, W / 2 - 0.08, hc, tc, "car", dynamic),
    ]
    R = rot_z(heading_rad)
    return [m.transformed(R, np.array([cx, cy, 0.0])) for m in meshes]


def _parked_cars(site: Site, cfg: SynthConfig, rng: np.random.Generator) -> None:
    for road in site.roads:
        if road.width < 10.0:
            continue
        for s in (-1, 1):
            a = road.a0 + float(rng.uniform(2, 10))
            while a < road.a1 - 3:
                other = [r for r in site.roads if r is not road]
                near_junction = (
                    any(abs(a) < r.width / 2 + 9 for r in other) and site.kind != "straight"
                )
                # No parking at a crossing (and parked cars would hide its markings).
                if site.crossing is not None and road.axis == "x":
                    near_junction |= abs(a - site.crossing[0]) < site.crossing[1] + 6
                if not near_junction and rng.random() < cfg.parked_car_prob:
                    off = s * (road.width / 2 - 1.25)
                    cx, cy = (a, off) if road.axis == "x" else (off, a)
                    hd = 0.0 if road.axis == "x" else np.pi / 2
                    for m in _car(site, cx, cy, hd, rng, dynamic=False):
                        site.add(m)
                a += float(rng.uniform(5.5, 9))


@dataclass
class DynamicSet:
    """Moving objects of one capture: meshes (ENU) and extra textures appended to the site's."""

    meshes: list[Mesh]
    textures: list[Texture]


class _TexSink:
    def __init__(self, base: int) -> None:
        self.base = base
        self.textures: list[Texture] = []

    def add_texture(self, img: NDArray[np.uint8], texel_m: float) -> int:
        self.textures.append(Texture(img, texel_m))
        return self.base + len(self.textures) - 1


def dynamic_objects(
    site: Site,
    cfg: SynthConfig,
    rng: np.random.Generator,
    keep_clear: list[F64] | None = None,
    scale: float = 1.0,
) -> DynamicSet:
    """Moving cars in lanes and pedestrians on sidewalks and crossings, new for each capture.

    ``keep_clear``: ENU points (e.g. camera positions) no object may come within 3 m of.
    """
    sink = _TexSink(len(site.textures))
    meshes: list[Mesh] = []
    clear = [site.enu_from_site.T @ np.asarray(p, float) for p in (keep_clear or [])]

    def free(x: float, y: float, r: float) -> bool:
        return all(np.hypot(x - c[0], y - c[1]) > r for c in clear)

    n_cars = int(round(rng.integers(cfg.n_moving_cars[0], cfg.n_moving_cars[1] + 1) * scale))
    placed: list[tuple[float, float]] = []
    for _ in range(n_cars * 4):
        if len(placed) >= n_cars or not site.lanes:
            break
        road, off, direction = site.lanes[int(rng.integers(len(site.lanes)))]
        a = float(rng.uniform(road.a0 + 3, road.a1 - 3))
        cx, cy = (a, off) if road.axis == "x" else (off, a)
        if not free(cx, cy, 4.0) or any(np.hypot(cx - p[0], cy - p[1]) < 6.0 for p in placed):
            continue
        hd = (0.0 if road.axis == "x" else np.pi / 2) + (0.0 if direction > 0 else np.pi)
        hd += float(rng.normal(0, 0.03))
        placed.append((cx, cy))
        meshes += _car(sink, cx, cy, hd, rng, dynamic=True)  # type: ignore[arg-type]
    n_ped = int(round(rng.integers(cfg.n_pedestrians[0], cfg.n_pedestrians[1] + 1) * scale))
    for _ in range(n_ped):
        if not site.sidewalk_boxes:
            break
        x0, x1, y0, y1 = site.sidewalk_boxes[int(rng.integers(len(site.sidewalk_boxes)))]
        # Near the road-facing edge: within 4 m of the block's edge closest to the origin.
        px = float(np.clip(rng.uniform(x0, x1), x0 + 0.5, x1 - 0.5))
        py = float(np.clip(rng.uniform(y0, y1), y0 + 0.5, y1 - 0.5))
        if abs(x0) < abs(x1):
            px = x0 + float(rng.uniform(0.8, 2.2)) if rng.random() < 0.5 else px
        if abs(y0) < abs(y1):
            py = y0 + float(rng.uniform(0.8, 2.2)) if rng.random() < 0.5 else py
        else:
            py = y1 - float(rng.uniform(0.8, 2.2)) if rng.random() < 0.5 else py
        if not free(px, py, 1.5):
            continue
        t = sink.add_texture(tx.clothing(rng), 0.02)
        hgt = float(rng.uniform(1.55, 1.9))
        m = box(-0.24, -0.16, KERB_M, 0.24, 0.16, KERB_M + hgt, t, "person", True)
        meshes.append(
            m.transformed(rot_z(float(rng.uniform(0, 2 * np.pi))), np.array([px, py, 0.0]))
        )
    enu = [m.transformed(site.enu_from_site, np.zeros(3)) for m in meshes]
    return DynamicSet(enu, sink.textures)
