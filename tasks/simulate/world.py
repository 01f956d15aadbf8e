"""Generate a synthetic world: sites, street-level panoramas, traffic-camera frames and
their ground truth, written in the public formats (docs/TEAM_BRIEF.md, "Synthetic world
output")::

    OUT/manifest.json      OUT/cameras.parquet      OUT/ground_truth.json
    OUT/imagery/images/*.jpg + OUT/imagery/images.csv    (one local-provider folder)
    OUT/cameras/<camera_id>.jpg                            (distorted still frames)
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.config import config_dict, config_hash
from planetcal.tasks.geo import (
    EnuFrame,
    heading_tilt_roll_from_world_from_cam,
    world_from_cam_rotation,
    world_from_pano_rotation,
)
from planetcal.tasks.imagery.providers.local import CSV_COLUMNS
from planetcal.tasks.log import get_logger
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.mesh import Mesh, Texture, box
from planetcal.tasks.simulate.parallel import WORKERS_ENV, RenderJob, RenderPool, RenderResult
from planetcal.tasks.simulate.render import Lighting, Renderer, skip_noise
from planetcal.tasks.simulate.scene import KERB_M, Site, build_site, dynamic_objects
from planetcal.tasks.simulate.textures import painted_metal, sky_texture

log = get_logger(__name__)

F64 = NDArray[np.float64]

# Real city anchors: (name, lat, lon, ellipsoidal height of street level in metres).
CITIES: tuple[tuple[str, float, float, float], ...] = (
    ("pittsburgh", 40.4406, -79.9959, 200.0),
    ("lisbon", 38.7223, -9.1393, 105.0),
    ("tokyo", 35.6762, 139.6503, 80.0),
    ("nairobi", -1.2921, 36.8219, 1650.0),
    ("sao-paulo", -23.5505, -46.6333, 755.0),
    ("melbourne", -37.8136, 144.9631, 35.0),
    ("helsinki", 60.1699, 24.9384, 35.0),
    ("toronto", 43.6532, -79.3832, 40.0),
    ("mumbai", 19.0760, 72.8777, -55.0),
    ("cape-town", -33.9249, 18.4241, 60.0),
    ("reykjavik", 64.1466, -21.9426, 85.0),
    ("mexico-city", 19.4326, -99.1332, 2245.0),
    ("berlin", 52.5200, 13.4050, 80.0),
    ("singapore", 1.3521, 103.8198, 25.0),
)

IMAGERY_DIR = "imagery"
# Sensor noise of the panoramas (8-bit units): a little, as from a good camera.
_PANO_NOISE = 1.0
CAMERAS_DIR = "cameras"
# The local-provider folder format (DESIGN.md) is defined once, by the provider that reads it.
PANO_CSV_COLUMNS = CSV_COLUMNS


class OutputExistsError(FileExistsError):
    """The output folder exists and is not empty (pass overwrite=True to replace it)."""


@dataclass
class CameraTruth:
    camera_id: str
    intrinsics: CameraIntrinsics
    R_world_from_cam: F64
    centre: F64
    lighting: Lighting
    captured_at: datetime
    marker_pairs: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class WorldSummary:
    """What :func:`generate_world` wrote: folder, counts and seconds spent rendering."""

    out_dir: Path
    n_sites: int
    n_panoramas: int
    n_cameras: int
    n_marker_pairs: int
    render_s: float
    total_s: float
    n_photos: int = 0


# --- sampling helpers --------------------------------------------------------------------


def sample_lighting(rng: np.random.Generator, gap: float, shadows: bool) -> Lighting:
    """A capture's lighting; ``gap`` in [0, 1] scales how far captures differ."""
    cloud = float(np.clip(rng.uniform(0.0, 0.4 + 0.6 * gap), 0, 1))
    sun_i = 1.0 - 0.75 * cloud
    temp = float(rng.normal(0, 0.10 * gap))  # colour temperature shift: + warm, - cool
    sun_rgb = (1.0 + temp, 0.95, 0.88 - temp)
    amb = 0.35 + 0.25 * cloud
    ambient = (amb * (0.92 - temp * 0.5), amb, amb * (1.12 + temp * 0.3))
    exposure = float(np.exp(rng.normal(0.0, 0.22 * gap))) * 0.75 / (0.45 + 0.55 * sun_i)
    wb = (float(1.0 + rng.normal(0, 0.05 * gap)), 1.0, float(1.0 + rng.normal(0, 0.05 * gap)))
    return Lighting(
        sun_azimuth_deg=float(rng.uniform(0, 360)),
        sun_elevation_deg=float(rng.uniform(18, 65)),
        sun_rgb=sun_rgb,
        sun_intensity=sun_i,
        ambient_rgb=ambient,
        zenith_rgb=(0.12 + 0.35 * cloud, 0.25 + 0.25 * cloud, 0.62 - 0.05 * cloud),
        horizon_rgb=(0.5, 0.56, 0.66),
        exposure=exposure,
        white_balance=wb,
        cloudiness=cloud,
        shadows=shadows,
    )


def sample_intrinsics(cfg: SynthConfig, rng: np.random.Generator) -> CameraIntrinsics:
    """OpenCV intrinsics within the config's ranges, distortion monotonic to the corners."""
    w, h = cfg.camera_sizes[int(rng.integers(len(cfg.camera_sizes)))]
    for _ in range(200):
        hfov = float(rng.uniform(*cfg.camera_hfov_deg))
        f = 0.5 * w / np.tan(np.radians(hfov) / 2)
        fy = f * float(rng.uniform(0.995, 1.005))
        off = cfg.principal_offset_frac
        cx = w / 2 + float(rng.uniform(-off, off)) * w
        cy = h / 2 + float(rng.uniform(-off, off)) * h
        intr = CameraIntrinsics(
            w,
            h,
            f,
            fy,
            cx,
            cy,
            float(rng.uniform(*cfg.k1)),
            float(rng.uniform(*cfg.k2)),
            float(rng.uniform(*cfg.p12)),
            float(rng.uniform(*cfg.p12)),
        )
        if intr.is_monotonic_in_frame():
            return intr
    raise ValueError(
        "could not sample a camera whose distortion is monotonic in the frame; "
        "narrow 'k1'/'k2' or 'camera_hfov_deg'"
    )


