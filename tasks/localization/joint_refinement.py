"""Joint refinement of a localized frame with the site's 3D points (the paper's last step).

The one-image adjustment of :mod:`planetcal.tasks.localization.refine` holds the site's
3D points constant, so their errors (a point triangulated from street level is least
certain along the street views' rays) pass straight into the frame's intrinsics: a
principal point or a focal length bends to absorb a few points that sit wrong. Here the frame's inlier points are
freed, each held by its observations in every site view of its track, and the frame's
camera is refined with them, so that a point the frame sees from a new angle can settle
where both the frame and the views agree.

The site's views stay as they are: they were adjusted together, rig frames kept, when the
site was built, and they fix the gauge (position, rotation and scale of the model) without
a prior. This is a bundle adjustment of the frame and its points with the views held
constant; the points no frame inlier reaches are unaffected by it and left out.

Also here: :func:`jointly_refined`, the localization's last step, which keeps the camera
before the refinement where the refinement fails or gives an implausible camera.

Shapes: ``uv`` (N, 2) distorted pixels, pixel centres at +0.5 as COLMAP's; ``xyz``
(N, 3) ENU metres; the frame's parameters the 14-vector of
:data:`planetcal.tasks.localization.projection.PARAM_NAMES`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import Correspondences, SiteLike
from planetcal.tasks.localization.projection import (
    PARAM_NAMES,
    camera_from_params,
    params_from_camera,
    project_params,
)
from planetcal.tasks.localization.refine import prior_residuals
from planetcal.tasks.localization.solve import LocalizationError, PoseSolution, lens_plausible
from planetcal.tasks.localization.vertical_lines import SegmentResiduals, select_vertical
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

FloatArray = NDArray[np.float64]
_N = len(PARAM_NAMES)


@dataclass(frozen=True)
class ViewObservations:
    """Every site-view observation of a set of 3D points.

    ``point`` (M,) index into the points; ``uv`` (M, 2) pixels in the view;
    ``R`` (M, 3, 3) and ``t`` (M, 3) the view's cam_from_enu; ``fx fy cx cy k1`` (M,) the
    view's camera (k1 radial, zero for pinhole views); ``scale`` (M,) the view's width
    / 1000."""

    point: NDArray[np.int64]
    uv: FloatArray
    R: FloatArray
    t: FloatArray
    K: FloatArray  # (M, 5): fx, fy, cx, cy, k1
    scale: FloatArray


def view_observations(rec: Any, point3D_ids: NDArray[np.int64]) -> ViewObservations:
    """The observations of ``point3D_ids`` in the posed views of ``rec`` (a
    pycolmap.Reconstruction in ENU metres). Raises ValueError for a camera model other
    than the pinhole or one-term radial models the site's cut views use."""
    poses: dict[int, tuple[FloatArray, FloatArray, FloatArray, float]] = {}
    point, uv, Rs, ts, Ks, scales = [], [], [], [], [], []
    for i, pid in enumerate(point3D_ids):
        for el in rec.point3D(int(pid)).track.elements:
            image_id = int(el.image_id)
            if image_id not in poses:
                image = rec.image(image_id)
                if not image.has_pose:
                    continue
                cam = rec.camera(image.camera_id)
                pose = image.cam_from_world()
                poses[image_id] = (
                    np.asarray(pose.rotation.matrix(), dtype=np.float64),
                    np.asarray(pose.translation, dtype=np.float64),
                    _view_K(cam),
                    cam.width / 1000.0,
                )
            R, t, K, s = poses[image_id]
            point.append(i)
            uv.append(np.asarray(rec.image(image_id).point2D(int(el.point2D_idx)).xy))
            Rs.append(R)
            ts.append(t)
            Ks.append(K)
            scales.append(s)
    if not point:
        return ViewObservations(
            np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3, 3)), np.zeros((0, 3)),
            np.zeros((0, 5)), np.zeros(0),
        )  # fmt: skip
    return ViewObservations(
        np.asarray(point, dtype=np.int64), np.asarray(uv, dtype=np.float64),
        np.asarray(Rs), np.asarray(ts), np.asarray(Ks), np.asarray(scales),
    )  # fmt: skip


def _view_K(cam: Any) -> FloatArray:
    p = [float(x) for x in cam.params]
    name = cam.model_name
    if name == "PINHOLE":
        return np.array([p[0], p[1], p[2], p[3], 0.0])
    if name == "SIMPLE_PINHOLE":
        return np.array([p[0], p[0], p[1], p[2], 0.0])
    if name == "SIMPLE_RADIAL":
        return np.array([p[0], p[0], p[1], p[2], p[3]])
    raise ValueError(f"site view camera model {name} is not supported by the joint refinement")


