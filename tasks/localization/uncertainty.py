"""The uncertainty of a localized camera: the camera centre's covariance propagated from
the adjustment's, the leave-one-view-out jackknife of the focal length, which sees the
errors of the site's 3D points that the covariance assumes away, and the site model's own
uncertainty (its GPS placement and scale) added to the camera's position.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import Correspondences, inliers_per_view
from planetcal.tasks.localization.projection import params_from_camera
from planetcal.tasks.localization.solve import LocalizationError, PoseSolution, solve_camera

if TYPE_CHECKING:
    from planetcal.tasks.localization.result import LocalizationResult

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


def site_figure(site: Any, name: str) -> float:
    """The site model's ``name`` (``placement_sigma_m``, ``scale_rel_sigma``): its own
    property where it has one, else its GPS registration's figure of that name
    (``placement_sigma_m`` falls back to the registration's horizontal residual RMS, the
    spread of the panoramas' GPS about the fit); NaN when neither is known."""
    value = getattr(site, name, float("nan"))
    try:
        value = float(value)
    except (TypeError, ValueError):
        value = float("nan")
    if np.isfinite(value):
        return value
    try:
        reg = dict(getattr(site, "stats", {}) or {}).get("registration") or {}
    except Exception:  # a rejected site model raises for its figures
        return float("nan")
    key = "rmse_horizontal_m" if name == "placement_sigma_m" else name
    raw = reg.get(name, reg.get(key))
    try:
        return float(raw) if raw is not None else float("nan")
    except (TypeError, ValueError):
        return float("nan")


def apply_site_uncertainty(res: LocalizationResult, site: Any, cfg: LocalizationConfig) -> None:
    """Make ``res``'s sigmas honest, in place: the covariance's rotation, principal point
    and in-site position sigmas times ``cfg.covariance_sigma_inflation``, the focal's times
    ``cfg.focal_sigma_inflation``, and ``position_sigma_m`` the in-site sigma with the
    site's GPS placement and its scale error at the camera's distance from the site's ENU
    origin added in quadrature (NaN when the site's figures are unknown). Metres, degrees
    and pixels, 1-sigma."""
    k = cfg.covariance_sigma_inflation
    res.rotation_sigma_deg *= k
    res.principal_point_sigma_px *= k
    res.position_sigma_local_m *= k
    res.focal_sigma_px *= cfg.focal_sigma_inflation
    centre = res.center_in_enu
    placement = site_figure(site, "placement_sigma_m")
    scale_rel = site_figure(site, "scale_rel_sigma")
    if centre is None:
        res.position_sigma_m = float("nan")
        return
    distance = float(np.linalg.norm(centre))
    res.position_sigma_m = float(
        np.sqrt(res.position_sigma_local_m**2 + placement**2 + (scale_rel * distance) ** 2)
    )
