"""Render a synthetic traffic clip for one camera of a synthetic world, with its ground
truth (the files are listed in :mod:`.traffic`, which simulates the traffic).

Ray-casting every frame would take hours, so the static scene is ray-cast once (colour,
the distance of every pixel along its ray, and whether the sun reaches it), and each frame
then draws the vehicles as shaded boxes exactly: every pixel in a vehicle's projected
bounding box intersects its own ray (the camera's distorted-pixel ray, as the renderer
uses) with the vehicle's boxes, so distortion and depth are right per pixel, and a z-buffer
against the scene's and the other vehicles' distances gives the occlusions. Shadows are
the boxes' outlines cast along the sun onto the road, where the scene is sunlit.

The module runs past 600 lines because the clip's writers (video, truth tables, traps)
share the camera, background and drawer types defined here; splitting them off is due.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.config import config_dict
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.log import get_logger
from planetcal.tasks.simulate.cameras import camera_pole
from planetcal.tasks.simulate.captures import sample_lighting
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.render import CameraRays, Lighting, Renderer, render_camera
from planetcal.tasks.simulate.scene import Site, build_site
from planetcal.tasks.simulate.sensor import to_srgb8
from planetcal.tasks.simulate.textures import painted_metal, sky_texture
from planetcal.tasks.simulate.traffic import (
    TrafficConfig,
    TrafficHistory,
    Vehicle,
    VehicleState,
    main_road,
    simulate_traffic,
    states_at,
    trap_crossings,
)

__all__ = ["TrafficClip", "render_traffic", "vehicle_parts"]

log = get_logger(__name__)
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
_ROLLOFF = 1.0 - np.exp(-1.6)


@dataclass(frozen=True)
class TrafficClip:
    """What :func:`render_traffic` wrote: folder, video (file or frames folder), counts and
    seconds spent (background ray casting, frames)."""

    out_dir: Path
    video: Path
    n_frames: int
    n_vehicles: int
    n_crossings: int
    background_s: float
    frames_s: float


@dataclass(frozen=True)
class _Camera:
    camera_id: str
    site_index: int
    site_id: str
    intr: CameraIntrinsics
    R_world_from_cam: F64
    centre: F64


def _world_config(gt: dict[str, Any]) -> SynthConfig:
    """The world's SynthConfig from ground_truth.json (lists back to tuples)."""

    def tup(v: Any) -> Any:
        return tuple(tup(x) for x in v) if isinstance(v, list) else v

    return SynthConfig(**{k: tup(v) for k, v in gt["config"].items()})


def _rebuild_site(gt: dict[str, Any], cam: _Camera) -> tuple[Site, F32]:
    """The camera's site with its poles, rebuilt from the world's seed in the draw order of
    :func:`planetcal.tasks.simulate.world.generate_world`, and its sky. The rebuilt road
    widths and yaw are checked against the world's ground truth."""
    cfg = _world_config(gt)
    si = cam.site_index
    srng = np.random.default_rng([cfg.seed, si, 7])
    kind = cfg.site_kinds[si % len(cfg.site_kinds)]
    site = build_site(cam.site_id, kind, cfg, srng)
    sky = sky_texture(srng, 1024, 0.5)
    truth = gt["sites"][si]
    if not np.allclose([r.width for r in site.roads], truth["road_widths_m"], atol=1e-9):
        raise ValueError(
            f"site {cam.site_id}: the rebuilt roads differ from the world's ground truth; "
            "regenerate the world with this version of planetcal"
        )
    pole_t = site.add_texture(painted_metal((32, 8), srng), 0.05)
    for c in gt["cameras"]:
        if c["site_id"] != cam.site_id:
            continue
        R = np.asarray(c["cam_from_enu"]["R"], float).T
        centre = -R @ np.asarray(c["cam_from_enu"]["t"], float)
        site.meshes.append(camera_pole(site, R, centre, pole_t))
    return site, sky


def _load_camera(gt: dict[str, Any], camera_id: str, width: int) -> _Camera:
    cams = {c["camera_id"]: c for c in gt["cameras"]}
    if camera_id not in cams:
        raise ValueError(f"camera {camera_id!r} is not in this world; choose one of {sorted(cams)}")
    c = cams[camera_id]
    intr = CameraIntrinsics.from_dict(c["intrinsics"])
    if width and width != intr.width:
        s = width / intr.width
        # Pixel centres at +0.5: scaling the continuous coordinates scales cx, cy as fx, fy.
        intr = intr.with_(
            width=int(width),
            height=int(round(intr.height * s)),
            fx=intr.fx * s,
            fy=intr.fy * s,
            cx=intr.cx * s,
            cy=intr.cy * s,
        )
    R = np.asarray(c["cam_from_enu"]["R"], float).T
    centre = -R @ np.asarray(c["cam_from_enu"]["t"], float)
    si = [s["site_id"] for s in gt["sites"]].index(c["site_id"])
    return _Camera(camera_id, si, c["site_id"], intr, R, centre)


