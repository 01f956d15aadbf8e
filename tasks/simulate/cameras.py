"""Traffic cameras: where they stand and look, their intrinsics, the frame each renders, and
their ground truth as ``ground_truth.json`` records it."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import (
    EnuFrame,
    heading_tilt_roll_from_world_from_cam,
    world_from_cam_rotation,
)
from planetcal.tasks.simulate.captures import random_date, sample_lighting
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.markers import (
    MIN_OFF_AXIS_PAIRS,
    choose_marker_pairs,
    off_axis_pairs,
    visible_marker_points,
)
from planetcal.tasks.simulate.mesh import Mesh, Texture, box
from planetcal.tasks.simulate.output import CAMERAS_DIR, IMAGERY_DIR
from planetcal.tasks.simulate.parallel import RenderJob
from planetcal.tasks.simulate.render import Lighting, Renderer
from planetcal.tasks.simulate.scene import KERB_M, Site, dynamic_objects
from planetcal.tasks.simulate.sensor import skip_noise
from planetcal.tasks.simulate.textures import sky_texture

F64 = NDArray[np.float64]


@dataclass
class CameraTruth:
    camera_id: str
    intrinsics: CameraIntrinsics
    R_world_from_cam: F64
    centre: F64
    lighting: Lighting
    captured_at: datetime
    marker_pairs: list[dict[str, Any]] = field(default_factory=list)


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


def site_renderer(
    site: Site, extra: list[Mesh], extra_tex: list[Texture], sky: NDArray[np.float32]
) -> Renderer:
    return Renderer(site.meshes + extra, site.textures + extra_tex, sky=sky)


def camera_candidate(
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


def camera_pole(site: Site, R_world_from_cam: F64, centre: F64, texture: int) -> Mesh:
    """The pole (ENU) a camera with rotation ``R_world_from_cam`` (3, 3) and centre (3,)
    hangs from: just behind it, from the kerb up, built in the site frame (z up from the
    road), which a sloped site tilts."""
    fwd = site.enu_from_site.T @ R_world_from_cam[:, 2]
    fwd[2] = 0.0
    fwd /= max(float(np.linalg.norm(fwd)), 1e-9)
    c_site = site.enu_from_site.T @ centre
    pc = c_site - 0.35 * fwd
    return box(
        pc[0] - 0.1,
        pc[1] - 0.1,
        KERB_M,
        pc[0] + 0.1,
        pc[1] + 0.1,
        c_site[2] + 0.1,
        texture,
        "pole",
    ).transformed(site.enu_from_site, np.zeros(3))


def place_camera(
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
        cand = camera_candidate(site, cfg, rng)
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
        pole = camera_pole(site, R, c, pole_t)
        if others and any(_sees(Renderer([pole], static.textures), o) > 0.0 for o in others):
            continue
        light = sample_lighting(rng, cfg.lighting_gap, cfg.shadows)
        return CameraTruth(camera_id, intr, R, c, light, random_date(rng)), pole
    raise RuntimeError(
        f"could not place camera {camera_id} at site {site.site_id} with "
        f">= {cfg.min_marker_pairs} visible marker pairs"
    )


def camera_frame_job(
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
        rend = site_renderer(site, dyn.meshes, dyn.textures, sky)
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


def camera_truth_json(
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


def catalog_row(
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
