"""The road plane: RANSAC (open3d) on 3D points about one camera height below the
panorama centres, normal near up, refined by least squares on the inliers; and the road
level right under the capture track (:func:`road_levels_under_track`, :func:`road_level`), the metric scale cue
(the capture camera's known height above the road it drives on).

Everything is in ENU metres; the plane is ``n . p + d = 0`` with ``n`` unit and up.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.geo import FloatArray
from planetcal.tasks.log import get_logger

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
    # Road under the capture track (the scale cue): points within track_radius_m of the
    # path between panorama centres; the road is the lowest well-supported height level
    # (kerbs and pavements stand 15 cm above it). The kernel is narrow enough to part the
    # road from a level 5-6 cm off it (a 3 cm kernel merged two such levels into one
    # between them).
    track_radius_m: float = 8.0
    road_bandwidth_m: float = 0.015
    road_window_m: float = 0.025
    road_min_support: int = 4
    road_peak_fraction: float = 0.5
    # Points count less with horizontal distance from the track (the road is right under
    # it, pavements beside it): weight 1 / (1 + (distance / track_weight_m)^2).
    track_weight_m: float = 4.0
    # Points on one line parallel to the track (a painted line, a kerb) share one error: seen
    # from a run along it, the line lies in one epipolar plane, so a match slid along it
    # still triangulates, off the road within that plane. Points within road_line_tol_m of
    # each other in distance from the track and within road_bandwidth_m in depth share
    # one weight. 0 turns it off.
    road_line_tol_m: float = 0.10
    # A level under the road is taken for noise only when the level above it is this many
    # times the stronger peak (:func:`road_level`): between two levels of near-equal
    # strength the peaks say nothing, and the deepest stands. 1.4 parts what the synthetic
    # worlds show: a road 1.5-1.6x stronger than a noise level 9 cm under it, and a noise
    # level 6 cm above a road 1.26x stronger than the road.
    road_yield_ratio: float = 1.4
    # Systematic error of the road height (triangulation bias, road camber), metres.
    road_systematic_m: float = 0.02
    # The road under the track may slope: the capture track's slope (a Gaussian prior on
    # it toward level, sigma as rise over run) replaces the level road only when its tilt
    # is significant at this chi-square (2 degrees of freedom; 9.21 = 99 %).
    road_slope_prior: float = 0.1
    road_tilt_chi2: float = 9.21
    # Scatter of a panorama centre's height above the road within one run (SfM noise,
    # suspension), metres.
    track_height_sigma_m: float = 0.03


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


@dataclass
class TrackRoad:
    """The road level under the capture track: centres' median height above it (metres in
    the frame of the inputs), its standard error, and the supporting points."""

    height: float
    sigma: float
    support: int
    candidates: int
    spread: float
    strength: float = 1.0  # the level's density peak over the strongest level's


def _distance_to_track(
    p_xy: FloatArray, centres: FloatArray, segments: list[tuple[int, int]]
) -> tuple[FloatArray, FloatArray]:
    """Horizontal distance (N,) of points (N, 2) to the track (centres (M, 3) and segments
    between them) and the track's height (N,) at the nearest place (interpolated)."""
    best = np.linalg.norm(p_xy[:, None, :] - centres[None, :, :2], axis=-1)  # (N, M)
    k = np.argmin(best, axis=1)
    dist = best[np.arange(len(p_xy)), k]
    z = centres[k, 2].copy()
    for a, b in segments:
        ab = centres[b, :2] - centres[a, :2]
        L2 = float(ab @ ab)
        if L2 < 1e-12:
            continue
        t = np.clip(((p_xy - centres[a, :2]) @ ab) / L2, 0.0, 1.0)
        d = np.linalg.norm(p_xy - (centres[a, :2] + t[:, None] * ab), axis=1)
        closer = d < dist
        dist = np.where(closer, d, dist)
        z = np.where(closer, centres[a, 2] + t * (centres[b, 2] - centres[a, 2]), z)
    return dist, z