# --- vehicle geometry -------------------------------------------------------------------

# A part: (x0, x1, y0, y1, z0, z1) in the vehicle frame (x forward, y left, z up, origin at
# the footprint centre on the road) and its albedo (linear RGB).
Part = tuple[tuple[float, float, float, float, float, float], tuple[float, float, float]]
_TYRE = (0.02, 0.02, 0.02)
_GLASS = (0.03, 0.04, 0.05)


def vehicle_parts(v: Vehicle) -> list[Part]:
    """The boxes a vehicle is drawn with: a dark running gear box from the road up, the
    body, and a cabin, cab or rider by kind; all inside its length x width x height."""
    L, W, H = v.length, v.width, v.height
    hl, hw = L / 2, W / 2
    body = v.rgb
    gear = ((-hl + 0.3, hl - 0.3, -hw + 0.05, hw - 0.05, 0.0, 0.45), _TYRE)
    if v.kind == "motorbike":
        return [
            ((-hl, hl, -0.15, 0.15, 0.0, 0.55), _TYRE),
            ((-hl * 0.6, hl * 0.7, -hw, hw, 0.45, 0.95), body),
            ((-0.35, 0.15, -0.25, 0.25, 0.95, H), _GLASS),
        ]
    if v.kind == "car":
        hb = 0.62 * H
        return [
            gear,
            ((-hl, hl, -hw, hw, 0.3, hb), body),
            ((-0.28 * L, 0.22 * L, -hw + 0.08, hw - 0.08, hb, H), _GLASS),
        ]
    if v.kind == "van":
        return [
            gear,
            ((-hl, hl - 0.8, -hw, hw, 0.3, H), body),
            ((hl - 0.8, hl, -hw, hw, 0.3, 1.1), body),
            ((hl - 0.82, hl - 0.78, -hw + 0.1, hw - 0.1, 1.2, H - 0.2), _GLASS),
        ]
    if v.kind == "bus":
        return [
            gear,
            ((-hl, hl, -hw, hw, 0.3, H), body),
            ((-hl + 0.5, hl - 0.3, -hw - 0.01, hw + 0.01, 1.3, H - 0.5), _GLASS),
        ]
    cab = 2.2
    return [
        gear,
        ((hl - cab, hl, -hw, hw, 0.35, min(H, 3.0)), body),
        ((hl - cab - 0.01, hl + 0.01, -hw + 0.15, hw - 0.15, 1.6, min(H, 3.0) - 0.3), _GLASS),
        ((-hl, hl - cab - 0.3, -hw, hw, 0.45, H), (0.55, 0.55, 0.52)),
    ]


# --- the static scene once ------------------------------------------------------------


@dataclass
class _Background:
    lin: F32  # (H, W, 3) linear RGB
    depth: F32  # (H, W) distance along each pixel's unit ray (inf: sky)
    sunlit: NDArray[np.bool_]  # (H, W) the sun reaches the surface this pixel sees
    rays_site: F64  # (H, W, 3) each pixel's unit ray in the site frame (NaN: none)
    renderer: Renderer


def _background(site: Site, sky: F32, cam: _Camera, light: Lighting) -> _Background:
    rend = Renderer(site.meshes, site.textures, sky=sky)
    intr = cam.intr
    lin = render_camera(rend, intr, cam.R_world_from_cam, cam.centre, light)
    rays = CameraRays(intr, cam.R_world_from_cam).grid(0, intr.width * intr.height)
    ok: NDArray[np.bool_] = np.asarray(np.isfinite(rays).all(axis=1))
    dirs = np.where(ok[:, None], rays, [0.0, 0.0, -1.0])
    hits = rend.cast(cam.centre, dirs)
    depth = np.where(ok, hits.t, np.inf).astype(np.float32)
    hit = np.isfinite(depth)
    sun = light.sun_dir
    sunlit = np.zeros(len(depth), bool)
    idx = np.flatnonzero(hit & (hits.normal @ sun > 0))
    p = cam.centre + dirs[idx] * hits.t[idx, None] + hits.normal[idx] * 0.02
    sunlit[idx] = ~rend.occluded(p, np.broadcast_to(sun, p.shape))
    h, w = intr.height, intr.width
    rays_site = np.where(ok[:, None], rays @ site.enu_from_site, np.nan)
    return _Background(
        lin, depth.reshape(h, w), sunlit.reshape(h, w), rays_site.reshape(h, w, 3), rend
    )


