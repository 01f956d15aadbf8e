"""Renderer speed: one synthetic site, 10 panoramas at 4096 x 2048 and 4 traffic cameras
(issue 3, item 8: target under 60 s on a 2-core CPU).

Times the site build (geometry + procedural textures) once, then renders the same jobs
(the same moving objects, lighting and noise) once per worker setting, side by side in one
run: serial in-process (``1``) and the default process pool (``0``), by default. For each
setting it records wall-clock seconds (worker start-up included), CPU seconds of this
process and its workers, and the 1-minute load average before and after, since on a shared
machine wall time alone overstates the renderer's cost when others compete for the cores.
It also checks that every setting gives the same image bytes.

    .venv/bin/python -m benchmarks.render_speed [--panoramas 10] [--width 4096] [--cameras 4]
        [--workers 1,0] [--out benchmarks/results]

Writes ``render_speed.json`` and ``.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    bench_command,
    code_version,
    load_note,
    machine_info,
    markdown_table,
    write_result,
)
from planetcal.tasks.geo import world_from_cam_rotation, world_from_pano_rotation
from planetcal.tasks.simulate import preset_config
from planetcal.tasks.simulate.cameras import sample_intrinsics
from planetcal.tasks.simulate.captures import sample_lighting
from planetcal.tasks.simulate.parallel import RenderJob, RenderPool, resolve_workers
from planetcal.tasks.simulate.scene import Site, build_site, dynamic_objects
from planetcal.tasks.simulate.sensor import skip_noise
from planetcal.tasks.simulate.textures import sky_texture

CAMERA_SIZE = (1920, 1080)


def _children_cpu_s() -> float:
    """User + system CPU seconds of this process's finished (waited-for) children."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _jobs(
    site: Site, n_panoramas: int, width: int, n_cameras: int, rng: np.random.Generator
) -> list[RenderJob]:
    """The benchmark's render jobs, with the random draws in the order of a serial render
    loop, so every worker setting renders the same scenes to the same images."""
    cfg = preset_config("standard", seed=0)
    light = sample_lighting(rng, cfg.lighting_gap, cfg.shadows)
    sky = sky_texture(rng, 512, light.cloudiness)
    jobs = []
    for k in range(n_panoramas):
        dyn = dynamic_objects(site, cfg, rng)
        pos = site.to_enu(np.array([[-20.0 + 5.0 * k, -2.0, 2.5]]))[0]
        jobs.append(
            RenderJob(
                pos,
                world_from_pano_rotation(30.0 + k),
                light,
                width=width,
                extra_meshes=tuple(dyn.meshes),
                extra_textures=tuple(dyn.textures),
                sky=sky,
                noise_rng=skip_noise(rng, (width // 2, width, 3), 1.0),
                noise_sigma=1.0,
            )
        )
    for k in range(n_cameras):
        intr = sample_intrinsics(cfg.with_(camera_sizes=(CAMERA_SIZE,)), rng)
        dyn = dynamic_objects(site, cfg, rng)
        ang = np.radians(45.0 + 90.0 * k)
        c_enu = site.to_enu(np.array([[18.0 * np.cos(ang), 18.0 * np.sin(ang), 8.0]]))[0]
        heading = float(np.degrees(np.arctan2(-c_enu[0], -c_enu[1])) % 360)
        jobs.append(
            RenderJob(
                c_enu,
                world_from_cam_rotation(heading, 25.0, 0.0),
                light,
                intrinsics=intr,
                extra_meshes=tuple(dyn.meshes),
                extra_textures=tuple(dyn.textures),
                sky=sky,
                noise_rng=skip_noise(rng, (intr.height, intr.width, 3), 3.0),
                noise_sigma=3.0,
            )
        )
    return jobs


def _render(site: Site, jobs: list[RenderJob], workers: int, n_panoramas: int) -> dict[str, Any]:
    """Render ``jobs`` with ``workers`` processes (0 = default); times and image digests."""
    load_before = os.getloadavg()
    t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu_s()
    digest = hashlib.sha256()
    render_s = []
    first_s = None
    with RenderPool(workers or None) as pool:
        n_proc = pool.workers
        pool.set_scene(site.meshes, site.textures)
        for res in pool.map(jobs):
            if first_s is None:
                first_s = time.perf_counter() - t0
            digest.update(res.image.tobytes())
            render_s.append(res.render_s)
    wall = time.perf_counter() - t0
    cpu = (time.process_time() - c0) + (_children_cpu_s() - k0)
    load_after = os.getloadavg()
    return {
        "workers_requested": workers,
        "processes": n_proc,
        "wall_s": wall,
        "cpu_s": cpu,
        "first_image_wall_s": first_s,
        "load_1min_before": load_before[0],
        "load_1min_after": load_after[0],
        "pano_render_s_each": render_s[:n_panoramas],
        "camera_render_s_each": render_s[n_panoramas:],
        "images_sha256": digest.hexdigest(),
    }


def run(
    n_panoramas: int = 10,
    width: int = 4096,
    n_cameras: int = 4,
    seed: int = 0,
    workers: tuple[int, ...] = (1, 0),
) -> dict[str, Any]:
    cfg = preset_config("standard", seed=seed)
    rng = np.random.default_rng(seed)
    load_before = os.getloadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    site = build_site("bench", "intersection", cfg, rng)
    build_wall, build_cpu = time.perf_counter() - t0, time.process_time() - c0
    jobs = _jobs(site, n_panoramas, width, n_cameras, rng)
    settings = [_render(site, jobs, w, n_panoramas) for w in workers]
    load_after = os.getloadavg()
    return {
        "machine": machine_info(),
        "load_note": load_note(load_before, load_after, os.cpu_count()),
        "n_panoramas": n_panoramas,
        "pano_width": width,
        "n_cameras": n_cameras,
        "camera_size": list(CAMERA_SIZE),
        "default_workers": resolve_workers(None),
        "site_build_wall_s": build_wall,
        "site_build_cpu_s": build_cpu,
        "settings": settings,
        "identical_images": len({s["images_sha256"] for s in settings}) == 1,
        "target_s": 60.0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panoramas", type=int, default=10)
    ap.add_argument("--width", type=int, default=4096)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--workers",
        default="1,0",
        help="comma-separated worker counts to time side by side (0 = the default count)",
    )
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    a = ap.parse_args(argv)
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    workers = tuple(int(w) for w in a.workers.split(","))
    res = run(a.panoramas, a.width, a.cameras, a.seed, workers)
    rows: list[list[Any]] = [
        ["site build (geometry + textures)", "–", res["site_build_wall_s"], res["site_build_cpu_s"]]
        + ["–", "–"],
    ]
    for s in res["settings"]:
        label = "serial, in-process" if s["processes"] == 1 else f"{s['processes']} processes"
        rows.append(
            [
                f"render {a.panoramas} panoramas {a.width}x{a.width // 2} + {a.cameras} cameras"
                f" {CAMERA_SIZE[0]}x{CAMERA_SIZE[1]}",
                label,
                s["wall_s"],
                s["cpu_s"],
                s["load_1min_before"],
                s["load_1min_after"],
            ]
        )
    md = (
        "# Synthetic world render speed\n\n"
        + markdown_table(
            ["step", "setting", "wall s", "CPU s (all processes)", "load before", "load after"],
            rows,
        )
        + f"\n\nTarget: rendering under {res['target_s']:.0f} s wall. Wall time includes "
        "starting the worker processes; CPU time adds up this process and its workers. "
        f"Same image bytes in every setting: {'yes' if res['identical_images'] else 'NO'}. "
        f"Load is the 1-minute load average; {res['load_note']}.\n"
        f"Machine: {res['machine']['cpu_count']} CPUs, {res['machine']['platform']}.\n"
    )
    write_result(
        a.out, "render_speed", res, md, config=preset_config("standard", seed=a.seed),
        command=bench_command("render_speed", argv),
    )  # fmt: skip
    sys.stdout.write(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
