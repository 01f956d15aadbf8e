"""Speed of one calibrated site, stage by stage, against COLMAP's panorama pipeline (issue 8).

    .venv/bin/python -m benchmarks.site_speed --preset standard --features sift \
        [--out benchmarks/results] [--name site_speed_sift]

On one site of a synthetic world (``planetcal synth``; generated once under ``--cache``,
or ``--world DIR``), for each feature preset: wall time, CPU time and peak RSS of every
stage -- imagery (search, select, fetch), decode, cutting, masks, extraction, retrieval
(index, pairs), matching, database, mapping, consistency, registration, plane, write, and
per camera the localization (its own extraction and matching nested) -- with pairs
matched, registered fraction, the registered panorama centres against the truth and the
localization issue's accuracy figures (:func:`tasks.evaluate.metrics.evaluate`). Timings come
from :mod:`planetcal.tasks.pipeline.profiling` wrapped around the pipeline's functions
(:func:`planetcal.tasks.pipeline.profiling.instrument`), not from edits to them; the site's own
``stats.timings`` are kept beside them as a cross-check.

Then, in the same run: the peer (:mod:`benchmarks.colmap_peer`, COLMAP's panorama recipe
with 12 yaw views, SIFT, sequential matching, plain GPS Sim3) followed by the same
localization and evaluation; the ratio ours/peer; a re-run of the unchanged site (cache
hit) as a fraction of the first run; and pair selection on the site -- exhaustive vs
retrieval only vs geometry only vs geometry + retrieval -- with pairs and registered
fractions (reusing the views and matches of the run with ``--pairs-features``). Unit
costs -- seconds per view extracted and per pair matched, for ``--cost-features`` --
project the site time of presets too slow to run in full on a shared box (marked as
projections). Writes ``OUT/NAME.json`` and ``OUT/NAME.md`` (``NAME`` by default
``site_speed_<features>``, e.g. ``site_speed_sift``) after every part; ``--deadline HH:MM``
(UTC) skips the parts not started by then.

Targets (issue 8): standard site end to end <= 5 min ALIKED, <= 2 min XFeat, >= 3x faster
than the peer at equal or better ground-distance accuracy, peak RSS <= 4 GiB, re-run
<= 2 % of the first run.

One module over 600 lines because every part -- the timing taps, ours, the peer, pair
selection, unit costs and the report -- fills and reads one result document.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.common import (  # noqa: E402
    RESULTS_DIR,
    add_pair_matcher_confidence_arg,
    bench_command,
    code_version,
    config_overrides,
    load_note,
    machine_info,
    markdown_table,
    write_result,
)
from planetcal.tasks.geo import EnuFrame  # noqa: E402
from planetcal.tasks.imagery.providers.base import ImageryRecord  # noqa: E402
from planetcal.tasks.log import get_logger  # noqa: E402
from planetcal.tasks.pipeline.profiling import GIB, Profiler, instrument, stage  # noqa: E402

log = get_logger("benchmarks.site_speed")

TARGETS = {
    "aliked_total_s": 300.0,
    "xfeat_total_s": 120.0,
    "speedup_vs_peer": 3.0,
    "peak_rss_gib": 4.0,
    "rerun_fraction": 0.02,
}
# Stage order in tables: (label, profiler paths summed).
STAGE_ROWS: list[tuple[str, tuple[str, ...]]] = [
    ("model load", ("model_load",)),
    ("imagery", ("imagery",)),
    # With more than one thread the site's images are cut, masked and extracted side by
    # side: one row for the phase (the four below it are then empty).
    ("views (threads)", ("reconstruct/views",)),
    ("decode", ("reconstruct/decode", "reconstruct/views/decode")),
    ("cutting", ("reconstruct/cutting", "reconstruct/views/cutting", "cutting")),
    ("masks", ("reconstruct/masks", "reconstruct/views/masks")),
    ("extraction", ("reconstruct/extraction", "reconstruct/views/extraction", "extraction")),
    ("retrieval", ("reconstruct/retrieval_index", "reconstruct/pair_selection")),
    ("matching", ("reconstruct/matching", "matching")),
    ("mapping", ("reconstruct/database", "reconstruct/mapping", "mapping")),
    ("consistency", ("reconstruct/consistency",)),
    ("registration", ("reconstruct/registration", "registration")),
    ("plane", ("reconstruct/plane", "plane")),
    ("write model", ("reconstruct/write", "write")),
    ("load model", ("load_model",)),
    ("localization (all cameras)", ("localize",)),
]


# --- inputs ---------------------------------------------------------------------------


def world_dir(preset: str, seed: int | None, cache: Path) -> tuple[Path, float]:
    """The world of ``preset`` (generated once under ``cache``) and the seconds it took now."""
    from benchmarks.common import cached_world
    from planetcal.tasks.simulate import preset_config

    cfg = preset_config(preset, seed=seed)
    return cached_world(cfg, cache / f"{preset}-{cfg.seed}")


def ground_truth(world: Path) -> dict[str, Any]:
    gt: dict[str, Any] = json.loads((world / "ground_truth.json").read_text())
    return gt


def site_of(world: Path, site_id: str | None) -> dict[str, Any]:
    sites = ground_truth(world)["sites"]
    if site_id is None:
        return dict(sites[0])
    for s in sites:
        if s["site_id"] == site_id:
            return dict(s)
    raise ValueError(f"site {site_id!r} is not in {world}; it has {[s['site_id'] for s in sites]}")


def site_images(
    world: Path, site_id: str | None = None, dest: Path | None = None, radius_m: float = 40.0
) -> list[tuple[ImageryRecord, Path]]:
    """Search, select and fetch the site's street imagery with the synthetic provider."""
    from planetcal.tasks.imagery.providers.selection import select_imagery
    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider

    s = site_of(world, site_id)
    provider = SyntheticProvider(world)
    lat, lon = s["origin"]["lat"], s["origin"]["lon"]
    chosen = select_imagery(provider.search(lat, lon, radius_m), lat, lon)
    dest = dest or Path(tempfile.mkdtemp(prefix="site-imagery-"))
    return [(r, Path(provider.fetch(r, dest))) for r in chosen]


def site_cameras(world: Path, site_id: str) -> list[dict[str, Any]]:
    """The site's ground-truth cameras with the catalog's (approximate) lat/lon added."""
    import pyarrow.parquet as pq

    cat = {r["camera_id"]: r for r in pq.read_table(world / "cameras.parquet").to_pylist()}
    out = []
    for c in ground_truth(world)["cameras"]:
        if c["site_id"] == site_id:
            row = cat.get(c["camera_id"], {})
            out.append(dict(c, catalog_lat=row.get("lat"), catalog_lon=row.get("lon")))
    return out