# --- per frame ------------------------------------------------------------------------


class _FrameDrawer:
    """Draws vehicles and their shadows over the background of one camera."""

    def __init__(self, site: Site, cam: _Camera, bg: _Background, light: Lighting) -> None:
        self.site, self.cam, self.bg, self.light = site, cam, bg, light
        self.c_site = site.enu_from_site.T @ cam.centre
        self.R_cam_from_site = cam.R_world_from_cam.T @ site.enu_from_site
        self.sun_site = site.enu_from_site.T @ light.sun_dir
        self.amb = np.asarray(light.ambient_rgb, np.float32)
        self.sun_rgb = np.asarray(light.sun_rgb, np.float32) * np.float32(light.sun_intensity)
        intr = cam.intr
        w, h = intr.width, intr.height
        border = np.concatenate(
            [
                np.stack([np.linspace(0, w, 32), np.zeros(32)], 1),
                np.stack([np.linspace(0, w, 32), np.full(32, h)], 1),
                np.stack([np.zeros(32), np.linspace(0, h, 32)], 1),
                np.stack([np.full(32, w), np.linspace(0, h, 32)], 1),
            ]
        )
        und = intr.undistort(intr.normalized_from_pixel(border))
        und = und[np.isfinite(und).all(axis=1)]
        self.norm_box = (*und.min(axis=0), *und.max(axis=0))  # xmin, ymin, xmax, ymax
        # Sunlit road keeps only its sky light in a vehicle's shadow.
        n_road = np.array([0.0, 0.0, 1.0])
        ndl = max(float(self.sun_site @ n_road), 0.0)
        sky_vis = np.float32(1.0)
        lit = sky_vis * self.amb + ndl * self.sun_rgb
        self.shadow_gain = (sky_vis * self.amb / np.maximum(lit, 1e-6)).astype(np.float32)
        # Pixel rectangles (u0, v0, u1, v1) drawn into since the last frame.
        self.dirty: list[tuple[int, int, int, int]] = []

    def pixel_box(self, pts_site: F64) -> tuple[int, int, int, int] | None:
        """Pixel bounding box (u0, v0, u1, v1), end exclusive, of the convex hull of points
        (N, 3) in the site frame, clipped to the frame; None if nothing of it is in view."""
        p = (pts_site - self.c_site) @ self.R_cam_from_site.T
        near = 0.05
        front = p[:, 2] > near
        if not front.any():
            return None
        keep = [p[front]]
        # Where the hull crosses the near plane: the segments between front and back points.
        fp, bp = p[front], p[~front]
        if len(bp):
            a = fp[:, None, :]
            b = bp[None, :, :]
            w = (a[..., 2] - near) / (a[..., 2] - b[..., 2])
            keep.append((a + (b - a) * w[..., None]).reshape(-1, 3))
        q = np.concatenate(keep)
        xy = q[:, :2] / q[:, 2:3]
        x0, y0, x1, y1 = self.norm_box
        lo = np.clip(xy.min(axis=0), [x0, y0], [x1, y1])
        hi = np.clip(xy.max(axis=0), [x0, y0], [x1, y1])
        if (hi - lo).min() <= 0 and (xy.max(axis=0) < [x0, y0]).any() | (
            xy.min(axis=0) > [x1, y1]
        ).any():
            return None
        s = np.linspace(0.0, 1.0, 9)
        edge = np.concatenate(
            [
                np.stack([lo[0] + (hi[0] - lo[0]) * s, np.full(9, lo[1])], 1),
                np.stack([lo[0] + (hi[0] - lo[0]) * s, np.full(9, hi[1])], 1),
                np.stack([np.full(9, lo[0]), lo[1] + (hi[1] - lo[1]) * s], 1),
                np.stack([np.full(9, hi[0]), lo[1] + (hi[1] - lo[1]) * s], 1),
            ]
        )
        intr = self.cam.intr
        uv = intr.pixel_from_normalized(intr.distort(edge))
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 2
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, intr.width), min(v1, intr.height)
        if u1 <= u0 or v1 <= v0:
            return None
        return int(u0), int(v0), int(u1), int(v1)

    def draw(self, frame_lin: F32, states: list[VehicleState]) -> tuple[NDArray[np.int32], F32]:
        """Draw the moving vehicles (the parked ones are in the background) with their
        shadows into ``frame_lin`` (H, W, 3) linear RGB; returns the id buffer (H, W)
        (vehicle id, -1 for the scene) and the z-buffer (H, W) (distance along the ray)."""
        h, w = frame_lin.shape[:2]
        zbuf = self.bg.depth.copy()
        ids = np.full((h, w), -1, np.int32)
        moving = [s for s in states if not s.vehicle.parked]
        for s in moving:
            self._shadow(frame_lin, s)
        for s in moving:
            self._vehicle(frame_lin, zbuf, ids, s)
        return ids, zbuf

    def _frame_of(self, s: VehicleState) -> tuple[F64, F64]:
        """(R_site_from_vehicle (3, 3), vehicle origin in the site frame (3,))."""
        c, sn = np.cos(s.yaw), np.sin(s.yaw)
        R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        return R, np.array([s.xy[0], s.xy[1], 0.0])

    def _hull(self, s: VehicleState) -> F64:
        v = s.vehicle
        R, t = self._frame_of(s)
        corners = np.array(
            [
                [x, y, z]
                for x in (-v.length / 2, v.length / 2)
                for y in (-v.width / 2, v.width / 2)
                for z in (0.0, v.height)
            ]
        )
        return corners @ R.T + t

    def _vehicle(self, img: F32, zbuf: F32, ids: NDArray[np.int32], s: VehicleState) -> None:
        bb = self.pixel_box(self._hull(s))
        if bb is None:
            return
        u0, v0, u1, v1 = bb
        R, t = self._frame_of(s)
        d = self.bg.rays_site[v0:v1, u0:u1].reshape(-1, 3) @ R  # rays in the vehicle frame
        o = R.T @ (self.c_site - t)
        best = np.full(len(d), np.inf)
        normal = np.zeros((len(d), 3))
        albedo = np.zeros((len(d), 3))
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            for (x0, x1, y0, y1, z0, z1), rgb in vehicle_parts(s.vehicle):
                lo = (np.array([x0, y0, z0]) - o) * inv
                hi = (np.array([x1, y1, z1]) - o) * inv
                tmin = np.minimum(lo, hi)
                tmax = np.maximum(lo, hi)
                t_near = np.nanmax(tmin, axis=1)
                t_far = np.nanmin(tmax, axis=1)
                hit = (t_near <= t_far) & (t_near > 0) & (t_near < best)
                if not hit.any():
                    continue
                ax = np.argmax(np.where(np.isnan(tmin), -np.inf, tmin), axis=1)[hit]
                n = np.zeros((int(hit.sum()), 3))
                n[np.arange(len(ax)), ax] = -np.sign(d[hit, ax])
                best[hit] = t_near[hit]
                normal[hit] = n
                albedo[hit] = rgb
        sub_z = zbuf[v0:v1, u0:u1].reshape(-1)
        vis = np.isfinite(best) & (best < sub_z)
        if not vis.any():
            return
        n_site = normal[vis] @ R.T
        ndl = np.clip(n_site @ self.sun_site, 0.0, None)
        # One shadow ray per vehicle: a vehicle under a building's shadow is not sunlit.
        top = t + np.array([0.0, 0.0, s.vehicle.height])
        if self.bg.renderer.occluded(
            (self.site.enu_from_site @ top)[None], self.light.sun_dir[None]
        )[0]:
            ndl[:] = 0.0
        sky_vis = 0.7 + 0.3 * n_site[:, 2]
        col = albedo[vis] * (sky_vis[:, None] * self.amb + ndl[:, None] * self.sun_rgb)
        self.dirty.append(bb)
        sub_img = img[v0:v1, u0:u1].reshape(-1, 3)
        sub_ids = ids[v0:v1, u0:u1].reshape(-1)
        idx = np.flatnonzero(vis)
        sub_img[idx] = col
        sub_z[idx] = best[vis]
        sub_ids[idx] = s.vehicle.vehicle_id
        img[v0:v1, u0:u1] = sub_img.reshape(v1 - v0, u1 - u0, 3)
        zbuf[v0:v1, u0:u1] = sub_z.reshape(v1 - v0, u1 - u0)
        ids[v0:v1, u0:u1] = sub_ids.reshape(v1 - v0, u1 - u0)

    def _shadow(self, img: F32, s: VehicleState) -> None:
        sun = self.sun_site
        if sun[2] <= 0.05:
            return
        hull = self._hull(s)
        ground = hull[:, :2] - hull[:, 2:3] / sun[2] * sun[:2]
        poly = cv2.convexHull(ground.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        if len(poly) < 3:
            return
        bb = self.pixel_box(np.concatenate([poly, np.zeros((len(poly), 1))], axis=1))
        if bb is None:
            return
        u0, v0, u1, v1 = bb
        d = self.bg.rays_site[v0:v1, u0:u1].reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -self.c_site[2] / d[:, 2]
        p = self.c_site[:2] + d[:, :2] * t[:, None]
        # Inside the convex polygon: on the same side of every edge.
        e0 = poly
        e1 = np.roll(poly, -1, axis=0)
        cross = (e1[:, 0] - e0[:, 0])[None] * (p[:, 1:2] - e0[:, 1][None]) - (e1[:, 1] - e0[:, 1])[
            None
        ] * (p[:, 0:1] - e0[:, 0][None])
        inside = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)
        dep = self.bg.depth[v0:v1, u0:u1].reshape(-1)
        lit = self.bg.sunlit[v0:v1, u0:u1].reshape(-1)
        on_road = (t > 0) & (np.abs(dep - t) < 0.02 * t + 0.05)
        m = np.flatnonzero(inside & on_road & lit)
        if len(m):
            self.dirty.append(bb)
            sub = img[v0:v1, u0:u1].reshape(-1, 3)
            sub[m] *= self.shadow_gain
            img[v0:v1, u0:u1] = sub.reshape(v1 - v0, u1 - u0, 3)

    def visible_fraction(self, s: VehicleState, ids: NDArray[np.int32], zbuf: F32) -> float:
        """Share of sample points on the vehicle's camera-facing hull faces (5 x 5 per face)
        that land in the frame and are the nearest surface there."""
        v = s.vehicle
        R, t = self._frame_of(s)
        o = R.T @ (self.c_site - t)
        g = (np.arange(5) + 0.5) / 5
        hl, hw, H = v.length / 2, v.width / 2, v.height
        pts = []
        faces = (
            (0, hl, lambda a, b: [hl, -hw + 2 * hw * a, H * b]),
            (0, -hl, lambda a, b: [-hl, -hw + 2 * hw * a, H * b]),
            (1, hw, lambda a, b: [-hl + 2 * hl * a, hw, H * b]),
            (1, -hw, lambda a, b: [-hl + 2 * hl * a, -hw, H * b]),
            (2, H, lambda a, b: [-hl + 2 * hl * a, -hw + 2 * hw * b, H]),
        )
        for axis, plane, fn in faces:
            if (o[axis] - plane) * np.sign(plane) <= 0:
                continue  # the camera is behind this face
            pts += [fn(a, b) for a in g for b in g]
        if not pts:
            return 0.0
        p_site = np.asarray(pts) @ R.T + t
        p_cam = (p_site - self.c_site) @ self.R_cam_from_site.T
        uv, valid = self.cam.intr.project(p_cam)
        intr = self.cam.intr
        inside = valid & (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0)
        inside &= uv[:, 1] < intr.height
        if not inside.any():
            return 0.0
        ui = uv[inside].astype(int)
        dist = np.linalg.norm(p_cam[inside], axis=1)
        z = zbuf[ui[:, 1], ui[:, 0]]
        who = ids[ui[:, 1], ui[:, 0]]
        seen = dist <= z + 0.03 * dist + 0.15
        if not v.parked:
            seen &= (who == v.vehicle_id) | (dist <= z + 0.05)
        return float(seen.sum() / len(pts))


