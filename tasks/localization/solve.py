"""A camera from 2D-3D correspondences: RANSAC for the pose with unknown focal (pycolmap's
P4Pf inside LO-RANSAC), then staged refinement rounds of every OpenCV intrinsic and the
pose (:mod:`planetcal.tasks.localization.refine`), with the refits that keep the lens
physical (a distortion that folds the frame over, an implausible principal point).

``uv`` (N, 2) distorted pixels of the frame (centres at +0.5); ``xyz`` (N, 3) ENU metres;
``R_cam_from_enu`` (3, 3) and ``t_cam_from_enu`` (3,) metres map ENU points into the
camera frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.projection import (
    PARAM_INDEX,
    camera_from_params,
    params_from_camera,
    project_params,
)
from planetcal.tasks.localization.refine import adjust_camera, free_mask
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

FloatArray = NDArray[np.float64]


@dataclass
class PoseSolution:
    """Refined camera from correspondences; ``inliers`` (N,) bool over the inputs."""

    intrinsics: CameraIntrinsics
    R_cam_from_enu: FloatArray
    t_cam_from_enu: FloatArray
    inliers: NDArray[np.bool_]
    rms_px: float
    covariance: FloatArray  # (14, 14), zero rows/cols for parameters held fixed
    free: NDArray[np.bool_]  # (14,)

    def sigma(self, name: str) -> float:
        i = PARAM_INDEX[name]
        return float(np.sqrt(max(self.covariance[i, i], 0.0))) if self.free[i] else 0.0


class LocalizationError(RuntimeError):
    """The correspondences do not determine a camera; the message says why."""


def _ransac_pose_focal(
    uv: FloatArray, xyz: FloatArray, width: int, height: int, cfg: LocalizationConfig
) -> tuple[CameraIntrinsics, FloatArray, FloatArray, NDArray[np.bool_]]:
    import pycolmap

    scale = width / 1000.0
    f0 = 0.5 * width / np.tan(np.radians(cfg.initial_hfov_deg) / 2.0)
    cam = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=width, height=height, params=[f0, width / 2.0, height / 2.0]
    )
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.max_error = cfg.ransac_max_error_px * scale
    est.ransac.min_inlier_ratio = cfg.ransac_min_inlier_ratio
    est.ransac.confidence = cfg.ransac_confidence
    est.ransac.max_num_trials = cfg.ransac_max_trials
    est.ransac.random_seed = cfg.ransac_seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    ref.refine_extra_params = False
    ans = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(uv, dtype=np.float64),
        np.ascontiguousarray(xyz, dtype=np.float64),
        cam,
        est,
        ref,
    )
    if ans is None:
        raise LocalizationError(
            f"RANSAC found no pose with unknown focal from {len(uv)} 2D-3D correspondences"
        )
    f = float(cam.params[0])
    if not np.isfinite(f) or f <= 0:
        raise LocalizationError(f"RANSAC returned an invalid focal length {f}")
    pose = ans["cam_from_world"]
    R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
    t = np.asarray(pose.translation, dtype=np.float64)
    intr = CameraIntrinsics(width, height, f, f, width / 2.0, height / 2.0)
    return intr, R, t, np.asarray(ans["inlier_mask"], dtype=bool)


def solve_camera(
    uv: FloatArray,
    xyz: FloatArray,
    width: int,
    height: int,
    cfg: LocalizationConfig = LocalizationConfig(),
    init: PoseSolution | None = None,
) -> PoseSolution:
    """Pose and full OpenCV intrinsics from 2D-3D correspondences.

    uv: (N, 2) distorted pixels of the frame; xyz: (N, 3) ENU metres; outliers allowed.
    ``init``: start from this camera instead of RANSAC (inliers: the pairs it reprojects
    within the RANSAC threshold), for correspondences found with its help.
    Raises :class:`LocalizationError` when no camera fits.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(uv) != len(xyz):
        raise ValueError(f"{len(uv)} pixels but {len(xyz)} points")
    if len(uv) < cfg.min_correspondences:
        raise LocalizationError(
            f"only {len(uv)} 2D-3D correspondences (need {cfg.min_correspondences})"
        )
    scale = width / 1000.0
    if init is None and cfg.ransac_restarts > 1:
        return _best_of_restarts(uv, xyz, width, height, cfg)
    if init is None:
        cam, R, t, inl = _ransac_pose_focal(uv, xyz, width, height, cfg)
    else:
        cam, R, t = init.intrinsics, init.R_cam_from_enu, init.t_cam_from_enu
        err0 = np.linalg.norm(project_params(params_from_camera(cam, R, t), xyz) - uv, axis=1)
        inl = err0 < cfg.ransac_max_error_px * scale
    if int(inl.sum()) < cfg.min_correspondences:
        raise LocalizationError(
            f"RANSAC kept only {int(inl.sum())} inliers (need {cfg.min_correspondences})"
        )
    inl0 = inl.copy()
    params = params_from_camera(cam, R, t)
    cov = np.zeros((14, 14))
    free = free_mask(cfg, 0)
    n_rounds = len(cfg.refine_thresholds_px)
    for rnd, thr in enumerate(cfg.refine_thresholds_px):
        stage = min(2, rnd)
        free = free_mask(cfg, stage, int(inl.sum()))
        params, cov = adjust_camera(params, uv[inl], xyz[inl], free, width, height, cfg)
        err = np.linalg.norm(project_params(params, xyz) - uv, axis=1)
        in_front = _in_front(params, xyz)
        new_inl = (err < thr * scale) & in_front
        if int(new_inl.sum()) < cfg.min_correspondences:
            # A tighter threshold than the model's accuracy: keep the last inlier set.
            log.debug("refinement round %d/%d kept only %d inliers; stopping", rnd + 1,
                      n_rounds, int(new_inl.sum()))  # fmt: skip
            break
        inl = new_inl
    # Final adjustment on the final inlier set.
    free = free_mask(cfg, min(2, n_rounds - 1), int(inl.sum()))
    start = params.copy()
    params, cov = adjust_camera(start, uv[inl], xyz[inl], free, width, height, cfg)
    k1, k2 = params[PARAM_INDEX["k1"]], params[PARAM_INDEX["k2"]]
    if (
        free[PARAM_INDEX["k2"]]
        and k1 < 0.0
        and k2 < _k2_monotonic(k1)
        and not _monotonic(params, width, height)
    ):
        # A barrel lens needs k2 >= 9 k1^2 / 20 to stay monotonic at every radius, and real
        # ones sit near that edge (a synthcutc lens: k1 -0.216, k2 0.026 against 0.021): a
        # fit just past it is the lens, not a fit gone astray. Hold k2 at the edge.
        # Dropping k2 instead folds the frame more, and the cascade below can end with no
        # distortion at 9.7 px RMS and fx 36 % off (seen in a view jackknife refit).
        # k1 grows to make up for the held k2, and may cross the edge again: a few rounds.
        free_k2 = free.copy()
        free_k2[PARAM_INDEX["k2"]] = False
        p_edge = params
        for _ in range(4):
            at_edge = start.copy()
            at_edge[PARAM_INDEX["k1"]] = p_edge[PARAM_INDEX["k1"]]
            at_edge[PARAM_INDEX["k2"]] = _k2_monotonic(p_edge[PARAM_INDEX["k1"]])
            p_edge, cov_edge = adjust_camera(
                at_edge, uv[inl], xyz[inl], free_k2, width, height, cfg
            )
            if _monotonic(p_edge, width, height):
                log.info("distortion folds over (k1=%.3f, k2=%.3f): k2 held at the "
                         "monotonic edge %.4f", k1, k2, p_edge[PARAM_INDEX["k2"]])  # fmt: skip
                params, cov, free = p_edge, cov_edge, free_k2
                break
    for drop in (("k2",), ("k2", "p1", "p2"), ("k1", "k2", "p1", "p2")):
        # Distortion that folds the frame over is the fit bending to points bunched in one
        # part of the frame, not a camera: refit with fewer terms (held at zero).
        if _monotonic(params, width, height):
            break
        log.info("distortion folds over (k1=%.3f, k2=%.3f): refitting without %s",
                 params[PARAM_INDEX["k1"]], params[PARAM_INDEX["k2"]],
                 "/".join(drop))  # fmt: skip
        free = free.copy()
        start = start.copy()
        for name in drop:
            free[PARAM_INDEX[name]] = False
            start[PARAM_INDEX[name]] = 0.0
        params, cov = adjust_camera(start, uv[inl], xyz[inl], free, width, height, cfg)
    if free[PARAM_INDEX["cx"]] and not lens_plausible(params, width, height, cfg):
        log.info("principal point (%.0f, %.0f) px or tangential (%.4f, %.4f) implausible: "
                 "refining again from the first camera with the principal point centred "
                 "and p1 = p2 = 0", params[PARAM_INDEX["cx"]], params[PARAM_INDEX["cy"]],
                 params[PARAM_INDEX["p1"]], params[PARAM_INDEX["p2"]])  # fmt: skip
        # From the first camera, through the staged rounds again: started from the bent
        # solution, the fit with the principal point held stayed in its basin (19 px RMS).
        first = PoseSolution(cam, R, t, inl0, float("nan"), np.zeros((14, 14)), free)
        centred = dataclasses.replace(cfg, refine_principal_point=False, refine_tangential=False)
        return solve_camera(uv, xyz, width, height, centred, init=first)
    err = np.linalg.norm(project_params(params, xyz) - uv, axis=1)
    try:
        intr, R, t = camera_from_params(params, width, height)
    except ValueError as e:
        raise LocalizationError(f"refinement produced an invalid camera: {e}") from e
    return PoseSolution(
        intrinsics=intr,
        R_cam_from_enu=R,
        t_cam_from_enu=t,
        inliers=inl,
        rms_px=float(np.sqrt(np.mean(err[inl] ** 2))),
        covariance=cov,
        free=free,
    )


