"""Synthetic view sequences of a pan-tilt-zoom camera, with known moves and confounders.

Ray-casting every view is slow (about 5 s for 8 M rays), so each camera's scene is
rendered ONCE as an equirectangular panorama from the camera's own centre, oriented with
the camera (:func:`camera_panorama`; the panorama's centre column is the optical axis).
A view after a rotation ``R_cur_from_ref`` and a zoom ``z`` is then exact resampling: each
pixel of the view (the camera's intrinsics with its focal scaled by ``z``, distortion
kept) is undistorted to its ray, rotated into the reference frame and looked up in the
panorama (:func:`render_view`). A pure rotation about the centre sees exactly the same
scene, so nothing but the pixel sampling is approximate: a 4096-pixel panorama has
0.088 deg per pixel, a little coarser than a 960-pixel camera of 60 deg (0.063 deg), so
views are slightly soft, the more so when zoomed in.

Confounders (:data:`CONFOUNDERS`) change pixels but not the view: a second panorama with
the sun low and on the other side (``dawn``: other shadows, other colours); ``dusk`` and
``night`` (gain, gamma, sensor noise); ``glare`` (a bright veil around a sun spot);
``rain`` (contrast loss, blur, streaks); ``traffic`` (many vehicle-like boxes);
``lorry`` (one box covering a fifth to a third of the frame); ``jpeg`` (quality 15-40).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import equirect_from_ray
from planetcal.tasks.simulate.cameras import CameraTruth, place_camera, site_renderer
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.render import Lighting, render_panorama
from planetcal.tasks.simulate.scene import build_site
from planetcal.tasks.simulate.sensor import to_srgb8
from planetcal.tasks.simulate.textures import painted_metal, sky_texture

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

CONFOUNDERS: tuple[str, ...] = (
    "dawn",
    "dusk",
    "night",
    "glare",
    "rain",
    "traffic",
    "lorry",
    "jpeg",
)


@dataclass(frozen=True)
class CameraPanoramas:
    """A camera and its scene seen from its centre: ``day`` (its own lighting) and
    ``dawn`` (low sun from the other side), uint8 RGB (W/2, W, 3) equirectangular, oriented
    with the camera (``R_world_from_pano = R_world_from_cam``)."""

    camera: CameraTruth
    day: U8
    dawn: U8


def site_cameras(cfg: SynthConfig, n_cameras: int) -> tuple[Any, list[CameraTruth], Any]:
    """The first site of the world ``cfg`` describes, with ``n_cameras`` cameras placed by
    the world's own draws (site 0, its first cameras: those of the generated world when
    it has as many). Returns (site, cameras, static renderer with their poles)."""
    from planetcal.tasks.simulate.world import CITIES

    rng = np.random.default_rng(cfg.seed)
    city = CITIES[int(rng.permutation(len(CITIES))[0])][0]
    srng = np.random.default_rng([cfg.seed, 0, 7])
    site_id = f"s00-{city}"
    site = build_site(site_id, cfg.site_kinds[0], cfg, srng)
    sky = sky_texture(srng, 1024, 0.5)
    pole_t = site.add_texture(painted_metal((32, 8), srng), 0.05)
    cams: list[CameraTruth] = []
    for ci in range(n_cameras):
        static = site_renderer(site, [], [], sky)
        cam, pole = place_camera(site, cfg, srng, static, f"{site_id}-cam{ci:02d}", cams, pole_t)
        cams.append(cam)
        site.meshes.append(pole)
    return site, cams, site_renderer(site, [], [], sky)


def dawn_lighting(light: Lighting) -> Lighting:
    """The sun 8 deg high on the other side of the sky, warm and dim."""
    return replace(
        light,
        sun_azimuth_deg=(light.sun_azimuth_deg + 160.0) % 360.0,
        sun_elevation_deg=8.0,
        sun_rgb=(1.0, 0.7, 0.45),
        sun_intensity=0.8,
        exposure=light.exposure * 0.8,
    )


def camera_panoramas(cfg: SynthConfig, n_cameras: int, width: int = 4096) -> list[CameraPanoramas]:
    """Both panoramas (``width`` x ``width/2``) of each of the first ``n_cameras`` cameras."""
    _, cams, rend = site_cameras(cfg, n_cameras)
    out = []
    for cam in cams:
        pans = [
            to_srgb8(render_panorama(rend, cam.centre, cam.R_world_from_cam, width, light), light)
            for light in (cam.lighting, dawn_lighting(cam.lighting))
        ]
        out.append(CameraPanoramas(cam, pans[0], pans[1]))
    return out


def view_intrinsics(intr: CameraIntrinsics, zoom: float) -> CameraIntrinsics:
    """The camera zoomed by ``zoom`` (focal lengths scaled, principal point and distortion
    kept)."""
    return intr.with_(fx=intr.fx * zoom, fy=intr.fy * zoom)


@functools.lru_cache(maxsize=4)
def pixel_rays(intr: CameraIntrinsics) -> F64:
    """Unit rays (H*W, 3) of every pixel centre of ``intr``, row by row; cached, since
    undistorting a 1280x720 frame takes about 1.5 s and every view of one zoom shares it."""
    u, v = np.meshgrid(np.arange(intr.width) + 0.5, np.arange(intr.height) + 0.5)
    rays = intr.ray_from_pixel(np.stack([u.ravel(), v.ravel()], 1))
    rays.setflags(write=False)
    return rays


def render_view(pano: U8, intr: CameraIntrinsics, R_cur_from_ref: F64, zoom: float = 1.0) -> U8:
    """The camera's distorted frame (H, W, 3) after rotating by ``R_cur_from_ref`` (3, 3)
    and zooming by ``zoom``, resampled (bilinear) from a panorama oriented with the
    reference view."""
    vi = view_intrinsics(intr, zoom)
    rays_ref = pixel_rays(vi) @ np.asarray(R_cur_from_ref, np.float64)  # R^T r for every row r
    uv = equirect_from_ray(np.nan_to_num(rays_ref, nan=1.0), pano.shape[1], pano.shape[0])
    mx = (uv[:, 0] - 0.5).reshape(vi.height, vi.width).astype(np.float32)
    my = (uv[:, 1] - 0.5).reshape(vi.height, vi.width).astype(np.float32)
    return np.asarray(
        cv2.remap(pano, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP), np.uint8
    )


def rotation_of(pan_deg: float, tilt_deg: float, roll_deg: float = 0.0) -> F64:
    """``R_cur_from_ref`` (3, 3) of a camera that panned right, tilted down and rolled
    clockwise by the given degrees (camera axes x right, y down, z forward)."""
    R_ref_from_cur = Rotation.from_euler("yxz", [pan_deg, -tilt_deg, roll_deg], degrees=True)
    return np.asarray(R_ref_from_cur.inv().as_matrix())


def jpeg(img: U8, quality: int) -> U8:
    """``img`` (RGB) after a JPEG round trip at ``quality``."""
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise RuntimeError("JPEG decoding failed")
    return np.ascontiguousarray(np.asarray(bgr, np.uint8)[..., ::-1])


def _boxes(img: U8, rng: np.random.Generator, n: int, size: tuple[float, float]) -> U8:
    """``n`` vehicle-like boxes (a body, a dark window band) in the lower 60 % of the frame,
    widths a fraction ``size`` of the frame's."""
    out = img.copy()
    h, w = img.shape[:2]
    for _ in range(n):
        bw = int(w * rng.uniform(*size))
        bh = int(bw * rng.uniform(0.4, 0.7))
        x0 = int(rng.uniform(-0.1 * bw, w - 0.9 * bw))
        y0 = int(rng.uniform(0.4 * h, h - 0.5 * bh))
        colour = tuple(int(c) for c in rng.integers(20, 235, 3))
        cv2.rectangle(out, (x0, y0), (x0 + bw, y0 + bh), colour, -1)
        cv2.rectangle(out, (x0 + bw // 8, y0 + bh // 8), (x0 + 7 * bw // 8, y0 + bh // 3),
                      (25, 30, 35), -1)  # fmt: skip
    return out


def confound(img: U8, kind: str, rng: np.random.Generator) -> U8:
    """``img`` (H, W, 3) RGB under the confounder ``kind`` (one of :data:`CONFOUNDERS`,
    ``dawn`` excepted: that one is a panorama of its own)."""
    h, w = img.shape[:2]
    f: NDArray[Any] = img.astype(np.float32)
    if kind in ("dusk", "night"):
        gain = rng.uniform(0.25, 0.4) if kind == "dusk" else rng.uniform(0.08, 0.15)
        f = 255.0 * (f / 255.0) ** 1.2 * gain + rng.normal(
            0, 2.0 if kind == "dusk" else 3.0, f.shape
        )
    elif kind == "glare":
        cx, cy = rng.uniform(0.1, 0.9) * w, rng.uniform(0.0, 0.5) * h
        yy, xx = np.mgrid[0:h, 0:w]
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.25 * w) ** 2
        veil = 230.0 * np.exp(-r2)[..., None] + 40.0
        f = f * 0.8 + veil
    elif kind == "rain":
        f = cv2.GaussianBlur(f, (0, 0), 1.5)
        f = 0.45 * f + 0.55 * 150.0
        for _ in range(300):
            x, y = int(rng.uniform(0, w)), int(rng.uniform(0, h))
            cv2.line(f, (x, y), (x + 3, y + 25), (200.0, 200.0, 205.0), 1)
    elif kind == "traffic":
        return _boxes(img, rng, int(rng.integers(10, 25)), (0.05, 0.15))
    elif kind == "lorry":
        out = img.copy()
        bw, bh = int(w * rng.uniform(0.45, 0.6)), int(h * rng.uniform(0.45, 0.6))
        x0 = int(rng.uniform(0, w - bw))
        colour = tuple(int(c) for c in rng.integers(120, 240, 3))
        cv2.rectangle(out, (x0, h - bh), (x0 + bw, h), colour, -1)
        return out
    elif kind == "jpeg":
        return jpeg(img, int(rng.integers(15, 41)))
    else:
        raise ValueError(f"unknown confounder {kind!r}; use one of {', '.join(CONFOUNDERS)}")
    return np.clip(f, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class SequenceView:
    """One frame of a sequence: the truth ``R_cur_from_ref`` (3, 3) and ``zoom`` relative
    to the reference view, its confounder ('' for none), the preset it shows (-1: none)."""

    image: U8
    R_cur_from_ref: F64
    zoom: float
    confounder: str = ""
    preset: int = -1

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(Rotation.from_matrix(self.R_cur_from_ref).magnitude()))