# --- accuracy of the model itself ---------------------------------------------------------


def centre_accuracy(site_dir: Path, gt_site: dict[str, Any]) -> dict[str, Any]:
    """Registered panorama centres against the truth: position errors (m, in the true site
    ENU frame) and the scale error (% over all pairwise centre distances, median)."""
    from planetcal.tasks.sfm.site_model import SiteModel

    site = SiteModel.load(site_dir)
    if site.status != "ok":
        return {"ok": False, "reason": site.reason}
    truth = {p["name"]: p for p in gt_site["panoramas"]}
    gt_frame = EnuFrame(
        gt_site["origin"]["lat"], gt_site["origin"]["lon"], gt_site["origin"]["alt"]
    )
    views = site.doc.get("views", {})
    rec = site.reconstruction
    centres: dict[str, list[np.ndarray]] = {}
    for img in rec.images.values():
        if not img.has_pose or img.name not in views:
            continue
        image_id = str(views[img.name]["image_id"])
        centres.setdefault(image_id, []).append(np.asarray(img.projection_center()).ravel())
    names, est, true = [], [], []
    for image_id, cs in sorted(centres.items()):
        t = truth.get(image_id) or truth.get(Path(image_id).stem)
        if t is None:
            continue
        llh = site.frame.wgs84_from_enu(np.mean(cs, axis=0))[0]
        est.append(gt_frame.enu_from_wgs84(*llh)[0])
        true.append(np.asarray(t["position_enu"], float))
        names.append(image_id)
    if not names:
        return {"ok": False, "reason": "no registered panorama matches the ground truth"}
    e, tr = np.array(est), np.array(true)
    err = e - tr
    out: dict[str, Any] = {
        "ok": True,
        "panoramas": len(names),
        "position_error_m_median": float(np.median(np.linalg.norm(err, axis=1))),
        "horizontal_error_m_median": float(np.median(np.linalg.norm(err[:, :2], axis=1))),
        "vertical_error_m_median": float(np.median(np.abs(err[:, 2]))),
    }
    if len(names) >= 2:
        iu = np.triu_indices(len(names), 1)
        de = np.linalg.norm(e[:, None] - e[None], axis=-1)[iu]
        dt = np.linalg.norm(tr[:, None] - tr[None], axis=-1)[iu]
        ok = dt > 0.5
        if ok.any():
            out["scale_error_pct_median"] = float(np.median(100 * np.abs(de[ok] - dt[ok]) / dt[ok]))
    return out


# --- one pipeline run ------------------------------------------------------------------


# The site build's functions timed as stages: (function name, stage name).
TIMED_FUNCTIONS: tuple[tuple[str, str], ...] = (
    ("load_rgb", "decode"),
    ("cut_equirectangular", "cutting"),
    ("geometric_mask", "masks"),
    ("select_pairs", "pair_selection"),
    ("build_database", "database"),
    ("verify_and_map", "mapping"),
    ("filter_inconsistent_points", "consistency"),
    ("register_to_enu", "registration"),
    ("fit_ground_plane", "plane"),
    ("write_site_atomically", "write"),
)


def function_holders(name: str) -> list[Any]:
    """Every loaded ``planetcal.tasks`` module holding a function ``name`` as a global: the
    module defining it and each one importing it, since a caller looks a function up in its
    own module's globals."""
    import inspect

    loaded = [m for k, m in list(sys.modules.items()) if k.startswith("planetcal.tasks.") and m]
    return [m for m in loaded if inspect.isfunction(getattr(m, name, None))]


@contextlib.contextmanager
def instrumented(feature_cfg: Any) -> Iterator[None]:
    """Time the reconstruction's and localization's inner stages without editing them."""
    import planetcal.tasks.sfm.reconstruct
    import planetcal.tasks.sfm.site_model  # noqa: F401
    from planetcal.tasks.sfm.features import get_extractor, get_matcher
    from planetcal.tasks.sfm.retrieval import RetrievalIndex

    hooks: list[tuple[Any, str, str]] = [(RetrievalIndex, "build", "retrieval_index")]
    for fn_name, stage_name in TIMED_FUNCTIONS:
        holders = function_holders(fn_name)
        if not holders:  # a stage's function was renamed: time what remains, say so
            log.warning("cannot time stage %s: no module holds %s", stage_name, fn_name)
        hooks += [(m, fn_name, stage_name) for m in holders]
    # Models load once per process (get_extractor caches them): charged to the first run.
    with stage("model_load"):
        hooks += [
            (type(get_extractor(feature_cfg)), "extract", "extraction"),
            (type(get_matcher(feature_cfg)), "match", "matching"),
        ]
    with contextlib.ExitStack() as stack:
        for owner, attr, name in hooks:
            stack.enter_context(instrument(owner, attr, name))
        yield


@dataclasses.dataclass
class Tap:
    """What a run of ours leaves for the pair comparison: its views (``make_views``
    output, features included) and every match it computed, keyed by the two Features
    objects' ids, with its seconds -- so the comparison re-extracts and re-matches nothing."""

    views: list[Any] = dataclasses.field(default_factory=list)
    matches: dict[tuple[int, int], tuple[Any, float]] = dataclasses.field(default_factory=dict)


@contextlib.contextmanager
def tapped(tap: Tap | None, feature_cfg: Any) -> Iterator[None]:
    """Record make_views results and matcher results into ``tap`` (no-op for None)."""
    if tap is None:
        yield
        return
    import planetcal.tasks.sfm.reconstruct  # noqa: F401
    from planetcal.tasks.sfm.features import get_matcher
    from planetcal.tasks.sfm.views import make_views

    holders = function_holders("make_views")
    mcls = type(get_matcher(feature_cfg))
    match = mcls.match

    def make_views_tap(*a: Any, **k: Any) -> Any:
        out = make_views(*a, **k)
        tap.views.extend(out)  # list.extend is atomic: safe from the site's threads
        return out

    def match_tap(self: Any, f0: Any, f1: Any) -> Any:
        t = time.perf_counter()
        m = match(self, f0, f1)
        tap.matches[(id(f0), id(f1))] = (m, time.perf_counter() - t)
        return m

    for m in holders:
        m.make_views = make_views_tap
    mcls.match = match_tap  # type: ignore[method-assign]
    try:
        yield
    finally:
        for m in holders:
            m.make_views = make_views
        mcls.match = match  # type: ignore[method-assign]