def _best_of_restarts(
    uv: FloatArray, xyz: FloatArray, width: int, height: int, cfg: LocalizationConfig
) -> PoseSolution:
    """:func:`solve_camera` from ``cfg.ransac_restarts`` RANSAC seeds; the refined camera
    with the most inliers, then the lowest RMS. Raises the first seed's error when none
    gives a camera."""
    best: PoseSolution | None = None
    first_error: LocalizationError | None = None
    for k in range(cfg.ransac_restarts):
        one = dataclasses.replace(cfg, ransac_seed=cfg.ransac_seed + k, ransac_restarts=1)
        try:
            sol = solve_camera(uv, xyz, width, height, one)
        except LocalizationError as e:
            first_error = first_error or e
            continue
        if best is None or (int(sol.inliers.sum()), -sol.rms_px) > (
            int(best.inliers.sum()),
            -best.rms_px,
        ):
            best = sol
    if best is None:
        assert first_error is not None
        raise first_error
    return best


def lens_plausible(params: FloatArray, width: int, height: int, cfg: LocalizationConfig) -> bool:
    """Whether the principal point of ``params`` (14,) lies within
    ``cfg.max_principal_offset_frac`` of the frame centre and its tangential terms within
    ``cfg.max_tangential``: beyond, the fit bent to a wrong or one-sided inlier set."""
    off_x = abs(params[PARAM_INDEX["cx"]] - width / 2.0) / width
    off_y = abs(params[PARAM_INDEX["cy"]] - height / 2.0) / height
    tangential = max(abs(params[PARAM_INDEX["p1"]]), abs(params[PARAM_INDEX["p2"]]))
    return bool(
        max(off_x, off_y) <= cfg.max_principal_offset_frac and tangential <= cfg.max_tangential
    )


def _k2_monotonic(k1: float, margin: float = 1.05) -> float:
    """The k2 (times ``margin``) above which r (1 + k1 r^2 + k2 r^4) increases at every
    radius, for a barrel k1 < 0: the derivative 1 + 3 k1 r^2 + 5 k2 r^4 has no real root
    when 9 k1^2 < 20 k2."""
    return margin * 9.0 * k1 * k1 / 20.0


def _monotonic(params: FloatArray, width: int, height: int) -> bool:
    try:
        cam, _, _ = camera_from_params(params, width, height)
    except ValueError:
        return False
    return bool(cam.is_monotonic_in_frame())


def _in_front(params: FloatArray, xyz: FloatArray) -> NDArray[np.bool_]:
    R = Rotation.from_rotvec(params[8:11]).as_matrix()
    return np.asarray((xyz @ R.T + params[11:14])[:, 2] > 0.0)
