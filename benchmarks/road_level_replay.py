"""Replay the metric scale's road level on site models already built, under other settings of
the road-level search (``GroundPlaneConfig``), against the worlds' ground truth.

A change to :func:`planetcal.tasks.sfm.ground_plane.road_levels_under_track` or
:func:`planetcal.tasks.sfm.ground_plane.road_level` changes every site's scale, and measuring it end to end
means rebuilding every site model (over an hour here). The scale cue needs only the site's
points, its panorama centres and the capture track, all in the stored model: undo the
applied height factor, search the levels again with each setting, combine with the GPS scale
as the pipeline does, and read the new scale error off the stored one.

    .venv/bin/python -m benchmarks.road_level_replay \\
        --set synthcutc='SITES_GLOB':build/bench/worlds/synthcutc-2024 \\
        --variant narrow=road_bandwidth_m=0.015,road_window_m=0.025 [--out benchmarks/results]

``SITES_GLOB`` names stored site model folders, e.g. those of a synthcutc run: under its
``--out``, ``work`` / variant / ``sites/*``. Writes ``road_level_replay.json`` and ``.md``
into ``--out``.

Approximations, named: sites whose stored scale came from the fitted plane are skipped, and
so are those whose level took the single-run points when the site folder predates
``points_single_run.ply`` (their "now" would not be the stored choice); a sloped road's
level is taken as vertical (the pipeline projects it on the road normal: on the `hard` world
the replayed "now" is 0.07 % from the stored scale error, elsewhere it matches to 0.01 %).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.common import (  # noqa: E402
    RESULTS_DIR,
    bench_command,
    code_version,
    markdown_table,
    write_result,
)
from planetcal.tasks.log import configure, get_logger  # noqa: E402

log = get_logger("benchmarks.road_level_replay")


# The value of a setting that does nothing, for site models stored without it: their "now"
# must replay the choice they made.
_BEFORE_FIELD = {"road_line_tol_m": 0.0, "road_yield_ratio": 1.0}


def _parse_overrides(text: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, _, value = item.partition("=")
        out[key.strip()] = float(value)
    return out


def track_of(site: Any) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Panorama centres (M, 3) of a site model and its capture track's segments (consecutive
    panoramas of one run: names ``<site>_r<run>_p<index>``, in index order)."""
    centres: dict[str, list[np.ndarray]] = {}
    for img in site.reconstruction.images.values():
        if img.has_pose and "/" in img.name:
            centres.setdefault(img.name.split("/", 1)[1], []).append(
                np.asarray(img.projection_center(), dtype=np.float64).ravel()
            )
    names = sorted(centres, key=lambda n: (n.rsplit("_", 2)[-2], n))
    run = [n.rsplit("_", 2)[-2] for n in names]
    segments = [(a, a + 1) for a in range(len(names) - 1) if run[a] == run[a + 1]]
    return np.array([np.mean(centres[n], axis=0) for n in names]), segments


