"""The road plane: RANSAC (open3d) on 3D points about one camera height below the
panorama centres, normal near up, refined by least squares on the inliers.

Everything is in ENU metres; the plane is ``n . p + d = 0`` with ``n`` unit and up.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasks.geo import FloatArray
from tasks.log import get_logger

log = get_logger(__name__)


@dataclass(frozen=True)
class GroundPlaneConfig:
    """Candidate selection and RANSAC settings; metres and degrees."""

    camera_height_m: float = 2.5
    # Candidates: within this band around one camera height below a centre ...
    height_band_m: float = 1.0
    # ... and within this horizontal distance of some centre.
    max_horizontal_m: float = 20.0
    distance_threshold_m: float = 0.05
    ransac_iterations: int = 2000
    max_tilt_deg: float = 10.0
    min_inliers: int = 15
    # Up to this many near-level planes compete; "near" means within near_radius_m of a centre.
    max_planes: int = 4
    near_radius_m: float = 6.0
    seed: int = 0


@dataclass
class PlaneFit:
    """A fitted plane (normal (3,), d) with its figures; heights in metres."""

    ok: bool
    reason: str
    normal: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    d: float = 0.0
    rmse_m: float = float("nan")
    inliers: int = 0
    candidates: int = 0
    camera_heights_m: list[float] = field(default_factory=list)

    @property
    def camera_height_m(self) -> float:
        return float(np.median(self.camera_heights_m)) if self.camera_heights_m else float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {
            "normal": [float(x) for x in self.normal],
            "d": float(self.d),
            "rmse_m": self.rmse_m,
            "inliers": self.inliers,
            "candidates": self.candidates,
            "camera_height_m": self.camera_height_m,
            "tilt_deg": float(np.degrees(np.arccos(np.clip(self.normal[2], -1, 1)))),
        }


def ground_candidates(
    points: FloatArray, centres: FloatArray, cfg: GroundPlaneConfig
) -> FloatArray:
    """Points (N, 3) near one camera height below some centre (M, 3) -> (K, 3)."""
    if len(points) == 0 or len(centres) == 0:
        return np.zeros((0, 3))
    dxy = np.linalg.norm(points[:, None, :2] - centres[None, :, :2], axis=-1)  # (N, M)
    nearest = np.argmin(dxy, axis=1)
    dz = points[:, 2] - (centres[nearest, 2] - cfg.camera_height_m)
    keep = (dxy[np.arange(len(points)), nearest] <= cfg.max_horizontal_m) & (
        np.abs(dz) <= cfg.height_band_m
    )
    return np.asarray(points[keep], dtype=np.float64)


def fit_ground_plane(points: FloatArray, centres: FloatArray, cfg: GroundPlaneConfig) -> PlaneFit:
    """RANSAC plane through the ground candidates of ``points`` (N, 3), ``centres`` (M, 3)."""
    import open3d as o3d

    cand = ground_candidates(np.asarray(points, float), np.asarray(centres, float), cfg)
    if len(cand) < max(3, cfg.min_inliers):
        return PlaneFit(
            False, f"only {len(cand)} points near the expected road height", candidates=len(cand)
        )
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cand))
    o3d.utility.random.seed(cfg.seed)
    # Several near-level planes can compete (road, raised pavements 15 cm up, car roofs):
    # the road is the one under the capture vehicle, so prefer the plane with the most
    # inliers near the centres, then the lower one.
    remaining = pcd
    options: list[tuple[int, float, np.ndarray]] = []
    ctr = np.asarray(centres, float)
    for _ in range(cfg.max_planes):
        if len(remaining.points) < cfg.min_inliers:
            break
        model, idx = remaining.segment_plane(
            distance_threshold=cfg.distance_threshold_m,
            ransac_n=3,
            num_iterations=cfg.ransac_iterations,
        )
        pts_i = np.asarray(remaining.points)[idx]
        remaining = remaining.select_by_index(idx, invert=True)
        n = np.asarray(model[:3], float)
        n = n / np.linalg.norm(n)
        if (
            len(idx) < cfg.min_inliers
            or np.degrees(np.arccos(min(1.0, abs(n[2])))) > cfg.max_tilt_deg
        ):
            continue
        dxy = np.linalg.norm(pts_i[:, None, :2] - ctr[None, :, :2], axis=-1).min(axis=1)
        near = int(np.sum(dxy <= cfg.near_radius_m))
        options.append((near, -float(np.median(pts_i[:, 2])), pts_i))
    if not options:
        return PlaneFit(False, "no near-level plane with enough inliers", candidates=len(cand))
    best_model = max(options, key=lambda o: (o[0], o[1]))[2]
    # Least squares on the inliers (and re-collect inliers once with the refined plane).
    inl = best_model
    for _ in range(2):
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c)
        n = vt[2] if vt[2][2] >= 0 else -vt[2]
        d = -float(n @ c)
        dist = np.abs(cand @ n + d)
        inl = cand[dist <= cfg.distance_threshold_m]
        if len(inl) < cfg.min_inliers:
            return PlaneFit(False, "plane lost its inliers on refinement", candidates=len(cand))
    c = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - c)
    n = vt[2] if vt[2][2] >= 0 else -vt[2]
    d = -float(n @ c)
    rmse = float(np.sqrt(np.mean((inl @ n + d) ** 2)))
    heights = [float(x) for x in np.asarray(centres) @ n + d]
    fit = PlaneFit(True, "", n, d, rmse, len(inl), len(cand), heights)
    log.info("road plane: %s", fit.to_dict())
    return fit