def _srgb8(lin: F32, light: Lighting) -> NDArray[np.uint8]:
    """The sensor's response of :func:`planetcal.tasks.simulate.sensor.to_srgb8` without
    noise, for pixels of any shape (..., 3)."""
    gain = light.exposure * np.asarray(light.white_balance, np.float32)
    x = np.sqrt(np.clip(lin * gain, 0.0, None))
    x = (1.0 - np.exp(-1.6 * x)) / _ROLLOFF * 255.0 + 0.5
    return np.clip(x, 0, 255).astype(np.uint8)


# --- the clip ---------------------------------------------------------------------------


def _choose_traps(site: Site, drawer: _FrameDrawer, n: int) -> list[float]:
    """Along-road positions (site metres) of up to ``n`` trap lines across the main road
    where the frame sees the whole carriageway unoccluded, best resolved first (pixels per
    metre along the road), at least 6 m apart."""
    road = main_road(site)
    bg = drawer.bg
    intr = drawer.cam.intr
    lat = np.linspace(-road.width / 2 + 0.3, road.width / 2 - 0.3, 21)
    scored = []
    for a in np.arange(road.a0 + 2.0, road.a1 - 2.0, 0.5):
        pts = np.zeros((len(lat), 3))
        if road.axis == "x":
            pts[:, 0], pts[:, 1] = a, lat
        else:
            pts[:, 0], pts[:, 1] = lat, a
        p_cam = (pts - drawer.c_site) @ drawer.R_cam_from_site.T
        uv, valid = intr.project(p_cam)
        ok = valid & (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0)
        ok &= uv[:, 1] < intr.height
        if not ok.all():
            continue
        ui = uv.astype(int)
        dist = np.linalg.norm(p_cam, axis=1)
        seen = np.abs(bg.depth[ui[:, 1], ui[:, 0]] - dist) < 0.02 * dist + 0.1
        if seen.mean() < 0.8:
            continue
        step = np.zeros(3)
        step[0 if road.axis == "x" else 1] = 0.5
        uv2, _ = intr.project(p_cam + step @ drawer.R_cam_from_site.T)
        res = float(np.median(np.linalg.norm(uv2 - uv, axis=1)) / 0.5)
        scored.append((res * seen.mean(), float(a)))
    out: list[float] = []
    for _, a in sorted(scored, reverse=True):
        if len(out) >= n:
            break
        if all(abs(a - b) >= 6.0 for b in out):
            out.append(a)
    return out


