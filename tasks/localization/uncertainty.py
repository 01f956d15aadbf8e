"""The uncertainty of a localized camera: the camera centre's covariance propagated from
the adjustment's, and the leave-one-view-out jackknife of the focal length, which sees the
errors of the site's 3D points that the covariance assumes away.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import Correspondences, inliers_per_view
from planetcal.tasks.localization.projection import params_from_camera
from planetcal.tasks.localization.solve import LocalizationError, PoseSolution, solve_camera

FloatArray = NDArray[np.float64]


def position_covariance(sol: PoseSolution) -> FloatArray:
    """Covariance (3, 3) of the camera centre C = -R^T t in ENU metres, by propagation."""
    params = params_from_camera(sol.intrinsics, sol.R_cam_from_enu, sol.t_cam_from_enu)

    def centre(p: FloatArray) -> FloatArray:
        R = Rotation.from_rotvec(p[8:11]).as_matrix()
        return np.asarray(-R.T @ p[11:14])

    J = np.zeros((3, 14))
    c0 = centre(params)
    for i in range(8, 14):
        h = 1e-6
        dp = params.copy()
        dp[i] += h
        J[:, i] = (centre(dp) - c0) / h
    return np.asarray(J @ sol.covariance @ J.T)


def view_jackknife_focal_sigma(
    sol: PoseSolution,
    corr: Correspondences,
    cfg: LocalizationConfig,
    min_view_inliers: int,
) -> float:
    """Jackknife sigma (px) of the focal length over the matched views: the camera is
    refined again without each view's correspondences (those no other view voted for),
    from ``sol``, and the spread of the focal estimates is scaled by (n - 1) / n. The
    covariance sigma assumes the 3D points exact; a view whose points are off pulls the
    focal, and only leaving it out shows by how much. NaN with fewer than 3 views."""
    inl_views = inliers_per_view(sol.inliers, corr.views)
    views = [v for v, n in inl_views.items() if n >= min_view_inliers]
    if len(views) < 3:
        return float("nan")
    w, h = sol.intrinsics.width, sol.intrinsics.height
    focals = []
    for v in views:
        keep = np.array([vs != [v] and bool(vs) for vs in corr.views])
        try:
            alt = solve_camera(corr.uv[keep], corr.xyz[keep], w, h, cfg, init=sol)
        except LocalizationError:
            continue
        focals.append(0.5 * (alt.intrinsics.fx + alt.intrinsics.fy))
    n = len(focals)
    if n < 3:
        return float("nan")
    f = np.asarray(focals)
    return float(np.sqrt((n - 1) / n * np.sum((f - f.mean()) ** 2)))
