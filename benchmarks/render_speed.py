"""Renderer speed: one synthetic site, 10 panoramas at 4096 x 2048 and 4 traffic cameras
(issue 3, item 8: target under 60 s on the 2-core dev box).

Times the site build (geometry + procedural textures) and the rendering separately, in
wall-clock and process CPU seconds, and notes the machine load (the dev box is shared, so
wall time alone overstates the renderer's cost when others compete for the cores).

    .venv/bin/python -m benchmarks.render_speed [--panoramas 10] [--width 4096] [--cameras 4]

Writes benchmarks/results/render_speed.json and .md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    load_note,
    machine_info,
    markdown_table,
    write_json,
    write_markdown,
)
from tasks.geo import world_from_cam_rotation, world_from_pano_rotation
from tasks.simulate import preset_config
from tasks.simulate.render import Renderer, render_camera, render_panorama, to_srgb8
from tasks.simulate.scene import build_site, dynamic_objects
from tasks.simulate.textures import sky_texture
from tasks.simulate.world import sample_intrinsics, sample_lighting


def run(
    n_panoramas: int = 10, width: int = 4096, n_cameras: int = 4, seed: int = 0
) -> dict[str, Any]:
    cfg = preset_config("standard", seed=seed)
    rng = np.random.default_rng(seed)
    load_before = os.getloadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    site = build_site("bench", "intersection", cfg, rng)
    build_wall, build_cpu = time.perf_counter() - t0, time.process_time() - c0
    pano_wall, pano_cpu, cam_wall, cam_cpu = [], [], [], []
    light = sample_lighting(rng, cfg.lighting_gap, cfg.shadows)
    sky = sky_texture(rng, 512, light.cloudiness)
    for k in range(n_panoramas):
        dyn = dynamic_objects(site, cfg, rng)
        rend = Renderer(site.meshes + dyn.meshes, site.textures + dyn.textures, sky=sky)
        pos = site.to_enu(np.array([[-20.0 + 5.0 * k, -2.0, 2.5]]))[0]
        t, c = time.perf_counter(), time.process_time()
        img = render_panorama(rend, pos, world_from_pano_rotation(30.0 + k), width, light)
        to_srgb8(img, light, rng, 1.0)
        pano_wall.append(time.perf_counter() - t)
        pano_cpu.append(time.process_time() - c)
    for k in range(n_cameras):
        intr = sample_intrinsics(cfg.with_(camera_sizes=((1920, 1080),)), rng)
        dyn = dynamic_objects(site, cfg, rng)
        rend = Renderer(site.meshes + dyn.meshes, site.textures + dyn.textures, sky=sky)
        ang = np.radians(45.0 + 90.0 * k)
        c_enu = site.to_enu(np.array([[18.0 * np.cos(ang), 18.0 * np.sin(ang), 8.0]]))[0]
        heading = float(np.degrees(np.arctan2(-c_enu[0], -c_enu[1])) % 360)
        R = world_from_cam_rotation(heading, 25.0, 0.0)
        t, c = time.perf_counter(), time.process_time()
        img = render_camera(rend, intr, R, c_enu, light)
        to_srgb8(img, light, rng, 3.0)
        cam_wall.append(time.perf_counter() - t)
        cam_cpu.append(time.process_time() - c)
    load_after = os.getloadavg()
    render_wall = sum(pano_wall) + sum(cam_wall)
    render_cpu = sum(pano_cpu) + sum(cam_cpu)
    info = machine_info()
    return {
        "machine": info,
        "load_note": load_note(load_before, load_after, os.cpu_count()),
        "n_panoramas": n_panoramas,
        "pano_width": width,
        "n_cameras": n_cameras,
        "camera_size": [1920, 1080],
        "site_build_wall_s": build_wall,
        "site_build_cpu_s": build_cpu,
        "render_wall_s": render_wall,
        "render_cpu_s": render_cpu,
        "total_wall_s": build_wall + render_wall,
        "pano_wall_s_each": pano_wall,
        "camera_wall_s_each": cam_wall,
        "target_s": 60.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panoramas", type=int, default=10)
    ap.add_argument("--width", type=int, default=4096)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    res = run(a.panoramas, a.width, a.cameras, a.seed)
    write_json(RESULTS_DIR / "render_speed.json", res)
    rows = [
        ["site build (geometry + textures)", res["site_build_wall_s"], res["site_build_cpu_s"]],
        [f"{a.panoramas} panoramas {a.width}x{a.width // 2}", sum(res["pano_wall_s_each"]), None],
        [f"{a.cameras} cameras 1920x1080", sum(res["camera_wall_s_each"]), None],
        ["rendering total", res["render_wall_s"], res["render_cpu_s"]],
        ["build + rendering", res["total_wall_s"], None],
    ]
    md = (
        "# Synthetic world render speed\n\n"
        + markdown_table(["step", "wall s", "CPU s (process)"], rows)
        + f"\n\nTarget: rendering under {res['target_s']:.0f} s. {res['load_note']}.\n"
        + f"Machine: {res['machine']['cpu_count']} CPUs, {res['machine']['platform']}.\n"
    )
    write_markdown(RESULTS_DIR / "render_speed.md", md)
    sys.stdout.write(md)


if __name__ == "__main__":
    main()
