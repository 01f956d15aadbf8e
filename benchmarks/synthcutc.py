"""The synthcutc accuracy benchmark (issue 5): calibrate every camera of a synthetic world
and score it with the paper's metrics; JSON + a Markdown table.

    .venv/bin/python -m benchmarks.synthcutc --out build/bench/synthcutc \
        [--variants default,sift,hard,no-rig] [--world DIR] [--recon-preset default] \
        [--results benchmarks/results --name synthcutc_sift]

Variants: ``default`` (the synthcutc world, default reconstruction: learned features, or
SIFT where their models are not built -- the table says which ran), ``sift``, ``no-rig``
(no panoramic constraint) and ``hard`` (the hard world). Each site is reconstructed once
(imagery found around the site's anchor, selected as for any camera) and every camera of
the site is localized in it. Worlds are generated once under ``--cache``. ``--out`` holds
the work (site models, records, each variant's ``eval.json``, ``summary.json`` and
``table.md``); the result -- every variant's summary and per-camera errors, with its
``meta`` -- is ``NAME.json`` and ``NAME.md`` in ``--results`` (default: ``--out``).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.common import (  # noqa: E402
    add_pair_matcher_confidence_arg,
    bench_command,
    code_version,
    config_overrides,
    write_result,
)
from planetcal.tasks.evaluate.metrics import (  # noqa: E402
    evaluate,
    evaluate_site,
    markdown_table,
    site_offset_ecef,
)
from planetcal.tasks.log import configure, get_logger  # noqa: E402
from planetcal.tasks.pipeline.calibrate import (  # noqa: E402
    CalibrateConfig,
    build_or_load_site,
    calibrate_in_site,
    failed_record,
    write_record,
)
from planetcal.tasks.record import CalibrationRecord  # noqa: E402
from planetcal.tasks.sfm.config import PAIR_MATCHERS  # noqa: E402

log = get_logger("benchmarks.synthcutc")

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {"world": "synthcutc", "recon": {}},
    "sift": {"world": "synthcutc", "recon": {"features": "sift"}},
    "aliked": {"world": "synthcutc", "recon": {"features": "aliked"}},
    "no-rig": {"world": "synthcutc", "recon": {"use_rig": False}},
    "hard": {"world": "hard", "recon": {}},
}


def world_dir(preset: str, cache: Path, seed: int | None) -> Path:
    from benchmarks.common import cached_world
    from planetcal.tasks.simulate import preset_config

    cfg = preset_config(preset, seed=seed)
    return cached_world(cfg, cache / f"{preset}-{cfg.seed}")[0]


def recon_config(base_preset: str, changes: dict[str, Any]) -> Any:
    """The variant's reconstruction config (see :func:`benchmarks.common.tuned_recon_config`)."""
    from benchmarks.common import tuned_recon_config

    return tuned_recon_config(base_preset, changes)


def calibrate_config(recon: Any, localization: dict[str, Any] | None = None) -> Any:
    """The ``CalibrateConfig`` of a variant: its reconstruction, localization overrides."""
    cfg = CalibrateConfig(reconstruction=recon)
    if localization:
        cfg = dataclasses.replace(
            cfg, localization=dataclasses.replace(cfg.localization, **localization)
        )
    return cfg


def catalog_positions(world: Path) -> dict[str, tuple[float, float]]:
    import pyarrow.parquet as pq

    t = pq.read_table(world / "cameras.parquet").to_pylist()
    return {r["camera_id"]: (float(r["lat"]), float(r["lon"])) for r in t}


def existing_site(work: Path, images: list[tuple[Any, Path]]) -> Any | None:
    """A site model under ``work`` built from exactly these images (any config), or None.
    For re-localizing in the models of an earlier run after a config or code change that
    moved the cache key but not the reconstruction."""
    from planetcal.tasks.sfm.site_model import SiteModel

    want = {r.image_id for r, _ in images}
    for doc_path in sorted(work.glob("**/site.json")):
        if any(part.startswith(".") for part in doc_path.relative_to(work).parts):
            continue  # a model being written
        try:
            doc = json.loads(doc_path.read_text())
        except (OSError, ValueError):
            continue
        if {str(i.get("image_id")) for i in doc.get("imagery", [])} == want:
            log.info("reusing the site model in %s", doc_path.parent)
            return SiteModel.load(doc_path.parent)
    return None


