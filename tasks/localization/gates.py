"""Quality gates: decide whether a localization result can be trusted.

Every gate has an explicit, configurable threshold and, when it fails, a reason of the
form ``"<gate>: <what was measured> <comparison> <threshold>"`` so that people (and SQL)
can tell why a camera was rejected. All gates are evaluated, so one rejection lists every
problem at once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.result import LocalizationResult, fill_result
from planetcal.tasks.localization.solve import PoseSolution
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

GateStatus = Literal["accepted", "rejected", "failed"]


@dataclass(frozen=True)
class GateConfig:
    """Thresholds. Pixel figures are for a 1000 px wide frame and scale with its width."""

    min_keypoints: int = 100  # fewer: blank, sky, blurred or featureless frame
    min_inliers: int = 40
    # Right cameras on synthcutc (SIFT) keep 0.43-0.91 of their correspondences, the Lund
    # photos 0.53-0.59; a wrong camera on the hard world (100 inliers, 5 views, fx 7-8 %
    # off, distances 15 % off) kept 0.21 and passed every other gate.
    min_inlier_ratio: float = 0.30
    max_reprojection_error_px: float = 2.5  # RMS over inliers
    # Views with >= 8 inliers each. On synthcutc (SIFT: with and without the rig, and with
    # a third fewer pairs) every wrong camera that reached 37-53 inliers drew them from at
    # most 2 views (one accepted with a rotation 8 deg off); every right one from 4 or more.
    min_matched_views: int = 3
    min_hfov_deg: float = 20.0
    max_hfov_deg: float = 150.0
    require_monotonic_distortion: bool = True
    min_height_above_road_m: float = 0.5  # camera must be above the road plane
    max_height_above_road_m: float = 100.0
    # Camera within this distance (horizontal, metres) of the catalog location, when known.
    search_radius_m: float = 40.0
    max_position_sigma_m: float = 2.0
    max_focal_sigma_frac: float = 0.05  # sigma(f) / f
    # Principal point within this fraction of the width / height of the frame centre.
    max_principal_offset_frac: float = 0.10
    # |fy / fx - 1| at most this: digital sensors have square pixels. On synthcutc the
    # right cameras came out within 1.4 %; two wrong ones at 5.8 % and 12.5 % (one accepted
    # with fx 18 % off and distances 26 % off). Frames digitised from analog video with
    # non-square pixels (720x480 at 10:11) need it raised to about 0.1.
    max_aspect_deviation: float = 0.04


def site_plane(site: Any) -> tuple[np.ndarray, float] | None:
    """The site's road plane (unit normal (3,), d) or None when it has none."""
    try:
        plane = site.plane
    except Exception:  # a rejected site model raises for its geometry
        return None
    if plane is None:
        return None
    n, d = plane
    n = np.asarray(n, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(n))
    if norm == 0:
        return None
    return n / norm, float(d) / norm


def camera_height_above_plane(result: LocalizationResult, site: Any) -> float | None:
    """Signed distance (metres) of the camera centre above the site's road plane."""
    c = result.center_in_enu
    pl = site_plane(site)
    if c is None or pl is None:
        return None
    n, d = pl
    return float(n @ c + d)


def distance_from_prior_m(result: LocalizationResult, site: Any) -> float | None:
    """Horizontal distance (metres) between the camera centre and the catalog location."""
    c = result.center_in_enu
    frame: EnuFrame | None = getattr(site, "frame", None)
    if c is None or result.prior_latlon is None or frame is None:
        return None
    lat, lon = result.prior_latlon
    p = frame.enu_from_wgs84(lat, lon, frame.alt_m)[0]
    return float(np.hypot(*(c[:2] - p[:2])))


