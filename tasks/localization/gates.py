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
    # RMS over inliers. On the worlds the right cameras reproject within 1.22 px per 1,000
    # px of width (42 accepted on synthcutc, the held-out world and ALIKED: 0.65-1.21)
    # and a wrong one came out at 1.95: 1.6 sits between, a quarter above the worst
    # right camera.
    max_reprojection_error_px: float = 1.6
    # Views with >= 8 inliers each. On synthcutc (SIFT: with and without the rig, and with
    # a third fewer pairs) every wrong camera that reached 37-53 inliers drew them from at
    # most 2 views (one accepted with a rotation 8 deg off); every right one from 4 or more.
    min_matched_views: int = 3
    min_hfov_deg: float = 20.0
    # Rectilinear traffic cameras reach about 110 deg (a 2.8 mm lens on a 1/2.7" sensor,
    # the widest fixed bullet cameras sell), PTZ domes at their widest about 60; wider is a
    # fisheye, whose strong barrel distortion (k1 below ``fisheye_k1``) the pinhole
    # field of view understates. The benchmark worlds' right cameras span 42-100 deg; a
    # wrong camera accepted at 146 deg (fx 292 px against 1,067) had an unrefined lens.
    max_hfov_deg: float = 120.0
    max_hfov_fisheye_deg: float = 150.0
    fisheye_k1: float = -0.5
    require_monotonic_distortion: bool = True
    min_height_above_road_m: float = 0.5  # camera must be above the road plane
    max_height_above_road_m: float = 100.0
    # Camera within this distance (horizontal, metres) of the catalog location, when known.
    search_radius_m: float = 40.0
    # The camera's position sigma within the site (LocalizationResult.
    # position_sigma_local_m, calibrated): the site's GPS placement, shared by every camera
    # of the site, is not the camera's measurement. Right cameras on the worlds reach 1.6 m.
    max_position_sigma_m: float = 3.0
    max_focal_sigma_frac: float = 0.05  # sigma(f) / f
    # Principal point within this fraction of the width / height of the frame centre.
    max_principal_offset_frac: float = 0.10
    # |fy / fx - 1| at most this: digital sensors have square pixels. On synthcutc the
    # right cameras came out within 1.4 % (0.56 % in the last builds of synthcutc, the
    # held-out world and ALIKED); wrong ones at 2.5 % (facing the opposite way, fx 12 %
    # off), 5.8 % and 12.5 % (one accepted with fx 18 % off and distances 26 % off). Frames digitised from analog video with
    # non-square pixels (720x480 at 10:11) need it raised to about 0.1.
    max_aspect_deviation: float = 0.02
    # Distortion a traffic camera's lens can have in the OpenCV model: the worlds' right
    # cameras have |k1| <= 0.36, |k2| <= 0.21, |p1|, |p2| <= 0.0031 (real lenses keep |p|
    # near 1e-3); a wrong camera came out at k1 -1.0, k2 2.95. Bounds well outside the
    # right ones, so a strong real barrel lens still passes.
    max_abs_k1: float = 0.8
    max_abs_k2: float = 1.0
    max_abs_tangential: float = 0.006
    # A camera whose adjustment did not refine its principal point and tangential terms
    # (too few inliers, or refit centred) is RANSAC's guess with the first rounds' focal:
    # the camera 72 % off in focal had cx, cy at the frame centre and p1 = p2 = 0.
    require_refined: bool = True
    # Median angle (deg) between the camera's rays to its inliers and the rays of the
    # site's views that observed them (LocalizationResult.viewpoint_change_deg). Matching
    # does not survive much beyond 60-80 deg; a camera facing the opposite way in a street
    # alike both ways sees its inliers from about 180 deg.
    max_viewpoint_change_deg: float = 90.0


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


def site_has_plane(site: Any) -> bool:
    """False only for a site that says it found no road plane (``has_plane``): its cameras
    are gated without the plane (no height gate) and carry no ground-derived fields. A
    site that does not say, yet has no plane, is one whose plane went missing."""
    try:
        return bool(getattr(site, "has_plane", True))
    except Exception:  # a rejected site model raises for its geometry
        return True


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
    per failed gate. A site model that is not ``ok`` rejects every camera of the site; an
    ``ok`` one without a road plane (:func:`site_has_plane`) skips the plane's gates."""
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
    local_sigma = result.position_sigma_local_m
    if not np.isfinite(local_sigma):
        local_sigma = result.position_sigma_m
    if not local_sigma <= cfg.max_position_sigma_m:
        reasons.append(f"position_sigma: {local_sigma:.2f} m > {cfg.max_position_sigma_m} m")
    if cfg.require_refined and not result.refined:
        reasons.append(
            "refinement: the principal point and tangential terms were not refined "
            f"({result.num_inliers} inliers), the lens is RANSAC's guess"
        )
    if result.viewpoint_change_deg > cfg.max_viewpoint_change_deg:
        reasons.append(
            f"viewpoint: inliers seen by the site's views from {result.viewpoint_change_deg:.0f}"
            f" deg away > {cfg.max_viewpoint_change_deg:.0f} deg (facing the wrong way?)"
        )
    reasons += distortion_size_reasons(result, cfg)
    if site_plane(site) is None and site_has_plane(site):
        reasons.append("road_plane: the site model has no road plane")
    status: GateStatus = "rejected" if reasons else "accepted"
    if reasons:
        log.info("gates rejected the camera: %s", "; ".join(reasons))
    return status, reasons


def distortion_size_reasons(result: LocalizationResult, cfg: GateConfig) -> list[str]:
    """The distortion terms beyond what a traffic camera's lens has (one reason, or none).
    Not a plausibility check during the solve: setting a right pose aside for its lens let
    RANSAC find a wrong one, and the refinement refits a bent lens itself."""
    cam = result.intrinsics
    if cam is None:
        return []
    too_large = [
        f"|{name}|={abs(value):.4f} > {bound}"
        for name, value, bound in (
            ("k1", cam.k1, cfg.max_abs_k1),
            ("k2", cam.k2, cfg.max_abs_k2),
            ("p1", cam.p1, cfg.max_abs_tangential),
            ("p2", cam.p2, cfg.max_abs_tangential),
        )
        if abs(value) > bound
    ]
    if not too_large:
        return []
    return [f"distortion: implausible for a traffic camera ({', '.join(too_large)})"]


def geometry_reasons(result: LocalizationResult, site: Any, cfg: GateConfig) -> list[str]:
    """The gates on what the camera is, not on how well it was measured: field of view
    (wider for a fisheye's barrel distortion), principal point near the centre, square
    pixels, distortion that keeps the frame monotonic, height above the road, distance from the catalog location. One reason per failed gate."""
    reasons: list[str] = []
    cam = result.intrinsics
    if cam is not None:
        fov = cam.hfov_deg
        max_fov = cfg.max_hfov_fisheye_deg if cam.k1 <= cfg.fisheye_k1 else cfg.max_hfov_deg
        if not cfg.min_hfov_deg <= fov <= max_fov:
            reasons.append(
                f"focal: horizontal FoV {fov:.1f} deg outside "
                f"[{cfg.min_hfov_deg}, {max_fov}] (fx={cam.fx:.1f} px)"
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
