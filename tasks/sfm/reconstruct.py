"""Reconstruction: street-level imagery -> a metric, geo-registered site model.

:func:`reconstruct_site` is the stage's entry and runs the steps, each in a module of its
own: check and order the imagery (:mod:`planetcal.tasks.sfm.inputs`); cut panoramas into a rig of
perspective views, mask them and extract local features (:mod:`planetcal.tasks.sfm.views`); pairs by
retrieval and GPS/frusta (:mod:`planetcal.tasks.sfm.retrieval`) and their matches; the pycolmap
database (:mod:`planetcal.tasks.sfm.database`); geometric verification and incremental mapping, each
panorama one rig frame with fixed rig-relative poses and fixed intrinsics
(:mod:`planetcal.tasks.sfm.mapping`); dynamic-object rejection by consistency (:mod:`planetcal.tasks.sfm.masks`);
geo-registration to ENU, the capture height as a second scale cue and the road plane
(:mod:`planetcal.tasks.sfm.georegister_site`); and the site model written atomically
(:mod:`planetcal.tasks.sfm.site_model`) under its cache key (:mod:`planetcal.tasks.sfm.cache`). What shapes the
model is :class:`planetcal.tasks.sfm.config.ReconstructionConfig`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

from planetcal.tasks.config import config_dict, config_hash
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.profiling import stage
from planetcal.tasks.sfm.cache import SITE_VERSION, site_cache_key
from planetcal.tasks.sfm.config import PAIR_MATCHERS, ReconstructionConfig
from planetcal.tasks.sfm.database import build_database
from planetcal.tasks.sfm.features import get_extractor, get_matcher, resolve_feature_config
from planetcal.tasks.sfm.features.base import Matcher, check_feature_names
from planetcal.tasks.sfm.features.models import ort_threads_shared_by
from planetcal.tasks.sfm.features.sift import MutualNNMatcher
from planetcal.tasks.sfm.georegister_site import georegister_and_fit_plane
from planetcal.tasks.sfm.inputs import (
    _check_inputs,
    _Image,
    _iso,
    canonical_image_order,
    default_origin,
)
from planetcal.tasks.sfm.mapping import verify_and_map
from planetcal.tasks.sfm.masks import ConsistencyReport, filter_inconsistent_points
from planetcal.tasks.sfm.retrieval import PairReport, RetrievalIndex, select_pairs
from planetcal.tasks.sfm.views import _View, _view_geometry, make_views

log = get_logger(__name__)

_T = TypeVar("_T")
_R = TypeVar("_R")

Status = Literal["ok", "rejected"]
# The reason of a stored site rejected for its road plane alone: a missing plane rejects no
# site, so such a model is built again rather than reused.
_NO_PLANE_REJECTION = "road plane not found"


@dataclass
class SiteResult:
    """What :func:`reconstruct_site` returns: status, reason, where and the statistics."""

    status: Status
    reason: str
    site_dir: Path
    stats: dict[str, Any] = field(default_factory=dict)
    cached: bool = False


def _in_threads(fn: Callable[[_T], _R], items: list[_T], workers: int) -> list[_R]:
    """``[fn(x) for x in items]``, on up to ``workers`` threads (in order).

    The threads do not see the caller's profiler (a context variable): stages that run
    side by side cannot be told apart in process CPU time, so the caller times the whole
    phase (:func:`planetcal.tasks.pipeline.profiling.stage`)."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="recon") as pool:
        return list(pool.map(fn, items))


def pair_matcher_for(cfg: ReconstructionConfig) -> Matcher:
    """The matcher of the site's view pairs (``cfg.pair_matcher``)."""
    if cfg.pair_matcher not in PAIR_MATCHERS:
        raise ValueError(
            f"ReconstructionConfig.pair_matcher={cfg.pair_matcher!r}: choose "
            f"{' or '.join(PAIR_MATCHERS)}"
        )
    used = resolve_feature_config(cfg.features)
    own = cfg.pair_matcher == "features" or (cfg.pair_matcher == "auto" and used.name != "aliked")
    confidence = {name: (depth, width) for name, depth, width in cfg.pair_matcher_confidence}
    check_feature_names(confidence, "ReconstructionConfig.pair_matcher_confidence")
    if own and used.name in confidence:
        depth, width = confidence[used.name]
        return get_matcher(
            dataclasses.replace(cfg.features, depth_confidence=depth, width_confidence=width)
        )
    if own or used.name == "sift":
        return get_matcher(cfg.features)
    if not 0.0 < cfg.pair_mnn_ratio <= 1.0:
        raise ValueError(
            f"ReconstructionConfig.pair_mnn_ratio={cfg.pair_mnn_ratio} must be in (0, 1]"
        )
    return MutualNNMatcher(dataclasses.replace(used, ratio=cfg.pair_mnn_ratio))


