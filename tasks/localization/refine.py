"""The one-image bundle adjustment: a frame's intrinsics, distortion and pose refined
against 2D-3D correspondences with the site's 3D points held constant.

Pose refinement alone cannot move the principal point; this adjustment can, because the
points are fixed in metric ENU coordinates and span depth. Weak priors (tangential terms
near zero, square pixels, principal point near the centre) hold the parameters the data
barely fix. Parameters are the 14-vector of
:data:`planetcal.tasks.localization.projection.PARAM_NAMES`; pixels distorted, centres at
+0.5; points ENU metres.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.projection import PARAM_INDEX, PARAM_NAMES, project_params

FloatArray = NDArray[np.float64]


def free_mask(cfg: LocalizationConfig, stage: int, n_inliers: int = 10**9) -> NDArray[np.bool_]:
    """Stage 0: shared focal, k1, pose. Stage 1: + k2 and aspect. Stage 2: everything.

    With fewer than ``cfg.min_inliers_full_model`` inliers the principal point stays at the
    frame centre and p1, p2 at zero: they are not observable from a few dozen points
    (on the tiny world, 24 inliers let cx wander by 50-130 px while fx stayed within 1 %).
    """
    free = np.zeros(len(PARAM_NAMES), dtype=bool)
    free[PARAM_INDEX["fx"]] = True
    free[8:14] = True
    if cfg.refine_distortion:
        free[PARAM_INDEX["k1"]] = True
        if stage >= 1:
            free[PARAM_INDEX["k2"]] = True
    if stage >= 1 and cfg.refine_aspect:
        free[PARAM_INDEX["fy"]] = True
    if stage >= 2 and n_inliers >= cfg.min_inliers_full_model:
        if cfg.refine_principal_point:
            free[PARAM_INDEX["cx"]] = free[PARAM_INDEX["cy"]] = True
        if cfg.refine_tangential:
            free[PARAM_INDEX["p1"]] = free[PARAM_INDEX["p2"]] = True
    return free


def prior_residuals(
    p: FloatArray, free: NDArray[np.bool_], width: int, height: int, cfg: LocalizationConfig
) -> FloatArray:
    """The weak priors' residuals for the free parameters of ``p`` (14,), each weighing
    like one pixel residual at 1 sigma: tangential terms near zero, fy / fx near 1, the
    principal point near the frame centre (see :class:`LocalizationConfig`)."""
    priors: list[float] = []
    if cfg.tangential_prior_sigma and free[PARAM_INDEX["p1"]]:
        priors += [p[PARAM_INDEX["p1"]] / cfg.tangential_prior_sigma,
                   p[PARAM_INDEX["p2"]] / cfg.tangential_prior_sigma]  # fmt: skip
    if cfg.aspect_prior_sigma and free[PARAM_INDEX["fy"]]:
        priors.append((p[PARAM_INDEX["fy"]] / p[PARAM_INDEX["fx"]] - 1.0) / cfg.aspect_prior_sigma)
    if cfg.principal_point_prior_frac and free[PARAM_INDEX["cx"]]:
        sigma = cfg.principal_point_prior_frac * width
        priors += [
            (p[PARAM_INDEX["cx"]] - width / 2.0) / sigma,
            (p[PARAM_INDEX["cy"]] - height / 2.0) / sigma,
        ]
    return np.asarray(priors, dtype=np.float64)


def huber_on_first(n: int) -> Callable[[FloatArray], FloatArray]:
    """A least_squares loss: Huber on the first ``n`` residuals, squared on the rest."""

    def loss(z: FloatArray) -> FloatArray:
        out = np.empty((3, z.size))
        out[0], out[1], out[2] = z, 1.0, 0.0
        d = z[:n]
        big = d > 1.0
        sq = np.sqrt(d[big])
        out[0, :n][big] = 2.0 * sq - 1.0
        out[1, :n][big] = 1.0 / sq
        out[2, :n][big] = -0.5 / (sq * d[big])
        return out

    return loss


def adjust_camera(
    params0: FloatArray,
    uv: FloatArray,
    xyz: FloatArray,
    free: NDArray[np.bool_],
    width: int,
    height: int,
    cfg: LocalizationConfig,
) -> tuple[FloatArray, FloatArray]:
    """One-image bundle adjustment with constant 3D points. Returns (params, covariance)."""
    tie_fy = not free[PARAM_INDEX["fy"]]
    scale = width / 1000.0

    def full(x: FloatArray) -> FloatArray:
        p = params0.copy()
        p[free] = x
        if tie_fy:
            p[PARAM_INDEX["fy"]] = p[PARAM_INDEX["fx"]]
        return p

    def residuals(x: FloatArray) -> FloatArray:
        p = full(x)
        r = (project_params(p, xyz) - uv).ravel()
        return np.concatenate([r, prior_residuals(p, free, width, height, cfg)])

    x0 = params0[free]
    n_data = 2 * len(uv)
    sol = least_squares(
        residuals,
        x0,
        loss=huber_on_first(n_data)
        if cfg.robust_loss == "huber" and not cfg.robust_priors
        else cfg.robust_loss,
        f_scale=cfg.loss_scale_px * scale,
        x_scale="jac",
        max_nfev=cfg.max_iterations * 4,
        method="trf",
    )
    p = full(sol.x)
    # Covariance of the free parameters: s^2 (J^T J)^-1 with J the loss-weighted Jacobian.
    J = sol.jac
    m, n = J.shape
    dof = max(m - n, 1)
    s2 = float(2.0 * sol.cost / dof)
    cov_free = s2 * np.linalg.pinv(J.T @ J)
    cov = np.zeros((len(PARAM_NAMES), len(PARAM_NAMES)))
    idx = np.flatnonzero(free)
    cov[np.ix_(idx, idx)] = cov_free
    if tie_fy:
        cov[PARAM_INDEX["fy"], :] = cov[PARAM_INDEX["fx"], :]
        cov[:, PARAM_INDEX["fy"]] = cov[:, PARAM_INDEX["fx"]]
    return p, cov