def localize_cameras(
    site_dir: Path, cams: list[dict[str, Any]], world: Path, prof: Profiler, cfg: Any, run_id: str
) -> tuple[list[Any], list[dict[str, Any]]]:
    """calibrate_in_site for each camera (stage ``localize``), through the calibration cache
    in the site's work folder as a run would; records and per-camera rows."""
    from planetcal.tasks.pipeline.calibrate import calibrate_in_site
    from planetcal.tasks.pipeline.store import ArtifactStore
    from planetcal.tasks.sfm.site_model import SiteModel

    cache = ArtifactStore(site_dir.parent / "store")

    with prof.stage("load_model"):
        site = SiteModel.load(site_dir)
        if site.status == "ok":
            _ = site.reconstruction  # read the model once, not inside the first camera
    records, rows = [], []
    for c in cams:
        size = (c["intrinsics"]["width"], c["intrinsics"]["height"])
        t0 = time.perf_counter()
        with prof.stage("localize"):
            rec = calibrate_in_site(
                c["camera_id"], world / c["image"], site, run_id, cfg,
                c.get("catalog_lat"), c.get("catalog_lon"), size, site_id=c["site_id"],
                cache=cache,
            )  # fmt: skip
        rows.append({"camera_id": c["camera_id"], "seconds": time.perf_counter() - t0,
                     "status": rec.status, "reason": rec.reason,
                     "inliers": rec.num_inliers})  # fmt: skip
        records.append(rec)
    return records, rows


def evaluation(world: Path, site_id: str, records: list[Any]) -> dict[str, Any]:
    """The localization issue's figures for this site's cameras (planetcal.tasks.evaluate.metrics)."""
    from planetcal.tasks.evaluate.metrics import evaluate

    gt = ground_truth(world)
    gt = dict(gt, cameras=[c for c in gt["cameras"] if c["site_id"] == site_id])
    s = evaluate(gt, records).summary
    keep = ("num_cameras", "num_localized", "num_accepted", "fraction_accepted",
            "intrinsics_mean_pct_error", "distance_pct_error", "rotation_error_deg",
            "position_error_m", "num_marker_pairs")  # fmt: skip
    return {k: s.get(k) for k in keep}


def _rss_at_start(prof_dict: dict[str, Any]) -> float:
    """Process RSS (GiB) when the run's first stage began: what earlier parts left."""
    st = list(prof_dict["stages"].values())
    return min((v["rss_start_bytes"] for v in st if v["rss_start_bytes"]), default=0) / GIB


def _stage_table(prof_dict: dict[str, Any]) -> dict[str, dict[str, float]]:
    st = prof_dict["stages"]
    out: dict[str, dict[str, float]] = {}
    for label, paths in STAGE_ROWS:
        hit = [st[p] for p in paths if p in st]
        if hit:
            out[label] = {
                "wall_s": sum(h["wall_s"] for h in hit),
                "cpu_s": sum(h["cpu_s"] for h in hit),
                "peak_rss_gib": max(h["peak_rss_bytes"] for h in hit) / GIB,
                "calls": sum(h["calls"] for h in hit),
            }
    views = out.get("views (threads)")
    if views is not None:
        # Run on one thread, the phase's own stages are recorded beneath it (and have rows
        # of their own): the phase row keeps only what they leave, so rows stay disjoint.
        inner = [v for k, v in st.items() if k.startswith("reconstruct/views/")]
        views["wall_s"] -= sum(v["wall_s"] for v in inner)
        views["cpu_s"] -= sum(v["cpu_s"] for v in inner)
    return out


FEATURE_NAMES = ("sift", "xfeat", "aliked")


def parse_feature_spec(spec: str) -> tuple[str, str | None]:
    """``"aliked"`` or ``"aliked:mnn"`` -> (features, pair matcher or None: the preset's).
    Raises ValueError for an unknown name or matcher."""
    from planetcal.tasks.sfm.config import PAIR_MATCHERS

    name, _, matcher = spec.strip().partition(":")
    if name not in FEATURE_NAMES:
        raise ValueError(f"unknown features {name!r}: choose from {', '.join(FEATURE_NAMES)}")
    if matcher and matcher not in PAIR_MATCHERS:
        raise ValueError(
            f"unknown pair matcher {matcher!r} in {spec!r}: choose from {', '.join(PAIR_MATCHERS)}"
        )
    return name, matcher or None


def _dir_name(spec: str) -> str:
    return spec.replace(":", "-")


def recon_config(recon_preset: str, feature: str, tuning: dict[str, Any] | None = None) -> Any:
    """The reconstruction preset with ``feature`` (a name, or ``name:pair_matcher``, e.g.
    ``aliked:mnn``) and optional smaller cuts/keypoints (``views``, ``view_px``,
    ``max_keypoints``: for smoke runs) or pair budgets (``top_k``, ``gps_pairs``); see
    :func:`benchmarks.common.tuned_recon_config`."""
    from benchmarks.common import tuned_recon_config

    name, matcher = parse_feature_spec(feature)
    changes = {**(tuning or {}), "features": name}
    if matcher is not None:
        changes["pair_matcher"] = matcher
    return tuned_recon_config(recon_preset, changes)


def run_ours(
    world: Path,
    site_id: str,
    feature: str,
    recon_preset: str,
    work: Path,
    run_id: str,
    tuning: dict[str, Any] | None = None,
    max_panoramas: int | None = None,
    tap: Tap | None = None,
) -> dict[str, Any]:
    """Imagery -> reconstruct_site -> every camera localized -> evaluation, profiled."""
    from planetcal.tasks.config import config_hash
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig
    from planetcal.tasks.sfm.features import resolve_feature_config
    from planetcal.tasks.sfm.reconstruct import reconstruct_site

    cfg = recon_config(recon_preset, feature, tuning)
    used = resolve_feature_config(cfg.features).name
    cams = site_cameras(world, site_id)
    site_dir = work / "site"
    t0 = time.perf_counter()
    with Profiler() as prof, instrumented(cfg.features):
        with prof.stage("imagery"):
            images = site_images(world, site_id, work / "imagery")[:max_panoramas]
        with prof.stage("reconstruct"), tapped(tap, cfg.features):
            res = reconstruct_site(images, site_dir, cfg)
        calibrate_cfg = CalibrateConfig(reconstruction=cfg)
        records, cam_rows = localize_cameras(site_dir, cams, world, prof, calibrate_cfg, run_id)
    total = time.perf_counter() - t0
    pd = prof.to_dict()
    st = res.stats
    return {
        "features_requested": feature,
        "features_used": used,
        "config_hash": config_hash(calibrate_cfg),
        "site_status": res.status,
        "site_reason": res.reason,
        "cached": res.cached,
        "total_s": total,
        "reconstruct_s": prof.seconds("reconstruct"),
        "localize_s": prof.seconds("localize"),
        "peak_rss_gib": pd["peak_rss_bytes"] / GIB,
        "rss_at_start_gib": _rss_at_start(pd),
        "stages": _stage_table(pd),
        "profile": pd,
        "site_timings_s": st.get("timings", {}),
        "pairs": st.get("pairs", {}),
        "views_total": st.get("views_total"),
        "views_registered": st.get("views_registered"),
        "registered_fraction": st.get("registered_fraction"),
        "panoramas": st.get("panoramas"),
        "panoramas_registered": st.get("panoramas_registered"),
        "points": st.get("points"),
        "cameras": cam_rows,
        "centres": centre_accuracy(site_dir, site_of(world, site_id)) if res.status == "ok" else {},
        "accuracy": evaluation(world, site_id, records),
    }


