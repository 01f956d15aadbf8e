"""The fallbacks of a localization whose retrieved views gave no convincing camera: when
they run, what they try (every view of a small site, simulated tilts), and the prescreen
that ranks the views retrieval left out before a costly learned matcher sees them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import SiteLike, view_observed_points
from planetcal.tasks.localization.result import LocalizationResult
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import FeatureConfig, Features, check_feature_names

log = get_logger(__name__)


def fallback_tilts_for(cfg: LocalizationConfig, features: str) -> tuple[float, ...]:
    """The simulated tilts the fallbacks add for frames matched with ``features`` (the
    extractor actually used): none where they would repeat the first attempt's, or for
    learned features unless ``cfg.fallback_tilts_learned``."""
    if not cfg.fallback_tilts or cfg.fallback_tilts == cfg.frame_tilts:
        return ()
    if features != "sift" and not cfg.fallback_tilts_learned:
        return ()
    return cfg.fallback_tilts


def fallback_attempts(
    cfg: LocalizationConfig, n_views: int, tilts: tuple[float, ...]
) -> list[tuple[str, LocalizationConfig]]:
    """The fallbacks to try in turn, each a label and the config of its attempt: every
    view of a site of ``n_views`` views when it has at most ``cfg.fallback_all_views_up_to``
    (then every view with the simulated ``tilts``, when there are any), else the tilts
    alone. ``tilts``: :func:`fallback_tilts_for` the frame's features."""
    attempts: list[tuple[str, LocalizationConfig]] = []
    if 0 < n_views <= cfg.fallback_all_views_up_to:
        attempts.append(("all views", dataclasses.replace(cfg, match_all_views_up_to=n_views)))
        if tilts:
            attempts.append(
                (
                    "all views + tilts",
                    dataclasses.replace(cfg, match_all_views_up_to=n_views, frame_tilts=tilts),
                )
            )
    elif tilts:
        attempts.append(("tilts", dataclasses.replace(cfg, frame_tilts=tilts)))
    return attempts


def convincing(res: LocalizationResult, good: bool, cfg: LocalizationConfig) -> bool:
    """Whether ``res`` (:func:`is_good` when ``good``) needs no further fallback: at least
    ``cfg.retry_below_inliers`` inliers from ``cfg.retry_below_views`` matched views
    (:func:`support_of`), an inlier ratio of ``cfg.retry_below_inlier_ratio`` and views
    that saw its inliers from its side (:func:`views_agree`)."""
    return (
        good
        and views_agree(res, cfg)
        and support_of(res)[0] >= cfg.retry_below_inliers
        and support_of(res)[1] >= cfg.retry_below_views
        and res.inlier_ratio >= cfg.retry_below_inlier_ratio
    )


def support_of(res: LocalizationResult) -> tuple[int, int]:
    """Inliers and matched views the retrieved (or matched) views gave, before guided
    matching over every view."""
    if res.base_inliers >= 0:
        return res.base_inliers, res.base_matched_views
    return res.num_inliers, res.matched_views


def is_good(res: LocalizationResult, checked: bool, max_rms_px: float) -> bool:
    """A camera was found and fully refined (:attr:`LocalizationResult.refined`),
    reprojecting its inliers within ``max_rms_px`` (at 1000 px width), and, where a
    plausibility check ran, it passed."""
    rms_ok = res.reprojection_error_px <= max_rms_px * max(res.width, 1) / 1000.0
    return res.ok and res.refined and rms_ok and (not checked or res.plausible)


def views_agree(res: LocalizationResult, cfg: LocalizationConfig) -> bool:
    """Whether the site's views saw the inliers from within ``cfg.max_viewpoint_change_deg``
    of the camera (:mod:`planetcal.tasks.localization.viewpoint`; True when not measured)."""
    return not res.viewpoint_change_deg > cfg.max_viewpoint_change_deg


def focal_consistent(res: LocalizationResult, cfg: LocalizationConfig) -> bool:
    """Whether the leave-one-view-out refits agree on the focal within
    ``cfg.max_jackknife_focal_frac`` of it (True when no jackknife ran)."""
    if res.intrinsics is None or not res.intrinsics.fx > 0:
        return False
    return not res.focal_sigma_jackknife_px / res.intrinsics.fx > cfg.max_jackknife_focal_frac


def attempt_evidence(
    res: LocalizationResult, good: bool, cfg: LocalizationConfig
) -> tuple[bool, bool, bool, int]:
    """What ranks the attempts of one frame, each refined: :func:`is_good` (``good``), then
    views that agree with the camera's viewpoint, then a focal the view jackknife agrees
    on, and only then the inliers (:func:`support_of`). A wrong camera can gather inliers
    from repeated structure, but not from views on the other side of the street, nor a
    focal that survives leaving out the view that carries it (the issue's camera at fx 292
    px against 1,067 came unrefined from 71 inliers and beat refined fallbacks of 70 and
    69 on the count alone)."""
    return good, views_agree(res, cfg), focal_consistent(res, cfg), support_of(res)[0]


def prescreens(fcfg: FeatureConfig, cfg: LocalizationConfig) -> bool:
    """Whether the frame's features (``fcfg``, as resolved: SIFT stands in for missing
    models) have their all-views fallback prescreened (``cfg.fallback_prescreen_features``)."""
    from planetcal.tasks.sfm.features import resolve_feature_config

    check_feature_names(
        cfg.fallback_prescreen_features, "LocalizationConfig.fallback_prescreen_features"
    )
    return resolve_feature_config(fcfg).name in cfg.fallback_prescreen_features


def prescreened_views(
    feats: Features, site: SiteLike, view_names: list[str], keep: int, ratio: float
) -> list[str]:
    """The ``keep`` of ``view_names`` whose observed 3D points' descriptors have the most
    mutual nearest neighbours (Lowe's ``ratio``) among the frame's keypoints; most first,
    ties in the given order."""
    from planetcal.tasks.sfm.features.sift import MutualNNMatcher

    mnn = MutualNNMatcher(FeatureConfig(name="sift", ratio=ratio))
    counts = []
    for name in view_names:
        _, vdesc = view_observed_points(site, name)
        view = Features(np.zeros((len(vdesc), 2), np.float32), vdesc,
                        np.zeros(len(vdesc), np.float32), (1, 1))  # fmt: skip
        counts.append(len(mnn.match(feats, view)))
    order = sorted(range(len(view_names)), key=lambda i: -counts[i])[:keep]
    log.debug("fallback prescreen: %d of %d views, mutual neighbours %s", keep,
              len(view_names), [counts[i] for i in order])  # fmt: skip
    return [view_names[i] for i in order]