def _same_line_counts(
    dist: FloatArray, depth: FloatArray, tol_dist: float, tol_depth: float, block: int = 2048
) -> FloatArray:
    """For each point (N,), how many points (itself included) lie within ``tol_dist`` of its
    distance from the track and ``tol_depth`` of its depth (metres); in row blocks, so
    memory stays O(block * N)."""
    out = np.empty(len(dist))
    for a in range(0, len(dist), block):
        b = min(a + block, len(dist))
        near = (np.abs(dist[a:b, None] - dist[None, :]) <= tol_dist) & (
            np.abs(depth[a:b, None] - depth[None, :]) <= tol_depth
        )
        out[a:b] = near.sum(axis=1)
    return out


def road_levels_under_track(
    points: FloatArray,
    centres: FloatArray,
    segments: list[tuple[int, int]],
    cfg: GroundPlaneConfig,
    band_m: tuple[float, float] | None = None,
) -> list[TrackRoad]:
    """Every well-supported surface level under the capture track, deepest first, from
    points (N, 3) in a levelled frame (z up, units of the inputs; ``cfg.camera_height_m``
    in those units sets the search band, 40 % either side, unless ``band_m`` gives it as
    (least, most) depth below the track), panorama centres (M, 3) and track segments
    (index pairs of consecutive centres).

    The car drives on the road, so points near its path and about one camera height below
    it are road surface, kerbs, pavement or noise. A kernel density of their depths below
    the track has a peak per surface; each peak with ``cfg.road_min_support`` points within
    ``cfg.road_window_m`` is a level. Which level is the road is for the caller to decide
    (:func:`road_level`: the deepest that agrees with the GPS scale): asphalt has less
    texture than paving, so the road's peak can be the weaker one. Points of one line
    parallel to the track share a weight (``cfg.road_line_tol_m``): a painted line seen
    along the run gives many points with one error, a peak of its own.
    """
    points = np.asarray(points, float)
    centres = np.asarray(centres, float)
    if len(points) == 0 or len(centres) == 0:
        return []
    dist, z_track = _distance_to_track(points[:, :2], centres, segments)
    h = z_track - points[:, 2]
    low, high = band_m or (0.6 * cfg.camera_height_m, 1.4 * cfg.camera_height_m)
    keep = (dist <= cfg.track_radius_m) & (h >= low) & (h <= high)
    h, weight = h[keep], 1.0 / (1.0 + (dist[keep] / cfg.track_weight_m) ** 2)
    if cfg.road_line_tol_m > 0 and len(h):
        weight = weight / _same_line_counts(
            dist[keep], h, cfg.road_line_tol_m, cfg.road_bandwidth_m
        )
    if len(h) < cfg.road_min_support:
        return []
    grid = np.arange(h.min(), h.max() + 1e-9, cfg.road_bandwidth_m / 6.0)
    kernel = np.exp(-0.5 * ((grid[:, None] - h[None, :]) / cfg.road_bandwidth_m) ** 2)
    dens = kernel @ weight
    peaks = [
        k
        for k in range(len(grid))
        if (k == 0 or dens[k] >= dens[k - 1]) and (k == len(grid) - 1 or dens[k] >= dens[k + 1])
    ]
    levels: list[TrackRoad] = []
    for k in sorted(peaks, key=lambda q: -grid[q]):
        sel = h[np.abs(h - grid[k]) <= cfg.road_window_m]
        if len(sel) < cfg.road_min_support:
            continue
        height = float(np.median(sel))
        spread = float(1.4826 * np.median(np.abs(sel - height)))
        sigma = float(np.hypot(1.25 * max(spread, 0.01) / np.sqrt(len(sel)), cfg.road_systematic_m))
        levels.append(
            TrackRoad(height, sigma, len(sel), len(h), spread, float(dens[k] / dens.max()))
        )
    return levels


