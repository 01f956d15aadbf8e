"""Perspective street photos, as from a phone on the sidewalk: images.csv rows with noisy
phone GPS and compass, their ground truth, and JPEGs with the EXIF a phone writes."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.simulate.cameras import camera_candidate, site_renderer
from planetcal.tasks.simulate.captures import random_date, sample_lighting
from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.output import write_jpeg
from planetcal.tasks.simulate.parallel import RenderJob
from planetcal.tasks.simulate.scene import Site, dynamic_objects
from planetcal.tasks.simulate.sensor import skip_noise
from planetcal.tasks.simulate.textures import sky_texture


def street_photo(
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
        cand = camera_candidate(site, cfg.with_(camera_height_m=(1.45, 1.75)), rng)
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
        static = site_renderer(site, [], [], sky)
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
    when = random_date(rng)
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


def write_photo(
    path: Path, rgb: NDArray[np.uint8], truth: dict[str, Any], rec: dict[str, Any]
) -> None:
    """JPEG with EXIF as a phone writes it: GPS (reported), compass, time, focal length."""
    import piexif

    write_jpeg(path, rgb, 90)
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