def _trap_records(site: Site, frame: EnuFrame, traps_along: list[float]) -> list[dict[str, Any]]:
    road = main_road(site)
    axis = np.array([1.0, 0.0, 0.0]) if road.axis == "x" else np.array([0.0, 1.0, 0.0])
    out = []
    for i, a in enumerate(traps_along):
        half = road.width / 2
        ends = (
            np.array([[a, -half, 0.0], [a, half, 0.0]])
            if road.axis == "x"
            else np.array([[-half, a, 0.0], [half, a, 0.0]])
        )
        enu = site.to_enu(ends)
        llh = frame.wgs84_from_enu(enu)
        out.append(
            {
                "trap_id": f"trap{i}",
                "a_enu": [float(v) for v in enu[0]],
                "b_enu": [float(v) for v in enu[1]],
                "a_wgs84": [float(v) for v in llh[0]],
                "b_wgs84": [float(v) for v in llh[1]],
                "forward_enu": [float(v) for v in site.enu_from_site @ axis],
                "along_road_m": float(a),
            }
        )
    return out


class _VideoWriter:
    """Frames (H, W, 3) RGB uint8 to H.264 through an ffmpeg pipe, or to numbered JPEGs."""

    def __init__(self, out_dir: Path, cfg: TrafficConfig, width: int, height: int) -> None:
        self.cfg = cfg
        self.k = 0
        self.proc: subprocess.Popen[bytes] | None = None
        if cfg.container == "frames":
            self.path = out_dir / "frames"
            self.path.mkdir()
            return
        exe = shutil.which("ffmpeg")
        if exe is None:
            raise RuntimeError(
                "ffmpeg not found: install it (apt-get install ffmpeg) or render with "
                "container='frames'"
            )
        self.path = out_dir / "video.mp4"
        pix = "yuv420p" if width % 2 == 0 and height % 2 == 0 else "yuv444p"
        cmd = [exe, "-nostdin", "-hide_banner", "-loglevel", "error", "-y"]
        cmd += ["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}"]
        cmd += ["-r", f"{cfg.fps:g}", "-i", "-", "-c:v", "libx264", "-preset", "veryfast"]
        cmd += ["-crf", str(cfg.crf), "-pix_fmt", pix, "-g", str(max(1, int(cfg.fps)))]
        cmd += ["-threads", "1", "-fflags", "+bitexact", "-flags", "+bitexact"]
        cmd += ["-map_metadata", "-1", str(self.path)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def write(self, rgb: NDArray[np.uint8]) -> None:
        if self.proc is None:
            name = self.path / f"{self.k:06d}.jpg"
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(str(name), bgr, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality]):
                raise OSError(f"could not write {name}")
        else:
            assert self.proc.stdin is not None
            self.proc.stdin.write(np.ascontiguousarray(rgb).tobytes())
        self.k += 1

    def close(self) -> None:
        if self.proc is None:
            return
        assert self.proc.stdin is not None and self.proc.stderr is not None
        self.proc.stdin.close()
        err = self.proc.stderr.read().decode(errors="replace").strip()
        if self.proc.wait() != 0:
            raise RuntimeError(f"ffmpeg failed writing {self.path}: {err}")