def replay_site(
    site_dir: Path, gt_site: dict[str, Any], variants: dict[str, dict[str, float]]
) -> dict[str, Any] | None:
    """The stored scale error and each variant's replayed one (fractions) for one site model;
    None where the stored scale did not come from a level under the track."""
    from planetcal.tasks.evaluate.metrics import evaluate_site
    from planetcal.tasks.sfm.config import ReconstructionConfig
    from planetcal.tasks.sfm.georegister_site import RunHeight, combine_scale_cues, run_road
    from planetcal.tasks.sfm.ground_plane import GroundPlaneConfig
    from planetcal.tasks.sfm.site_model import SINGLE_RUN_PLY, SiteModel, read_ply_xyz

    site = SiteModel.load(site_dir)
    if site.status != "ok":
        return None
    doc = site.doc
    reg = doc["stats"]["registration"]
    single_run_ply = site_dir / SINGLE_RUN_PLY
    if reg.get("scale_height_source") != "road under track" or (
        reg.get("road_level_points") and not single_run_ply.is_file()
    ):
        return None
    fields = {f.name for f in dataclasses.fields(GroundPlaneConfig)}
    stored_cfg = {k: v for k, v in doc["config"]["ground"].items() if k in fields}
    base = GroundPlaneConfig(**{**_BEFORE_FIELD, **stored_cfg})
    scale = doc["stats"].get("scale", {})
    applied = float(reg["scale_factor_applied"])
    sig_gps = max(float(reg["scale_sigma_gps"]), 1e-3)
    # Each capture run's own track and known height, as the pipeline's cue takes them.
    run_of = {g: run for run, known in scale.get("runs", {}).items() for g in known["panoramas"]}
    by_run: dict[str, dict[tuple[str, str], list[np.ndarray]]] = {}
    for img in site.reconstruction.images.values():
        view = doc["views"].get(img.name, {})
        if img.has_pose and view.get("group") in run_of:
            key = (view.get("captured_at") or "", view["group"])
            by_run.setdefault(run_of[view["group"]], {}).setdefault(key, []).append(
                np.asarray(img.projection_center(), float)
            )
    points = np.array([p.xyz for p in site.reconstruction.points3D.values()], dtype=np.float64)
    centres_all = np.array(
        [np.mean(cs, axis=0) for views in by_run.values() for cs in views.values()]
    )
    pivot = centres_all.mean(axis=0)
    # Back to the GPS scale the levels were searched at (the height factor is applied about
    # the panoramas' mean centre).
    points_gps = pivot + (points - pivot) / applied
    single_gps = (
        pivot + (read_ply_xyz(single_run_ply) - pivot) / applied
        if single_run_ply.is_file()
        else None
    )
    tracks = {}
    for date, views in by_run.items():
        cs = np.array([np.mean(views[k], axis=0) for k in sorted(views)])
        tracks[date] = (pivot + (cs - pivot) / applied, [(k, k + 1) for k in range(len(cs) - 1)])
    stored = float(evaluate_site(site, gt_site)["scale_error_pct"]) / 100.0
    out: dict[str, Any] = {"stored": stored, "variants": {}}
    for name, overrides in variants.items():
        cfg = ReconstructionConfig(ground=dataclasses.replace(base, **overrides))
        cues: list[tuple[float, float]] = []
        levels: list[Any] = []
        heights: list[float] = []
        for date, known in scale.get("runs", {}).items():
            rh = RunHeight(known["known_m"], known["known_sigma_m"], known["source"])
            if date not in tracks:
                continue
            road, found = run_road(points_gps, single_gps, *tracks[date], rh, cfg, sig_gps)
            levels += found
            if road is not None and rh.source != "unknown":
                heights.append(road.height)
                sig_r = float(np.hypot(road.sigma / road.height, rh.known_sigma_m / rh.known_m))
                cues.append((rh.known_m / road.height, sig_r))
        rec: dict[str, Any] = {
            "levels": [(lv.height, lv.support, lv.strength) for lv in levels],
            "road_height": float(np.median(heights)) if heights else None,
        }
        factor = 1.0
        if cues:
            alarm = cfg.georegistration.check_false_alarm
            f, _, agree, _ = combine_scale_cues(cues, sig_gps, alarm)
            factor = f if agree else 1.0
        rec["scale_error"] = (1.0 + stored) * factor / applied - 1.0
        out["variants"][name] = rec
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        help="NAME=SITES_GLOB:WORLD_DIR (site model folders and their world); repeatable",
    )
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        help="NAME=key=value,key=value (GroundPlaneConfig overrides); 'now' is always run",
    )
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    configure(logging.INFO)
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    variants: dict[str, dict[str, float]] = {"now": {}}
    for v in args.variant:
        name, _, spec = v.partition("=")
        variants[name.strip()] = _parse_overrides(spec)
    results: dict[str, dict[str, Any]] = {}
    for s in args.set:
        name, _, rest = s.partition("=")
        pattern, _, world = rest.rpartition(":")
        truth = json.loads((Path(world) / "ground_truth.json").read_text())
        sites = {t["site_id"]: t for t in truth["sites"]}
        for site_dir in sorted(glob.glob(pattern)):
            doc = json.loads((Path(site_dir) / "site.json").read_text())
            sid = str(doc["imagery"][0]["image_id"]).rsplit("_r", 1)[0]
            if sid not in sites:
                log.warning("%s: site %s is not in %s; skipped", site_dir, sid, world)
                continue
            rep = replay_site(Path(site_dir), sites[sid], variants)
            if rep is None:
                log.info("%s %s: scale not from a level under the track; skipped", name, sid)
                continue
            results[f"{name}/{sid}"] = rep
            log.info("%s %s: stored %+.2f %%, %s", name, sid, 100 * rep["stored"], ", ".join(
                f"{k} {100 * r['scale_error']:+.2f} %" for k, r in rep["variants"].items()))  # fmt: skip
    rows = [
        [key, 100 * r["stored"], *(100 * r["variants"][v]["scale_error"] for v in variants)]
        for key, r in results.items()
    ]
    summary = [
        ["max abs error", max((abs(r[1]) for r in rows), default=float("nan"))]
        + [max((abs(r[2 + i]) for r in rows), default=float("nan")) for i in range(len(variants))],
        ["median abs error", float(np.median([abs(r[1]) for r in rows])) if rows else float("nan")]
        + [
            float(np.median([abs(r[2 + i]) for r in rows])) if rows else float("nan")
            for i in range(len(variants))
        ],
    ]
    headers = ["site", "stored scale error %", *(f"{v} %" for v in variants)]
    md = "# Road level replayed on stored site models\n\n"
    md += "Variants: " + "; ".join(f"`{k}` {v or 'as built'}" for k, v in variants.items())
    md += "\n\n" + markdown_table(headers, rows + summary, digits=2) + "\n"
    _, md_path = write_result(
        args.out, "road_level_replay", {"variants": variants, "sites": results}, md,
        command=bench_command("road_level_replay", argv),
    )  # fmt: skip
    log.info("wrote %s", md_path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
