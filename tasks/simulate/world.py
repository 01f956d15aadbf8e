"""Generate a synthetic world: sites, street-level panoramas, traffic-camera frames and
their ground truth, written in the product's formats (docs/formats.md, "Synthetic world"; the
files are listed in :mod:`.output`).

The world is drawn from seeded streams (one for the world, one per site), each in the
serial order its images would be made: the site (:mod:`.scene`), its cameras
(:mod:`.cameras`), then each image's own content, panoramas in capture runs
(:mod:`.captures`), street photos (:mod:`.photos`) and camera frames with their marker
pairs (:mod:`.markers`); a pool renders the images (:mod:`.parallel`), so the bytes do not
depend on how many processes render them.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.config import config_hash
from planetcal.tasks.geo import EnuFrame, world_from_pano_rotation
from planetcal.tasks.log import get_logger
from planetcal.tasks.simulate.cameras import (
    CameraTruth,
    camera_frame_job,
    camera_truth_json,
    catalog_row,
    place_camera,
    site_renderer,
)
from planetcal.tasks.simulate.captures import (
    gps_bias,
    gps_jitter,
    panorama_poses,
    random_date,
    sample_lighting,
)
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.output import (
    CAMERAS_DIR,
    IMAGERY_DIR,
    OutputExistsError,
    capture_height_columns,
    prepare_out,
    write_jpeg,
    write_records,
)
from planetcal.tasks.simulate.parallel import WORKERS_ENV, RenderJob, RenderPool, RenderResult
from planetcal.tasks.simulate.photos import street_photo, write_photo
from planetcal.tasks.simulate.scene import Site, build_site, dynamic_objects
from planetcal.tasks.simulate.sensor import skip_noise
from planetcal.tasks.simulate.textures import painted_metal, sky_texture

__all__ = ["CITIES", "OutputExistsError", "WorldSummary", "generate_world", "world_layout"]

log = get_logger(__name__)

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

# Sensor noise of the panoramas (8-bit units): a little, as from a good camera.
_PANO_NOISE = 1.0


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


def _cam_counts(cfg: SynthConfig, rng: np.random.Generator) -> list[int]:
    """Cameras per site: ``cameras_total`` spread over the sites (each within ``n_cameras``
    while it can be), or a draw from ``n_cameras`` per site."""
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
    it (:mod:`planetcal.tasks.simulate.parallel`).
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    prepare_out(out, overwrite)  # refuse a folder in use before starting any worker
    from planetcal.tasks.settings import env_value

    if workers is None and not env_value(WORKERS_ENV) and _pixels(cfg) < _PARALLEL_MIN_PX:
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
        prepare_out(out, overwrite)  # again: someone may have written there meanwhile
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


def world_layout(cfg: SynthConfig, out_dir: str | os.PathLike[str]) -> WorldSummary:
    """Draw the world of ``cfg`` and write its tables (images.csv, cameras.parquet,
    ground_truth.json, manifest.json) into the new folder ``out_dir`` without rendering a
    pixel: the same records :func:`generate_world` writes, for checks of the layout and
    metadata (the provider cannot read it: the images are missing)."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    prepare_out(out, False)
    summary = _generate(cfg, out, False, None)
    return dataclasses.replace(summary, total_s=time.perf_counter() - t0)