def render_traffic(
    world_dir: str | Path, camera_id: str, out_dir: str | Path, cfg: TrafficConfig
) -> TrafficClip:
    """Simulate traffic at ``camera_id``'s site of the synthetic world in ``world_dir`` and
    write the clip and its ground truth into the new (or empty) folder ``out_dir`` (the
    files of :mod:`planetcal.tasks.simulate.traffic`)."""
    world = Path(world_dir)
    out = Path(out_dir)
    gt_path = world / "ground_truth.json"
    if not gt_path.is_file():
        raise FileNotFoundError(
            f"{world} holds no synthetic world (ground_truth.json); make one with planetcal synth"
        )
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"output folder {out} exists and is not empty; choose another")
    out.mkdir(parents=True, exist_ok=True)
    gt = json.loads(gt_path.read_text())
    cam = _load_camera(gt, camera_id, cfg.width)
    log.info("traffic clip for %s (%s) -> %s", camera_id, config_dict(cfg), out)
    t0 = time.perf_counter()
    site, sky = _rebuild_site(gt, cam)
    light = sample_lighting(np.random.default_rng([cfg.seed, 32]), 0.6, True)
    bg = _background(site, sky, cam, light)
    drawer = _FrameDrawer(site, cam, bg, light)
    bg_s = time.perf_counter() - t0
    history = simulate_traffic(site, cfg)
    origin = gt["sites"][cam.site_index]["origin"]
    frame = EnuFrame(origin["lat"], origin["lon"], origin["alt"])
    traps_along = _choose_traps(site, drawer, cfg.n_traps)
    if not traps_along:
        log.warning("camera %s sees no stretch of the main road whole: no trap lines", camera_id)
    t1 = time.perf_counter()
    rows = _render_frames(out, cfg, cam, bg, drawer, light, history)
    frames_s = time.perf_counter() - t1
    _write_truth(out, cfg, cam, site, frame, history, traps_along, rows, gt)
    n_frames = int(round(cfg.duration_s * cfg.fps))
    n_cross = pq.read_metadata(out / "crossings.parquet").num_rows
    log.info(
        "clip written: %d frames at %dx%d, %d vehicles, %d crossings; background %.1f s, "
        "frames %.1f s",
        n_frames,
        cam.intr.width,
        cam.intr.height,
        len({r["state"].vehicle.vehicle_id for r in rows}),
        n_cross,
        bg_s,
        frames_s,
    )
    video = out / ("frames" if cfg.container == "frames" else "video.mp4")
    return TrafficClip(
        out,
        video,
        n_frames,
        len({r["state"].vehicle.vehicle_id for r in rows}),
        n_cross,
        bg_s,
        frames_s,
    )


