"""Learned-feature speed on the CPU (onnxruntime), on real view pairs of a synthetic site.

ALIKED-n16 + LightGlue and XFeat + LighterGlue, each matcher mode side by side in one run:

- ``full``: every layer on every point (one graph; the reference);
- ``adaptive``: LightGlue's early stop and point pruning, the whole-layer graph per layer and
  nothing reused across pairs (the run time before per-view reuse);
- ``adaptive+reuse``: the same decisions (identical matches), with what depends on one view
  alone -- descriptor projection, positional encoding and layer 0's self-attention (the
  split-layer graphs) -- computed once per view and reused in all its pairs;
- ``fast``: ``adaptive+reuse`` with lower confidence thresholds (earlier stop, more pruning);

at two keypoint budgets (``--budgets``, default 2048 and 1024; the smaller budget keeps the
best-scored keypoints of the larger one, which a check below compares with a real
extraction), plus onnxruntime session settings (spinning, arena, memory pattern, one thread)
on a few pairs.

The pairs are what the site pipeline matches: views cut from the panoramas of a synthetic
``standard`` site (1024x1024, 12 per panorama), masked, features extracted, pairs selected
by geometry + retrieval (planetcal.tasks.sfm.retrieval), then ``--pairs`` of them drawn at random. Every
mode runs on every pair, interleaved pair by pair, so load from other users of the box
falls on all modes alike. Per pair: process CPU seconds (the load-robust figure), wall
seconds, matches, RANSAC-fundamental inliers, and the overlap with the full-depth matches
at the same budget. Per-view work (extraction; the reused state) is timed per view.

Projection per standard site (``--site-views`` 96 views, ``--site-pairs`` 800 pairs):
``views x (extract + per-view state) + pairs x per-pair`` CPU seconds. An estimate from unit
costs, not a site run.

    .venv/bin/python -m benchmarks.features_speed [--pairs 20] [--panoramas 4] [--world DIR]

Writes ``features_speed.json`` and ``.md`` into ``--out`` (default benchmarks/results).
Needs the models built (the split graphs for ``adaptive+reuse``: ``planetcal models
build``). One module over 600 lines because the modes, the per-view timing, the projection
and the report all read one result document.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import random
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.common import (  # noqa: E402
    RESULTS_DIR,
    bench_command,
    code_version,
    load_note,
    machine_info,
    markdown_table,
    write_result,
)
from planetcal.tasks.log import get_logger  # noqa: E402
from planetcal.tasks.sfm.features.base import FeatureConfig, Features  # noqa: E402

log = get_logger("benchmarks.features_speed")

DEFAULT_CACHE = REPO / "build" / "features-speed"
# Lower thresholds for the "fast" mode: stop earlier and prune more than the packages'
# defaults (ALIKED's LightGlue 0.95/0.99; LighterGlue no early stop/0.95).
FAST = {"aliked": (0.9, 0.95), "xfeat": (0.9, 0.9)}
TARGET_S = {"aliked": 300.0, "xfeat": 120.0}  # issue 8: end to end per standard site


@dataclass(frozen=True)
class Mode:
    """One matcher configuration to time."""

    label: str
    matcher_mode: str  # "full" or "adaptive"
    reuse: bool  # per-view state reuse (split-layer graphs + view cache)
    depth: float | None = None
    width: float | None = None
    settings: str = "default"  # key of ort_variants()


@dataclass
class Timing:
    cpu: list[float] = dataclasses.field(default_factory=list)
    wall: list[float] = dataclasses.field(default_factory=list)
    matches: list[int] = dataclasses.field(default_factory=list)
    inliers: list[int] = dataclasses.field(default_factory=list)
    layers: list[int] = dataclasses.field(default_factory=list)
    kept: list[float] = dataclasses.field(default_factory=list)
    recall: list[float] = dataclasses.field(default_factory=list)
    precision: list[float] = dataclasses.field(default_factory=list)
    identical: list[bool] = dataclasses.field(default_factory=list)


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float, float]:
    """(fn(*args), wall seconds, process CPU seconds)."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - wall, time.process_time() - cpu


# --- the site's views and pairs --------------------------------------------------------