def _random_date(rng: np.random.Generator) -> datetime:
    """A daytime capture moment between 2014 and 2025 (UTC, whole seconds)."""
    day = datetime(2014, 1, 1, tzinfo=UTC) + timedelta(days=int(rng.integers(0, 365 * 11)))
    return day + timedelta(seconds=int(rng.uniform(8, 17) * 3600))


def _site_renderer(
    site: Site, extra: list[Mesh], extra_tex: list[Texture], sky: NDArray[np.float32]
) -> Renderer:
    return Renderer(site.meshes + extra, site.textures + extra_tex, sky=sky)


# --- marker pairs ------------------------------------------------------------------------


def visible_marker_points(
    renderer: Renderer,
    intr: CameraIntrinsics,
    R_world_from_cam: F64,
    centre: F64,
    points: F64,
    margin_px: float = 4.0,
    ray_tol_rad: float = 1e-6,
    depth_tol_m: float = 0.03,
) -> tuple[NDArray[np.int64], F64]:
    """Indices of ``points`` (K, 3) ENU truly seen by the camera, and their distorted pixels.

    A point counts only if it projects inside the frame within the distortion's monotonic
    range, its pixel undistorts back to its own ray (no fold-over ghost) and the ray cast
    from the camera hits the scene at the point itself (not occluded).
    """
    if len(points) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    p_cam = (points - centre) @ R_world_from_cam  # = R_cam_from_world @ (p - c)
    uv, valid = intr.project(p_cam)
    inside = (uv[:, 0] >= margin_px) & (uv[:, 0] <= intr.width - margin_px)
    inside &= (uv[:, 1] >= margin_px) & (uv[:, 1] <= intr.height - margin_px)
    ok = valid & inside
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx, np.zeros((0, 2))
    rays = intr.ray_from_pixel(uv[idx])
    want = p_cam[idx] / np.linalg.norm(p_cam[idx], axis=1, keepdims=True)
    ang = np.arccos(np.clip(np.sum(rays * want, axis=1), -1, 1))
    good = np.isfinite(ang) & (ang < ray_tol_rad)
    idx, rays = idx[good], rays[good]
    dirs = rays @ R_world_from_cam.T
    h = renderer.cast(np.broadcast_to(centre, dirs.shape).copy(), dirs)
    dist = np.linalg.norm(points[idx] - centre, axis=1)
    seen = np.abs(h.t - dist) < depth_tol_m
    return idx[seen], uv[idx[seen]]


# Marker pairs more than this far from a camera's main pair direction count as "across".
OFF_AXIS_DEG = 30.0
# A camera's final pairs include at least this many across its main direction (placement
# asks for one more: moving objects may hide some in the final frame).
MIN_OFF_AXIS_PAIRS = 2


def choose_marker_pairs(
    points: F64,
    uv: F64,
    rng: np.random.Generator,
    n_max: int,
    min_dist_m: float = 1.5,
    max_dist_m: float = 45.0,
    min_px: float = 25.0,
) -> list[dict[str, Any]]:
    """CUTC-style pairs of visible road-marking points (K, 3) ENU, pixels ``uv`` (K, 2) in
    the distorted frame, with their true distances (metres), spread over directions.

    Candidates are point pairs ``min_dist_m``..``max_dist_m`` apart on the road and at least
    ``min_px`` apart in the image; each point serves in at most two pairs. Pairs are picked
    one by one: each time the candidate whose road-plane direction is farthest (in 15 deg
    steps, modulo 180 deg) from every pair picked so far, the first such in a random order.
    So a view with markings across the road (stop lines, crossing stripes, the other
    lanes' lines) gets pairs across it and diagonally, not only along the lane line that
    holds the most points."""
    k = len(points)
    cands = [
        (i, j)
        for i in range(k)
        for j in range(i + 1, k)
        if min_dist_m <= np.linalg.norm(points[i] - points[j]) <= max_dist_m
    ]
    # The one random draw: a shuffle of the candidate list (the same draws as before the
    # direction spreading, so the rest of a world's random stream does not move).
    rng.shuffle(cands)
    if not cands:
        return []
    ci = np.array([c[0] for c in cands])
    cj = np.array([c[1] for c in cands])
    d = points[cj, :2] - points[ci, :2]
    theta = np.arctan2(d[:, 1], d[:, 0]) % np.pi  # direction modulo 180 deg
    ok_px = np.linalg.norm(uv[ci] - uv[cj], axis=1) >= min_px  # else too short to measure
    use = np.zeros(k, int)
    picked: list[int] = []
    step = np.radians(15.0)
    while len(picked) < n_max:
        usable = np.flatnonzero(ok_px & (use[ci] < 2) & (use[cj] < 2))
        if len(usable) == 0:
            break
        if picked:
            gap = np.abs(theta[usable, None] - theta[None, picked])
            gap = np.minimum(gap, np.pi - gap).min(axis=1)  # to the nearest picked direction
            score = np.floor(gap / step + 1e-9)
            best = usable[int(np.argmax(score))]  # argmax: the first of the best, in order
        else:
            best = int(usable[0])
        picked.append(int(best))
        use[ci[best]] += 1
        use[cj[best]] += 1
    pairs: list[dict[str, Any]] = []
    for c in picked:
        i, j = int(ci[c]), int(cj[c])
        pairs.append(
            {
                "a_px": [float(uv[i, 0]), float(uv[i, 1])],
                "b_px": [float(uv[j, 0]), float(uv[j, 1])],
                "a_enu": [float(v) for v in points[i]],
                "b_enu": [float(v) for v in points[j]],
                "distance_m": float(np.linalg.norm(points[i] - points[j])),
            }
        )
    return pairs


def off_axis_pairs(pairs: list[dict[str, Any]], off_axis_deg: float = OFF_AXIS_DEG) -> int:
    """How many ``pairs`` run more than ``off_axis_deg`` from their main direction (the
    doubled-angle mean of the pairs' road-plane directions): 0 for collinear pairs."""
    if not pairs:
        return 0
    d = np.array([np.subtract(p["b_enu"][:2], p["a_enu"][:2]) for p in pairs], float)
    theta = np.arctan2(d[:, 1], d[:, 0])
    main = 0.5 * np.arctan2(np.sin(2 * theta).sum(), np.cos(2 * theta).sum())
    gap = np.abs(theta - main) % np.pi
    gap = np.minimum(gap, np.pi - gap)
    return int(np.sum(gap > np.radians(off_axis_deg)))