def _render_frames(
    out: Path,
    cfg: TrafficConfig,
    cam: _Camera,
    bg: _Background,
    drawer: _FrameDrawer,
    light: Lighting,
    history: TrafficHistory,
) -> list[dict[str, Any]]:
    """Draw and write every frame; returns the per-vehicle, per-frame truth rows in the
    site frame (ENU and WGS84 are added by :func:`_write_truth`)."""
    intr = cam.intr
    noise_rng = np.random.default_rng([cfg.seed, 33])
    bg8 = to_srgb8(bg.lin, light)
    lin = bg.lin.copy()
    writer = _VideoWriter(out, cfg, intr.width, intr.height)
    rows: list[dict[str, Any]] = []
    n_frames = int(round(cfg.duration_s * cfg.fps))
    try:
        for k in range(n_frames):
            states = states_at(history, k * cfg.substeps)
            ids, zbuf = drawer.draw(lin, states)
            img = bg8.copy()
            for u0, v0, u1, v1 in drawer.dirty:
                img[v0:v1, u0:u1] = _srgb8(lin[v0:v1, u0:u1], light)
            if cfg.noise_sigma > 0:
                noise = noise_rng.standard_normal(img.shape, dtype=np.float32)
                noise *= np.float32(cfg.noise_sigma)
                noise += img
                np.clip(noise, 0, 255, out=noise)
                img = (noise + np.float32(0.5)).astype(np.uint8)
            writer.write(img)
            for u0, v0, u1, v1 in drawer.dirty:
                lin[v0:v1, u0:u1] = bg.lin[v0:v1, u0:u1]
            drawer.dirty.clear()
            for s in states:
                rows.append(
                    {
                        "frame": k,
                        "t_s": k / cfg.fps,
                        "state": s,
                        "visible_fraction": drawer.visible_fraction(s, ids, zbuf),
                    }
                )
    finally:
        writer.close()
    return rows


