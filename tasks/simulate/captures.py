"""When and how the street-level imagery is captured: the lighting and date of a capture,
panorama capture runs driven along the roads, and the GPS error a provider reports them with.

GPS error is a bias shared by one capture run plus a small jitter between its panoramas
(``gps_jitter_fraction`` of the sigma), or, with ``gps_independent``, a full independent
error per panorama: a bias moves the site model, only jitter and differences between runs
distort its scale. Each run may have its own sigma (a good fix and a poor one) and its own
capture camera height (a car's mast, a phone behind a windscreen).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.simulate.config import SynthConfig
from planetcal.tasks.simulate.render import Lighting
from planetcal.tasks.simulate.scene import Site

F64 = NDArray[np.float64]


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


def random_date(rng: np.random.Generator) -> datetime:
    """A daytime capture moment between 2014 and 2025 (UTC, whole seconds)."""
    day = datetime(2014, 1, 1, tzinfo=UTC) + timedelta(days=int(rng.integers(0, 365 * 11)))
    return day + timedelta(seconds=int(rng.uniform(8, 17) * 3600))


def gps_bias(cfg: SynthConfig, rng: np.random.Generator, run: int = 0) -> F64:
    """The GPS error (3,) ENU metres shared by every panorama of capture run ``run``: the
    run's sigma (:meth:`SynthConfig.run_gps_sigma_m`) less its jitter share; zero with
    ``gps_independent``."""
    if cfg.gps_independent:
        return np.zeros(3)
    f = cfg.gps_jitter_fraction
    sigma_h, sigma_v = cfg.run_gps_sigma_m(run)
    sh = sigma_h * np.sqrt(max(0.0, 1 - f * f))
    sv = sigma_v * np.sqrt(max(0.0, 1 - f * f))
    return np.array([rng.normal(0, sh), rng.normal(0, sh), rng.normal(0, sv)])


def gps_jitter(cfg: SynthConfig, rng: np.random.Generator, run: int = 0) -> F64:
    """One panorama's own GPS error (3,) ENU metres, on top of its run's bias: the jitter
    share of the run's sigma, or all of it with ``gps_independent``."""
    f = 1.0 if cfg.gps_independent else cfg.gps_jitter_fraction
    sigma_h, sigma_v = cfg.run_gps_sigma_m(run)
    return np.array(
        [
            rng.normal(0, sigma_h * f),
            rng.normal(0, sigma_h * f),
            rng.normal(0, sigma_v * f),
        ]
    )


def panorama_poses(site: Site, cfg: SynthConfig, rng: np.random.Generator) -> list[dict[str, Any]]:
    """Positions (ENU) and headings of the panoramas, driven along the roads in runs, each
    run at its own capture height above the road (:meth:`SynthConfig.run_height_m`)."""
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
        height = cfg.run_height_m(r)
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
            ps = np.array([ak, lane, height]) if axis == "x" else np.array([lane, ak, height])
            p = site.to_enu(ps[None])[0]
            dir_site = np.array([direction, 0, 0]) if axis == "x" else np.array([0, direction, 0])
            d = site.to_enu(dir_site[None].astype(float))[0]
            heading = float((np.degrees(np.arctan2(d[0], d[1])) + rng.normal(0, 1.0)) % 360)
            out.append(
                {"position": p, "heading_deg": heading, "capture_run": r, "height_m": height}
            )
    return out