def world(args: argparse.Namespace) -> Path:
    """The synthetic world: ``--world``, or a ``standard`` one generated once in --cache."""
    if args.world is not None:
        return Path(args.world)
    from benchmarks.common import cached_world
    from planetcal.tasks.simulate import preset_config

    cfg = preset_config("standard", n_panoramas=args.panoramas, n_cameras=(1, 1))
    return cached_world(cfg, Path(args.cache) / f"standard-{cfg.seed}-p{args.panoramas}")[0]


def cut_views(world_dir: Path, max_panoramas: int, cache: Path) -> list[dict[str, Any]]:
    """Masked 1024x1024 views (planetcal.tasks.imagery.panorama's default cut) of the first site's panoramas:
    dicts with name, group, image (H, W, 3) uint8, mask (H, W) bool, geometry inputs."""
    import json

    from planetcal.tasks.imagery.panorama import PRESETS, cut_equirectangular, view_name
    from planetcal.tasks.imagery.providers.selection import select_imagery
    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider
    from planetcal.tasks.sfm.inputs import _check_inputs, default_origin, load_rgb
    from planetcal.tasks.sfm.masks import MaskConfig, geometric_mask

    site = json.loads((world_dir / "ground_truth.json").read_text())["sites"][0]
    provider = SyntheticProvider(world_dir)
    lat, lon = site["origin"]["lat"], site["origin"]["lon"]
    chosen = select_imagery(provider.search(lat, lon, 40.0), lat, lon)
    dest = cache / "imagery"
    usable, _ = _check_inputs([(r, Path(provider.fetch(r, dest))) for r in chosen])
    panos = [u for u in usable if u.kind == "panorama"][:max_panoramas]
    frame = default_origin(panos, 2.5)
    out: list[dict[str, Any]] = []
    for u in panos:
        rec = u.record
        pos = frame.enu_from_wgs84(rec.lat, rec.lon, rec.alt if rec.alt is not None else 0.0)[0]
        cuts = cut_equirectangular(
            load_rgb(u.path),
            PRESETS["default"],
            rec.heading_deg or 0.0,
            rec.pitch_deg or 0.0,
            rec.roll_deg or 0.0,
        )
        for v in cuts:
            mask = geometric_mask(v.image, v.intrinsics, v.world_from_view, MaskConfig(), v.valid)  # type: ignore[arg-type]
            out.append(
                {
                    "name": view_name(v.index, u.group),
                    "group": u.group,
                    "image": np.asarray(v.image),
                    "mask": mask,
                    "intrinsics": v.intrinsics,
                    "world_from_view": v.world_from_view,
                    "position": pos,
                }
            )
    return out


def select_site_pairs(views: list[dict[str, Any]], feats: list[Features]) -> list[tuple[int, int]]:
    """The pipeline's pairs (geometry + retrieval, planetcal.tasks.sfm.retrieval) as view index pairs."""
    from planetcal.tasks.sfm.retrieval import (
        RetrievalConfig,
        RetrievalIndex,
        ViewGeometry,
        select_pairs,
    )

    cfg = RetrievalConfig()
    names = [v["name"] for v in views]
    index = RetrievalIndex.build(names, [f.descriptors for f in feats], cfg)
    geoms = []
    for v in views:
        z = np.asarray(v["world_from_view"])[:, 2]
        intr = v["intrinsics"]
        geoms.append(
            ViewGeometry(
                name=v["name"],
                group=v["group"],
                position=tuple(float(x) for x in v["position"]),  # type: ignore[arg-type]
                azimuth_deg=float(np.degrees(np.arctan2(z[0], z[1])) % 360.0),
                hfov_deg=intr.hfov_deg,
                vfov_deg=float(np.degrees(2 * np.arctan(intr.height / (2 * intr.fy)))),
                pitch_deg=float(np.degrees(np.arcsin(np.clip(z[2], -1, 1)))),
            )
        )
    report = select_pairs(geoms, index, cfg)
    where = {n: i for i, n in enumerate(names)}
    return [(where[a], where[b]) for a, b in report.pairs]