def _write_truth(
    out: Path,
    cfg: TrafficConfig,
    cam: _Camera,
    site: Site,
    frame: EnuFrame,
    history: TrafficHistory,
    traps_along: list[float],
    rows: list[dict[str, Any]],
    gt: dict[str, Any],
) -> None:
    """trajectories.parquet, traps.json, crossings.parquet and clip.json."""
    states: list[VehicleState] = [r["state"] for r in rows]
    xy = np.array([s.xy for s in states]).reshape(-1, 2)
    enu = site.to_enu(np.concatenate([xy, np.zeros((len(xy), 1))], axis=1))
    llh = frame.wgs84_from_enu(enu) if len(enu) else np.zeros((0, 3))
    yaw = np.array([s.yaw for s in states])
    fwd = site.to_enu(np.stack([np.cos(yaw), np.sin(yaw), np.zeros(len(yaw))], axis=1))
    heading = np.degrees(np.arctan2(fwd[:, 0], fwd[:, 1])) % 360.0 if len(fwd) else yaw
    table = pa.table(
        {
            "frame": pa.array([r["frame"] for r in rows], pa.int32()),
            "t_s": pa.array([r["t_s"] for r in rows], pa.float64()),
            "vehicle_id": pa.array([s.vehicle.vehicle_id for s in states], pa.int32()),
            "kind": pa.array([s.vehicle.kind for s in states], pa.string()),
            "length_m": pa.array([s.vehicle.length for s in states], pa.float64()),
            "width_m": pa.array([s.vehicle.width for s in states], pa.float64()),
            "height_m": pa.array([s.vehicle.height for s in states], pa.float64()),
            "e_m": pa.array(enu[:, 0], pa.float64()),
            "n_m": pa.array(enu[:, 1], pa.float64()),
            "u_m": pa.array(enu[:, 2], pa.float64()),
            "lat": pa.array(llh[:, 0], pa.float64()),
            "lon": pa.array(llh[:, 1], pa.float64()),
            "heading_deg": pa.array(heading, pa.float64()),
            "speed_mps": pa.array([s.speed for s in states], pa.float64()),
            "lane": pa.array([s.lane for s in states], pa.int32()),
            "parked": pa.array([s.vehicle.parked for s in states], pa.bool_()),
            "visible_fraction": pa.array([r["visible_fraction"] for r in rows], pa.float64()),
        }
    )
    pq.write_table(table, out / "trajectories.parquet")
    traps = _trap_records(site, frame, traps_along)
    (out / "traps.json").write_text(json.dumps(traps, indent=1))
    cross = trap_crossings(history, traps_along)
    pq.write_table(
        pa.table(
            {
                "trap_id": pa.array([traps[c[0]]["trap_id"] for c in cross], pa.string()),
                "vehicle_id": pa.array([c[1] for c in cross], pa.int32()),
                "t_s": pa.array([c[2] for c in cross], pa.float64()),
                "speed_mps": pa.array([c[3] for c in cross], pa.float64()),
                "direction": pa.array([c[4] for c in cross], pa.int8()),
                "lane": pa.array([c[5] for c in cross], pa.int32()),
            }
        ),
        out / "crossings.parquet",
    )
    R_cam_from_enu = cam.R_world_from_cam.T
    lanes = []
    for ln in history.lanes:
        a0, a1 = ln.road.a0, ln.road.a1
        ends = (
            np.array([[a0, ln.offset, 0.0], [a1, ln.offset, 0.0]])
            if ln.road.axis == "x"
            else np.array([[ln.offset, a0, 0.0], [ln.offset, a1, 0.0]])
        )
        e = site.to_enu(ends)
        lanes.append(
            {
                "lane": ln.index,
                "road": site.roads.index(ln.road),
                "direction": ln.direction,
                "width_m": ln.width,
                "driven": bool(ln.driven),
                "centre_enu": [[float(v) for v in p] for p in e],
            }
        )
    clip = {
        "version": 1,
        "fps": cfg.fps,
        "duration_s": cfg.duration_s,
        "n_frames": int(round(cfg.duration_s * cfg.fps)),
        "width": cam.intr.width,
        "height": cam.intr.height,
        "camera_id": cam.camera_id,
        "site_id": cam.site_id,
        "origin": gt["sites"][cam.site_index]["origin"],
        "intrinsics": {
            k: (int(v) if k in ("width", "height") else float(v))
            for k, v in cam.intr.to_dict().items()
        },
        "cam_from_enu": {
            "R": R_cam_from_enu.tolist(),
            "t": (-R_cam_from_enu @ cam.centre).tolist(),
        },
        "road_plane_enu": gt["sites"][cam.site_index]["road_plane_enu"],
        "lanes": lanes,
        "video": "frames" if cfg.container == "frames" else "video.mp4",
        "config": config_dict(cfg),
    }
    (out / "clip.json").write_text(json.dumps(clip, indent=1))
