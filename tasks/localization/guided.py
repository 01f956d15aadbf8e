"""Guided matching: the site's 3D points projected with the current camera and matched
only to the frame's keypoints near their projections, then the camera refined from them.

Far more true matches survive than in unguided image-to-image matching across the change
of viewpoint between a pole-mounted camera and street-level views. Radii are pixels at a
frame width of 1000 px.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import (
    Correspondences,
    SiteLike,
    view_observed_points,
)
from planetcal.tasks.localization.projection import params_from_camera, project_params
from planetcal.tasks.localization.solve import LocalizationError, PoseSolution, solve_camera
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import Features

log = get_logger(__name__)


def guided_correspondences(
    feats: Features,
    site: SiteLike,
    view_names: list[str],
    sol: PoseSolution,
    radius_px: float,
    cfg: LocalizationConfig,
) -> Correspondences:
    """2D-3D pairs found by projecting the views' 3D points with ``sol``'s camera and
    matching each point's descriptors (one per observation in the views) to the frame's
    keypoints within ``radius_px`` (at 1000 px width) of its projection. Lowe's ratio
    among the candidates in the window, then one point per keypoint (smallest distance)."""
    from scipy.spatial import cKDTree

    rec = site.reconstruction
    width, height = sol.intrinsics.width, sol.intrinsics.height
    pid_parts: list[NDArray[np.int64]] = []
    desc_parts: list[NDArray[np.float32]] = []
    view_of: list[str] = []
    for name in view_names:
        pids, vdesc = view_observed_points(site, name)
        pid_parts.append(pids)
        desc_parts.append(vdesc)
        view_of += [name] * len(pids)
    empty = Correspondences(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64), [])
    if not view_of or len(feats) == 0:
        return empty
    pid_list = np.concatenate(pid_parts)
    uniq, inverse = np.unique(pid_list, return_inverse=True)
    xyz = np.array([rec.point3D(int(pid)).xyz for pid in uniq], dtype=np.float64)[inverse]
    params = params_from_camera(sol.intrinsics, sol.R_cam_from_enu, sol.t_cam_from_enu)
    uv = project_params(params, xyz)
    R = sol.R_cam_from_enu
    depth = (xyz @ R.T + sol.t_cam_from_enu)[:, 2]
    xy = np.zeros((len(xyz), 2))
    xy_ok = depth > 0
    xy[xy_ok] = ((xyz @ R.T + sol.t_cam_from_enu)[xy_ok, :2]) / depth[xy_ok, None]
    valid = xy_ok & sol.intrinsics._radial_increasing(np.sum(xy * xy, axis=1))
    valid &= (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    if not valid.any():
        return empty
    tree = cKDTree(feats.keypoints.astype(np.float64))
    r = radius_px * width / 1000.0
    ratio = cfg.match_ratio if cfg.match_ratio is not None else 0.9
    fdesc = feats.descriptors.astype(np.float32)
    desc = np.concatenate(desc_parts)
    obs_ids = np.flatnonzero(valid)
    # Every (observation, keypoint within r of its projection) candidate, as arrays.
    near = tree.sparse_distance_matrix(cKDTree(uv[obs_ids]), r, output_type="ndarray")
    if len(near) == 0:
        return empty
    cand_kp = near["i"].astype(np.int64)
    cand_obs = obs_ids[near["j"]]
    dist = np.empty(len(cand_kp), dtype=np.float32)
    for a in range(0, len(cand_kp), 1 << 16):  # bounded memory: 64k candidates at a time
        b = a + (1 << 16)
        dist[a:b] = np.linalg.norm(fdesc[cand_kp[a:b]] - desc[cand_obs[a:b]], axis=1)
    # Per observation (candidates are grouped by observation): nearest and second nearest
    # descriptor in its window, then Lowe's ratio among them.
    order = np.lexsort((dist, cand_obs))
    cand_obs, cand_kp, dist = cand_obs[order], cand_kp[order], dist[order]
    first = np.flatnonzero(np.r_[True, cand_obs[1:] != cand_obs[:-1]])
    n_in = np.diff(np.r_[first, len(cand_obs)])
    second = np.where(n_in > 1, dist[np.minimum(first + 1, len(dist) - 1)], np.inf)
    keep = ~(dist[first] > ratio * second)
    win_obs, win_kp, win_d = cand_obs[first][keep], cand_kp[first][keep], dist[first][keep]
    # One observation per keypoint: the smallest distance (ties: the first observation).
    order = np.lexsort((win_obs, win_d, win_kp))
    win_obs, win_kp, win_d = win_obs[order], win_kp[order], win_d[order]
    lead = np.r_[True, win_kp[1:] != win_kp[:-1]]
    kps, obs = win_kp[lead], win_obs[lead]  # keypoints ascending
    if not len(kps):
        return empty
    return Correspondences(
        feats.keypoints[kps].astype(np.float64),
        xyz[obs],
        pid_list[obs],
        [[view_of[o]] for o in obs],
    )


def guided_round(
    feats: Features,
    site: SiteLike,
    view_names: list[str],
    sol: PoseSolution,
    corr: Correspondences,
    radius: float,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
) -> tuple[PoseSolution, Correspondences, bool]:
    """One round of guided matching over ``view_names``: the refined camera and its
    correspondences when it has more inliers and is plausible (True), else the inputs."""
    width, height = sol.intrinsics.width, sol.intrinsics.height
    guided = guided_correspondences(feats, site, view_names, sol, radius, cfg)
    if len(guided.uv) <= int(sol.inliers.sum()):
        return sol, corr, False
    try:
        # From the current camera, not a fresh RANSAC: the guided pairs were chosen near
        # its projections, and a fresh RANSAC over them can settle on another camera that
        # the window's ambiguous matches happen to support.
        sol2 = solve_camera(guided.uv, guided.xyz, width, height, cfg, init=sol)
    except LocalizationError as e:
        log.info("guided matching at %.0f px gave no better camera: %s", radius, e)
        return sol, corr, False
    if int(sol2.inliers.sum()) <= int(sol.inliers.sum()):
        return sol, corr, False
    if plausible is not None and plausible(sol2) is not None:
        return sol, corr, False
    return sol2, guided, True