# --- camera placement ------------------------------------------------------------------


def _camera_candidate(
    site: Site, cfg: SynthConfig, rng: np.random.Generator
) -> tuple[F64, float, float, float] | None:
    """A camera centre (ENU) on a sidewalk near the kerb, heading, tilt and roll."""
    if not site.sidewalk_boxes:
        return None
    x0, x1, y0, y1 = site.sidewalk_boxes[int(rng.integers(len(site.sidewalk_boxes)))]
    px = (
        float(rng.uniform(max(x0, -32.0), min(x1, 32.0)))
        if min(x1, 32.0) > max(x0, -32.0)
        else None
    )
    py = (
        float(rng.uniform(max(y0, -32.0), min(y1, 32.0)))
        if min(y1, 32.0) > max(y0, -32.0)
        else None
    )
    if px is None or py is None:
        return None
    # Snap to within 0.4-1.5 m of the nearest road-facing edge.
    edges = []
    for r in site.roads:
        if r.axis == "x":
            edges.append((abs(py) - r.width / 2, "y", np.sign(py) * (r.width / 2)))
        else:
            if r.a0 - 2 <= py <= r.a1 + 2:
                edges.append((abs(px) - r.width / 2, "x", np.sign(px) * (r.width / 2)))
    edges = [e for e in edges if e[0] >= 0]
    if not edges:
        return None
    _, ax, val = min(edges, key=lambda e: e[0])
    d = float(rng.uniform(0.4, 1.5))
    if ax == "y":
        py = float(val + np.sign(val) * d)
    else:
        px = float(val + np.sign(val) * d)
    hgt = float(rng.uniform(*cfg.camera_height_m))
    if site.kind == "straight":
        # Toward the mid-block crossing, as cameras at a junction look toward it: its
        # stripes and stop lines give marker pairs across the road.
        mid = site.crossing[0] if site.crossing is not None else 0.0
        target = np.array([mid + float(rng.normal(0, 4)), float(rng.normal(0, 2)), 0.0])
    else:
        target = np.array([float(rng.normal(0, 4)), float(rng.normal(0, 4)), 0.0])
    c_site = np.array([px, py, hgt])  # height above the road surface (z = 0)
    c = site.to_enu(c_site[None])[0]
    t = site.to_enu(target[None])[0]
    heading = float(np.degrees(np.arctan2(t[0] - c[0], t[1] - c[1])) % 360)
    tilt = float(rng.uniform(*cfg.camera_tilt_deg))
    roll = float(rng.normal(0, 1.0))
    return c, heading, tilt, roll


def _sees(renderer: Renderer, cam: CameraTruth) -> float:
    """Fraction of a coarse grid of ``cam``'s rays that hit anything in ``renderer``."""
    intr = cam.intrinsics
    gu, gv = np.meshgrid(
        np.linspace(0.0, 1.0, 32) * intr.width, np.linspace(0.0, 1.0, 18) * intr.height
    )
    rays = intr.ray_from_pixel(np.stack([gu.ravel(), gv.ravel()], 1)) @ cam.R_world_from_cam.T
    h = renderer.cast(cam.centre, rays)
    return float(np.mean(np.isfinite(h.t)))


def _frame_unusable(renderer: Renderer, intr: CameraIntrinsics, R: F64, c: F64) -> bool:
    """True if the view is blocked or bare: more than 2 % of a grid of the frame's rays hit
    street furniture or a vehicle within 8 m (a pole or tree right in front), or under
    20 % see anything but the road surface (too little background to match, the paper's
    stated limitation)."""
    gu, gv = np.meshgrid(
        np.linspace(0.02, 0.98, 40) * intr.width, np.linspace(0.02, 0.98, 24) * intr.height
    )
    rays = intr.ray_from_pixel(np.stack([gu.ravel(), gv.ravel()], 1)) @ R.T
    h = renderer.cast(c, rays)
    kinds = np.where(h.tri >= 0, renderer.tri_kind[np.maximum(h.tri, 0)], "sky")
    ground = (kinds == "road") | (kinds == "sidewalk") | (kinds == "kerb")
    near_clutter = float(np.mean((h.t < 8.0) & ~ground & (kinds != "building")))
    return near_clutter > 0.02 or float(np.mean(~ground)) < 0.2


# --- the generator -----------------------------------------------------------------------


