"""Geo-registration: the similarity transform from an SfM model to the site's ENU metres.

GPS altitude is the worst coordinate and a plain Sim3 fit to GPS tilts the model
(DESIGN.md, "Error budget"), so the rotation is constrained: the model's up direction is
known from levelled panoramas (every cut view's image-down axis is world down), so we
rotate model-up onto ENU-up first and fit only a rotation about the vertical, a scale and
a horizontal translation to the panorama centres' GPS, robustly (RANSAC over all
minimal pairs, then least squares on the inliers). The vertical offset comes from the
GPS altitudes (a median, weighted less than the horizontal fit: it moves the model, it
does not tilt or scale it). Two positions suffice, so the 3-position case and a straight
street are not degenerate. Without a known up (photos only) the up direction is taken
from the photos' mean image-down axis (upright street photos), and the result says so.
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
class GeoRegistrationConfig:
    """Robust fit settings; distances in metres."""

    inlier_threshold_m: float = 4.0
    min_inliers: int = 2
    max_rmse_m: float = 6.0
    # Altitude is trusted this much less than horizontal position (for reporting weights).
    altitude_weight: float = 0.1
    # GPS error = a bias shared by one capture run + jitter between its positions; the
    # fit weights positions by this covariance (generalised least squares).
    per_run_bias: bool = True
    run_bias_sigma_m: float = 1.5
    jitter_sigma_m: float = 0.3
    # Natural-log likelihood ratio the residuals must give the run-bias model over
    # independent per-position errors before it is used (4.6: odds of 100 to 1).
    run_model_evidence: float = 4.6
    # A model that bent or broke in two still fits the GPS of the part that holds, but
    # puts the rest tens of metres off: reject it when at least max(gross_min_count,
    # gross_max_fraction x positions) lie farther than gross_error_m horizontally (phone
    # GPS is seldom 25 m off; a wild fix or two among many is not a bent model).
    gross_error_m: float = 25.0
    gross_max_fraction: float = 0.15
    gross_min_count: int = 3
    # The whole-site check (:mod:`planetcal.tasks.sfm.site_checks`): every panorama's
    # residual is tested under the GPS error model above plus the SfM's own placement noise
    # (sfm_sigma_m, horizontal, per axis), at this false-alarm rate per test (chi-square);
    # a panorama that fails is removed and the site registered again without it. At 1e-3
    # and the defaults a panorama of a run whose bias the others fix fails beyond ~2.3 m.
    sfm_sigma_m: float = 0.5
    check_false_alarm: float = 1e-3
    # Heading check: a panorama's reconstructed yaw against its metadata heading; the
    # provider's heading noise (synthetic worlds: 1-3 deg) and the SfM's own yaw noise.
    heading_sigma_deg: float = 3.0
    sfm_yaw_sigma_deg: float = 1.0
    # An offset every heading of a site may share (a run's compass, a provider's
    # convention), tested on the site as a whole: the site's median offset must stay within
    # what this, the headings' own noise and the registration's yaw sigma allow.
    heading_common_sigma_deg: float = 3.0
    # The panoramas that pass must be a strict majority of those registered: with half
    # or fewer, which part is right cannot be told from the GPS.
    min_inlier_fraction: float = 0.5


@dataclass
class Sim3:
    """``p_in_b = scale * R @ p_in_a + t``: R (3, 3), t (3,), scale > 0."""

    scale: float
    R: FloatArray
    t: FloatArray

    def apply(self, p: NDArray[np.floating[Any]]) -> FloatArray:
        """Points (N, 3) -> (N, 3)."""
        return np.asarray(self.scale * (np.atleast_2d(p) @ self.R.T) + self.t, dtype=np.float64)

    def compose_after(self, other: Sim3) -> Sim3:
        """``self ∘ other``: apply ``other`` first."""
        return Sim3(
            self.scale * other.scale, self.R @ other.R, self.scale * self.R @ other.t + self.t
        )

    def to_dict(self) -> dict[str, Any]:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Sim3:
        return cls(float(d["scale"]), np.asarray(d["R"], float), np.asarray(d["t"], float))

    @classmethod
    def identity(cls) -> Sim3:
        return cls(1.0, np.eye(3), np.zeros(3))


@dataclass
class RegistrationResult:
    """The fit and its figures; residuals in metres, horizontal and vertical separately."""

    ok: bool
    reason: str
    enu_from_model: Sim3
    inliers: list[int] = field(default_factory=list)
    rmse_horizontal_m: float = float("nan")
    rmse_vertical_m: float = float("nan")
    residuals_m: list[float] = field(default_factory=list)
    up_source: str = ""
    per_run_bias: bool = False
    # Horizontal residual once each run's bias is removed (the jitter; = rmse without runs).
    rmse_within_runs_m: float = float("nan")
    # Relative standard deviation of the scale from the fit's covariance.
    scale_rel_sigma: float = float("nan")
    # Horizontal placement sigma of the site on WGS84 (metres, per axis) at the centroid
    # of the fitted positions: what the GPS errors leave of the translation (a run's bias
    # counts once per run, so with run biases it is about their sigma over sqrt(runs)).
    placement_sigma_m: float = float("nan")

    def summary(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "reason": self.reason,
            "inliers": len(self.inliers),
            "positions": len(self.residuals_m),
            "rmse_horizontal_m": self.rmse_horizontal_m,
            "rmse_vertical_m": self.rmse_vertical_m,
            "scale": self.enu_from_model.scale,
            "up_source": self.up_source,
            "per_run_bias": self.per_run_bias,
            "rmse_within_runs_m": self.rmse_within_runs_m,
            "scale_rel_sigma": self.scale_rel_sigma,
            "placement_sigma_m": self.placement_sigma_m,
        }


def rotation_between(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation (3, 3) taking unit direction ``a`` onto ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-12:
        # Opposite: rotate by pi about any axis orthogonal to a.
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return np.asarray(2.0 * np.outer(axis, axis) - np.eye(3), dtype=np.float64)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.asarray(np.eye(3) + vx + vx @ vx / (1.0 + c), dtype=np.float64)


def _fit_similarity_2d(
    w: NDArray[np.complex128], z: NDArray[np.complex128]
) -> tuple[complex, complex]:
    """Least-squares ``z ≈ a w + b`` for complex a (rotation and scale) and b."""
    wm, zm = w.mean(), z.mean()
    wc, zc = w - wm, z - zm
    denom = float(np.sum(np.abs(wc) ** 2))
    a = complex(np.sum(np.conj(wc) * zc) / denom) if denom > 0 else 1.0 + 0j
    return a, complex(zm - a * wm)


def _fit_gls(
    w: NDArray[np.complex128],
    z: NDArray[np.complex128],
    runs: NDArray[np.int64],
    sigma_bias: float,
    sigma_jitter: float,
) -> tuple[complex, complex, float, float, float]:
    """Generalised least squares ``z ≈ a w + b`` with GPS errors correlated within a run.

    Error covariance: ``sigma_jitter^2 I + sigma_bias^2 S`` (S: 1 where two positions share
    a run), so positions of one run count as one biased group: long within-run baselines
    fix the scale, across-run geometry helps only as much as the biases allow. Returns
    (a, b, relative standard deviation of |a|, Gaussian log-likelihood of the residuals,
    per-axis standard deviation in metres of the fitted position at the centroid of ``w``).

    The sigma is scaled by the a-posteriori variance factor when the residuals are larger
    than the assumed noise (never smaller: a handful of positions would make it
    over-confident).
    """
    same = (runs[:, None] == runs[None, :]).astype(float)
    C = sigma_jitter**2 * np.eye(len(w)) + sigma_bias**2 * same
    Ci = np.linalg.inv(C)
    X = np.stack([w, np.ones_like(w)], axis=1)
    A = X.conj().T @ Ci @ X
    theta = np.linalg.solve(A, X.conj().T @ Ci @ z)
    cov = np.linalg.inv(A)
    a, b = complex(theta[0]), complex(theta[1])
    # Per real component variance of a is cov[0, 0] / 2 for complex isotropic noise.
    rel = float(np.sqrt(max(cov[0, 0].real, 0.0) / 2.0) / max(abs(a), 1e-12))
    x0 = np.array([w.mean(), 1.0])
    placement = float(np.sqrt(max(float((x0.conj() @ cov @ x0).real), 0.0) / 2.0))
    r = z - X @ theta
    chi2 = float((r.conj() @ Ci @ r).real)
    dof = 2 * len(w) - 4  # two real components per position; a and b are complex
    if dof > 0:
        inflate = float(np.sqrt(max(1.0, chi2 / dof)))
        rel *= inflate
        placement *= inflate
    # Two real components per position share C: log det counts twice.
    loglik = -0.5 * chi2 - float(np.linalg.slogdet(C)[1])
    return a, b, rel, loglik, placement


def _independent_sigma(cfg: GeoRegistrationConfig) -> float:
    """Per-position horizontal GPS sigma (m) when errors are not shared within a run."""
    return float(np.hypot(cfg.run_bias_sigma_m, cfg.jitter_sigma_m))


def register_to_enu(
    p_in_model: FloatArray,
    p_in_enu: FloatArray,
    up_in_model: FloatArray,
    cfg: GeoRegistrationConfig,
    up_source: str = "levelled panoramas",
    runs: NDArray[np.int64] | None = None,
) -> RegistrationResult:
    """Fit ``enu_from_model`` from positions (N, 3) in the model and GPS in ENU (N, 3).

    ``up_in_model`` (3,) is the model's up direction (unit). ``runs`` (N,) optional capture
    run of each position: GPS error is mostly a bias shared by one run, so with two or more
    runs of two or more positions, rotation and scale come from the geometry within runs
    and each run's bias is estimated (``cfg.per_run_bias``). Needs at least two positions
    apart in the model; returns ``ok=False`` with the reason otherwise.
    """
    p_in_model = np.asarray(p_in_model, float)
    p_in_enu = np.asarray(p_in_enu, float)
    n = len(p_in_model)
    fail = RegistrationResult(False, "", Sim3.identity(), up_source=up_source)
    if n < 2:
        fail.reason = f"only {n} registered position(s) with GPS; need at least 2"
        return fail
    R_level = rotation_between(np.asarray(up_in_model, float), np.array([0.0, 0.0, 1.0]))
    q = p_in_model @ R_level.T  # model levelled: its z is up
    w = q[:, 0] + 1j * q[:, 1]
    z = p_in_enu[:, 0] + 1j * p_in_enu[:, 1]
    best: tuple[int, float, tuple[complex, complex]] | None = None
    for i in range(n):
        for j in range(i + 1, n):
            dw = w[i] - w[j]
            if abs(dw) < 1e-9:
                continue
            a = (z[i] - z[j]) / dw
            b = z[i] - a * w[i]
            res = np.abs(a * w + b - z)
            inl = res < cfg.inlier_threshold_m
            score = (int(inl.sum()), -float(np.sum(np.minimum(res, cfg.inlier_threshold_m) ** 2)))
            if best is None or score > best[:2]:
                best = (score[0], score[1], (a, b))
    if best is None:
        fail.reason = "all registered positions coincide in the model; cannot fix scale"
        return fail
    a, b = best[2]
    inl = np.abs(a * w + b - z) < cfg.inlier_threshold_m
    for _ in range(3):  # refit on inliers, re-select
        if inl.sum() >= 2:
            a, b = _fit_similarity_2d(w[inl], z[inl])
        inl = np.abs(a * w + b - z) < cfg.inlier_threshold_m
    run_model = False
    rel_sigma = placement = float("nan")
    if cfg.per_run_bias and runs is not None and inl.sum() >= 3:
        r_inl = np.asarray(runs)[inl]
        if len(np.unique(r_inl)) >= 2:
            a_r, b_r, rel_r, ll_run, place_r = _fit_gls(
                w[inl], z[inl], r_inl, cfg.run_bias_sigma_m, cfg.jitter_sigma_m
            )
            # Keep the run-bias model only when the residuals favour it clearly over
            # independent errors (a likelihood ratio of cfg.run_model_evidence, natural log;
            # with a handful of positions either fits by chance, and the independent
            # model's sigma is the safe one): a capture whose panoramas each carry their own
            # GPS error (the hard preset) claimed a 2.5 % scale sigma for an 11 % error under
            # it, and shut out the camera-height cue that was right.
            ll_ind = _fit_gls(
                w[inl], z[inl], np.arange(int(inl.sum())), 0.0, _independent_sigma(cfg)
            )[3]
            if ll_run - ll_ind >= cfg.run_model_evidence:
                a, b, rel_sigma, placement = a_r, b_r, rel_r, place_r
                run_model = True
    if not run_model and inl.sum() >= 3:
        _, _, rel_sigma, _, placement = _fit_gls(
            w[inl], z[inl], np.arange(int(inl.sum())), 0.0, _independent_sigma(cfg)
        )
    scale = abs(a)
    if inl.sum() < max(2, cfg.min_inliers) or scale <= 0:
        fail.reason = (
            f"{int(inl.sum())} of {n} positions agree with one similarity (need {cfg.min_inliers})"
        )
        return fail
    theta = float(np.angle(a))
    c, s = np.cos(theta), np.sin(theta)
    R_yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R = R_yaw @ R_level
    tz = float(np.median(p_in_enu[inl, 2] - scale * q[inl, 2]))
    sim = Sim3(scale, R, np.array([b.real, b.imag, tz]))
    pred = sim.apply(p_in_model)
    dh = np.linalg.norm(pred[:, :2] - p_in_enu[:, :2], axis=1)
    dv = np.abs(pred[:, 2] - p_in_enu[:, 2])
    res = RegistrationResult(
        ok=True,
        reason="",
        enu_from_model=sim,
        inliers=[int(i) for i in np.flatnonzero(inl)],
        rmse_horizontal_m=float(np.sqrt(np.mean(dh[inl] ** 2))),
        rmse_vertical_m=float(np.sqrt(np.mean(dv[inl] ** 2))),
        residuals_m=[float(x) for x in np.hypot(dh, cfg.altitude_weight * dv)],
        up_source=up_source,
        per_run_bias=run_model,
        scale_rel_sigma=rel_sigma,
        placement_sigma_m=placement,
    )
    res.rmse_within_runs_m = res.rmse_horizontal_m
    if run_model and runs is not None:
        pz = a * w
        rr = np.asarray(runs)
        within = np.zeros(n)
        for r in np.unique(rr[inl]):
            sel = inl & (rr == r)
            off = np.mean(z[sel] - pz[sel])
            within[sel] = np.abs(z[sel] - pz[sel] - off)
        res.rmse_within_runs_m = float(np.sqrt(np.mean(within[inl] ** 2)))
    if res.rmse_horizontal_m > cfg.max_rmse_m:
        res.ok = False
        res.reason = (
            f"GPS residual {res.rmse_horizontal_m:.2f} m exceeds {cfg.max_rmse_m} m: the model "
            "does not agree with the imagery's positions"
        )
    gross = int((dh > cfg.gross_error_m).sum())
    if res.ok and gross >= max(cfg.gross_min_count, cfg.gross_max_fraction * n):
        res.ok = False
        res.reason = (
            f"{gross} of {n} registered positions lie more than {cfg.gross_error_m:g} m from "
            "their GPS: the model is bent or in pieces (too little overlap between images); "
            "add imagery between them or use learned features"
        )
    log.info("geo-registration: %s", res.summary())
    return res


def rescale_about(sim: Sim3, factor: float, pivot_in_enu: FloatArray) -> Sim3:
    """``sim`` followed by scaling ENU by ``factor`` about ``pivot_in_enu`` (3,)."""
    return Sim3(sim.scale * factor, sim.R, factor * (sim.t - pivot_in_enu) + pivot_in_enu)