def road_plane_from_track(
    centres: FloatArray,
    runs: NDArray[np.int64],
    level: TrackRoad,
    cfg: GroundPlaneConfig,
    points: FloatArray | None = None,
    segments: list[tuple[int, int]] | None = None,
    heights: FloatArray | None = None,
) -> PlaneFit | None:
    """The road under the capture track as a possibly sloped plane, from the panorama
    centres (M, 3) in a levelled frame (z up) and their capture runs (M,).

    The capture camera rides at a fixed height above the road it drives on, so the road's
    slope is the track's: ``z = a x + b y + c_run`` by least squares, one offset per run
    (vehicles and mounts differ between runs), with the slope prior
    ``cfg.road_slope_prior`` toward level and ``cfg.track_height_sigma_m`` per centre.
    A direction no run drives along (a straight street's cross slope) stays level. The
    plane then lies ``level.height`` (vertical) below the centres. Returns None where the
    tilt is not significant (``cfg.road_tilt_chi2``) or exceeds ``cfg.max_tilt_deg``: the
    level road stands. Road points are no substitute: their triangulation errors grow with
    distance, and on level synthetic sites they gave "significant" tilts of 0.3-0.4 deg.
    But they can veto: with ``points`` (N, 3) and the track ``segments``, the sloped plane
    must hold more of the points near the track within ``cfg.distance_threshold_m`` than
    the level road does (a two-panorama model without the rig had its centres 10 cm off
    in height and a false 1.1 deg slope). ``heights`` (M,): each centre's own vertical
    depth above the road (runs with capture cameras of different heights), else
    ``level.height`` for all."""
    centres = np.asarray(centres, float)
    runs = np.asarray(runs, np.int64)
    labels = sorted(set(runs.tolist()))
    if len(centres) < 3:
        return None
    origin = centres.mean(axis=0)
    q = centres - origin
    A = np.zeros((len(q), 2 + len(labels)))
    A[:, :2] = q[:, :2]
    for k, r in enumerate(labels):
        A[runs == r, 2 + k] = 1.0
    w = 1.0 / cfg.track_height_sigma_m**2
    prior = np.zeros((A.shape[1], A.shape[1]))
    prior[0, 0] = prior[1, 1] = 1.0 / cfg.road_slope_prior**2
    normal_eq = w * A.T @ A + prior
    try:
        cov = np.linalg.inv(normal_eq)
    except np.linalg.LinAlgError:
        return None
    coef = cov @ (w * A.T @ q[:, 2])
    slope = coef[:2]
    chi2 = float(slope @ np.linalg.solve(cov[:2, :2], slope))
    n = np.array([-slope[0], -slope[1], 1.0])
    n /= np.linalg.norm(n)
    tilt = float(np.degrees(np.arccos(n[2])))
    if chi2 < cfg.road_tilt_chi2 or tilt > cfg.max_tilt_deg:
        log.info("capture track: tilt %.2f deg (chi2 %.1f): the road stays level", tilt, chi2)
        return None
    # The road right below each centre, at the level's (vertical) depth under the track.
    depth = np.full(len(centres), level.height) if heights is None else np.asarray(heights)
    below = centres - depth[:, None] * np.array([0.0, 0.0, 1.0])
    d = -float(np.median(below @ n))
    if points is not None and segments is not None and len(points):
        pts = np.asarray(points, float)
        dist, z_track = _distance_to_track(pts[:, :2], centres, segments)
        near = (dist <= cfg.track_radius_m) & (
            np.abs(z_track - pts[:, 2] - cfg.camera_height_m) <= 0.4 * cfg.camera_height_m
        )
        z_level = float(np.median(centres[:, 2] - depth))
        on_level = int(np.sum(np.abs(pts[near, 2] - z_level) <= cfg.distance_threshold_m))
        on_slope = int(np.sum(np.abs(pts[near] @ n + d) <= cfg.distance_threshold_m))
        if on_slope <= on_level:
            log.info("capture track: tilt %.2f deg (chi2 %.1f), but the road points near the "
                     "track fit the level road as well (%d against %d): the road stays level",
                     tilt, chi2, on_slope, on_level)  # fmt: skip
            return None
    above = [float(x) for x in centres @ n + d]
    fit = PlaneFit(True, "", n, d, level.spread, level.support, level.candidates, above)
    log.info("the capture track slopes: tilt %.2f deg (chi2 %.1f), %s", tilt, chi2,
             fit.to_dict())  # fmt: skip
    return fit


