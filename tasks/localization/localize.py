"""Localize an uncalibrated camera's still frame in a metric site model.

The paper's second half: retrieve the site's views most like the frame, match the frame
to each, lift the matches to 2D-3D correspondences through the views' tracks, estimate
the pose and focal length with RANSAC (pycolmap's P4Pf inside LO-RANSAC), then refine
every OpenCV intrinsic (fx, fy, cx, cy, k1, k2, p1, p2) and the pose by robust least
squares with the 3D points held constant -- a one-image bundle adjustment. Pose refinement
alone cannot move the principal point; this adjustment can, because the points are fixed
in metric ENU coordinates and span depth. Last, the camera is refined once more with its
inlier points freed and held by the site's views.

This module runs those steps for one frame (:func:`localize_frame`) and its fallbacks;
each step lives in its own module of :mod:`planetcal.tasks.localization`: ``frame``
(features of the frame), ``correspondences``, ``solve`` (RANSAC and the staged
refinement), ``refine`` (the adjustment), ``guided``, ``joint_refinement``,
``uncertainty``, ``fallback`` and ``result``.

Everything is in the site's ENU frame (metres); pixels follow :mod:`planetcal.tasks.geo`
(centres at +0.5). ``R_cam_from_enu``/``t_cam_from_enu`` map ENU points into the camera
frame.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import (
    Correspondences,
    SiteLike,
    collect_correspondences,
    inliers_per_view,
)
from planetcal.tasks.localization.fallback import (
    attempt_evidence,
    convincing,
    fallback_attempts,
    fallback_tilts_for,
    is_good,
    prescreened_views,
    prescreens,
    support_of,
)
from planetcal.tasks.localization.frame import (
    extract_frame_parts,
    frame_feature_config,
    pooled,
    read_frame,
)
from planetcal.tasks.localization.guided import guided_round
from planetcal.tasks.localization.joint_refinement import jointly_refined
from planetcal.tasks.localization.result import LocalizationResult, fill_result, inlier_set
from planetcal.tasks.localization.solve import LocalizationError, PoseSolution, solve_camera
from planetcal.tasks.localization.uncertainty import (
    apply_site_uncertainty,
    view_jackknife_focal_sigma,
)
from planetcal.tasks.localization.vertical_lines import detect_segments
from planetcal.tasks.localization.viewpoint import observer_centres, viewpoint_change_deg
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import Features

log = get_logger(__name__)

FloatArray = NDArray[np.float64]


def localize_frame(
    frame: Path | NDArray[np.uint8],
    site: SiteLike,
    cfg: LocalizationConfig = LocalizationConfig(),
    prior_latlon: tuple[float, float] | None = None,
    plausible: Callable[[PoseSolution], str | None] | None = None,
) -> LocalizationResult:
    """Localize a still frame (path or (H, W, 3) RGB array) in ``site``.

    Never raises for the frame's own problems: the result has ``ok=False`` and a reason.
    ``prior_latlon`` (the catalog location) is recorded for the gates, not required.
    ``plausible`` says why a camera cannot be the answer (None: it can), e.g. one below
    the road; an implausible camera's inliers are set aside and RANSAC tries again (up to
    ``cfg.max_hypotheses`` cameras), as a repeated structure can outvote the true one.

    When the first attempt finds no plausible camera with ``cfg.retry_below_inliers``
    inliers from ``cfg.retry_below_views`` matched views, an inlier ratio of
    ``cfg.retry_below_inlier_ratio`` and an RMS within ``cfg.retry_above_rms_px``, the
    fallbacks run in turn (every view of a small site, then simulated tilts too, for
    SIFT: :func:`planetcal.tasks.localization.fallback.fallback_attempts`) and the
    plausible, fully refined result with the best evidence is kept; where it found no camera at all, they
    run only with ``cfg.fallback_without_camera``. Every attempt is refined before they are
    compared, on more than inliers (:func:`planetcal.tasks.localization.fallback.attempt_evidence`).
    """
    from planetcal.tasks.sfm.features import resolve_feature_config

    t0 = time.perf_counter()
    try:
        image = read_frame(Path(frame)) if not isinstance(frame, np.ndarray) else frame
    except ValueError as e:
        return LocalizationResult(ok=False, reason=str(e), prior_latlon=prior_latlon)
    parts_memo: dict[tuple[float, float], Features] = {}
    # Matches of a frame part to a view, shared by the attempts: the fallbacks match the
    # views retrieval already matched, and the tilts' first part is the untilted frame.
    match_memo: dict[tuple[int, str], NDArray[np.int64]] = {}
    # The frame's line segments, found once for every attempt (they depend on the pixels).
    segments = (
        detect_segments(image, cfg.vertical_line_min_length_frac)
        if cfg.joint_refinement and cfg.vertical_line_weight > 0 and cfg.vertical_line_select_deg
        else None
    )
    res = _localize_once(image, site, cfg, prior_latlon, plausible, parts_memo, match_memo,
                         segments)  # fmt: skip
    res.timings_s["read"] = time.perf_counter() - t0 - sum(res.timings_s.values())
    n_views = len(getattr(site, "view_names", []))
    tilts = fallback_tilts_for(cfg, resolve_feature_config(frame_feature_config(
        site.feature_config, cfg)).name)  # fmt: skip
    attempts = fallback_attempts(cfg, n_views, tilts)
    if res.base_inliers < 0 and not cfg.fallback_without_camera and attempts:
        log.info("localization: no camera from the retrieved views (%s); no fallback",
                 res.reason)  # fmt: skip
        attempts = []
    best, best_ok = res, is_good(res, plausible is not None, cfg.retry_above_rms_px)
    tried = ["retrieval"]
    for label, acfg in attempts:
        if convincing(best, best_ok, cfg):
            break
        log.info("localization: %d inliers (%s); retrying with %s",
                 support_of(best)[0], best.reason or "weak", label)  # fmt: skip
        alt = _localize_once(image, site, acfg, prior_latlon, plausible, parts_memo, match_memo,
                             segments)  # fmt: skip
        tried.append(label)
        for k, v in alt.timings_s.items():
            best.timings_s[f"{label}: {k}"] = v
        alt_ok = is_good(alt, plausible is not None, cfg.retry_above_rms_px)
        if attempt_evidence(alt, alt_ok, cfg) > attempt_evidence(best, best_ok, cfg):
            alt.timings_s = best.timings_s
            best, best_ok = alt, alt_ok
    best.attempts = tried
    return best


def _localize_once(
    image: NDArray[np.uint8],
    site: SiteLike,
    cfg: LocalizationConfig,
    prior_latlon: tuple[float, float] | None,
    plausible: Callable[[PoseSolution], str | None] | None,
    parts_memo: dict[tuple[float, float], Features],
    match_memo: dict[tuple[int, str], NDArray[np.int64]] | None = None,
    segments: FloatArray | None = None,
) -> LocalizationResult:
    """One localization attempt of the decoded frame (see :func:`localize_frame`);
    ``segments`` (S, 2, 2) the frame's line segments for the joint refinement."""
    from planetcal.tasks.sfm.features import get_matcher

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    height, width = image.shape[:2]
    res = LocalizationResult(ok=False, width=width, height=height, prior_latlon=prior_latlon)
    fcfg = frame_feature_config(site.feature_config, cfg)
    parts = extract_frame_parts(image, fcfg, cfg.frame_scales, cfg.frame_tilts, parts_memo)
    feats = pooled(parts)
    res.num_keypoints = len(feats)
    timings["extract"] = time.perf_counter() - t0
    if len(feats) < cfg.min_correspondences:
        res.reason = f"only {len(feats)} keypoints in the frame (blank, blurred or featureless)"
        res.timings_s = timings
        return res
    t1 = time.perf_counter()
    skip: frozenset[str] = frozenset()
    if cfg.min_view_pitch_deg is not None and hasattr(site, "views_below_pitch"):
        skip = site.views_below_pitch(cfg.min_view_pitch_deg)
    all_views = [str(v) for v in getattr(site, "view_names", []) if v not in skip]
    if all_views and len(all_views) <= cfg.match_all_views_up_to:
        # Retrieval order first (for the record), then the rest.
        ranked = site.retrieve(feats, cfg.top_k, skip)
        in_ranked = set(ranked)
        rest = [v for v in all_views if v not in in_ranked]
        if 0 < cfg.fallback_prescreen_views < len(rest) and prescreens(fcfg, cfg):
            rest = prescreened_views(feats, site, rest, cfg.fallback_prescreen_views,
                                     cfg.fallback_prescreen_ratio)  # fmt: skip
        views = ranked + rest
    else:
        views = site.retrieve(feats, cfg.top_k, skip)
    res.retrieved_views = list(views)
    corr = collect_correspondences(parts, site, list(views), get_matcher(fcfg), match_memo)
    timings["match"] = time.perf_counter() - t1
    res.num_correspondences = len(corr.uv)
    t2 = time.perf_counter()
    try:
        candidates = _seed_solutions(corr, width, height, cfg, plausible)
    except LocalizationError as e:
        res.reason = str(e)
        res.timings_s = timings
        return res
    timings["solve"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    guided: list[tuple[PoseSolution, Correspondences]] = []
    for sol, corr in candidates:
        for radius in cfg.guided_radii_px:
            # Guided matching: project the retrieved views' 3D points with the current
            # camera and match each only to frame keypoints near its projection. Far more
            # true matches survive than in unguided image-to-image matching across the
            # pole-to-street change of viewpoint.
            sol, corr, grown = guided_round(feats, site, list(views), sol, corr, radius, cfg,
                                            plausible)  # fmt: skip
            if not grown:
                break
        guided.append((sol, corr))
    # The plausible camera with the most inliers, then the lowest RMS (the order in which
    # solve_camera compares its RANSAC seeds, after the guided rounds).
    sol, corr = max(
        guided,
        key=lambda sc: (
            plausible is None or plausible(sc[0]) is None,
            int(sc[0].inliers.sum()),
            -sc[0].rms_px,
        ),
    )
    if len(guided) > 1:
        log.debug("seeds after guided matching: %s inliers",
                  [int(g[0].inliers.sum()) for g in guided])  # fmt: skip
    # What the matched views support decides the fallbacks and which attempt wins, and the
    # jackknife refits over them: the extension below finds points near any camera's
    # projections, a wrong one's too.
    base_sol, base_corr = sol, corr
    res.base_inliers = int(sol.inliers.sum())
    res.base_matched_views = _matched_views(sol, corr.views, cfg)
    matched = set(views)
    others = [v for v in getattr(site, "view_names", []) if v not in matched]
    if cfg.guided_all_views and cfg.guided_radii_px and others:
        sol, corr, _ = guided_round(feats, site, list(views) + others, sol, corr,
                                    cfg.guided_radii_px[-1], cfg, plausible)  # fmt: skip
    timings["guided"] = time.perf_counter() - t3
    if cfg.joint_refinement:
        t5 = time.perf_counter()
        sol = jointly_refined(sol, corr, site, cfg, plausible, segments)
        timings["joint"] = time.perf_counter() - t5
    fill_result(res, sol, corr.views, cfg)
    res.inliers = inlier_set(sol, corr.uv, corr.xyz)
    centre = res.center_in_enu
    if centre is not None:
        ids = corr.point3D_ids[sol.inliers]
        res.viewpoint_change_deg = viewpoint_change_deg(
            centre, corr.xyz[sol.inliers], observer_centres(site.reconstruction, ids)
        )
    if cfg.jackknife_focal:
        t4 = time.perf_counter()
        # From the camera the site's points gave as built, before the extension: started
        # from the jointly refined one, the refits of a demo camera 4 % off in focal stayed
        # in its basin (sigma 6 px against 56 px) and the gate let it through.
        res.focal_sigma_jackknife_px = view_jackknife_focal_sigma(
            base_sol, base_corr, cfg, cfg.min_view_correspondences
        )
        if np.isfinite(res.focal_sigma_jackknife_px):
            # The reported sigma (and the gate's) is the larger of the two: on the demo a
            # camera 4 % off in focal claimed 0.5 % from the covariance, 9.2 % here; the
            # right synthcutc cameras stay within 2.5 %.
            res.focal_sigma_px = max(res.focal_sigma_px, res.focal_sigma_jackknife_px)
        timings["jackknife"] = time.perf_counter() - t4
    apply_site_uncertainty(res, site, cfg)
    res.plausible = plausible is None or plausible(sol) is None
    res.timings_s = timings
    log.info(
        "localized frame: %d/%d inliers, %d views, f=%.1f px, rms %.2f px",
        res.num_inliers, res.num_correspondences, res.matched_views,
        sol.intrinsics.fx, res.reprojection_error_px,
    )  # fmt: skip
    return res


def _matched_views(sol: PoseSolution, views: list[list[str]], cfg: LocalizationConfig) -> int:
    """Views with at least ``cfg.min_view_correspondences`` of the solution's inliers."""
    per_view = inliers_per_view(sol.inliers, views)
    return sum(1 for n in per_view.values() if n >= cfg.min_view_correspondences)


def _subset(corr: Correspondences, keep: NDArray[np.bool_]) -> Correspondences:
    idx = np.flatnonzero(keep)
    return Correspondences(
        corr.uv[idx], corr.xyz[idx], corr.point3D_ids[idx], [corr.views[i] for i in idx]
    )


def _seed_solutions(
    corr: Correspondences,
    width: int,
    height: int,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
) -> list[tuple[PoseSolution, Correspondences]]:
    """:func:`_plausible_solution` from each RANSAC seed when ``cfg.seeds_through_guided``
    (one per distinct inlier set, in seed order), else from the best of the seeds.
    Raises the first seed's LocalizationError when no seed gives a camera."""
    if not cfg.seeds_through_guided or cfg.ransac_restarts <= 1:
        return [_plausible_solution(corr, width, height, cfg, plausible)]
    out: list[tuple[PoseSolution, Correspondences]] = []
    seen: set[bytes] = set()
    first_error: LocalizationError | None = None
    for k in range(cfg.ransac_restarts):
        one = dataclasses.replace(cfg, ransac_seed=cfg.ransac_seed + k, ransac_restarts=1)
        try:
            sol, sub = _plausible_solution(corr, width, height, one, plausible)
        except LocalizationError as e:
            first_error = first_error or e
            continue
        # The inlier pairs themselves: sequential RANSAC may have solved from a subset.
        key = sub.point3D_ids[sol.inliers].tobytes() + sub.uv[sol.inliers].tobytes()
        if key in seen:
            continue
        seen.add(key)
        out.append((sol, sub))
    if not out:
        assert first_error is not None
        raise first_error
    return out


def _plausible_solution(
    corr: Correspondences,
    width: int,
    height: int,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
) -> tuple[PoseSolution, Correspondences]:
    """Sequential RANSAC: the first plausible camera, each implausible one's inliers set
    aside before the next try; when none is plausible, the first (the gates reject it).
    Returns the solution and the correspondences it was solved from."""
    first: tuple[PoseSolution, Correspondences] | None = None
    remaining = np.ones(len(corr.uv), dtype=bool)
    for attempt in range(max(1, cfg.max_hypotheses)):
        sub = _subset(corr, remaining)
        try:
            sol = solve_camera(sub.uv, sub.xyz, width, height, cfg)
        except LocalizationError:
            if first is None:
                raise
            break
        why = plausible(sol) if plausible is not None else None
        if why is None:
            return sol, sub
        log.info("camera hypothesis %d (%d inliers) is implausible: %s", attempt + 1,
                 int(sol.inliers.sum()), why)  # fmt: skip
        if first is None:
            first = (sol, sub)
        remaining[np.flatnonzero(remaining)[sol.inliers]] = False
    assert first is not None
    return first