def project_views(obs: ViewObservations, xyz: FloatArray) -> FloatArray:
    """Pixels (M, 2) of the points ``xyz`` (P, 3) in their observing views."""
    pc = np.einsum("mij,mj->mi", obs.R, xyz[obs.point]) + obs.t
    z = np.where(np.abs(pc[:, 2]) < 1e-9, 1e-9, pc[:, 2])
    x, y = pc[:, 0] / z, pc[:, 1] / z
    radial = 1.0 + obs.K[:, 4] * (x * x + y * y)
    return np.stack(
        [obs.K[:, 0] * x * radial + obs.K[:, 2], obs.K[:, 1] * y * radial + obs.K[:, 3]], axis=-1
    )


def refine_with_site_points(
    sol: PoseSolution,
    corr: Correspondences,
    rec: Any,
    cfg: LocalizationConfig = LocalizationConfig(),
    max_iterations: int = 50,
    vertical_segments: FloatArray | None = None,
) -> tuple[PoseSolution, FloatArray]:
    """The frame's camera and its inlier points refined together, the site's views fixed.

    ``sol`` solved from ``corr``; ``rec`` the site's pycolmap.Reconstruction (ENU metres)
    that ``corr.point3D_ids`` index. The frame's free parameters stay those of ``sol``
    (with its priors); the inlier set stays ``sol.inliers``; points seen by fewer than two
    views are held. Each residual is weighed as a pixel of its own image, in the frame's
    pixels (a view 1024 px wide and a frame 1920 px wide: a view pixel counts 1.9 frame
    pixels), under the same robust loss.

    Levenberg-Marquardt on the Schur complement of the points: each point's 3x3 block is
    eliminated, leaving a system in the camera's parameters alone, so an iteration costs
    about as much as the one-image adjustment (a generic sparse solver needed more than
    1,000 evaluations on a site of 190 points and 2,700 view observations).

    ``vertical_segments`` (S, 2, 2): frame segments taken for images of vertical lines
    (:mod:`planetcal.tasks.localization.vertical_lines`); each adds a residual on the camera alone, weighed
    ``cfg.vertical_line_weight`` times a frame pixel.

    Returns the refined solution (its covariance the frame block, marginalised over the
    points) and the refined inlier points (K, 3), in the order of ``sol.inliers``'s
    True entries. Raises LocalizationError when the refined camera is invalid.
    """
    inl = np.flatnonzero(sol.inliers)
    uv = corr.uv[inl]
    width, height = sol.intrinsics.width, sol.intrinsics.height
    scale = width / 1000.0
    obs = view_observations(rec, corr.point3D_ids[inl])
    view_weight = scale / obs.scale  # view pixels into frame pixels
    free = sol.free.copy()
    free_idx = np.flatnonzero(free)
    tie_fy = not free[PARAM_NAMES.index("fy")]
    n_pts, n_cam = len(inl), len(free_idx)
    # A point seen by fewer than two of the site's views has no depth of its own in the
    # site: freed, the frame alone would place it, and it would stop constraining the
    # frame. Such points stay where they are.
    held = np.bincount(obs.point, minlength=n_pts) < 2
    delta = cfg.loss_scale_px * scale
    huber = cfg.robust_loss == "huber"

    def full(p: FloatArray) -> FloatArray:
        q = p.copy()
        if tie_fy:
            q[1] = q[0]
        return q

    def frame_res(p: FloatArray, pts: FloatArray) -> FloatArray:  # (K, 2)
        return project_params(full(p), pts) - uv

    def view_res(pts: FloatArray) -> FloatArray:  # (M, 2)
        return (project_views(obs, pts) - obs.uv) * view_weight[:, None]

    segs = np.zeros((0, 2, 2)) if vertical_segments is None else vertical_segments
    lines = SegmentResiduals(segs, 1.0 / max(cfg.vertical_line_weight, 1e-12))

    def prior_res(p: FloatArray) -> FloatArray:
        # The camera-only residuals: the priors, then the vertical segments.
        q = full(p)
        return np.concatenate([prior_residuals(q, free, width, height, cfg), lines(q)])

    def rho(r: FloatArray) -> float:
        """0.5 * sum of the robust loss, as scipy's least_squares counts its cost."""
        a = np.abs(r)
        if not huber:
            return float(0.5 * np.sum(a**2))
        return float(0.5 * np.sum(np.where(a <= delta, a**2, 2.0 * delta * a - delta**2)))

    def weights(r: FloatArray) -> FloatArray:
        """IRLS weights of the Huber loss, per scalar residual."""
        if not huber:
            return np.ones_like(r)
        a = np.abs(r)
        return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-12))

    p = params_from_camera(sol.intrinsics, sol.R_cam_from_enu, sol.t_cam_from_enu)
    n_priors = len(prior_residuals(full(p), free, width, height, cfg))

    def prior_rho(r: FloatArray) -> float:
        # The segments always pass through the loss: one may be a slanted edge that the
        # camera's error let through.
        pri, lines = r[:n_priors], r[n_priors:]
        return (rho(pri) if cfg.robust_priors else float(0.5 * np.sum(pri**2))) + rho(lines)

    def prior_weights(r: FloatArray) -> FloatArray:
        pri, lines = r[:n_priors], r[n_priors:]
        return np.concatenate(
            [weights(pri) if cfg.robust_priors else np.ones_like(pri), weights(lines)]
        )

    def cost(p: FloatArray, pts: FloatArray) -> float:
        # The priors pass through the loss too unless cfg.robust_priors is off, as in the
        # one-image adjustment.
        return rho(frame_res(p, pts)) + rho(view_res(pts)) + prior_rho(prior_res(p))

    pts = corr.xyz[inl].copy()
    xyz0 = pts.copy()
    c = cost(p, pts)
    lam = 1e-3
    c_prev, step = c, np.inf
    for _ in range(max_iterations):
        rf, rv, rp = frame_res(p, pts), view_res(pts), prior_res(p)
        # Forward-difference Jacobians: the camera's columns through the frame and prior
        # rows; each point's three through its own rows only, so one pass moves them all.
        Jc = np.empty((n_pts, 2, n_cam))
        Jpc = np.empty((len(rp), n_cam))
        for j, k in enumerate(free_idx):
            h = 1e-6 * max(1.0, abs(p[k]))
            q = p.copy()
            q[k] += h
            Jc[:, :, j] = (frame_res(q, pts) - rf) / h
            Jpc[:, j] = (prior_res(q) - rp) / h
        Jf = np.empty((n_pts, 2, 3))
        Jv = np.empty((len(obs.point), 2, 3))
        for axis in range(3):
            q = pts.copy()
            q[:, axis] += 1e-6 * np.maximum(1.0, np.abs(q[:, axis]))
            hs = q[:, axis] - pts[:, axis]
            Jf[:, :, axis] = (frame_res(p, q) - rf) / hs[:, None]
            Jv[:, :, axis] = (view_res(q) - rv) / hs[obs.point, None]
        wf, wv = weights(rf), weights(rv)
        wp = prior_weights(rp)
        # Normal equations: U (camera), V (3x3 per point), W (camera x point), gradients.
        U = np.einsum("kia,ki,kib->ab", Jc, wf, Jc) + Jpc.T @ (wp[:, None] * Jpc)
        gc = -np.einsum("kia,ki,ki->a", Jc, wf, rf) - Jpc.T @ (wp * rp)
        V = np.einsum("kia,ki,kib->kab", Jf, wf, Jf)
        np.add.at(V, obs.point, np.einsum("mia,mi,mib->mab", Jv, wv, Jv))
        gp = -np.einsum("kia,ki,ki->ka", Jf, wf, rf)
        np.add.at(gp, obs.point, -np.einsum("mia,mi,mi->ma", Jv, wv, rv))
        W = np.einsum("kia,ki,kib->kab", Jc, wf, Jf)  # (K, n_cam, 3)
        improved = False
        for _ in range(10):
            Ud = U + lam * np.diag(np.diag(U))
            Vd = V + lam * np.einsum("kaa->ka", V)[:, :, None] * np.eye(3)
            Vinv = np.linalg.inv(Vd + 1e-12 * np.eye(3))
            Vinv[held] = 0.0
            WVinv = np.einsum("kab,kbc->kac", W, Vinv)
            S = Ud - np.einsum("kac,kdc->ad", WVinv, W)
            b = gc - np.einsum("kac,kc->a", WVinv, gp)
            try:
                dc = np.linalg.solve(S, b)
            except np.linalg.LinAlgError:
                dc = np.linalg.lstsq(S, b, rcond=None)[0]
            dp = np.einsum("kab,kb->ka", Vinv, gp - np.einsum("kab,a->kb", W, dc))
            q = p.copy()
            q[free_idx] += dc
            c_new = cost(q, pts + dp)
            if c_new < c:
                improved = True
                step = float(np.max(np.abs(dc) / np.maximum(np.abs(p[free_idx]), 1.0)))
                p, pts, c_prev, c = q, pts + dp, c, c_new
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or (c_prev - c) < 1e-9 * c_prev or step < 1e-10:
            break
    # Frame block of s^2 (J^T J)^-1 at the solution: the undamped Schur complement.
    n_res = 2 * n_pts + 2 * len(obs.point) + len(prior_res(p))
    dof = max(n_res - n_cam - 3 * int((~held).sum()), 1)
    V0inv = np.linalg.pinv(V)
    V0inv[held] = 0.0
    S0 = U - np.einsum("kac,kdc->ad", np.einsum("kab,kbc->kac", W, V0inv), W)
    cov = np.zeros((_N, _N))
    cov[np.ix_(free_idx, free_idx)] = 2.0 * c / dof * np.linalg.pinv(S0)
    if tie_fy:
        cov[1, :], cov[:, 1] = cov[0, :], cov[:, 0]
    p = full(p)
    try:
        intr, R, t = camera_from_params(p, width, height)
    except ValueError as e:
        raise LocalizationError(f"joint refinement produced an invalid camera: {e}") from e
    err = np.linalg.norm(frame_res(p, pts), axis=1)
    moved = np.linalg.norm(pts - xyz0, axis=1)
    log.debug(
        "joint refinement: %d points, %d view observations; points moved median %.3f m, "
        "max %.3f m; frame rms %.2f px",
        n_pts, len(obs.point), float(np.median(moved)), float(moved.max()),
        float(np.sqrt(np.mean(err**2))),
    )  # fmt: skip
    refined = PoseSolution(
        intrinsics=intr,
        R_cam_from_enu=R,
        t_cam_from_enu=t,
        inliers=sol.inliers.copy(),
        rms_px=float(np.sqrt(np.mean(err**2))),
        covariance=cov,
        free=free,
    )
    return refined, pts