def _generate(cfg: SynthConfig, out: Path, preview: bool, pool: RenderPool | None) -> WorldSummary:
    """Draw and write the world into ``out``; with ``pool`` None, draw it and write its
    tables only."""
    rng = np.random.default_rng(cfg.seed)
    (out / IMAGERY_DIR / "images").mkdir(parents=True, exist_ok=True)
    (out / CAMERAS_DIR).mkdir(exist_ok=True)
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
            static = site_renderer(site, [], [], sky)  # with the poles placed so far
            cam, pole = place_camera(
                site, cfg, srng, static, f"{site_id}-cam{ci:02d}", cams, pole_t
            )
            cams.append(cam)
            site.meshes.append(pole)
        # Every image of the site renders against this static scene (poles included) plus
        # its own moving objects. Jobs are prepared here in the serial order of the random
        # draws and rendered by the pool; finishers[k] writes image k once it is back.
        if pool is not None:
            pool.set_scene(site.meshes, site.textures)
        site_gt_panos: list[dict[str, Any]] = []
        site_gt_photos: list[dict[str, Any]] = []
        site_gt_runs: list[dict[str, Any]] = []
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
            site_gt_runs,
        )
        if pool is None:
            for _ in jobs:  # draw everything, render nothing
                pass
        else:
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
                "capture_runs": site_gt_runs,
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
    write_records(out, cfg, csv_rows, catalog_rows, gt_sites, gt_cameras)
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
    gt_runs: list[dict[str, Any]],
) -> Iterator[RenderJob]:
    """The render jobs of one site in serial order: panoramas, street photos, camera frames.

    Everything random is drawn here, in the order the images would be made one after
    another, and the records (CSV rows, ground truth, catalog rows) are appended as each
    job is made; for job k, ``finishers[k]`` writes its image. The pool consumes this lazily
    a few jobs ahead, so preparing the next job overlaps rendering. ``gt_runs`` receives
    each capture run's truth (height, GPS sigmas and bias)."""
    site_id = site.site_id
    images = out / IMAGERY_DIR / "images"
    # Panoramas, in capture runs.
    panos = panorama_poses(site, cfg, rng)
    run_light = {
        r: sample_lighting(rng, cfg.lighting_gap, cfg.shadows)
        for r in {p["capture_run"] for p in panos}
    }
    run_date = {r: random_date(rng) for r in run_light}
    run_bias = {r: gps_bias(cfg, rng, r) for r in run_light}
    for r in sorted(run_bias):
        sigma_h, sigma_v = cfg.run_gps_sigma_m(r)
        gt_runs.append(
            {
                "capture_run": int(r),
                "capture_height_m": cfg.run_height_m(r),
                "gps_sigma_h_m": sigma_h,
                "gps_sigma_v_m": sigma_v,
                "gps_bias_enu_m": [float(v) for v in run_bias[r]],
            }
        )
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
        err = run_bias[r] + gps_jitter(cfg, rng, r)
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
                **capture_height_columns(cfg, p["height_m"]),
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
                # Height of the panorama's centre above the road, along the road's normal.
                "capture_height_m": float(p["height_m"]),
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
        rec, truth, job = street_photo(site, cfg, rng, frame, sky, f"{site_id}_photo{k:03d}.jpg")
        csv_rows.append(rec)
        gt_photos.append(truth)
        finishers.append(functools.partial(_finish_photo, images / rec["name"], truth, rec))
        yield job
    # Camera frames, each with its own moving objects and lighting.
    for cam in cams:
        job, cam.marker_pairs = camera_frame_job(site, cfg, rng, cam)
        q = int(rng.integers(cfg.camera_jpeg_quality[0], cfg.camera_jpeg_quality[1] + 1))
        gt_cameras.append(camera_truth_json(cam, site_id, frame, site.enu_from_site[:, 2]))
        catalog_rows.append(catalog_row(cam, site_id, frame, cfg, rng))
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
    write_jpeg(path, res.image, quality)
    if previews is not None:
        previews.append({"kind": "pano", "site": site_id, "image": res.image})


def _finish_photo(
    path: Path, truth: dict[str, Any], rec: dict[str, Any], res: RenderResult
) -> None:
    write_photo(path, res.image, truth, rec)


def _finish_camera(
    path: Path,
    quality: int,
    previews: list[dict[str, Any]] | None,
    site_id: str,
    pairs: list[dict[str, Any]],
    res: RenderResult,
) -> None:
    write_jpeg(path, res.image, quality)
    if previews is not None:
        previews.append({"kind": "camera", "site": site_id, "image": res.image, "pairs": pairs})