def truncate(f: Features, k: int) -> Features:
    """The ``k`` best-scored keypoints of ``f`` (features are stored best first)."""
    return Features(f.keypoints[:k], f.descriptors[:k], f.scores[:k], f.image_size)


def keypoint_agreement(a: Features, b: Features) -> float:
    """Share of ``b``'s keypoints that ``a`` has too (within 1e-3 px)."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return 0.0
    dist, _ = cKDTree(a.keypoints).query(b.keypoints)
    return float((dist < 1e-3).mean())


def inliers(f0: Features, f1: Features, m: np.ndarray) -> int:
    """Matches consistent with one fundamental matrix (RANSAC, 1.5 px, as the tests use)."""
    if len(m) < 8:
        return 0
    cv2.setRNGSeed(0)
    p0 = f0.keypoints[m[:, 0]].astype(np.float64)
    p1 = f1.keypoints[m[:, 1]].astype(np.float64)
    _, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 1.5, 0.999)
    return 0 if mask is None else int(mask.sum())


# --- matchers ------------------------------------------------------------------------------


def ort_variants() -> dict[str, Any]:
    """onnxruntime settings to compare; "default" is what the run time uses."""
    from planetcal.tasks.sfm.features.models import ort_settings

    base = ort_settings()
    return {
        "default": base,
        "spin": dataclasses.replace(base, spin=True),
        "no arena": dataclasses.replace(base, arena=False),
        "no mem pattern": dataclasses.replace(base, mem_pattern=False),
        "1 thread": dataclasses.replace(base, threads=1),
        "no denormal flush": dataclasses.replace(base, denormal_as_zero=False),
    }


def modes_for(kind: str, budgets: list[int]) -> list[tuple[int, Mode]]:
    depth, width = FAST[kind]
    out: list[tuple[int, Mode]] = []
    for k in budgets:
        out += [
            (k, Mode("full", "full", False)),
            (k, Mode("adaptive", "adaptive", False)),
            (k, Mode("adaptive+reuse", "adaptive", True)),
            (k, Mode(f"fast ({depth}/{width})", "adaptive", True, depth, width)),
        ]
    return out


def make_matcher(kind: str, k: int, mode: Mode, settings: Any) -> Any:
    from planetcal.tasks.sfm.features import learned

    cfg = FeatureConfig(
        name=kind,  # type: ignore[arg-type]
        max_keypoints=k,
        matcher_mode=mode.matcher_mode,  # type: ignore[arg-type]
        depth_confidence=mode.depth,
        width_confidence=mode.width,
    )
    cls = learned.LightGlueMatcher if kind == "aliked" else learned.LighterGlueMatcher
    if mode.matcher_mode == "full":
        return cls(cfg, settings=settings)
    return cls(
        cfg,
        split_layers=mode.reuse,
        view_cache_bytes=learned.VIEW_CACHE_BYTES if mode.reuse else 0,
        settings=settings,
    )


def _summary(t: Timing) -> dict[str, Any]:
    def mean(xs: list[Any]) -> float | None:
        return float(np.mean(xs)) if xs else None

    return {
        "pairs": len(t.cpu),
        "cpu_s_mean": mean(t.cpu),
        "cpu_s_median": statistics.median(t.cpu) if t.cpu else None,
        "wall_s_mean": mean(t.wall),
        "matches_mean": mean(t.matches),
        "inliers_mean": mean(t.inliers),
        "layers_mean": mean(t.layers),
        "points_kept_fraction_mean": mean(t.kept),
        "recall_vs_full_mean": mean(t.recall),
        "precision_vs_full_mean": mean(t.precision),
        "identical_to_adaptive_fraction": mean([float(x) for x in t.identical])
        if t.identical
        else None,
        "cpu_s_per_pair": t.cpu,
        "wall_s_per_pair": t.wall,
        "matches_per_pair": t.matches,
    }


def bench_set(
    kind: str,
    views: list[dict[str, Any]],
    args: argparse.Namespace,
) -> dict[str, Any]:
    """Extraction, pairs, and every matcher mode on the same pairs, for one feature set."""
    from planetcal.tasks.sfm.features import learned
    from planetcal.tasks.sfm.features.models import split_layers_available

    budgets = sorted(args.budgets, reverse=True)
    top = budgets[0]
    ex_cls = learned.AlikedExtractor if kind == "aliked" else learned.XFeatExtractor
    ex = ex_cls(FeatureConfig(name=kind, max_keypoints=top))  # type: ignore[arg-type]
    ex.extract(views[0]["image"], views[0]["mask"])  # warm-up: first-run allocations
    feats: list[Features] = []
    ext_cpu, ext_wall = [], []
    for v in views:
        f, w, c = _timed(ex.extract, v["image"], v["mask"])
        feats.append(f)
        ext_cpu.append(c)
        ext_wall.append(w)
    extraction: dict[str, Any] = {
        str(top): {
            "views": len(views),
            "cpu_s_mean": float(np.mean(ext_cpu)),
            "wall_s_mean": float(np.mean(ext_wall)),
            "keypoints_mean": float(np.mean([len(f) for f in feats])),
        }
    }
    # Smaller budgets: timed on a few views, compared with the truncation that is matched.
    for k in budgets[1:]:
        small = ex_cls(FeatureConfig(name=kind, max_keypoints=k))  # type: ignore[arg-type]
        small.extract(views[0]["image"], views[0]["mask"])
        cpu, wall, agree, n = [], [], [], []
        for v, f in list(zip(views, feats, strict=True))[: args.extract_views]:
            g, w, c = _timed(small.extract, v["image"], v["mask"])
            cpu.append(c)
            wall.append(w)
            n.append(len(g))
            agree.append(keypoint_agreement(truncate(f, k), g))
        extraction[str(k)] = {
            "views": len(cpu),
            "cpu_s_mean": float(np.mean(cpu)),
            "wall_s_mean": float(np.mean(wall)),
            "keypoints_mean": float(np.mean(n)),
            "same_keypoints_as_truncation": float(np.mean(agree)),
        }
    site_pairs = select_site_pairs(views, feats)
    pairs = random.Random(args.seed).sample(site_pairs, min(args.pairs, len(site_pairs)))
    by_budget = {k: [truncate(f, k) for f in feats] for k in budgets}

    split = split_layers_available(kind)
    settings = ort_variants()
    modes = [(k, m) for k, m in modes_for(kind, budgets) if m.reuse is False or split]
    if not split:
        log.warning("%s: split-layer graphs not built: adaptive+reuse and fast skipped", kind)
    ort_modes = [
        (top, dataclasses.replace(Mode("adaptive+reuse", "adaptive", True), settings=s))
        for s in settings
        if s != "default"
    ]
    if not split:
        ort_modes = []
    all_modes = modes + ort_modes
    matchers = {(k, m): make_matcher(kind, k, m, settings[m.settings]) for k, m in all_modes}
    used_views = sorted({i for p in pairs for i in p})
    # Per-view state of the reuse modes, timed apart (a site computes it once per view).
    per_view: dict[str, dict[str, float]] = {}
    for (k, m), matcher in matchers.items():
        if not m.reuse:
            continue
        matcher.prepare_view(by_budget[k][used_views[0]])  # warm-up
        matcher.views.clear()
        cpu = []
        for i in used_views:
            _, _, c = _timed(matcher.prepare_view, by_budget[k][i])
            cpu.append(c)
        per_view[f"{k}/{m.label}/{m.settings}"] = {"cpu_s_mean": float(np.mean(cpu))}
    # Warm-up pair per matcher (first-run allocations), then every mode on every pair.
    for (k, _), matcher in matchers.items():
        a, b = pairs[0]
        matcher.match(by_budget[k][a], by_budget[k][b])
    timings = {key: Timing() for key in matchers}
    for p_idx, (a, b) in enumerate(pairs):
        full_sets: dict[int, set[tuple[int, int]]] = {}
        adaptive_sets: dict[int, set[tuple[int, int]]] = {}
        for (k, m), matcher in matchers.items():
            if m.settings != "default" and p_idx >= args.ort_pairs:
                continue
            f0, f1 = by_budget[k][a], by_budget[k][b]
            (res, stats), w, c = _timed(matcher.match_with_stats, f0, f1)
            t = timings[(k, m)]
            got = set(map(tuple, res.tolist()))
            t.cpu.append(c)
            t.wall.append(w)
            t.matches.append(len(res))
            t.inliers.append(inliers(f0, f1, res))
            t.layers.append(stats.layers)
            t.kept.append((stats.kept0 + stats.kept1) / max(1, len(f0) + len(f1)))
            if m.matcher_mode == "full":
                full_sets[k] = got
            elif m.label == "adaptive" and m.settings == "default":
                adaptive_sets[k] = got
            full = full_sets.get(k)
            if full is not None:
                both = len(got & full)
                t.recall.append(both / max(1, len(full)))
                t.precision.append(both / max(1, len(got)))
            if m.reuse and m.depth is None and k in adaptive_sets:
                t.identical.append(got == adaptive_sets[k])
        log.info("%s: pair %d/%d done", kind, p_idx + 1, len(pairs))
    rows = []
    for (k, m), t in timings.items():
        row = {"keypoints": k, "mode": m.label, "settings": m.settings, **_summary(t)}
        adaptive = m.matcher_mode == "adaptive"
        row["depth_confidence"] = matchers[(k, m)].depth_confidence if adaptive else None
        row["width_confidence"] = matchers[(k, m)].width_confidence if adaptive else None
        pv = per_view.get(f"{k}/{m.label}/{m.settings}")
        row["per_view_state_cpu_s"] = pv["cpu_s_mean"] if pv else 0.0
        rows.append(row)
    for matcher in matchers.values():
        matcher.views.clear()  # the next set's memory
    return {
        "extractor": ex.name,
        "matcher": matchers[next(iter(matchers))].name,
        "split_layer_graphs": split,
        "views": len(views),
        "site_pairs": len(site_pairs),
        "pairs_timed": len(pairs),
        "extraction": extraction,
        "modes": rows,
    }


def bench_build() -> dict[str, Any]:
    """Wall and CPU seconds of ``planetcal models build`` into a temporary folder."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(Path(sys.executable).with_name("planetcal")), "models", "build", "--out", tmp]
        wall, cpu0 = time.perf_counter(), os.times()
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        cpu1 = os.times()
        if proc.returncode != 0:
            raise SystemExit(f"models build failed:\n{proc.stderr}")
        return {
            "build_wall_s": time.perf_counter() - wall,
            "build_cpu_s": (cpu1.children_user - cpu0.children_user)
            + (cpu1.children_system - cpu0.children_system),
        }