def _write_rejected(
    site_dir: Path, reason: str, stats: dict[str, Any], base: dict[str, Any]
) -> SiteResult:
    from planetcal.tasks.sfm.site_model import write_site_atomically

    log.warning("site %s rejected: %s", site_dir, reason)
    doc = dict(base, status="rejected", reason=reason, stats=stats)
    write_site_atomically(site_dir, doc, None)
    return SiteResult("rejected", reason, site_dir, stats)


def reconstruct_site(
    images: list[tuple[ImageryRecord, Path]],
    out_dir: Path,
    cfg: ReconstructionConfig | None = None,
    origin: EnuFrame | None = None,
) -> SiteResult:
    """Build the site model in ``out_dir`` (written atomically) from (record, local file) pairs.

    Reuses an existing model whose cache key (imagery ids + config + origin) matches. Never
    raises for the site's own failure: returns status ``rejected`` with the reason.
    """
    from planetcal.tasks.sfm.site_model import ModelPayload, read_site_json, write_site_atomically

    cfg = cfg or ReconstructionConfig()
    out_dir = Path(out_dir)
    # COLMAP's incremental mapping depends on the order of its images, and callers list
    # them as they selected them (per camera, per provider page). One set of imagery must
    # give one model whoever selected it, so build in a canonical order.
    images = sorted(images, key=canonical_image_order)
    key = site_cache_key(images, cfg, origin)
    old = read_site_json(out_dir)
    if old is not None and str(old.get("reason", "")).startswith(_NO_PLANE_REJECTION):
        old = None
    if old is not None and old.get("cache_key") == key:
        log.info("site model %s is up to date (cache key %s)", out_dir, key)
        return SiteResult(
            old["status"], old.get("reason", ""), out_dir, old.get("stats", {}), cached=True
        )
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    used_features = resolve_feature_config(cfg.features)
    base: dict[str, Any] = {
        "version": SITE_VERSION,
        "cache_key": key,
        "config": config_dict(cfg),
        "config_hash": config_hash(cfg),
        "feature_config": dataclasses.asdict(used_features),
        "imagery": [
            {
                "provider": r.provider,
                "image_id": r.image_id,
                "captured_at": r.captured_at.isoformat() if r.captured_at else None,
                "camera_type": r.camera_type,
            }
            for r, _ in images
        ],
    }
    usable, skipped = _check_inputs(images)
    stats: dict[str, Any] = {
        "images_total": len(images),
        "images_skipped": len(skipped),
        "skipped": skipped,
    }
    n_pano = sum(i.kind == "panorama" for i in usable)
    n_photo = len(usable) - n_pano
    stats.update(
        {"panoramas": n_pano, "photos": n_photo, "features": used_features.name, "rig": cfg.use_rig}
    )
    if n_pano < cfg.min_panoramas and (n_photo == 0 or len(usable) < cfg.min_images):
        return _write_rejected(
            out_dir,
            f"too little imagery: {n_pano} usable panorama(s) and {n_photo} photo(s); need at least "
            f"{cfg.min_panoramas} panoramas (or {cfg.min_images} images)",
            stats,
            base,
        )
    frame = origin or default_origin(usable, cfg.camera_height_m or cfg.nominal_camera_height_m)
    base["origin"] = {"lat": frame.lat_deg, "lon": frame.lon_deg, "alt": frame.alt_m}
    by_group = {i.group: i for i in usable}
    with tempfile.TemporaryDirectory(
        prefix=".recon-", dir=out_dir.parent if out_dir.parent.exists() else None
    ) as tmp:
        work = Path(tmp)
        views_dir = work / "views" if cfg.write_views else None
        views: list[_View] = []
        t = time.perf_counter()

        todo = list(usable)
        workers = cfg.num_threads if len(todo) > 1 else 1

        def views_of(img: _Image) -> list[_View] | ValueError:
            try:
                with ort_threads_shared_by(workers):
                    return make_views(img, cfg, views_dir)
            except ValueError as exc:
                return exc

        # Images in parallel threads (decoding, remapping, SIFT and onnxruntime release
        # the GIL); results in input order, so the site is the same for any thread count.
        with stage("views"):
            made = _in_threads(views_of, todo, cfg.num_threads)
        # The views' arenas go back: the cameras localized next would carry them (learned
        # extractors only; the next site's views grow them again).
        release_arenas = getattr(get_extractor(cfg.features), "release_arenas", None)
        if release_arenas is not None:
            release_arenas()
        for img, got in zip(todo, made, strict=True):
            if isinstance(got, ValueError):
                log.warning("skipping %s: %s", img.record.image_id, got)
                skipped.append({"image_id": img.record.image_id, "reason": str(got)})
                usable.remove(img)
                del by_group[img.group]
            else:
                views.extend(got)
        stats["images_skipped"] = len(skipped)
        timings["cut_mask_features_s"] = time.perf_counter() - t
        n_pano = sum(i.kind == "panorama" for i in usable)
        stats["panoramas"] = n_pano
        if len(usable) < cfg.min_images or (n_pano < cfg.min_panoramas and n_pano == len(usable)):
            return _write_rejected(
                out_dir, f"too little decodable imagery: {len(usable)} image(s)", stats, base
            )
        # Retrieval and pairs.
        t = time.perf_counter()
        pos = {
            g: frame.enu_from_wgs84(
                i.record.lat,
                i.record.lon,
                i.record.alt if i.record.alt is not None else frame.alt_m,
            )[0]
            for g, i in by_group.items()
        }
        index = RetrievalIndex.build(
            [v.name for v in views], [v.features.descriptors for v in views], cfg.retrieval
        )
        geoms = [_view_geometry(v, pos[v.group]) for v in views]
        pair_report: PairReport = select_pairs(geoms, index, cfg.retrieval)
        timings["retrieval_s"] = time.perf_counter() - t
        # Matching.
        t = time.perf_counter()
        matcher = pair_matcher_for(cfg)
        by_name = {v.name: v for v in views}
        with stage("matching"):
            found = _in_threads(
                lambda ab: matcher.match(by_name[ab[0]].features, by_name[ab[1]].features),
                list(pair_report.pairs),
                cfg.num_threads,
            )
        matches = dict(zip(pair_report.pairs, found, strict=True))
        timings["matching_s"] = time.perf_counter() - t
        stats["pairs"] = pair_report.summary()
        stats["raw_matches_mean"] = (
            float(np.mean([len(m) for m in matches.values()])) if matches else 0.0
        )
        # SfM.
        t = time.perf_counter()
        db_path = work / "database.db"
        build_database(db_path, views, matches, cfg)
        rec = verify_and_map(work, db_path, pair_report.pairs, views, cfg)
        timings["mapping_s"] = time.perf_counter() - t
        stats["views_total"] = len(views)
        if rec is None:
            stats["timings"] = timings
            return _write_rejected(
                out_dir, "mapping produced no model (too few verified matches)", stats, base
            )
        group_of = {v.name: v.group for v in views}
        reg_names = {img.name for img in rec.images.values() if img.has_pose}
        reg_groups = {group_of[n] for n in reg_names}
        stats["views_registered"] = len(reg_names)
        stats["images_registered"] = len(reg_groups)
        stats["panoramas_registered"] = sum(by_group[g].kind == "panorama" for g in reg_groups)
        stats["registered_fraction"] = len(reg_names) / max(1, len(views))
        pano_views = [v.name for v in views if by_group[v.group].kind == "panorama"]
        stats["registered_panorama_fraction"] = (
            sum(n in reg_names for n in pano_views) / len(pano_views) if pano_views else 1.0
        )
        # Dynamic objects: consistency across panoramas and capture dates.
        cons: ConsistencyReport | None = None
        if cfg.consistency_filter:
            # Capture dates are those of the panorama runs: a photo is a capture of its own
            # (it counts as a second date for the points it sees), but photos taken on other
            # days must not make every point seen by one panorama run look dynamic.
            pano_dates = {g: i.date for g, i in by_group.items() if i.kind == "panorama"}
            cons = filter_inconsistent_points(
                rec, group_of, pano_dates or {g: i.date for g, i in by_group.items()}, cfg.masks
            )
            stats["consistency"] = cons.to_dict()
        # Geo-registration and plane.
        t = time.perf_counter()
        reg, plane, extra = georegister_and_fit_plane(
            rec,
            by_group,
            group_of,
            frame,
            cfg,
            cons.single_date_xyz if cons is not None else None,
        )
        timings["georegistration_plane_s"] = time.perf_counter() - t
        if extra.get("removed_panoramas"):
            # The whole-site check took panoramas out of the model.
            reg_names = {img.name for img in rec.images.values() if img.has_pose}
            reg_groups = {group_of[n] for n in reg_names}
            stats["views_registered"] = len(reg_names)
            stats["images_registered"] = len(reg_groups)
            stats["panoramas_registered"] = sum(by_group[g].kind == "panorama" for g in reg_groups)
        stats["registration"] = reg.summary()
        stats["registration"].update(
            {k: v for k, v in extra.items() if k not in ("centre_error_vs_gps_m", "scale")}
        )
        stats["scale"] = extra.get("scale", {})
        stats["centre_error_vs_gps_m"] = extra.get("centre_error_vs_gps_m", {})
        stats["points"] = rec.num_points3D()
        stats["plane"] = plane.to_dict() if plane.ok else {"ok": False, "reason": plane.reason}
        timings["total_s"] = time.perf_counter() - t0
        stats["timings"] = timings
        reasons = []
        if stats["registered_fraction"] < cfg.min_registered_fraction:
            reasons.append(
                f"only {stats['views_registered']} of {len(views)} views registered "
                f"(< {cfg.min_registered_fraction:.0%})"
            )
        if stats["registered_panorama_fraction"] < cfg.min_registered_panorama_fraction:
            reasons.append(
                f"only {stats['registered_panorama_fraction']:.0%} of the panoramas' views "
                f"registered (< {cfg.min_registered_panorama_fraction:.0%}): the model is a "
                "fragment of the site; add imagery between the panoramas or use learned features"
            )
        if (
            n_pano >= 1
            and stats["panoramas_registered"] < min(cfg.min_panoramas, n_pano)
            and n_photo == 0
        ):
            reasons.append(f"only {stats['panoramas_registered']} panorama(s) registered")
        if not reg.ok:
            # A scale disagreement is named as such (reasons starting ``scale:``).
            reasons.append(
                reg.reason
                if reg.reason.startswith("scale:")
                else f"geo-registration failed: {reg.reason}"
            )
        # No road plane is no reason to reject: localization needs none, and cameras get
        # their intrinsics and pose without the ground-derived fields (stats.plane says why).
        if reg.ok and not plane.ok:
            log.warning("site %s has no road plane: %s", out_dir, plane.reason)
        if reasons:
            return _write_rejected(out_dir, "; ".join(reasons), stats, base)
        doc = dict(
            base,
            status="ok",
            reason="",
            enu_from_model=reg.enu_from_model.to_dict(),
            plane_enu={
                "normal": [float(x) for x in plane.normal],
                "d": float(plane.d),
                "rmse_m": plane.rmse_m,
                "inliers": plane.inliers,
            }
            if plane.ok
            else None,
            stats=stats,
            views={
                v.name: {
                    "image_id": by_group[v.group].record.image_id,
                    "group": v.group,
                    "kind": by_group[v.group].kind,
                    "rig_index": v.rig_index,
                    "captured_at": _iso(by_group[v.group].record),
                    "intrinsics": v.intrinsics.to_dict(),
                    "registered": v.name in reg_names,
                }
                for v in views
            },
            rig={
                "num_views": cfg.cut.views_per_panorama,
                "rig_from_view": [
                    cfg.cut.rig_from_view(j).tolist() for j in range(cfg.cut.views_per_panorama)
                ],
            }
            if n_pano
            else None,
        )
        payload = ModelPayload(
            reconstruction=rec,
            features={v.name: v.features for v in views},
            index=index,
            database=db_path,
            views_dir=views_dir,
            pairs=pair_report.pairs,
            removed_points=reg.enu_from_model.apply(cons.removed_xyz)
            if cons is not None and len(cons.removed_xyz)
            else None,
            single_run_points=reg.enu_from_model.apply(cons.single_date_xyz)
            if cons is not None and len(cons.single_date_xyz)
            else None,
        )
        write_site_atomically(out_dir, doc, payload)
        with contextlib.suppress(Exception):
            shutil.rmtree(work / "sparse")
    log.info(
        "site %s: %s", out_dir, {k: stats[k] for k in ("views_registered", "views_total", "points")}
    )
    return SiteResult("ok", "", out_dir, stats)