def make_view(
    pans: CameraPanoramas,
    R_cur_from_ref: F64,
    zoom: float,
    rng: np.random.Generator,
    confounder: str = "",
    preset: int = -1,
    quality: int = 85,
    noise_sigma: float = 0.0,
) -> SequenceView:
    """One view of the camera: rendered, with Gaussian sensor noise of ``noise_sigma``
    (0-255 levels) when it is positive, confounded, and JPEG-encoded at ``quality``."""
    pano = pans.dawn if confounder == "dawn" else pans.day
    img = render_view(pano, pans.camera.intrinsics, R_cur_from_ref, zoom)
    if noise_sigma > 0:
        noisy = img.astype(np.float32) + rng.normal(0.0, noise_sigma, img.shape)
        img = np.clip(noisy, 0, 255).astype(np.uint8)
    if confounder and confounder != "dawn":
        img = confound(img, confounder, rng)
    if confounder != "jpeg":
        img = jpeg(img, quality)
    return SequenceView(img, np.asarray(R_cur_from_ref, np.float64), zoom, confounder, preset)


def random_move(rng: np.random.Generator, min_deg: float = 0.1, max_deg: float = 30.0) -> F64:
    """A pan/tilt (roll at most a tenth of it) of log-uniform size in [min_deg, max_deg]."""
    size = float(np.exp(rng.uniform(np.log(min_deg), np.log(max_deg))))
    a = rng.uniform(0, 2 * np.pi)
    return rotation_of(size * np.cos(a), size * np.sin(a), float(rng.uniform(-0.1, 0.1)) * size)


def view_sequence(
    pans: CameraPanoramas, rng: np.random.Generator, n_views: int = 12, n_presets: int = 3
) -> list[SequenceView]:
    """A PTZ tour: preset 0 is the reference view; presets 1.. are random moves (some with
    a zoom of 1-2x); every view is a preset (returns included) under a random confounder,
    or a new random move ("operator moved it"), in random order."""
    presets = [(np.eye(3), 1.0)] + [
        (random_move(rng, 1.0, 30.0), float(rng.uniform(1.0, 2.0)) if rng.random() < 0.5 else 1.0)
        for _ in range(n_presets - 1)
    ]
    views = []
    for _ in range(n_views):
        conf = str(rng.choice(("",) + CONFOUNDERS))
        if rng.random() < 0.7:
            k = int(rng.integers(len(presets)))
            views.append(make_view(pans, presets[k][0], presets[k][1], rng, conf, preset=k))
        else:
            views.append(make_view(pans, random_move(rng), 1.0, rng, conf))
    return views
