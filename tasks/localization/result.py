"""The outcome of localizing one frame, :class:`LocalizationResult`, and how a solved
camera fills it (quality figures, per-view inliers, uncertainty).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import inliers_per_view
from planetcal.tasks.localization.projection import PARAM_INDEX, PARAM_NAMES
from planetcal.tasks.localization.solve import PoseSolution
from planetcal.tasks.localization.uncertainty import position_covariance

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class InlierSet:
    """The solved camera's inlier correspondences: frame pixels ``uv`` (N, 2) (centres at
    +0.5), the site's points ``xyz_enu`` (N, 3) in ENU metres, and each one's reprojection
    error through the solved camera ``error_px`` (N,) in pixels."""

    uv: FloatArray
    xyz_enu: FloatArray
    error_px: FloatArray

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write ``path`` (an ``.npz``) atomically; returns it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, uv=self.uv, xyz_enu=self.xyz_enu, error_px=self.error_px)
        tmp.replace(path)
        return path

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> InlierSet:
        """The set written by :meth:`write`; raises ValueError for a file that is not one."""
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                out = cls(np.asarray(z["uv"], np.float64), np.asarray(z["xyz_enu"], np.float64),
                          np.asarray(z["error_px"], np.float64))  # fmt: skip
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path} is not an inlier file: {e}") from e
        n = len(out.error_px)
        if out.uv.shape != (n, 2) or out.xyz_enu.shape != (n, 3):
            raise ValueError(f"{path}: inlier arrays of shapes {out.uv.shape}, "
                             f"{out.xyz_enu.shape}, {out.error_px.shape} do not agree")  # fmt: skip
        return out


def inlier_set(sol: PoseSolution, uv: FloatArray, xyz_enu: FloatArray) -> InlierSet:
    """The inliers of ``sol`` among correspondences ``uv`` (N, 2) px / ``xyz_enu`` (N, 3) m,
    with their reprojection errors through its camera (NaN where a point projects behind it
    or beyond the distortion's range)."""
    keep = np.asarray(sol.inliers, dtype=bool)
    uv_in = np.asarray(uv, np.float64)[keep]
    xyz_in = np.asarray(xyz_enu, np.float64)[keep]
    proj, valid = sol.intrinsics.project(xyz_in @ sol.R_cam_from_enu.T + sol.t_cam_from_enu)
    err = np.linalg.norm(proj - uv_in, axis=1)
    err[~valid] = np.nan
    return InlierSet(uv_in, xyz_in, err)


@dataclass
class LocalizationResult:
    """Outcome of localizing one frame.

    ``R_cam_from_enu`` (3, 3), ``t_cam_from_enu`` (3,) metres; ``intrinsics`` the refined
    OpenCV camera. Sigmas are 1-sigma: from the adjustment's covariance here
    (:func:`fill_result`), then made honest by
    :func:`planetcal.tasks.localization.uncertainty.apply_site_uncertainty`:
    ``focal_sigma_px`` the larger of the covariance's and the leave-one-view-out
    jackknife's (``focal_sigma_jackknife_px``), inflated; ``position_sigma_m`` the
    adjustment's (kept in ``position_sigma_local_m``) with the site's GPS placement and
    scale added.
    """

    ok: bool
    reason: str = ""
    width: int = 0
    height: int = 0
    intrinsics: CameraIntrinsics | None = None
    R_cam_from_enu: FloatArray | None = None
    t_cam_from_enu: FloatArray | None = None
    num_keypoints: int = 0
    num_correspondences: int = 0
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    reprojection_error_px: float = float("nan")  # RMS over inliers
    matched_views: int = 0
    retrieved_views: list[str] = field(default_factory=list)
    view_inliers: dict[str, int] = field(default_factory=dict)
    focal_sigma_px: float = float("nan")
    # Leave-one-view-out spread of the focal (px; see view_jackknife_focal_sigma).
    focal_sigma_jackknife_px: float = float("nan")
    position_sigma_m: float = float("nan")
    # The camera centre's sigma (m) from the adjustment alone, within the site model.
    position_sigma_local_m: float = float("nan")
    rotation_sigma_deg: float = float("nan")  # total rotation angle, 1-sigma
    principal_point_sigma_px: float = float("nan")  # RMS of the cx and cy sigmas
    # Whether the one-image bundle adjustment refined every parameter the config frees
    # (principal point and tangential terms included): with too few inliers, or after a
    # refit with the principal point centred, it did not, and the camera is as RANSAC and
    # the first rounds left it (cx, cy at the frame centre, p1 = p2 = 0).
    refined: bool = False
    # Median over the inliers of the smallest angle (deg) between the camera's ray to a
    # 3D point and the rays of the site's views that observed it (NaN: not measured).
    viewpoint_change_deg: float = float("nan")
    param_sigmas: dict[str, float] = field(default_factory=dict)
    prior_latlon: tuple[float, float] | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    plausible: bool = True  # the plausibility check passed (or none ran)
    # Inliers and matched views before guided matching over every view (the evidence the
    # fallbacks go by; -1: not localized).
    base_inliers: int = -1
    base_matched_views: int = -1
    attempts: list[str] = field(default_factory=list)  # "retrieval", then fallbacks tried
    # The solution's inliers, for pictures of the calibration; arrays, so never in
    # summary() or a record.
    inliers: InlierSet | None = None

    @property
    def center_in_enu(self) -> FloatArray | None:
        """Camera centre in ENU metres (3,)."""
        if self.R_cam_from_enu is None or self.t_cam_from_enu is None:
            return None
        return np.asarray(-self.R_cam_from_enu.T @ self.t_cam_from_enu, dtype=np.float64)

    def summary(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "ok": self.ok,
            "reason": self.reason,
            "num_keypoints": self.num_keypoints,
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "inlier_ratio": self.inlier_ratio,
            "reprojection_error_px": self.reprojection_error_px,
            "matched_views": self.matched_views,
            "focal_sigma_px": self.focal_sigma_px,
            "position_sigma_m": self.position_sigma_m,
            "position_sigma_local_m": self.position_sigma_local_m,
            "rotation_sigma_deg": self.rotation_sigma_deg,
            "principal_point_sigma_px": self.principal_point_sigma_px,
            "refined": self.refined,
            "viewpoint_change_deg": self.viewpoint_change_deg,
        }
        if self.intrinsics is not None:
            d["intrinsics"] = self.intrinsics.to_dict()
        return d


def fill_result(
    res: LocalizationResult, sol: PoseSolution, views: list[list[str]], cfg: LocalizationConfig
) -> None:
    """Copy a solution's camera, quality figures and uncertainty into ``res`` (ok=True)."""
    res.ok = True
    res.reason = ""
    res.width, res.height = sol.intrinsics.width, sol.intrinsics.height
    res.intrinsics = sol.intrinsics
    res.R_cam_from_enu = sol.R_cam_from_enu
    res.t_cam_from_enu = sol.t_cam_from_enu
    res.num_correspondences = len(sol.inliers)
    res.num_inliers = int(sol.inliers.sum())
    res.inlier_ratio = res.num_inliers / max(len(sol.inliers), 1)
    res.reprojection_error_px = sol.rms_px
    res.view_inliers = inliers_per_view(sol.inliers, views)
    res.matched_views = sum(
        1 for n in res.view_inliers.values() if n >= cfg.min_view_correspondences
    )
    res.param_sigmas = {n: sol.sigma(n) for n in PARAM_NAMES}
    res.focal_sigma_px = float(np.hypot(sol.sigma("fx"), sol.sigma("fy")) / np.sqrt(2.0))
    res.position_sigma_local_m = float(np.sqrt(max(np.trace(position_covariance(sol)), 0.0)))
    res.position_sigma_m = res.position_sigma_local_m
    rot = sol.covariance[8:11, 8:11]
    res.rotation_sigma_deg = float(np.degrees(np.sqrt(max(np.trace(rot), 0.0))))
    res.principal_point_sigma_px = float(np.hypot(sol.sigma("cx"), sol.sigma("cy")) / np.sqrt(2.0))
    res.refined = fully_refined(sol, cfg)


def fully_refined(sol: PoseSolution, cfg: LocalizationConfig) -> bool:
    """Whether the adjustment freed every intrinsic ``cfg`` asks it to refine."""
    wanted = ["fx"]
    if cfg.refine_principal_point:
        wanted += ["cx", "cy"]
    if cfg.refine_tangential:
        wanted += ["p1", "p2"]
    return all(bool(sol.free[PARAM_INDEX[n]]) for n in wanted)