def project(result: dict[str, Any], views: int, pairs: int) -> list[dict[str, Any]]:
    """Per-site CPU seconds from unit costs: views x (extract + state) + pairs x match."""
    out = []
    for row in result["modes"]:
        if row["settings"] != "default":
            continue
        ext = result["extraction"][str(row["keypoints"])]["cpu_s_mean"]
        extract_s = views * ext
        state_s = views * row["per_view_state_cpu_s"]
        match_s = pairs * row["cpu_s_mean"]
        out.append(
            {
                "keypoints": row["keypoints"],
                "mode": row["mode"],
                "extract_cpu_s": extract_s,
                "per_view_state_cpu_s": state_s,
                "match_cpu_s": match_s,
                "total_cpu_s": extract_s + state_s + match_s,
            }
        )
    return out


# --- report ----------------------------------------------------------------------------------


def summary_rows(report: dict[str, Any]) -> list[list[Any]]:
    """Per set and budget: before (adaptive), after (reuse, fast), full; CPU s per pair."""
    rows: list[list[Any]] = []
    for kind, r in report["results"].items():
        by = {
            (m["keypoints"], m["mode"].split(" ")[0]): m
            for m in r["modes"]
            if m["settings"] == "default"
        }
        for k in sorted({m["keypoints"] for m in r["modes"]}, reverse=True):
            before, reuse = by.get((k, "adaptive")), by.get((k, "adaptive+reuse"))
            fast, full = by.get((k, "fast")), by.get((k, "full"))
            if before is None or reuse is None or fast is None or full is None:
                continue
            b = before["cpu_s_mean"]
            rows.append(
                [
                    kind,
                    k,
                    b,
                    reuse["cpu_s_mean"],
                    f"{100 * (reuse['cpu_s_mean'] / b - 1):+.0f} %",
                    fast["cpu_s_mean"],
                    f"{100 * (fast['cpu_s_mean'] / b - 1):+.0f} %",
                    f"{100 * (fast['inliers_mean'] / max(1e-9, before['inliers_mean']) - 1):+.1f} %",
                    full["cpu_s_mean"],
                ]
            )
    return rows