def apply_gates(
    result: LocalizationResult, site: Any, cfg: GateConfig = GateConfig()
) -> tuple[GateStatus, list[str]]:
    """(status, reasons): ``accepted`` with no reasons, else ``rejected`` with one reason
    per failed gate. A site model that is not ``ok`` rejects every camera of the site."""
    reasons: list[str] = []
    site_status = getattr(site, "status", "ok")
    if site_status != "ok":
        site_reason = getattr(site, "reason", "")
        reasons.append(f"site_model: status {site_status!r} {site_reason}".strip())
    if result.num_keypoints < cfg.min_keypoints:
        reasons.append(f"keypoints: {result.num_keypoints} < {cfg.min_keypoints}")
    if result.num_inliers < cfg.min_inliers:
        reasons.append(f"inliers: {result.num_inliers} < {cfg.min_inliers}")
    if not result.ok:
        reasons.append(f"localization: {result.reason}")
        if result.matched_views < cfg.min_matched_views:
            reasons.append(f"matched_views: {result.matched_views} < {cfg.min_matched_views}")
        return "rejected", reasons
    scale = max(result.width, 1) / 1000.0
    if result.inlier_ratio < cfg.min_inlier_ratio:
        reasons.append(f"inlier_ratio: {result.inlier_ratio:.3f} < {cfg.min_inlier_ratio}")
    max_err = cfg.max_reprojection_error_px * scale
    if not result.reprojection_error_px <= max_err:
        reasons.append(
            f"reprojection_error: {result.reprojection_error_px:.2f} px > {max_err:.2f} px"
        )
    if result.matched_views < cfg.min_matched_views:
        reasons.append(f"matched_views: {result.matched_views} < {cfg.min_matched_views}")
    reasons += geometry_reasons(result, site, cfg)
    cam = result.intrinsics
    if cam is not None:
        f_sigma_frac = result.focal_sigma_px / cam.fx
        if not f_sigma_frac <= cfg.max_focal_sigma_frac:
            reasons.append(
                f"focal_sigma: {result.focal_sigma_px:.1f} px "
                f"({100 * f_sigma_frac:.1f} %) > {100 * cfg.max_focal_sigma_frac:.1f} %"
            )
    if not result.position_sigma_m <= cfg.max_position_sigma_m:
        reasons.append(
            f"position_sigma: {result.position_sigma_m:.2f} m > {cfg.max_position_sigma_m} m"
        )
    if site_plane(site) is None:
        reasons.append("road_plane: the site model has no road plane")
    status: GateStatus = "rejected" if reasons else "accepted"
    if reasons:
        log.info("gates rejected the camera: %s", "; ".join(reasons))
    return status, reasons


def geometry_reasons(result: LocalizationResult, site: Any, cfg: GateConfig) -> list[str]:
    """The gates on what the camera is, not on how well it was measured: field of view,
    principal point near the centre, square pixels, distortion that keeps the frame monotonic, height
    above the road, distance from the catalog location. One reason per failed gate."""
    reasons: list[str] = []
    cam = result.intrinsics
    if cam is not None:
        fov = cam.hfov_deg
        if not cfg.min_hfov_deg <= fov <= cfg.max_hfov_deg:
            reasons.append(
                f"focal: horizontal FoV {fov:.1f} deg outside "
                f"[{cfg.min_hfov_deg}, {cfg.max_hfov_deg}] (fx={cam.fx:.1f} px)"
            )
        off = max(
            abs(cam.cx - cam.width / 2.0) / cam.width, abs(cam.cy - cam.height / 2.0) / cam.height
        )
        if off > cfg.max_principal_offset_frac:
            reasons.append(
                f"principal_point: ({cam.cx:.0f}, {cam.cy:.0f}) px is {100 * off:.1f} % of the "
                f"frame from its centre > {100 * cfg.max_principal_offset_frac:.0f} %"
            )
        aspect = cam.fy / cam.fx if cam.fx > 0 else float("inf")
        if abs(aspect - 1.0) > cfg.max_aspect_deviation:
            reasons.append(
                f"aspect: fy/fx = {aspect:.3f}, more than {100 * cfg.max_aspect_deviation:.0f} % "
                "from square pixels (for analog video with non-square pixels raise "
                "GateConfig.max_aspect_deviation)"
            )
        if cfg.require_monotonic_distortion and not cam.is_monotonic_in_frame():
            reasons.append(
                f"distortion: folds over inside the frame (k1={cam.k1:.4f}, k2={cam.k2:.4f})"
            )
    h = camera_height_above_plane(result, site)
    if h is not None and not cfg.min_height_above_road_m <= h <= cfg.max_height_above_road_m:
        reasons.append(
            f"height_above_road: {h:.2f} m outside "
            f"[{cfg.min_height_above_road_m}, {cfg.max_height_above_road_m}] m"
        )
    dist = distance_from_prior_m(result, site)
    if dist is not None and dist > cfg.search_radius_m:
        reasons.append(
            f"position: {dist:.1f} m from the catalog location > {cfg.search_radius_m} m"
        )
    return reasons


def plausibility_check(
    site: Any, cfg: GateConfig, prior_latlon: tuple[float, float] | None
) -> Callable[[PoseSolution], str | None]:
    """For :func:`planetcal.tasks.localization.localize.localize_frame`: why a candidate
    camera cannot be the answer by :func:`geometry_reasons` (joined), or None."""

    # Distortion is not checked here: a fold-over is the refinement's problem (it refits
    # with fewer terms), and setting a right pose aside for it let RANSAC find a wrong one.
    pose_cfg = dataclasses.replace(cfg, require_monotonic_distortion=False)

    def check(sol: PoseSolution) -> str | None:
        res = LocalizationResult(ok=True, prior_latlon=prior_latlon)
        fill_result(res, sol, [], LocalizationConfig())
        why = geometry_reasons(res, site, pose_cfg)
        return "; ".join(why) if why else None

    return check