def run_variant(
    name: str, world: Path, recon: Any, work: Path, out: Path, max_sites: int | None = None,
    reuse_sites: bool = False, cameras: set[str] | None = None,
    localization: dict[str, Any] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Calibrate every camera of ``world`` (of its first ``max_sites`` sites); returns the
    evaluation summary (+ timings). The evaluation is rewritten after every site, so an
    interrupted run leaves the figures of the sites it finished."""
    from planetcal.tasks.imagery.providers.selection import select_imagery
    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider

    gt = json.loads((world / "ground_truth.json").read_text())
    cat = catalog_positions(world)
    provider = SyntheticProvider(world)
    cfg = calibrate_config(recon, localization)
    records: list[CalibrationRecord] = []
    site_info: dict[str, Any] = {}
    t0 = time.perf_counter()
    sites = gt["sites"][:max_sites] if max_sites else gt["sites"]
    if cameras:
        gt = dict(gt, cameras=[c for c in gt["cameras"] if c["camera_id"] in cameras])
        sites = [s for s in sites if any(c["site_id"] == s["site_id"] for c in gt["cameras"])]
    done_ids = {s["site_id"] for s in sites}
    gt_used = dict(gt, cameras=[c for c in gt["cameras"] if c["site_id"] in done_ids])
    summary: dict[str, Any] = {}
    offsets: dict[str, Any] = {}
    for s in sites:
        sid = s["site_id"]
        cams = [c for c in gt["cameras"] if c["site_id"] == sid]
        lat0, lon0 = s["origin"]["lat"], s["origin"]["lon"]
        ts = time.perf_counter()
        try:
            found = provider.search(lat0, lon0, cfg.search_radius_m)
            chosen = select_imagery(found, lat0, lon0)
            images = [(r, Path(provider.fetch(r, work / "imagery"))) for r in chosen]
            found_site = existing_site(work, images) if reuse_sites else None
            if found_site is not None:
                site = found_site
            else:
                site, _ = build_or_load_site(images, work, recon, origin=None)
            site_eval = evaluate_site(site, s)
            off = site_offset_ecef(site, s)
            if off is not None:
                offsets[sid] = off
            site_info[sid] = {
                "truth": site_eval,
                "status": site.status,
                "reason": site.reason,
                "images": len(images),
                "features": site.doc.get("feature_config", {}).get("name"),
                "stats": {
                    k: site.stats.get(k) for k in ("views_registered", "views_total", "points")
                },
                "registration": site.stats.get("registration"),
                "seconds": time.perf_counter() - ts,
            }
        except Exception as e:  # one site's failure must not lose the others
            log.exception("site %s failed", sid)
            site_info[sid] = {"status": "failed", "reason": f"{type(e).__name__}: {e}"}
            for c in cams:
                records.append(failed_record(c["camera_id"], name, f"site model failed: {e}"))
            continue
        for c in cams:
            cid = c["camera_id"]
            lat, lon = cat.get(cid, (None, None))
            size = (c["intrinsics"]["width"], c["intrinsics"]["height"])
            rec = calibrate_in_site(
                cid, world / c["image"], site, name, cfg, lat, lon, size, site_id=sid
            )
            write_record(rec, out / name / "records")
            records.append(rec)
            log.info("%s %s: %s %s", name, cid, rec.status, rec.reason)
        summary = _write_eval(name, gt_used, records, site_info, world, out, t0, offsets)
    return summary


def world_digest(world: Path) -> str:
    """sha256 (16 hex) over the names and bytes of the world's imagery and camera frames:
    two runs that report different models can tell a different world from a different
    build of one world (a world rendered on another machine need not match to the byte)."""
    h = hashlib.sha256()
    for sub in ("imagery", "cameras"):
        for f in sorted((world / sub).rglob("*")):
            if f.is_file():
                h.update(str(f.relative_to(world)).encode())
                h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()[:16]


def _write_eval(
    name: str, gt: dict[str, Any], records: list[CalibrationRecord], site_info: dict[str, Any],
    world: Path, out: Path, t0: float, offsets: dict[str, Any] | None = None,
) -> dict[str, Any]:  # fmt: skip
    done = {r.camera_id for r in records}
    gt_done = dict(gt, cameras=[c for c in gt["cameras"] if c["camera_id"] in done])
    report = evaluate(gt_done, records, site_offsets_ecef=offsets)
    report.write_json(out / name / "eval.json")
    summary = dict(report.summary)
    summary["seconds"] = time.perf_counter() - t0
    summary["sites"] = site_info
    summary["world"] = str(world)
    summary["world_digest"] = world_digest(world)
    summary["cameras"] = [
        {"camera_id": r.camera_id, "status": r.status, "reason": r.reason} for r in records
    ]
    (out / name / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    (out / name / "table.md").write_text(
        markdown_table({name: summary}) + "\n" + site_table(site_info)
    )
    return summary


SITE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("views", ""),
    ("centre RMSE h m", "centre_rmse_horizontal_m"),
    ("GPS RMSE h m", "gps_rmse_horizontal_m"),
    ("centre RMSE v m", "centre_rmse_vertical_m"),
    ("scale error %", "scale_error_pct"),
    ("plane normal error °", "plane_normal_error_deg"),
    ("plane offset error m", "plane_offset_error_m"),
    ("capture height error m", "capture_height_error_m"),
)


def site_table(site_info: dict[str, Any]) -> str:
    """One row per site model: its figures against the ground truth (evaluate_site)."""
    head = "| site | status | " + " | ".join(c for c, _ in SITE_COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(SITE_COLUMNS) + 2)]
    for sid, info in site_info.items():
        t = info.get("truth") or {}
        cells = [sid, str(info.get("status"))]
        cells.append(f"{t.get('views_registered', 0)}/{t.get('views_total', 0)}")
        for _, key in SITE_COLUMNS[1:]:
            v = t.get(key)
            cells.append("–" if v is None else f"{v:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=REPO / "build" / "bench" / "synthcutc")
    ap.add_argument("--cache", type=Path, default=REPO / "build" / "bench" / "worlds")
    ap.add_argument("--variants", default="default", help=f"comma list of {sorted(VARIANTS)}")
    ap.add_argument(
        "--world", type=Path, default=None, help="use this world for synthcutc variants"
    )
    ap.add_argument(
        "--recon-preset", default="default", help="planetcal.tasks.sfm.config.PRESETS name"
    )
    ap.add_argument(
        "--features",
        default=None,
        help="features for every variant that names none (aliked|xfeat|sift); "
        "default: the reconstruction preset's",
    )
    ap.add_argument("--max-keypoints", type=int, default=None, help="per view (site model)")
    ap.add_argument(
        "--resize-max", type=int, default=None, help="longest side the extractor sees, px"
    )
    ap.add_argument("--top-k", type=int, default=None, help="retrieval neighbours per view")
    ap.add_argument("--gps-pairs", type=int, default=None, help="frustum neighbours per view")
    ap.add_argument("--views", type=int, default=None, help="level views per panorama")
    ap.add_argument(
        "--pair-matcher",
        choices=PAIR_MATCHERS,
        default=None,
        help="how the site's view pairs are matched (ReconstructionConfig.pair_matcher)",
    )
    add_pair_matcher_confidence_arg(ap)
    ap.add_argument(
        "--view-pitch", type=float, default=None, help="pitch of the cut views, degrees up +"
    )
    ap.add_argument(
        "--down-views", type=int, default=None, help="views of the tilted ring per panorama"
    )
    ap.add_argument(
        "--down-pitch", type=float, default=None, help="pitch of the tilted ring, degrees up +"
    )
    ap.add_argument(
        "--localization",
        default="",
        help="LocalizationConfig overrides, e.g. 'top_k=20,principal_point_prior_frac=0.01' "
        "or \"fallback_prescreen_features=('aliked','xfeat')\" (Python literals)",
    )
    ap.add_argument(
        "--reconstruction",
        default="",
        help="ReconstructionConfig field overrides, e.g. 'ba_global_growth_ratio=1.1' "
        "(Python literals; applied after the knobs above)",
    )
    ap.add_argument("--cameras", default="", help="comma list of camera ids (default: all)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--max-sites", type=int, default=None, help="only the first N sites")
    ap.add_argument(
        "--reuse-sites",
        action="store_true",
        help="localize in any site model under the variant's work folder built from the "
        "same images (whatever its config hash), instead of rebuilding on a cache miss",
    )
    ap.add_argument(
        "--results", type=Path, default=None, help="folder of the result files (default: --out)"
    )
    ap.add_argument(
        "--name", default="results", help="the result files' name: NAME.json and NAME.md"
    )
    args = ap.parse_args(argv)
    configure(logging.INFO)
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {sorted(VARIANTS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    summaries: dict[str, dict[str, Any]] = {}
    configs: dict[str, Any] = {}
    from planetcal.tasks.localization.config import LocalizationConfig
    from planetcal.tasks.sfm.config import ReconstructionConfig

    localization = config_overrides(args.localization, LocalizationConfig, "--localization", ap)
    recon_fields = config_overrides(
        args.reconstruction, ReconstructionConfig, "--reconstruction", ap
    )
    for name in names:
        v = VARIANTS[name]
        world = (
            args.world
            if args.world is not None and v["world"] == "synthcutc"
            else world_dir(v["world"], args.cache, args.seed)
        )
        changes = dict(v["recon"])
        if args.features and "features" not in changes:
            changes["features"] = args.features
        knobs = ("max_keypoints", "resize_max", "top_k", "gps_pairs", "views", "view_pitch",
                 "down_views", "down_pitch", "pair_matcher", "pair_matcher_confidence")  # fmt: skip
        for key in knobs:
            if getattr(args, key) is not None:
                changes[key] = getattr(args, key)
        recon = recon_config(args.recon_preset, {**changes, **recon_fields})
        work = args.out / "work" / name
        configs[name] = calibrate_config(recon, localization)
        summaries[name] = run_variant(
            name, world, recon, work, args.out, args.max_sites, args.reuse_sites,
            {c.strip() for c in args.cameras.split(",") if c.strip()} or None,
            localization,
        )  # fmt: skip
    md = markdown_table(summaries) + "".join(
        f"\n`{n}` site models:\n\n" + site_table(s.get("sites", {})) for n, s in summaries.items()
    )
    cameras = {
        n: json.loads(ev.read_text())["cameras"]
        for n in summaries
        if (ev := args.out / n / "eval.json").is_file()
    }
    write_result(
        args.results or args.out,
        args.name,
        {"variants": summaries, "cameras": cameras},
        md,
        config=configs,
        command=bench_command("synthcutc", argv),
    )
    sys.stdout.write(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
