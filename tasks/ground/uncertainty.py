"""How far a distance measured on the road can be trusted, from the record's own sigmas.

Two parts, added in quadrature:

* **scale**: the site model's metric scale comes from the panoramas' GPS, so every
  distance at the site shares one relative error, ``site_scale_rel_sigma`` (a fraction)
  when the record carries it;
* **geometry**: the focal length (``focal_sigma_px``) and the camera centre
  (``position_sigma_m``, isotropic, metres) propagated numerically: the record is sampled
  within its sigmas (seeded, so a measurement is reproducible) and the distance recomputed
  for each sample; its standard deviation is the geometric sigma. The camera's height
  above the road is what the position sigma changes most: a distance scales with it.

The rotation's uncertainty is not in the record and is not counted.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from planetcal.tasks.ground.measure import RoadView, pixel_to_ground, road_view

DEFAULT_SAMPLES = 256


@dataclass(frozen=True)
class DistanceEstimate:
    """A distance on the road (metres) with its 1-sigma uncertainty (metres), split into
    the scale part and the geometric (focal, position) part; None where the record has no
    such sigma."""

    distance_m: float
    sigma_m: float | None
    scale_sigma_m: float | None
    geometry_sigma_m: float | None

    def to_dict(self) -> dict[str, float | None]:
        return {
            "distance_m": self.distance_m,
            "sigma_m": self.sigma_m,
            "scale_sigma_m": self.scale_sigma_m,
            "geometry_sigma_m": self.geometry_sigma_m,
        }


def _sigma(rec: Any, name: str) -> float | None:
    v = getattr(rec, name, None)
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) and v >= 0.0 else None


def _sampled_views(
    view: RoadView, focal_sigma_px: float, position_sigma_m: float, n: int, seed: int
) -> list[RoadView]:
    rng = np.random.default_rng(seed)
    intr = view.intrinsics
    # One relative focal error for fx and fy: they are estimated together.
    rel_focal = rng.normal(0.0, focal_sigma_px / intr.fx, n)
    centres = view.centre_in_enu + rng.normal(0.0, position_sigma_m, (n, 3))
    out: list[RoadView] = []
    for f, c in zip(rel_focal, centres, strict=True):
        if 1.0 + f <= 0.0:
            continue
        cam = intr.with_(fx=intr.fx * (1.0 + f), fy=intr.fy * (1.0 + f))
        out.append(replace(view, intrinsics=cam, t_cam_from_enu=-view.R_cam_from_enu @ c))
    return out


def distance_estimates(
    rec: Any, uv: ArrayLike, samples: int = DEFAULT_SAMPLES, seed: int = 0
) -> list[DistanceEstimate]:
    """The distances (N - 1) between the road points of consecutive distorted pixels ``uv``
    (N, 2), each with its uncertainty (module docstring). Raises
    :class:`~planetcal.tasks.ground.measure.AboveHorizonError` for pixels off the road."""
    pts = pixel_to_ground(rec, uv)
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    scale_rel = _sigma(rec, "site_scale_rel_sigma")
    focal_sigma = _sigma(rec, "focal_sigma_px")
    position_sigma = _sigma(rec, "position_sigma_m")
    geom: np.ndarray | None = None
    if (focal_sigma is not None or position_sigma is not None) and len(d):
        view = road_view(rec)
        p = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        sampled = []
        for v in _sampled_views(view, focal_sigma or 0.0, position_sigma or 0.0, samples, seed):
            q = v.ground_points(p)
            if np.isfinite(q).all():  # a sample that lifts a pixel over the horizon is left out
                sampled.append(np.linalg.norm(np.diff(q, axis=0), axis=1))
        if len(sampled) >= 2:
            geom = np.std(np.asarray(sampled), axis=0, ddof=1)
    out: list[DistanceEstimate] = []
    for i, di in enumerate(d):
        s_scale = float(di * scale_rel) if scale_rel is not None else None
        s_geom = float(geom[i]) if geom is not None else None
        parts = [s for s in (s_scale, s_geom) if s is not None]
        total = float(np.sqrt(sum(s * s for s in parts))) if parts else None
        out.append(DistanceEstimate(float(di), total, s_scale, s_geom))
    return out