def gps_disagreement(
    height: float, camera_height_m: float, sig_gps: float, sig_height: float
) -> float:
    """How many sigmas the scale a surface ``height`` below the capture track (GPS-scaled
    units) implies (``camera_height_m / height``) lies from the GPS scale, for relative
    sigmas ``sig_gps`` (GPS scale) and ``sig_height`` (the height's own)."""
    return abs(camera_height_m / height - 1.0) / float(np.hypot(sig_gps, sig_height))


def height_agrees_with_gps(
    height: float, camera_height_m: float, sig_gps: float, sig_height: float
) -> bool:
    """Whether the scale a surface ``height`` implies is within 3 sigma of the GPS scale
    (:func:`gps_disagreement`)."""
    return gps_disagreement(height, camera_height_m, sig_gps, sig_height) <= 3.0


def blended_scale_factor(
    height: float, camera_height_m: float, sig_gps: float, sig_height: float
) -> float:
    """The scale factor to apply to a GPS-scaled model: the height cue's
    ``camera_height_m / height`` and the GPS scale's 1, weighed by inverse variance of
    their relative sigmas ``sig_height`` and ``sig_gps``."""
    w_gps, w_h = 1.0 / sig_gps**2, 1.0 / sig_height**2
    return (w_gps * 1.0 + w_h * camera_height_m / height) / (w_gps + w_h)


def road_level(
    levels: list[TrackRoad],
    camera_height_m: float,
    sig_gps: float,
    yield_ratio: float = GroundPlaneConfig.road_yield_ratio,
    height_sigma_rel: float = 0.0,
) -> TrackRoad | None:
    """Which of the levels under the track (:func:`road_levels_under_track`, deepest first)
    is the road: the deepest whose implied scale (camera height over the level's height)
    agrees with the GPS scale (relative sigma ``sig_gps``) within 3 sigma. Asphalt carries
    less texture than paving, so the road's level can be the weaker peak and the strongest
    one a pavement or kerb 10-20 cm higher -- about 6 % of scale, far outside the GPS
    scale's 1-2 %. None when no level agrees (the caller falls back to the plane fit).

    Nothing extensive lies below a road, so a level under it is noise (single-run points
    mis-triangulated along their rays; a gutter): the deepest agreeing level yields to the
    next agreeing one above it when that one is both the stronger peak (by ``yield_ratio``)
    and the closer to the GPS scale. A pavement above a weak road is the stronger peak but
    not the closer (it fails the GPS test outright where the scale is good to 1-2 %).
    ``height_sigma_rel``: the relative sigma of ``camera_height_m`` itself (metadata)."""

    def z_gps(lv: TrackRoad) -> float:
        sig = float(np.hypot(lv.sigma / lv.height, height_sigma_rel))
        return gps_disagreement(lv.height, camera_height_m, sig_gps, sig)

    agreeing = [lv for lv in levels if z_gps(lv) <= 3.0]
    if agreeing:
        pick = agreeing[0]
        for above in agreeing[1:]:
            if above.strength > yield_ratio * pick.strength and z_gps(above) < z_gps(pick):
                log.info("level %.3f m below the road is taken for noise: %s is stronger "
                         "and closer to the GPS scale", pick.height, above)  # fmt: skip
                pick = above
            else:
                break
        log.info("road under the capture track: %s", pick)
        return pick
    if levels:
        log.warning(
            "no surface level under the capture track agrees with the GPS scale "
            "(levels %s m, GPS scale sigma %.3f)",
            [round(lv.height, 3) for lv in levels], sig_gps,
        )  # fmt: skip
    return None
