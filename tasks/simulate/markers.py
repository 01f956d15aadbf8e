"""Ground-truth distances: pairs of road-marking points a camera truly sees, with their
pixels in its distorted frame and their distance on the road, spread over directions as the
checkerboard-free CUTC benchmark measures them."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.simulate.render import Renderer

F64 = NDArray[np.float64]


def visible_marker_points(
    renderer: Renderer,
    intr: CameraIntrinsics,
    R_world_from_cam: F64,
    centre: F64,
    points: F64,
    margin_px: float = 4.0,
    ray_tol_rad: float = 1e-6,
    depth_tol_m: float = 0.03,
) -> tuple[NDArray[np.int64], F64]:
    """Indices of ``points`` (K, 3) ENU truly seen by the camera, and their distorted pixels.

    A point counts only if it projects inside the frame within the distortion's monotonic
    range, its pixel undistorts back to its own ray (no fold-over ghost) and the ray cast
    from the camera hits the scene at the point itself (not occluded).
    """
    if len(points) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    p_cam = (points - centre) @ R_world_from_cam  # = R_cam_from_world @ (p - c)
    uv, valid = intr.project(p_cam)
    inside = (uv[:, 0] >= margin_px) & (uv[:, 0] <= intr.width - margin_px)
    inside &= (uv[:, 1] >= margin_px) & (uv[:, 1] <= intr.height - margin_px)
    ok = valid & inside
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx, np.zeros((0, 2))
    rays = intr.ray_from_pixel(uv[idx])
    want = p_cam[idx] / np.linalg.norm(p_cam[idx], axis=1, keepdims=True)
    ang = np.arccos(np.clip(np.sum(rays * want, axis=1), -1, 1))
    good = np.isfinite(ang) & (ang < ray_tol_rad)
    idx, rays = idx[good], rays[good]
    dirs = rays @ R_world_from_cam.T
    h = renderer.cast(np.broadcast_to(centre, dirs.shape).copy(), dirs)
    dist = np.linalg.norm(points[idx] - centre, axis=1)
    seen = np.abs(h.t - dist) < depth_tol_m
    return idx[seen], uv[idx[seen]]


# Marker pairs more than this far from a camera's main pair direction count as "across".
OFF_AXIS_DEG = 30.0
# A camera's final pairs include at least this many across its main direction (placement
# asks for one more: moving objects may hide some in the final frame).
MIN_OFF_AXIS_PAIRS = 2


def choose_marker_pairs(
    points: F64,
    uv: F64,
    rng: np.random.Generator,
    n_max: int,
    min_dist_m: float = 1.5,
    max_dist_m: float = 45.0,
    min_px: float = 25.0,
) -> list[dict[str, Any]]:
    """CUTC-style pairs of visible road-marking points (K, 3) ENU, pixels ``uv`` (K, 2) in
    the distorted frame, with their true distances (metres), spread over directions.

    Candidates are point pairs ``min_dist_m``..``max_dist_m`` apart on the road and at least
    ``min_px`` apart in the image; each point serves in at most two pairs. Pairs are picked
    one by one: each time the candidate whose road-plane direction is farthest (in 15 deg
    steps, modulo 180 deg) from every pair picked so far, the first such in a random order.
    So a view with markings across the road (stop lines, crossing stripes, the other
    lanes' lines) gets pairs across it and diagonally, not only along the lane line that
    holds the most points."""
    k = len(points)
    cands = [
        (i, j)
        for i in range(k)
        for j in range(i + 1, k)
        if min_dist_m <= np.linalg.norm(points[i] - points[j]) <= max_dist_m
    ]
    # The one random draw: a shuffle of the candidate list. The picking below is
    # deterministic, so how pairs are chosen never moves the rest of a world's random stream.
    rng.shuffle(cands)
    if not cands:
        return []
    ci = np.array([c[0] for c in cands])
    cj = np.array([c[1] for c in cands])
    d = points[cj, :2] - points[ci, :2]
    theta = np.arctan2(d[:, 1], d[:, 0]) % np.pi  # direction modulo 180 deg
    ok_px = np.linalg.norm(uv[ci] - uv[cj], axis=1) >= min_px  # else too short to measure
    use = np.zeros(k, int)
    picked: list[int] = []
    step = np.radians(15.0)
    while len(picked) < n_max:
        usable = np.flatnonzero(ok_px & (use[ci] < 2) & (use[cj] < 2))
        if len(usable) == 0:
            break
        if picked:
            gap = np.abs(theta[usable, None] - theta[None, picked])
            gap = np.minimum(gap, np.pi - gap).min(axis=1)  # to the nearest picked direction
            score = np.floor(gap / step + 1e-9)
            best = usable[int(np.argmax(score))]  # argmax: the first of the best, in order
        else:
            best = int(usable[0])
        picked.append(int(best))
        use[ci[best]] += 1
        use[cj[best]] += 1
    pairs: list[dict[str, Any]] = []
    for c in picked:
        i, j = int(ci[c]), int(cj[c])
        pairs.append(
            {
                "a_px": [float(uv[i, 0]), float(uv[i, 1])],
                "b_px": [float(uv[j, 0]), float(uv[j, 1])],
                "a_enu": [float(v) for v in points[i]],
                "b_enu": [float(v) for v in points[j]],
                "distance_m": float(np.linalg.norm(points[i] - points[j])),
            }
        )
    return pairs


def off_axis_pairs(pairs: list[dict[str, Any]], off_axis_deg: float = OFF_AXIS_DEG) -> int:
    """How many ``pairs`` run more than ``off_axis_deg`` from their main direction (the
    doubled-angle mean of the pairs' road-plane directions): 0 for collinear pairs."""
    if not pairs:
        return 0
    d = np.array([np.subtract(p["b_enu"][:2], p["a_enu"][:2]) for p in pairs], float)
    theta = np.arctan2(d[:, 1], d[:, 0])
    main = 0.5 * np.arctan2(np.sin(2 * theta).sum(), np.cos(2 * theta).sum())
    gap = np.abs(theta - main) % np.pi
    gap = np.minimum(gap, np.pi - gap)
    return int(np.sum(gap > np.radians(off_axis_deg)))