def run_peer_chain(
    world: Path,
    site_id: str,
    work: Path,
    run_id: str,
    matcher: str,
    loc_features: Any,
    num_yaws: int = 12,
    max_panoramas: int | None = None,
) -> dict[str, Any]:
    """The peer on the same imagery, then the same localization and evaluation."""
    from benchmarks.colmap_peer import PeerConfig, run_peer
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig

    cams = site_cameras(world, site_id)
    site_dir = work / "site"
    pcfg = PeerConfig(matcher=matcher, localization_features=loc_features, num_yaws=num_yaws)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    with Profiler() as prof, instrumented(loc_features):
        with prof.stage("imagery"):
            images = site_images(world, site_id, work / "imagery")[:max_panoramas]
        with prof.stage("reconstruct"):
            res = run_peer(images, site_dir, pcfg)
        records, cam_rows = localize_cameras(site_dir, cams, world, prof, CalibrateConfig(), run_id)
    total = time.perf_counter() - t0
    pd = prof.to_dict()
    # The peer's stages run inside "reconstruct": lift them to the table's names.
    st = pd["stages"]
    for k in list(st):
        if k.startswith("reconstruct/"):
            st[k.split("/", 1)[1]] = st.pop(k)
    return {
        "features_used": "sift (COLMAP)",
        "matcher": matcher,
        "site_status": res.status,
        "site_reason": res.reason,
        "total_s": total,
        "reconstruct_s": prof.seconds("reconstruct"),
        "localize_s": prof.seconds("localize"),
        "peak_rss_gib": pd["peak_rss_bytes"] / GIB,
        "rss_at_start_gib": _rss_at_start(pd),
        "stages": _stage_table(pd),
        "profile": pd,
        "pairs": {
            "pairs": res.stats.get("pairs_matched"),
            "verified": res.stats.get("pairs_verified"),
        },
        "views_total": res.stats.get("views_total"),
        "views_registered": res.stats.get("views_registered"),
        "registered_fraction": res.stats.get("registered_fraction"),
        "panoramas": res.stats.get("panoramas"),
        "panoramas_registered": res.stats.get("panoramas_registered"),
        "model_sizes_views": res.stats.get("model_sizes_views"),
        "points": res.stats.get("points"),
        "registration": res.stats.get("registration"),
        "levelled": res.stats.get("levelled"),
        "cameras": cam_rows,
        "centres": centre_accuracy(site_dir, site_of(world, site_id)) if res.status == "ok" else {},
        "accuracy": evaluation(world, site_id, records),
    }


# --- pair selection ---------------------------------------------------------------------


def pair_selection(
    world: Path,
    site_id: str,
    feature: str,
    recon_preset: str,
    work: Path,
    tuning: dict[str, Any] | None = None,
    max_panoramas: int | None = None,
    tap: Tap | None = None,
) -> dict[str, Any]:
    """Exhaustive vs retrieval only vs geometry only vs geometry + retrieval on one site:
    pairs, matching seconds (each pair matched once, its time charged to every variant that
    uses it) and the registered fraction after the verification and mapping."""
    from planetcal.tasks.sfm.database import build_database
    from planetcal.tasks.sfm.features import get_matcher
    from planetcal.tasks.sfm.inputs import _check_inputs, canonical_image_order, default_origin
    from planetcal.tasks.sfm.mapping import verify_and_map
    from planetcal.tasks.sfm.retrieval import RetrievalIndex, select_pairs
    from planetcal.tasks.sfm.views import _view_geometry, make_views

    cfg = recon_config(recon_preset, feature, tuning)
    work.mkdir(parents=True, exist_ok=True)
    images = site_images(world, site_id, work / "imagery")[:max_panoramas]
    # In the order the build puts them (the retrieval vocabulary depends on it).
    usable, _ = _check_inputs(sorted(images, key=canonical_image_order))
    frame = default_origin(usable, cfg.camera_height_m or cfg.nominal_camera_height_m)
    t0 = time.perf_counter()
    reused = tap is not None and len(tap.views) > 0
    if tap is not None and reused:
        # The run made its images' views on several threads, finishing in any order: put
        # them back in the build's order.
        rank = {img.group: k for k, img in enumerate(usable)}
        views = sorted(tap.views, key=lambda v: (rank.get(v.group, len(rank)), v.name))
    else:
        views = [v for img in usable for v in make_views(img, cfg, None)]
    t_views = time.perf_counter() - t0
    pos = {
        i.group: frame.enu_from_wgs84(i.record.lat, i.record.lon,
                                      i.record.alt if i.record.alt is not None else frame.alt_m)[0]
        for i in usable
    }  # fmt: skip
    index = RetrievalIndex.build([v.name for v in views], [v.features.descriptors for v in views],
                                 cfg.retrieval)  # fmt: skip
    geoms = [_view_geometry(v, pos[v.group]) for v in views]
    r = cfg.retrieval
    variants = {
        "geometry+retrieval": select_pairs(geoms, index, r).pairs,
        "retrieval only": select_pairs(
            geoms, index, dataclasses.replace(r, gps_radius_m=-1.0)
        ).pairs,
        "geometry only": select_pairs(geoms, index, dataclasses.replace(r, top_k=0)).pairs,
    }
    names = [v.name for v in views]
    groups = {v.name: v.group for v in views}
    variants["exhaustive"] = [
        (a, b) for i, a in enumerate(names) for b in names[i + 1 :] if groups[a] != groups[b]
    ]
    matcher = get_matcher(cfg.features)
    by_name = {v.name: v for v in views}
    matches: dict[tuple[str, str], Any] = {}
    seconds: dict[tuple[str, str], float] = {}
    done = tap.matches if tap is not None else {}
    n_reused = 0
    for pair in sorted({p for ps in variants.values() for p in ps}):
        fa, fb = by_name[pair[0]].features, by_name[pair[1]].features
        if (id(fa), id(fb)) in done:
            matches[pair], seconds[pair] = done[(id(fa), id(fb))]
            n_reused += 1
            continue
        t = time.perf_counter()
        matches[pair] = matcher.match(fa, fb)
        seconds[pair] = time.perf_counter() - t
    out: dict[str, Any] = {"features": feature, "views": len(views), "view_seconds": t_views,
                           "views_reused": reused, "matches_reused": n_reused,
                           "variants": {}}  # fmt: skip
    for name, pairs in variants.items():
        with tempfile.TemporaryDirectory(prefix=".pairs-", dir=work) as tmp:
            w = Path(tmp)
            t = time.perf_counter()
            build_database(w / "database.db", views, {p: matches[p] for p in pairs}, cfg)
            rec = verify_and_map(w, w / "database.db", pairs, views, cfg)
            t_map = time.perf_counter() - t
        reg = 0 if rec is None else sum(1 for im in rec.images.values() if im.has_pose)
        out["variants"][name] = {
            "pairs": len(pairs),
            "matching_s": float(sum(seconds[p] for p in pairs)),
            "mapping_s": t_map,
            "views_registered": reg,
            "registered_fraction": reg / max(1, len(views)),
        }
        log.info("pairs %s: %s", name, out["variants"][name])
    return out