def jointly_refined(
    sol: PoseSolution,
    corr: Correspondences,
    site: SiteLike,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
    segments: FloatArray | None = None,
) -> PoseSolution:
    """``sol`` refined with its points freed (:func:`refine_with_site_points`), or ``sol``
    itself where that fails or gives an implausible camera. ``segments`` (S, 2, 2): the
    frame's line segments, of which those the camera takes for vertical (chosen again at
    each angle of ``cfg.vertical_line_select_deg``) join the refinement."""
    try:
        refined, _ = refine_with_site_points(sol, corr, site.reconstruction, cfg)
        if segments is not None and len(segments):
            for max_angle in cfg.vertical_line_select_deg:
                current = params_from_camera(
                    refined.intrinsics, refined.R_cam_from_enu, refined.t_cam_from_enu
                )
                vertical = select_vertical(current, segments, max_angle)
                # From the camera before the refinement, so that each angle's segments
                # decide the camera from one start.
                refined, _ = refine_with_site_points(
                    sol, corr, site.reconstruction, cfg, vertical_segments=vertical
                )
                log.debug("joint refinement within %.1f deg: %d vertical segments of %d",
                          max_angle, len(vertical), len(segments))  # fmt: skip
    except (LocalizationError, ValueError) as e:
        log.info("joint refinement skipped: %s", e)
        return sol
    width, height = refined.intrinsics.width, refined.intrinsics.height
    refined_params = params_from_camera(
        refined.intrinsics, refined.R_cam_from_enu, refined.t_cam_from_enu
    )
    if not lens_plausible(refined_params, width, height, cfg):
        log.info("joint refinement gave an implausible lens; kept the camera before it")
        return sol
    if plausible is not None and plausible(refined) is not None:
        log.info("joint refinement gave an implausible camera; kept the camera before it")
        return sol
    if not refined.intrinsics.is_monotonic_in_frame() and sol.intrinsics.is_monotonic_in_frame():
        # The one-image fit refits a folding lens (see solve_camera); this refinement has
        # no such cascade. On a real photo of the Lund hold-out it doubled k1 (0.05 to
        # 0.10) with k2 < 0, and the gates rejected a camera they accept without it.
        log.info("joint refinement folded the distortion over; kept the camera before it")
        return sol
    return refined