def markdown(report: dict[str, Any]) -> str:
    args = report["args"]
    md = [
        "# Learned features on the CPU (onnxruntime), on a synthetic site's view pairs\n",
        f"{report['machine'].get('cpu_count')}-core CPU, {report['ort']['threads']} "
        f"intra-op threads; {report['load_note']}. World: `{report['world']}` "
        f"({args['panoramas']} panoramas, 1024x1024 views). Every mode ran on the same "
        f"{args['pairs']} pairs drawn from the site's geometry+retrieval pairs, interleaved "
        "pair by pair. CPU s = process CPU seconds (load-robust); wall s under the load "
        "above overstates the cost. Recall/precision: share of the full-depth matches (same "
        "budget) found / share of the mode's matches that full depth also finds. Inliers: "
        "RANSAC fundamental matrix, 1.5 px. Models: `" + str(report.get("models_dir")) + "`.\n",
        "\n## Before and after, CPU s per pair\n",
        markdown_table(
            [
                "features",
                "budget",
                "adaptive (before)",
                "adaptive+reuse",
                "change",
                "fast",
                "change",
                "fast inliers vs adaptive",
                "full depth",
            ],
            summary_rows(report),
            digits=3,
        ),
    ]
    for r in report["results"].values():
        md.append(f"\n## {r['extractor']} + {r['matcher']}\n")
        ext_rows = [
            [
                k,
                e["views"],
                e["keypoints_mean"],
                e["cpu_s_mean"],
                e["wall_s_mean"],
                e.get("same_keypoints_as_truncation"),
            ]
            for k, e in r["extraction"].items()
        ]
        md.append(
            f"Extraction ({r['views']} views; the site has {r['site_pairs']} pairs):\n\n"
            + markdown_table(
                [
                    "budget",
                    "views timed",
                    "keypoints",
                    "CPU s/view",
                    "wall s/view",
                    "same keypoints as the truncated top budget",
                ],
                ext_rows,
                digits=3,
            )
        )
        rows = [
            [
                m["keypoints"],
                m["mode"],
                m["pairs"],
                m["cpu_s_mean"],
                m["cpu_s_median"],
                m["wall_s_mean"],
                m["per_view_state_cpu_s"],
                m["layers_mean"],
                m["points_kept_fraction_mean"],
                m["matches_mean"],
                m["inliers_mean"],
                m["recall_vs_full_mean"],
                m["precision_vs_full_mean"],
                m["identical_to_adaptive_fraction"],
            ]
            for m in r["modes"]
            if m["settings"] == "default"
        ]
        md.append(
            "\nMatching, per pair:\n\n"
            + markdown_table(
                [
                    "budget",
                    "mode",
                    "pairs",
                    "CPU s mean",
                    "CPU s median",
                    "wall s mean",
                    "per-view state CPU s",
                    "layers",
                    "points kept",
                    "matches",
                    "inliers",
                    "recall vs full",
                    "precision vs full",
                    "identical to adaptive",
                ],
                rows,
                digits=3,
            )
        )
        n_ort = args["ort_pairs"]
        ort_rows = [
            [
                m["settings"],
                len(m["cpu_s_per_pair"][:n_ort]),
                float(np.mean(m["cpu_s_per_pair"][:n_ort])),
                float(np.mean(m["wall_s_per_pair"][:n_ort])),
                float(np.mean(m["matches_per_pair"][:n_ort])),
                m["identical_to_adaptive_fraction"],
            ]
            for m in r["modes"]
            if m["mode"] == "adaptive+reuse"
            and m["keypoints"] == max(args["budgets"])
            and m["cpu_s_per_pair"]
        ]
        ort_rows.sort(key=lambda row: row[0] != "default")
        if len(ort_rows) > 1:
            md.append(
                f"\nonnxruntime session settings (adaptive+reuse, {max(args['budgets'])} "
                f"keypoints, the first {n_ort} pairs; 'default' is the run time's: "
                f"{report['ort']['threads']} threads, no spinning, arena and memory pattern "
                "on, denormals flushed; spinning threads' busy-waiting counts as CPU):\n\n"
                + markdown_table(
                    [
                        "settings",
                        "pairs",
                        "CPU s mean",
                        "wall s mean",
                        "matches",
                        "identical to adaptive",
                    ],
                    ort_rows,
                    digits=3,
                )
            )
    proj_rows = []
    for kind, rows_p in report["projection"].items():
        for p in rows_p:
            proj_rows.append(
                [
                    kind,
                    p["keypoints"],
                    p["mode"],
                    p["extract_cpu_s"],
                    p["per_view_state_cpu_s"],
                    p["match_cpu_s"],
                    p["total_cpu_s"],
                    p["total_cpu_s"] / 2,
                    TARGET_S[kind],
                ]
            )
    md.append(
        f"\n## Projected per standard site ({args['site_views']} views, {args['site_pairs']} "
        "pairs)\n\nFrom the unit costs above (estimates, not a site run). Wall on an idle "
        "2-core box lies between CPU/2 (both cores busy) and CPU; the end-to-end target also "
        "has to hold cutting, masks, retrieval, mapping and localization (about 75 CPU s in "
        "the last SIFT site run).\n\n"
        + markdown_table(
            [
                "features",
                "budget",
                "mode",
                "extract CPU s",
                "per-view state CPU s",
                "match CPU s",
                "total CPU s",
                "wall if both cores busy s",
                "end-to-end target s",
            ],
            proj_rows,
            digits=0,
        )
    )
    build = report.get("build")
    if build:
        md.append(
            f"\n`planetcal models build` (both sets): {build['build_wall_s']:.1f} s wall, "
            f"{build['build_cpu_s']:.1f} s CPU.\n"
        )
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", type=Path, default=None, help="a synthetic world folder")
    ap.add_argument("--panoramas", type=int, default=4, help="panoramas of the site to use")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    ap.add_argument("--pairs", type=int, default=20, help="site pairs to time")
    ap.add_argument("--ort-pairs", type=int, default=6, help="pairs for the ORT settings")
    ap.add_argument("--extract-views", type=int, default=6, help="views timed per extra budget")
    ap.add_argument("--budgets", type=lambda s: [int(x) for x in s.split(",")], default=None)
    ap.add_argument("--sets", default="xfeat,aliked")
    ap.add_argument("--site-views", type=int, default=96)
    ap.add_argument("--site-pairs", type=int, default=800)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--build", action="store_true", help="also time `planetcal models build`")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    args.budgets = args.budgets or [2048, 1024]
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)

    from planetcal.tasks.sfm.features.models import models_available, models_dir, ort_settings

    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    for kind in sets:
        if not models_available(kind):
            raise SystemExit(f"{kind} models are not built: run `planetcal models build` first")
    info = machine_info()
    before = info.get("load_avg_1_5_15")
    t0 = time.perf_counter()
    world_dir = world(args)
    views = cut_views(world_dir, args.panoramas, Path(args.cache))
    log.info("%d views cut from %s", len(views), world_dir)
    results = {kind: bench_set(kind, views, args) for kind in sets}
    build = bench_build() if args.build else None
    after = [round(x, 2) for x in os.getloadavg()]
    report = {
        "machine": info,
        "ort": dataclasses.asdict(ort_settings()),
        "models_dir": str(models_dir()),
        "world": str(world_dir),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "load_after": after,
        "load_note": load_note(before, after, info.get("cpu_count")),
        "run_wall_s": time.perf_counter() - t0,
        "fast_thresholds": FAST,
        "build": build,
        "results": results,
        "projection": {
            kind: project(r, args.site_views, args.site_pairs) for kind, r in results.items()
        },
    }
    out_json, _ = write_result(
        args.out, "features_speed", report, markdown(report),
        command=bench_command("features_speed", argv),
    )  # fmt: skip
    log.info("wrote %s", out_json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