# --- unit costs -------------------------------------------------------------------------


def feature_costs(
    world: Path,
    site_id: str,
    features: list[str],
    recon_preset: str,
    work: Path,
    n_views: int = 4,
    n_repeat: int = 2,
    tuning: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Seconds (wall and CPU) per view extracted and per pair matched for each feature
    preset, on ``n_views`` same-azimuth views of the site's first two panoramas (pairs:
    view j of one with view j of the other). Cheap; it projects a preset's site time when
    its full run does not fit (``summary.projected``)."""
    from planetcal.tasks.imagery.panorama import cut_equirectangular
    from planetcal.tasks.sfm.features import get_extractor, get_matcher, resolve_feature_config
    from planetcal.tasks.sfm.inputs import _check_inputs, load_rgb

    images = site_images(world, site_id, work / "imagery")[:2]
    usable, _ = _check_inputs(images)
    if len(usable) < 2:
        return {"error": "needs two panoramas"}
    out: dict[str, Any] = {}
    for f in features:
        cfg = recon_config(recon_preset, f, tuning)
        with Profiler() as prof:
            with prof.stage("model_load"):
                ex, m = get_extractor(cfg.features), get_matcher(cfg.features)
            feats: list[list[Any]] = []
            for img in usable:
                rgb = load_rgb(img.path)
                rec = img.record
                views = cut_equirectangular(rgb, cfg.cut, rec.heading_deg or 0.0)[:n_views]
                with prof.stage("extract"):
                    feats.append([ex.extract(v.image) for v in views])  # type: ignore[arg-type]
            n_matches = []
            with prof.stage("match"):
                for _ in range(n_repeat):
                    n_matches = [
                        len(m.match(a, b)) for a, b in zip(feats[0], feats[1], strict=True)
                    ]
        st = prof.to_dict()["stages"]
        nv, npairs = 2 * len(feats[0]), n_repeat * len(feats[0])
        out[f] = {
            "features_used": resolve_feature_config(cfg.features).name,
            "model_load_s": st["model_load"]["wall_s"],
            "extract_s_per_view": st["extract"]["wall_s"] / nv,
            "extract_cpu_s_per_view": st["extract"]["cpu_s"] / nv,
            "match_s_per_pair": st["match"]["wall_s"] / npairs,
            "match_cpu_s_per_pair": st["match"]["cpu_s"] / npairs,
            "keypoints_mean": float(np.mean([len(x) for fs in feats for x in fs])),
            "matches_mean": float(np.mean(n_matches)) if n_matches else 0.0,
            "view_px": [cfg.cut.width, cfg.cut.height],
        }
        log.info("unit costs %s: %s", f, out[f])
    return out


def projections(doc: dict[str, Any]) -> dict[str, Any]:
    """Projected seconds of each preset's site run from a measured run and unit costs:
    the measured run with its extraction and matching swapped for views x extract cost and
    pairs x match cost of the other preset (same views, same pairs)."""
    costs = doc.get("unit_costs") or {}
    out: dict[str, Any] = {}
    for base_name, run in doc["ours"].items():
        b = costs.get(base_name)
        views, pairs = run.get("views_total") or 0, (run.get("pairs") or {}).get("pairs") or 0
        if not b or not views or not pairs:
            continue
        st = run["stages"]
        # A threaded run has one row for its views (decode, cut, masks and extraction
        # together, the last ~80 % of it): swapped out whole, it errs a little low.
        ext = st.get("extraction") or st.get("views (threads)") or {}
        rest = run["total_s"] - ext.get("wall_s", 0.0) - st.get(
            "matching", {}).get("wall_s", 0.0)  # fmt: skip
        rest_cpu = cpu_total(run) - ext.get("cpu_s", 0.0) - st.get(
            "matching", {}).get("cpu_s", 0.0)  # fmt: skip
        for f, c in costs.items():
            if "extract_s_per_view" not in c:
                continue
            out[f"{f} (from the {base_name} run)"] = {
                "features_used": c["features_used"],
                "views": views,
                "pairs": pairs,
                "extraction_s": views * c["extract_s_per_view"],
                "matching_s": pairs * c["match_s_per_pair"],
                "total_s": rest + views * c["extract_s_per_view"] + pairs * c["match_s_per_pair"],
                "total_cpu_s": rest_cpu
                + views * c["extract_cpu_s_per_view"]
                + pairs * c["match_cpu_s_per_pair"],
            }
    return out


# --- report -----------------------------------------------------------------------------


def _dist(acc: dict[str, Any], k: str) -> Any:
    return (acc.get("distance_pct_error") or {}).get(k)


def summarize(doc: dict[str, Any]) -> dict[str, Any]:
    """Ratios and target checks from the runs."""
    runs = doc["ours"]
    peer = doc.get("peer")
    out: dict[str, Any] = {"targets": TARGETS}
    for name, r in runs.items():
        s: dict[str, Any] = {"total_s": r["total_s"], "cpu_s": cpu_total(r),
                             "peak_rss_gib": r["peak_rss_gib"]}  # fmt: skip
        if peer and peer.get("total_s"):
            s["speedup_vs_peer"] = peer["total_s"] / max(r["total_s"], 1e-9)
            s["ratio_ours_over_peer"] = r["total_s"] / peer["total_s"]
            s["speedup_vs_peer_cpu"] = cpu_total(peer) / max(cpu_total(r), 1e-9)
            s["speedup_vs_peer_reconstruct"] = peer["reconstruct_s"] / max(r["reconstruct_s"], 1e-9)
            a, b = _dist(r["accuracy"], "median"), _dist(peer["accuracy"], "median")
            s["distance_median_pct_ours_vs_peer"] = [a, b]
            s["accuracy_equal_or_better"] = (
                None if a is None else (True if b is None else bool(a <= b))
            )
        lim = TARGETS.get(f"{r['features_used']}_total_s") if r["features_used"] == name else None
        if lim is not None:
            s["meets_time_target"] = r["total_s"] <= lim
        s["meets_memory_target"] = r["peak_rss_gib"] <= TARGETS["peak_rss_gib"]
        slowest: tuple[str | None, dict[str, Any]] = max(
            r["stages"].items(), key=lambda kv: kv[1]["wall_s"], default=(None, {})
        )
        s["slowest_stage"] = slowest[0]
        s["slowest_stage_s"] = slowest[1].get("wall_s")
        out[name] = s
    if doc.get("rerun"):
        out["rerun"] = doc["rerun"]
    out["projected"] = projections(doc)
    return out


def cpu_total(run: dict[str, Any]) -> float:
    """CPU seconds of a run: the sum over its (disjoint) table stages."""
    return float(sum(v["cpu_s"] for v in run["stages"].values()))


def to_markdown(doc: dict[str, Any]) -> str:
    runs: dict[str, Any] = dict(doc["ours"])
    cols = list(runs)
    if doc.get("peer"):
        runs["COLMAP peer"] = doc["peer"]
        cols.append("COLMAP peer")
    m = doc["machine"]
    lines = [
        f"# Site speed: `{doc['preset']}` world, site `{doc['site_id']}`",
        "",
        f"{doc['n_panoramas']} panoramas, {doc['n_cameras']} cameras. Machine: "
        f"{m.get('cpu_count')}-core CPU, {m.get('memory_total_gib')} GiB; "
        f"{doc['load_note']}. Started {m.get('time_utc')}.",
        "",
        "## Seconds per stage: wall (CPU, all threads) and peak RSS",
        "",
        "CPU seconds are the load-robust figure on a shared box: on an idle 2-core machine a "
        "stage's wall time lies between CPU/2 (both cores busy) and CPU (one core).",
        "",
    ]
    head = ["stage"] + [f"{c} ({runs[c].get('features_used')})" for c in cols]
    rows: list[list[Any]] = []

    def cell(st: dict[str, Any] | None) -> str:
        return "–" if not st else f"{st['wall_s']:.1f} ({st['cpu_s']:.1f})"

    for label, _ in STAGE_ROWS:
        if any(label in runs[c]["stages"] for c in cols):
            rows.append([label] + [cell(runs[c]["stages"].get(label)) for c in cols])
    rows.append(["**total**"] + [f"**{runs[c]['total_s']:.1f}** ({cpu_total(runs[c]):.1f})"
                                  for c in cols])  # fmt: skip
    rows.append(["peak RSS GiB"] + [runs[c]["peak_rss_gib"] for c in cols])
    rows.append(["RSS at start GiB"] + [runs[c].get("rss_at_start_gib") for c in cols])
    lines.append(markdown_table(head, rows))
    lines += ["## Model and accuracy", ""]
    acc_rows = []

    def _get(r: dict[str, Any], *ks: str) -> Any:
        v: Any = r
        for k in ks:
            v = (v or {}).get(k) if isinstance(v, dict) else None
        return v

    for label, f in [
        ("pairs matched", lambda r: _get(r, "pairs", "pairs")),
        ("views registered", lambda r: f"{r.get('views_registered')}/{r.get('views_total')}"),
        ("registered fraction", lambda r: r.get("registered_fraction")),
        ("panoramas registered", lambda r: f"{r.get('panoramas_registered')}/{r.get('panoramas')}"),
        ("3D points", lambda r: r.get("points")),
        ("centre error median m", lambda r: _get(r, "centres", "position_error_m_median")),
        ("scale error median %", lambda r: _get(r, "centres", "scale_error_pct_median")),
        (
            "cameras accepted",
            lambda r: f"{_get(r, 'accuracy', 'num_accepted')}/{_get(r, 'accuracy', 'num_cameras')}",
        ),
        ("distance error median %", lambda r: _get(r, "accuracy", "distance_pct_error", "median")),
        ("distance error RMSE %", lambda r: _get(r, "accuracy", "distance_pct_error", "rmse")),
        ("distance error max %", lambda r: _get(r, "accuracy", "distance_pct_error", "max")),
        ("fx error mean %", lambda r: _get(r, "accuracy", "intrinsics_mean_pct_error", "fx")),
        (
            "camera position error median m",
            lambda r: _get(r, "accuracy", "position_error_m", "median"),
        ),
        ("model tilt after GPS Sim3 °", lambda r: _get(r, "registration", "model_tilt_deg")),
        ("levelled with gravity (peer fallback)", lambda r: r.get("levelled")),
        ("site status", lambda r: r.get("site_status")),
    ]:
        acc_rows.append([label] + [f(runs[c]) for c in cols])
    lines.append(markdown_table(["figure"] + cols, acc_rows, digits=2))
    summ = doc["summary"]
    lines += ["## Against the targets", ""]
    t_rows = []
    for c in doc["ours"]:
        s = summ.get(c, {})
        t_rows.append([c, doc["ours"][c]["features_used"], s.get("total_s"), s.get("cpu_s"),
                       s.get("speedup_vs_peer"), s.get("speedup_vs_peer_cpu"), s.get("peak_rss_gib"),
                       s.get("slowest_stage"), s.get("slowest_stage_s")])  # fmt: skip
    lines.append(markdown_table(["run", "features used", "total s", "CPU s", "speed-up vs peer × (wall)", "× (CPU)",
                                 "peak RSS GiB", "slowest stage", "its s"], t_rows, digits=2))  # fmt: skip
    lines.append(
        "Targets: ≤ 300 s ALIKED, ≤ 120 s XFeat, ≥ 3× faster than the peer at equal or better "
        "distance accuracy, ≤ 4 GiB, re-run ≤ 2 %.\n"
    )
    uc = doc.get("unit_costs")
    if uc and "error" not in uc:
        lines += ["## Unit costs and projections", ""]
        lines.append(markdown_table(
            ["features", "used", "model load s", "extract s/view (CPU)", "match s/pair (CPU)",
             "keypoints", "matches"],
            [[f, c["features_used"], c["model_load_s"],
              f"{c['extract_s_per_view']:.2f} ({c['extract_cpu_s_per_view']:.2f})",
              f"{c['match_s_per_pair']:.3f} ({c['match_cpu_s_per_pair']:.3f})",
              c["keypoints_mean"], c["matches_mean"]] for f, c in uc.items()],
            digits=2,
        ))  # fmt: skip
        pj = summ.get("projected") or {}
        if pj:
            lines.append(markdown_table(
                ["projection", "views", "pairs", "extraction s", "matching s", "total s",
                 "total CPU s"],
                [[k, v["views"], v["pairs"], v["extraction_s"], v["matching_s"], v["total_s"],
                  v["total_cpu_s"]] for k, v in pj.items()],
            ))  # fmt: skip
            lines.append("Projections are estimates (measured run, extraction and matching "
                         "swapped for unit cost x count), not measurements.\n")  # fmt: skip
    if doc.get("skipped"):
        lines.append(f"Skipped (past the deadline): {', '.join(doc['skipped'])}.\n")
    rr = doc.get("rerun")
    if rr:
        lines += [
            "## Re-run of the unchanged site",
            "",
            f"`{rr['features']}`: first run {rr['first_total_s']:.1f} s, re-run "
            f"{rr['rerun_total_s']:.1f} s = **{100 * rr['fraction']:.1f} %** (site model "
            f"{'cache hit' if rr['cached'] else 'REBUILT'}: {rr['rerun_reconstruct_s']:.2f} s vs "
            f"{rr['first_reconstruct_s']:.1f} s = {100 * rr['reconstruct_fraction']:.2f} %; the "
            f"rest is the cameras, {rr['rerun_localize_s']:.1f} s, their calibrations from "
            f"the cache when nothing changed).",
            "",
        ]
    ps = doc.get("pair_selection")
    if ps:
        lines += [f"## Pair selection ({ps['features']}, {ps['views']} views)", ""]
        prow = [[k, v["pairs"], v["matching_s"], v["mapping_s"], v["registered_fraction"]]
                for k, v in ps["variants"].items()]  # fmt: skip
        lines.append(markdown_table(["pairs from", "pairs", "matching s", "verify+map s",
                                     "registered fraction"], prow, digits=2))  # fmt: skip
    return "\n".join(lines) + "\n"


# --- main ---------------------------------------------------------------------------------


def _past(deadline: str | None) -> bool:
    """True once the UTC clock is past ``deadline`` ("HH:MM", today)."""
    if not deadline:
        return False
    from datetime import UTC, datetime

    now = datetime.now(UTC)
    hh, mm = (int(x) for x in deadline.split(":"))
    return (now.hour, now.minute) >= (hh, mm)


def run_benchmark(args: argparse.Namespace, out: Path | None = None) -> dict[str, Any]:
    """All parts in order -- ours with the first features, the peer, the re-run, pair
    selection, ours with the other features, unit costs -- writing the JSON and Markdown
    after each part to ``out`` (if given), so parts skipped by ``--deadline`` (or a run
    stopped early) lose nothing done before them."""
    from planetcal.tasks.sfm.features.base import FeatureConfig

    m0 = machine_info()
    if args.world is not None:
        source, gen_s = Path(args.world), 0.0
    else:
        source, gen_s = world_dir(args.preset, args.seed, args.cache)
    if not (source / "ground_truth.json").is_file():
        raise FileNotFoundError(f"{source} is not a synthetic world (no ground_truth.json)")
    work = args.work / args.preset
    if work.exists() and not args.keep_work:
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    # A private snapshot: shared world caches get regenerated under a running benchmark.
    world = work / "world"
    if not (world / "ground_truth.json").is_file():
        shutil.copytree(source, world, dirs_exist_ok=True)
    gt_site = site_of(world, args.site)
    sid = gt_site["site_id"]
    cams = site_cameras(world, sid)
    tuning = {
        "views": args.views,
        "view_px": args.view_px,
        "max_keypoints": args.max_keypoints,
        "resize_max": args.resize_max,
        "top_k": args.top_k,
        "gps_pairs": args.gps_pairs,
        "pair_mnn_ratio": args.pair_mnn_ratio,
        "pair_matcher_confidence": args.pair_matcher_confidence,
        **args.reconstruction,
    }
    npano = args.max_panoramas
    features = [f.strip() for f in args.features.split(",") if f.strip()]
    doc: dict[str, Any] = {
        "version": 1,
        "preset": args.preset,
        "world": str(source),
        "world_generation_s": gen_s,
        "site_id": sid,
        "n_panoramas": min(len(gt_site["panoramas"]), npano or 10**9),
        "tuning": tuning,
        "n_cameras": len(cams),
        "recon_preset": args.recon_preset,
        "machine": m0,
        "ours": {},
        "skipped": [],
        "load_trace": [],
    }
    tap = Tap() if not args.no_pairs else None

    def ours(f: str) -> None:
        log.info("=== ours, features %s ===", f)
        t = tap if f == args.pairs_features else None
        doc["ours"][f] = run_ours(world, sid, f, args.recon_preset, work / _dir_name(f), f"speed-{f}",
                                  tuning, npano, t)  # fmt: skip

    def rerun() -> None:
        f = features[0]
        if f not in doc["ours"]:
            return
        log.info("=== re-run, features %s ===", f)
        first = doc["ours"][f]
        again = run_ours(world, sid, f, args.recon_preset, work / _dir_name(f), f"speed-{f}-rerun",
                         tuning, npano)  # fmt: skip
        doc["rerun"] = {
            "features": f,
            "cached": again["cached"],
            "first_total_s": first["total_s"],
            "rerun_total_s": again["total_s"],
            "fraction": again["total_s"] / max(first["total_s"], 1e-9),
            "first_reconstruct_s": first["reconstruct_s"],
            "rerun_reconstruct_s": again["reconstruct_s"],
            "reconstruct_fraction": again["reconstruct_s"] / max(first["reconstruct_s"], 1e-9),
            "rerun_localize_s": again["localize_s"],
            "stages": again["stages"],
        }

    def peer() -> None:
        log.info("=== COLMAP peer ===")
        base = FeatureConfig(name="sift")
        doc["peer"] = run_peer_chain(world, sid, work / "peer", "speed-peer", args.peer_matcher,
                                     base, args.peer_yaws, npano)  # fmt: skip

    def pairs() -> None:
        log.info("=== pair selection ===")
        doc["pair_selection"] = pair_selection(world, sid, args.pairs_features, args.recon_preset,
                                               work / "pairs", tuning, npano, tap)  # fmt: skip

    def costs() -> None:
        log.info("=== unit costs ===")
        cf = [f.strip() for f in (args.cost_features or args.features).split(",") if f.strip()]
        cf += [f for f in features if f not in cf]
        doc["unit_costs"] = feature_costs(world, sid, cf, args.recon_preset, work / "costs",
                                          tuning=tuning)  # fmt: skip

    steps: list[tuple[str, Any]] = []
    if features:
        steps.append((f"ours:{features[0]}", lambda: ours(features[0])))
    if not args.no_peer:
        steps.append(("peer", peer))
    if features and not args.no_rerun:
        steps.append(("rerun", rerun))
    if not args.no_pairs:
        steps.append(("pairs", pairs))
    steps += [(f"ours:{f}", (lambda f=f: ours(f))) for f in features[1:]]
    # Last: the learned models it loads stay resident and would inflate the RSS of the runs.
    if not args.no_costs:
        steps.append(("costs", costs))
    for name, fn in steps:
        if _past(args.deadline):
            log.warning("past the deadline %s UTC: skipping %s", args.deadline, name)
            doc["skipped"].append(name)
            continue
        fn()
        doc["load_trace"].append(
            {"after": name, "load_avg_1_5_15": machine_info()["load_avg_1_5_15"]}
        )
        _finish(doc, m0)
        if out is not None:
            write_results(doc, out, args)
    _finish(doc, m0)
    return doc


def _finish(doc: dict[str, Any], m0: dict[str, Any]) -> None:
    m1 = machine_info()
    doc["machine_after"] = m1
    doc["load_note"] = load_note(m0.get("load_avg_1_5_15"), m1.get("load_avg_1_5_15"),
                                 m0.get("cpu_count"))  # fmt: skip
    doc["summary"] = summarize(doc)


def result_name(args: argparse.Namespace) -> str:
    """``--name``, else ``site_speed_<features>`` (``site_speed_sift``; ``:`` -> ``-``)."""
    if args.name:
        return str(args.name)
    feats = [f.strip().replace(":", "-") for f in args.features.split(",") if f.strip()]
    return "_".join(["site_speed", *feats])


def write_results(doc: dict[str, Any], out: Path, args: argparse.Namespace) -> None:
    """The result so far: ``OUT/NAME.json`` (with ``meta``; the config hash of each
    feature set's calibration) and ``OUT/NAME.md``."""
    hashes = {f: r["config_hash"] for f, r in doc["ours"].items() if r.get("config_hash")}
    write_result(
        Path(out), result_name(args), doc, to_markdown(doc), config=hashes or None,
        command=bench_command("site_speed", args.argv),
    )  # fmt: skip


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--preset", default="standard", help="synthetic world preset")
    ap.add_argument("--seed", type=int, default=None, help="world seed (default: the preset's)")
    ap.add_argument("--world", type=Path, default=None, help="use this world folder instead")
    ap.add_argument("--site", default=None, help="site id (default: the world's first)")
    ap.add_argument(
        "--features",
        default="sift,xfeat,aliked",
        help="comma list of sift, xfeat, aliked; NAME:mnn matches the site's view pairs by "
        "mutual nearest neighbours, NAME:features by the features' own matcher (NAME alone: "
        "ReconstructionConfig.pair_matcher's default, nearest neighbours for ALIKED)",
    )
    ap.add_argument(
        "--recon-preset", default="default", help="planetcal.tasks.sfm.config.PRESETS name"
    )
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    ap.add_argument(
        "--name", default=None, help="result files NAME.json/.md (default: site_speed_FEATURES)"
    )
    ap.add_argument("--cache", type=Path, default=REPO / "build" / "bench" / "worlds")
    ap.add_argument("--work", type=Path, default=REPO / "build" / "bench" / "site_speed")
    ap.add_argument("--keep-work", action="store_true", help="don't clear the work folder first")
    ap.add_argument("--peer-matcher", choices=["sequential", "exhaustive"], default="sequential")
    ap.add_argument("--pairs-features", default="sift", help="features of the pair comparison")
    ap.add_argument("--max-panoramas", type=int, default=None, help="use only the nearest N")
    ap.add_argument("--views", type=int, default=None, help="views per panorama (ours)")
    ap.add_argument("--view-px", type=int, default=None, help="view size in pixels (ours)")
    ap.add_argument("--max-keypoints", type=int, default=None, help="keypoints per view (ours)")
    ap.add_argument("--resize-max", type=int, default=None, help="longest side SIFT/learned sees")
    ap.add_argument("--top-k", type=int, default=None, help="retrieval neighbours per view")
    ap.add_argument("--gps-pairs", type=int, default=None, help="frustum neighbours per view")
    ap.add_argument(
        "--pair-mnn-ratio",
        type=float,
        default=None,
        help="Lowe ratio of NAME:mnn pair matching (ReconstructionConfig.pair_mnn_ratio)",
    )
    add_pair_matcher_confidence_arg(ap)
    ap.add_argument("--peer-yaws", type=int, default=12, help="peer's yaw views per panorama")
    ap.add_argument("--deadline", default=None, help="UTC HH:MM: start no part after it")
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--no-costs", action="store_true", help="skip the per-view/pair unit costs")
    ap.add_argument("--cost-features", default=None,
                    help="features of the unit costs (default: --features)")  # fmt: skip
    ap.add_argument("--no-pairs", action="store_true")
    ap.add_argument("--no-rerun", action="store_true")
    ap.add_argument(
        "--reconstruction",
        default="",
        help="ReconstructionConfig field overrides for our site, e.g. "
        "'ba_global_growth_ratio=1.1' (Python literals; applied after the knobs above)",
    )
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    from planetcal.tasks.sfm.config import ReconstructionConfig

    args.reconstruction = config_overrides(
        args.reconstruction, ReconstructionConfig, "--reconstruction", ap
    )
    return args


def main(argv: list[str] | None = None) -> int:
    from planetcal.tasks.log import configure

    args = parse_args(argv)
    configure(logging.INFO)
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    for f in args.features.split(","):
        if f.strip():
            try:
                parse_feature_spec(f)
            except ValueError as exc:
                log.error("--features: %s", exc)
                return 2
    out = Path(args.out)
    doc = run_benchmark(args, out)
    write_results(doc, out, args)
    name = result_name(args)
    log.info("wrote %s and %s", out / f"{name}.json", out / f"{name}.md")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    raise SystemExit(main())