def _prepare_out(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise OutputExistsError(f"output path {out_dir} exists and is not a folder")
        if any(out_dir.iterdir()):
            if not overwrite:
                raise OutputExistsError(
                    f"output folder {out_dir} exists and is not empty; choose another --out or pass --overwrite"
                )
            marker = out_dir / "manifest.json"
            if not marker.exists():
                raise OutputExistsError(
                    f"output folder {out_dir} is not empty and holds no synthetic world (manifest.json); "
                    "refusing to delete it even with --overwrite"
                )


def _write_jpeg(path: Path, rgb: NDArray[np.uint8], quality: int) -> None:
    ok = cv2.imwrite(
        str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise OSError(f"could not write {path}")


def _cam_counts(cfg: SynthConfig, rng: np.random.Generator) -> list[int]:
    if cfg.cameras_total:
        counts = [cfg.n_cameras[0]] * cfg.n_sites
        left = cfg.cameras_total - sum(counts)
        while left > 0:
            i = int(rng.integers(cfg.n_sites))
            if counts[i] < cfg.n_cameras[1] or all(c >= cfg.n_cameras[1] for c in counts):
                counts[i] += 1
                left -= 1
        while left < 0:
            i = int(np.argmax(counts))
            counts[i] -= 1
            left += 1
        return counts
    return [int(rng.integers(cfg.n_cameras[0], cfg.n_cameras[1] + 1)) for _ in range(cfg.n_sites)]


def generate_world(
    cfg: SynthConfig,
    out_dir: str | os.PathLike[str],
    overwrite: bool = False,
    preview: bool = False,
    workers: int | None = None,
) -> WorldSummary:
    """Generate and write the whole world for ``cfg`` into ``out_dir``.

    The folder is built under a temporary name beside ``out_dir`` and renamed at the end,
    so a half-written world never looks complete. An existing non-empty ``out_dir`` is an
    error unless ``overwrite`` (and then only if it holds a synthetic world, which is kept
    until the new one is complete).

    ``workers``: processes rendering the images (None: ``$PLANETCAL_RENDER_WORKERS``, else
    the CPU count, capped, or 1 for a world too small to repay starting workers; always 1
    inside a daemonic process such as a Dask worker). The world's bytes do not depend on
    it (:mod:`tasks.simulate.parallel`).
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    _prepare_out(out, overwrite)  # refuse a folder in use before starting any worker
    if workers is None and not os.environ.get(WORKERS_ENV) and _pixels(cfg) < _PARALLEL_MIN_PX:
        workers = 1
    # Started early: the workers import their libraries while the first site is built.
    with RenderPool(workers) as pool:
        return _generate_into(cfg, out, overwrite, preview, pool, t_start)


# Below this many rendered pixels (one 4096 x 2048 panorama) starting worker processes
# (about a CPU-second each for their imports and the scene) costs more than it saves.
_PARALLEL_MIN_PX = 4096 * 2048


def _pixels(cfg: SynthConfig) -> int:
    """Pixels a world of ``cfg`` renders, roughly (the largest camera size for every camera)."""
    n_cams = cfg.cameras_total or cfg.n_sites * cfg.n_cameras[1]
    cam_px = max(w * h for w, h in cfg.camera_sizes)
    photo_px = cfg.photo_size[0] * cfg.photo_size[1]
    pano_px = cfg.pano_width * (cfg.pano_width // 2)
    per_site = cfg.n_panoramas * pano_px + cfg.n_street_photos * photo_px
    return cfg.n_sites * per_site + n_cams * cam_px


def _generate_into(
    cfg: SynthConfig, out: Path, overwrite: bool, preview: bool, pool: RenderPool, t_start: float
) -> WorldSummary:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    log.info(
        "synthetic world %s (seed %d, config %s, %d render process(es)) -> %s",
        cfg.preset,
        cfg.seed,
        config_hash(cfg),
        pool.workers,
        out,
    )
    try:
        summary = _generate(cfg, tmp, preview, pool)
        _prepare_out(out, overwrite)  # again: someone may have written there meanwhile
        old = None
        if out.exists():
            # Swap: the old world moves aside, the new one takes its name, the old goes.
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.replace(out, old / "world")
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    total = time.perf_counter() - t_start
    log.info(
        "world written: %d sites, %d panoramas, %d cameras, %d marker pairs in %.1f s",
        summary.n_sites,
        summary.n_panoramas,
        summary.n_cameras,
        summary.n_marker_pairs,
        total,
    )
    return dataclasses.replace(summary, out_dir=out, total_s=total)


def _generate(cfg: SynthConfig, out: Path, preview: bool, pool: RenderPool) -> WorldSummary:
    rng = np.random.default_rng(cfg.seed)
    (out / IMAGERY_DIR / "images").mkdir(parents=True)
    (out / CAMERAS_DIR).mkdir()
    city_order = rng.permutation(len(CITIES))
    cam_counts = _cam_counts(cfg, rng)
    csv_rows: list[dict[str, Any]] = []
    gt_sites: list[dict[str, Any]] = []
    gt_cameras: list[dict[str, Any]] = []
    catalog_rows: list[dict[str, Any]] = []
    previews: list[dict[str, Any]] = []
    render_s = 0.0
    n_pairs = 0
    n_photos = 0
    for si in range(cfg.n_sites):
        srng = np.random.default_rng([cfg.seed, si, 7])
        city, lat0, lon0, alt0 = CITIES[int(city_order[si % len(CITIES)])]
        # Spread sites of one city apart (a few km) when cities repeat.
        lat0 += 0.02 * (si // len(CITIES))
        kind = cfg.site_kinds[si % len(cfg.site_kinds)]
        site_id = f"s{si:02d}-{city}"
        frame = EnuFrame(lat0, lon0, alt0)
        site = build_site(site_id, kind, cfg, srng)
        sky = sky_texture(srng, 1024, 0.5)
        log.info(
            "site %s: %s, roads %s, %d meshes, %d textures",
            site_id,
            kind,
            [round(r.width, 1) for r in site.roads],
            len(site.meshes),
            len(site.textures),
        )
        # Cameras first: their poles are part of the static scene the panoramas see.
        pole_t = site.add_texture(painted_metal((32, 8), srng), 0.05)
        cams: list[CameraTruth] = []
        for ci in range(cam_counts[si]):
            static = _site_renderer(site, [], [], sky)  # with the poles placed so far
            cam, pole = _place_camera(
                site, cfg, srng, static, f"{site_id}-cam{ci:02d}", cams, pole_t
            )
            cams.append(cam)
            site.meshes.append(pole)
        # Every image of the site renders against this static scene (poles included) plus
        # its own moving objects. Jobs are prepared here in the serial order of the random
        # draws and rendered by the pool; finishers[k] writes image k once it is back.
        pool.set_scene(site.meshes, site.textures)
        site_gt_panos: list[dict[str, Any]] = []
        site_gt_photos: list[dict[str, Any]] = []
        finishers: list[Callable[[RenderResult], None]] = []
        jobs = _site_jobs(
            site,
            cfg,
            srng,
            frame,
            sky,
            cams,
            out,
            csv_rows,
            site_gt_panos,
            site_gt_photos,
            gt_cameras,
            catalog_rows,
            previews if preview else None,
            finishers,
        )
        for k, res in enumerate(pool.map(jobs)):
            render_s += res.render_s
            finishers[k](res)
        n_photos += len(site_gt_photos)
        n_pairs += sum(len(c.marker_pairs) for c in cams)
        gt_sites.append(
            {
                "site_id": site_id,
                "kind": kind,
                "origin": {"lat": lat0, "lon": lon0, "alt": alt0},
                # The site frame's z is the road's normal; its origin (ENU 0) on the road.
                "road_plane_enu": {
                    "normal": [float(v) for v in site.enu_from_site[:, 2]],
                    "d": 0.0,
                },
                "road_widths_m": [float(r.width) for r in site.roads],
                "yaw_deg": float(
                    np.degrees(np.arctan2(site.enu_from_site[1, 0], site.enu_from_site[0, 0]))
                ),
                "panoramas": site_gt_panos,
                "street_photos": site_gt_photos,
            }
        )
        if preview:
            previews.append(
                {
                    "kind": "map",
                    "site": site_id,
                    "site_obj": site,
                    "panos": site_gt_panos,
                    "cams": [c for c in gt_cameras if c["site_id"] == site_id],
                }
            )
    if n_photos:
        log.info("%d perspective street photos", n_photos)
    _write_csv(out / IMAGERY_DIR / "images.csv", csv_rows)
    from planetcal.catalog.cameras import write_cameras

    write_cameras(catalog_rows, out / "cameras.parquet")
    gt = {
        "version": 1,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "config": config_dict(cfg),
        "config_hash": config_hash(cfg),
        "sites": gt_sites,
        "cameras": gt_cameras,
    }
    (out / "ground_truth.json").write_text(json.dumps(gt, indent=1))
    manifest = {
        "version": 1,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "sites": [s["site_id"] for s in gt_sites],
        "config_hash": config_hash(cfg),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if preview:
        from planetcal.tasks.simulate.preview import contact_sheet

        contact_sheet(previews, out / "preview.png")
    return WorldSummary(
        out,
        len(gt_sites),
        len(csv_rows) - n_photos,
        len(gt_cameras),
        n_pairs,
        render_s,
        0.0,
        n_photos,
    )


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(PANO_CSV_COLUMNS))
        w.writeheader()
        w.writerows(rows)


def _gps_bias(cfg: SynthConfig, rng: np.random.Generator) -> F64:
    if cfg.gps_independent:
        return np.zeros(3)
    f = cfg.gps_jitter_fraction
    sh = cfg.gps_sigma_h_m * np.sqrt(max(0.0, 1 - f * f))
    sv = cfg.gps_sigma_v_m * np.sqrt(max(0.0, 1 - f * f))
    return np.array([rng.normal(0, sh), rng.normal(0, sh), rng.normal(0, sv)])


def _gps_jitter(cfg: SynthConfig, rng: np.random.Generator) -> F64:
    f = 1.0 if cfg.gps_independent else cfg.gps_jitter_fraction
    return np.array(
        [
            rng.normal(0, cfg.gps_sigma_h_m * f),
            rng.normal(0, cfg.gps_sigma_h_m * f),
            rng.normal(0, cfg.gps_sigma_v_m * f),
        ]
    )


def _panorama_poses(site: Site, cfg: SynthConfig, rng: np.random.Generator) -> list[dict[str, Any]]:
    """Positions (ENU) and headings of the panoramas, driven along the roads in runs."""
    n_runs = min(cfg.n_capture_runs, cfg.n_panoramas)
    counts = [
        cfg.n_panoramas // n_runs + (1 if i < cfg.n_panoramas % n_runs else 0)
        for i in range(n_runs)
    ]
    # One road per direction of travel: x, then y (the y strips together form one road).
    axes = ["x"] + (["y"] if site.kind != "straight" else [])
    out: list[dict[str, Any]] = []
    for r, n in enumerate(counts):
        axis = axes[r % len(axes)]
        road = next(rd for rd in site.roads if rd.axis == axis)
        width = road.width
        direction = 1 if rng.random() < 0.5 else -1
        lane = direction * (-1 if axis == "x" else 1) * width / 4 * float(rng.uniform(0.6, 1.0))
        steps = rng.uniform(*cfg.pano_spacing_m, size=max(0, n - 1))
        length = float(steps.sum())
        lo = -site.half_extent + 6
        hi = site.half_extent - 6
        if site.kind == "t_junction" and axis == "y":
            lo = 0.0
        centre = float(
            np.clip(rng.normal(0, 3), lo + length / 2, max(lo + length / 2, hi - length / 2))
        )
        if site.kind == "t_junction" and axis == "y":
            centre = max(centre, lo + length / 2 + 2)
        a = centre - direction * length / 2
        pos_a = [a] + list(a + direction * np.cumsum(steps))
        for ak in pos_a:
            ps = (
                np.array([ak, lane, cfg.pano_height_m])
                if axis == "x"
                else np.array([lane, ak, cfg.pano_height_m])
            )
            p = site.to_enu(ps[None])[0]
            dir_site = np.array([direction, 0, 0]) if axis == "x" else np.array([0, direction, 0])
            d = site.to_enu(dir_site[None].astype(float))[0]
            heading = float((np.degrees(np.arctan2(d[0], d[1])) + rng.normal(0, 1.0)) % 360)
            out.append({"position": p, "heading_deg": heading, "capture_run": r})
    return out


def _place_camera(
    site: Site,
    cfg: SynthConfig,
    rng: np.random.Generator,
    static: Renderer,
    camera_id: str,
    others: list[CameraTruth],
    pole_texture: int,
) -> tuple[CameraTruth, Mesh]:
    """Sample a camera pose and intrinsics that see enough background and >= min marker
    pairs (with headroom), plus its pole mesh. Cameras stand >= 5 m apart and no pole
    blocks another camera."""
    pole_t = pole_texture
    for _ in range(400):
        cand = _camera_candidate(site, cfg, rng)
        if cand is None:
            continue
        c, heading, tilt, roll = cand
        if any(np.linalg.norm(c[:2] - o.centre[:2]) < 5.0 for o in others):
            continue
        intr = sample_intrinsics(cfg, rng)
        R = world_from_cam_rotation(heading, tilt, roll)
        if _frame_unusable(static, intr, R, c):
            continue
        idx, uv = visible_marker_points(static, intr, R, c, site.marker_points)
        pairs = choose_marker_pairs(site.marker_points[idx], uv, rng, cfg.max_marker_pairs)
        # Leave headroom: moving objects will hide some points in the final frame.
        if len(pairs) < cfg.min_marker_pairs + 2:
            continue
        if off_axis_pairs(pairs) < MIN_OFF_AXIS_PAIRS + 1:
            continue  # pairs (nearly) along one line: a view without markings across
        # The camera's pole stands just behind it; it must not block another camera's view.
        # Built in the site frame (z up from the road), which a sloped site tilts.
        fwd = site.enu_from_site.T @ R[:, 2]
        fwd[2] = 0.0
        fwd /= max(float(np.linalg.norm(fwd)), 1e-9)
        c_site = site.enu_from_site.T @ c
        pc = c_site - 0.35 * fwd
        pole = box(
            pc[0] - 0.1,
            pc[1] - 0.1,
            KERB_M,
            pc[0] + 0.1,
            pc[1] + 0.1,
            c_site[2] + 0.1,
            pole_t,
            "pole",
        ).transformed(site.enu_from_site, np.zeros(3))
        if others and any(_sees(Renderer([pole], static.textures), o) > 0.0 for o in others):
            continue
        light = sample_lighting(rng, cfg.lighting_gap, cfg.shadows)
        return CameraTruth(camera_id, intr, R, c, light, _random_date(rng)), pole
    raise RuntimeError(
        f"could not place camera {camera_id} at site {site.site_id} with "
        f">= {cfg.min_marker_pairs} visible marker pairs"
    )


def _camera_frame_job(
    site: Site,
    cfg: SynthConfig,
    rng: np.random.Generator,
    cam: CameraTruth,
) -> tuple[RenderJob, list[dict[str, Any]]]:
    """A camera frame's render job with its own moving objects, and its marker pairs
    (checked against those objects). Draws from ``rng`` in the order of the serial renderer:
    moving objects, sky, pairs (retried with fewer objects), then the frame's sensor noise."""
    scale = 1.0
    for _attempt in range(6):
        dyn = dynamic_objects(site, cfg, rng, keep_clear=[cam.centre], scale=scale)
        sky = sky_texture(rng, 512, cam.lighting.cloudiness)
        rend = _site_renderer(site, dyn.meshes, dyn.textures, sky)
        idx, uv = visible_marker_points(
            rend, cam.intrinsics, cam.R_world_from_cam, cam.centre, site.marker_points
        )
        pairs = choose_marker_pairs(site.marker_points[idx], uv, rng, cfg.max_marker_pairs)
        if len(pairs) >= cfg.min_marker_pairs and off_axis_pairs(pairs) >= MIN_OFF_AXIS_PAIRS:
            break
        scale *= 0.5
    else:
        raise RuntimeError(
            f"camera {cam.camera_id}: fewer than {cfg.min_marker_pairs} marker pairs visible, "
            f"or fewer than {MIN_OFF_AXIS_PAIRS} across the main pair direction"
        )
    intr = cam.intrinsics
    job = RenderJob(
        cam.centre,
        cam.R_world_from_cam,
        cam.lighting,
        intrinsics=intr,
        extra_meshes=tuple(dyn.meshes),
        extra_textures=tuple(dyn.textures),
        sky=sky,
        supersample_edges=cfg.supersample_edges,
        noise_rng=skip_noise(rng, (intr.height, intr.width, 3), cfg.camera_noise_sigma),
        noise_sigma=cfg.camera_noise_sigma,
    )
    return job, pairs


def _site_jobs(
    site: Site,
    cfg: SynthConfig,
    rng: np.random.Generator,
    frame: EnuFrame,
    sky: NDArray[np.float32],
    cams: list[CameraTruth],
    out: Path,
    csv_rows: list[dict[str, Any]],
    gt_panos: list[dict[str, Any]],
    gt_photos: list[dict[str, Any]],
    gt_cameras: list[dict[str, Any]],
    catalog_rows: list[dict[str, Any]],
    previews: list[dict[str, Any]] | None,
    finishers: list[Callable[[RenderResult], None]],
) -> Iterator[RenderJob]:
    """The render jobs of one site in serial order: panoramas, street photos, camera frames.

    Everything random is drawn here, in the order the images would be made one after
    another, and the records (CSV rows, ground truth, catalog rows) are appended as each
    job is made; for job k, ``finishers[k]`` writes its image. The pool consumes this lazily
    a few jobs ahead, so preparing the next job overlaps rendering."""
    site_id = site.site_id
    images = out / IMAGERY_DIR / "images"
    # Panoramas, in capture runs.
    panos = _panorama_poses(site, cfg, rng)
    run_light = {
        r: sample_lighting(rng, cfg.lighting_gap, cfg.shadows)
        for r in {p["capture_run"] for p in panos}
    }
    run_date = {r: _random_date(rng) for r in run_light}
    run_bias = {r: _gps_bias(cfg, rng) for r in run_light}
    for k, p in enumerate(panos):
        r = p["capture_run"]
        dyn = dynamic_objects(
            site, cfg, rng, keep_clear=[p["position"]] + [c.centre for c in cams], scale=1.0
        )
        pitch = roll = 0.0
        if cfg.pano_tilt_sigma_deg > 0.0:
            # Drawn only when asked for, so that level worlds keep their random stream.
            pitch, roll = (float(v) for v in rng.normal(0.0, cfg.pano_tilt_sigma_deg, 2))
        job = RenderJob(
            p["position"],
            world_from_pano_rotation(p["heading_deg"], pitch, roll),
            run_light[r],
            width=cfg.pano_width,
            extra_meshes=tuple(dyn.meshes),
            extra_textures=tuple(dyn.textures),
            sky=sky_texture(rng, 512, run_light[r].cloudiness),
            supersample_edges=cfg.supersample_edges,
            # Keyword arguments evaluate in order: the noise draws follow the sky's.
            noise_rng=skip_noise(rng, (cfg.pano_width // 2, cfg.pano_width, 3), _PANO_NOISE),
            noise_sigma=_PANO_NOISE,
        )
        name = f"{site_id}_r{r}_p{k:03d}.jpg"
        when = run_date[r] + timedelta(seconds=4.0 * k)
        true_llh = frame.wgs84_from_enu(p["position"])[0]
        err = run_bias[r] + _gps_jitter(cfg, rng)
        rep_llh = frame.wgs84_from_enu(p["position"] + err)[0]
        rep_heading = float((p["heading_deg"] + rng.normal(0, cfg.heading_sigma_deg)) % 360)
        csv_rows.append(
            {
                "name": name,
                "lat": f"{rep_llh[0]:.8f}",
                "lon": f"{rep_llh[1]:.8f}",
                "alt": f"{rep_llh[2]:.3f}",
                "camera_type": "spherical",
                "heading_deg": f"{rep_heading:.3f}",
                "pitch_deg": "0.0",
                "roll_deg": "0.0",
                "fx": "",
                "fy": "",
                "cx": "",
                "cy": "",
                "captured_at": when.isoformat(),
            }
        )
        gt_panos.append(
            {
                "name": name,
                "position_enu": [float(v) for v in p["position"]],
                "heading_deg": float(p["heading_deg"]),
                # True orientation; images.csv reports the panorama level.
                "pitch_deg": pitch,
                "roll_deg": roll,
                "captured_at": when.isoformat(),
                "capture_run": int(r),
                "lat": float(true_llh[0]),
                "lon": float(true_llh[1]),
                "alt": float(true_llh[2]),
                "reported": {
                    "lat": float(rep_llh[0]),
                    "lon": float(rep_llh[1]),
                    "alt": float(rep_llh[2]),
                    "heading_deg": rep_heading,
                },
            }
        )
        finishers.append(
            functools.partial(
                _finish_panorama,
                images / name,
                cfg.pano_jpeg_quality,
                previews if k < 2 else None,
                site_id,
            )
        )
        yield job
    # Optional smartphone-like perspective photos from the sidewalks, EXIF-tagged.
    for k in range(cfg.n_street_photos):
        rec, truth, job = _street_photo(site, cfg, rng, frame, sky, f"{site_id}_photo{k:03d}.jpg")
        csv_rows.append(rec)
        gt_photos.append(truth)
        finishers.append(functools.partial(_finish_photo, images / rec["name"], truth, rec))
        yield job
    # Camera frames, each with its own moving objects and lighting.
    for cam in cams:
        job, cam.marker_pairs = _camera_frame_job(site, cfg, rng, cam)
        q = int(rng.integers(cfg.camera_jpeg_quality[0], cfg.camera_jpeg_quality[1] + 1))
        gt_cameras.append(_camera_truth_json(cam, site_id, frame, site.enu_from_site[:, 2]))
        catalog_rows.append(_catalog_row(cam, site_id, frame, cfg, rng))
        finishers.append(
            functools.partial(
                _finish_camera,
                out / CAMERAS_DIR / f"{cam.camera_id}.jpg",
                q,
                previews,
                site_id,
                cam.marker_pairs,
            )
        )
        yield job


def _finish_panorama(
    path: Path, quality: int, previews: list[dict[str, Any]] | None, site_id: str, res: RenderResult
) -> None:
    _write_jpeg(path, res.image, quality)
    if previews is not None:
        previews.append({"kind": "pano", "site": site_id, "image": res.image})


def _finish_photo(
    path: Path, truth: dict[str, Any], rec: dict[str, Any], res: RenderResult
) -> None:
    _write_photo(path, res.image, truth, rec)


def _finish_camera(
    path: Path,
    quality: int,
    previews: list[dict[str, Any]] | None,
    site_id: str,
    pairs: list[dict[str, Any]],
    res: RenderResult,
) -> None:
    _write_jpeg(path, res.image, quality)
    if previews is not None:
        previews.append({"kind": "camera", "site": site_id, "image": res.image, "pairs": pairs})


def _camera_truth_json(
    cam: CameraTruth, site_id: str, frame: EnuFrame, road_normal: F64
) -> dict[str, Any]:
    """``road_normal`` (3,): the site's road plane normal in ENU (the plane passes through
    the ENU origin)."""
    R_cam_from_enu = cam.R_world_from_cam.T
    t_cam_from_enu = -R_cam_from_enu @ cam.centre
    R_ecef, t_ecef = frame.cam_from_ecef(R_cam_from_enu, t_cam_from_enu)
    x, y, z, w = Rotation.from_matrix(R_ecef).as_quat()
    llh = frame.wgs84_from_enu(cam.centre)[0]
    heading, tilt, roll = heading_tilt_roll_from_world_from_cam(cam.R_world_from_cam)
    return {
        "camera_id": cam.camera_id,
        "site_id": site_id,
        "image": f"{CAMERAS_DIR}/{cam.camera_id}.jpg",
        "intrinsics": {
            k: (int(v) if k in ("width", "height") else float(v))
            for k, v in cam.intrinsics.to_dict().items()
        },
        "cam_from_enu": {"R": R_cam_from_enu.tolist(), "t": t_cam_from_enu.tolist()},
        "cam_from_ecef": {
            "qvec_wxyz": [float(w), float(x), float(y), float(z)],
            "t": t_ecef.tolist(),
        },
        "lat": float(llh[0]),
        "lon": float(llh[1]),
        "alt": float(llh[2]),
        "heading_deg": heading,
        "tilt_deg": tilt,
        "roll_deg": roll,
        "height_above_road_m": float(np.dot(road_normal, cam.centre)),
        "captured_at": cam.captured_at.isoformat(),
        "marker_pairs": cam.marker_pairs,
    }


def _catalog_row(
    cam: CameraTruth, site_id: str, frame: EnuFrame, cfg: SynthConfig, rng: np.random.Generator
) -> dict[str, Any]:
    # Catalog positions are approximate (as in real open-data camera lists).
    off = np.array(
        [
            rng.normal(0, cfg.catalog_position_sigma_m),
            rng.normal(0, cfg.catalog_position_sigma_m),
            0.0,
        ]
    )
    llh = frame.wgs84_from_enu((cam.centre + off)[None])[0]
    heading, _, _ = heading_tilt_roll_from_world_from_cam(cam.R_world_from_cam)
    hint = float(round((heading + rng.normal(0, 8.0)) % 360, 1))
    return {
        "camera_id": cam.camera_id,
        "lat": float(llh[0]),
        "lon": float(llh[1]),
        "image_uri": f"{CAMERAS_DIR}/{cam.camera_id}.jpg",
        "name": f"Synthetic {cam.camera_id}",
        "heading_deg": hint,
        "radius_m": 40.0,
        "providers": ["synthetic"],
        "enabled": True,
        "tags": {"site_id": site_id, "preset": cfg.preset, "synthetic": "true"},
        "imagery_uri": IMAGERY_DIR,
    }


# --- perspective street photos ---------------------------------------------------------


def _street_photo(
    site: Site,
    cfg: SynthConfig,
    rng: np.random.Generator,
    frame: EnuFrame,
    sky: NDArray[np.float32],
    name: str,
) -> tuple[dict[str, Any], dict[str, Any], RenderJob]:
    """A handheld photo from a sidewalk: its images.csv row (noisy phone GPS and compass),
    its ground truth and its render job."""
    for _ in range(200):
        cand = _camera_candidate(site, cfg.with_(camera_height_m=(1.45, 1.75)), rng)
        if cand is None:
            continue
        c, _, _, _ = cand
        # Along the street (either way) or across it toward the facades opposite.
        road_dir = float(np.degrees(np.arctan2(site.enu_from_site[0, 0], site.enu_from_site[1, 0])))
        heading = (
            road_dir + float(rng.choice([0.0, 90.0, 180.0, 270.0])) + float(rng.normal(0, 20))
        ) % 360
        tilt = float(rng.uniform(-8.0, 4.0))
        roll = float(rng.normal(0, 1.5))
        intr = CameraIntrinsics.from_fov(*cfg.photo_size, float(rng.uniform(60.0, 72.0)))
        R = world_from_cam_rotation(heading, tilt, roll)
        static = _site_renderer(site, [], [], sky)
        gu, gv = np.meshgrid(
            np.linspace(0.1, 0.9, 8) * intr.width, np.linspace(0.1, 0.9, 6) * intr.height
        )
        rays = intr.ray_from_pixel(np.stack([gu.ravel(), gv.ravel()], 1)) @ R.T
        h = static.cast(c, rays)
        if float(np.mean(h.t < 3.0)) < 0.1:
            break
    else:
        raise RuntimeError(f"could not place street photo {name} at site {site.site_id}")
    light = sample_lighting(rng, cfg.lighting_gap, cfg.shadows)
    dyn = dynamic_objects(site, cfg, rng, keep_clear=[c])
    job = RenderJob(
        c,
        R,
        light,
        intrinsics=intr,
        extra_meshes=tuple(dyn.meshes),
        extra_textures=tuple(dyn.textures),
        sky=sky_texture(rng, 512, light.cloudiness),
        supersample_edges=cfg.supersample_edges,
        noise_rng=skip_noise(rng, (intr.height, intr.width, 3), cfg.camera_noise_sigma),
        noise_sigma=cfg.camera_noise_sigma,
    )
    when = _random_date(rng)
    true_llh = frame.wgs84_from_enu(c)[0]
    err = np.array([rng.normal(0, 3.0), rng.normal(0, 3.0), rng.normal(0, 6.0)])  # phone GPS
    rep = frame.wgs84_from_enu(c + err)[0]
    rep_heading = float((heading + rng.normal(0, 10.0)) % 360)  # phone compass
    rec = {
        "name": name,
        "lat": f"{rep[0]:.8f}",
        "lon": f"{rep[1]:.8f}",
        "alt": f"{rep[2]:.3f}",
        "camera_type": "perspective",
        "heading_deg": f"{rep_heading:.2f}",
        "pitch_deg": "",
        "roll_deg": "",
        "fx": "",
        "fy": "",
        "cx": "",
        "cy": "",
        "captured_at": when.isoformat(),
    }
    R_cam_from_enu = R.T
    truth = {
        "name": name,
        "position_enu": [float(v) for v in c],
        "heading_deg": heading,
        "tilt_deg": tilt,
        "roll_deg": roll,
        "captured_at": when.isoformat(),
        "intrinsics": intr.to_dict(),
        "cam_from_enu": {"R": R_cam_from_enu.tolist(), "t": (-R_cam_from_enu @ c).tolist()},
        "lat": float(true_llh[0]),
        "lon": float(true_llh[1]),
        "alt": float(true_llh[2]),
        "reported": {
            "lat": float(rep[0]),
            "lon": float(rep[1]),
            "alt": float(rep[2]),
            "heading_deg": rep_heading,
        },
    }
    return rec, truth, job


def _rational(x: float, den: int = 1000) -> tuple[int, int]:
    return (int(round(abs(x) * den)), den)


def _dms(deg: float) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    a = abs(deg)
    d = int(a)
    m = int((a - d) * 60)
    sec = (a - d - m / 60) * 3600
    return ((d, 1), (m, 1), (int(round(sec * 10000)), 10000))


def _write_photo(
    path: Path, rgb: NDArray[np.uint8], truth: dict[str, Any], rec: dict[str, Any]
) -> None:
    """JPEG with EXIF as a phone writes it: GPS (reported), compass, time, focal length."""
    import piexif

    _write_jpeg(path, rgb, 90)
    lat, lon, alt = float(rec["lat"]), float(rec["lon"]), float(rec["alt"])
    intr = truth["intrinsics"]
    f35 = intr["fx"] * 36.0 / max(intr["width"], intr["height"])
    when = datetime.fromisoformat(truth["captured_at"])
    exif = {
        "0th": {piexif.ImageIFD.Make: b"planetcal", piexif.ImageIFD.Model: b"synthetic phone"},
        "Exif": {
            piexif.ExifIFD.DateTimeOriginal: when.strftime("%Y:%m:%d %H:%M:%S").encode(),
            piexif.ExifIFD.FocalLengthIn35mmFilm: int(round(f35)),
            piexif.ExifIFD.FocalLength: _rational(f35 * 4.25 / 26.0),
            piexif.ExifIFD.PixelXDimension: int(intr["width"]),
            piexif.ExifIFD.PixelYDimension: int(intr["height"]),
        },
        "GPS": {
            piexif.GPSIFD.GPSLatitudeRef: b"N" if lat >= 0 else b"S",
            piexif.GPSIFD.GPSLatitude: _dms(lat),
            piexif.GPSIFD.GPSLongitudeRef: b"E" if lon >= 0 else b"W",
            piexif.GPSIFD.GPSLongitude: _dms(lon),
            piexif.GPSIFD.GPSAltitudeRef: 0 if alt >= 0 else 1,
            piexif.GPSIFD.GPSAltitude: _rational(alt, 100),
            piexif.GPSIFD.GPSImgDirectionRef: b"T",
            piexif.GPSIFD.GPSImgDirection: _rational(float(rec["heading_deg"]), 100),
        },
    }
    piexif.insert(piexif.dump(exif), str(path))
