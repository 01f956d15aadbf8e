"""The failure-worlds benchmark (issue 34): calibrate the worlds unlike the project's own
(symmetric crossroads with repetitive plain facades, capture runs with different GPS
bias, phone captures 1.4 m up with and without the height in metadata) and count what
went wrong.

    .venv/bin/python -m benchmarks.failure_worlds --out build/bench/failure_worlds \
        [--worlds crossroads,crossroads32,phone,phone-nometa] [--features sift,default] \
        [--recon-preset default] [--world DIR] [--results benchmarks/results --name NAME]

One variant per (world preset, feature set), run as :func:`benchmarks.synthcutc.run_variant`
runs a synthcutc variant. The table counts site models built (``ok``), repaired (``ok``
after removing panoramas the site checks rejected) and rejected (any other status), and
cameras accepted right, accepted wrong (ground distance error max over 5 % or focal error
over 5 %: a calibration that would ruin measured speeds), accepted but not scorable (no
marker pair measured), and not accepted. ``--world DIR`` uses that world for every preset
named (one preset then). The result is ``NAME.json`` and ``NAME.md`` in ``--results``
(default: ``--out``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.common import bench_command, code_version, write_result  # noqa: E402
from benchmarks.synthcutc import (  # noqa: E402
    calibrate_config,
    recon_config,
    run_variant,
    world_dir,
)
from planetcal.tasks.log import configure, get_logger  # noqa: E402

log = get_logger("benchmarks.failure_worlds")

WORLDS = ("crossroads", "crossroads32", "phone", "phone-nometa")
FEATURES = ("sift", "default")
# An accepted camera is wrong beyond these (issue 34, "no false accepts"); the rotation
# limit also counts a camera facing the wrong way in a street that looks alike both ways,
# whose distances can stay within 5 %.
WRONG_DISTANCE_MAX_PCT = 5.0
WRONG_FOCAL_PCT = 5.0
WRONG_ROTATION_DEG = 5.0


def camera_verdict(cam: dict[str, Any]) -> str:
    """``right``, ``wrong``, ``unscored`` (accepted, no measured marker pair or focal) or
    ``not accepted`` for one camera of an ``eval.json`` (a ``CameraEval`` as a dict)."""
    if cam.get("status") != "accepted":
        return "not accepted"
    pct = cam.get("pct_error") or {}
    focal = [v for k in ("fx", "fy") if (v := pct.get(k)) is not None and math.isfinite(v)]
    dist = [
        100.0 * abs(dh - d) / dh
        for d, dh in cam.get("distances") or []
        if math.isfinite(dh) and dh > 0
    ]
    missed = any(not math.isfinite(dh) for _, dh in cam.get("distances") or [])
    rot = cam.get("rotation_error_deg")
    if (
        (focal and max(focal) > WRONG_FOCAL_PCT)
        or (dist and max(dist) > WRONG_DISTANCE_MAX_PCT)
        or (rot is not None and math.isfinite(rot) and rot > WRONG_ROTATION_DEG)
    ):
        return "wrong"
    if not focal or not dist or missed:
        return "unscored"
    return "right"


def site_verdict(info: dict[str, Any]) -> str:
    """``built``, ``repaired`` (``ok`` with panoramas removed by the site checks) or
    ``rejected`` for one site of a variant's summary."""
    if info.get("status") != "ok":
        return "rejected"
    reg = info.get("registration") or {}
    removed = (
        [v for k, v in reg.items() if k.startswith("removed") and v]
        if isinstance(reg, dict)
        else []
    )
    return "repaired" if removed else "built"


def count_row(summary: dict[str, Any], cameras: list[dict[str, Any]]) -> dict[str, Any]:
    """The table's counts for one variant: its summary and its eval.json cameras."""
    sites = [site_verdict(i) for i in (summary.get("sites") or {}).values()]
    cams = [camera_verdict(c) for c in cameras]
    row: dict[str, Any] = {f"sites_{k}": sites.count(k) for k in ("built", "repaired", "rejected")}
    for k in ("right", "wrong", "unscored", "not accepted"):
        row[f"cameras_{k.replace(' ', '_')}"] = cams.count(k)
    row["cameras"] = len(cams)
    row["wrong_ids"] = [c["camera_id"] for c, v in zip(cameras, cams, strict=True) if v == "wrong"]
    return row


COLUMNS = (
    ("sites built", "sites_built"),
    ("repaired", "sites_repaired"),
    ("rejected", "sites_rejected"),
    ("cameras", "cameras"),
    ("accepted right", "cameras_right"),
    ("accepted wrong", "cameras_wrong"),
    ("accepted unscored", "cameras_unscored"),
    ("not accepted", "cameras_not_accepted"),
)


def counts_table(rows: dict[str, dict[str, Any]]) -> str:
    """Markdown: one row per variant with the counts of :func:`count_row`."""
    lines = [
        "| variant | " + " | ".join(c for c, _ in COLUMNS) + " | wrong cameras |",
        "|" + "---|" * (len(COLUMNS) + 2),
    ]
    for name, r in rows.items():
        cells = [name] + [str(r[k]) for _, k in COLUMNS] + [", ".join(r["wrong_ids"]) or "–"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=REPO / "build" / "bench" / "failure_worlds")
    ap.add_argument("--cache", type=Path, default=REPO / "build" / "bench" / "worlds")
    ap.add_argument("--worlds", default=",".join(WORLDS), help=f"comma list of {WORLDS}")
    ap.add_argument(
        "--features", default="sift", help="comma list of feature sets (sift, default, ...)"
    )
    ap.add_argument(
        "--recon-preset", default="default", help="planetcal.tasks.sfm.config.PRESETS name"
    )
    ap.add_argument("--world", type=Path, default=None, help="use this world (one preset)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--results", type=Path, default=None, help="folder of the result files")
    ap.add_argument("--name", default="failure_worlds", help="the result files' name")
    args = ap.parse_args(argv)
    configure(logging.INFO)
    code_version()
    from planetcal.tasks.simulate import PRESETS

    worlds = [w.strip() for w in args.worlds.split(",") if w.strip()]
    unknown = [w for w in worlds if w not in PRESETS]
    if unknown:
        ap.error(f"unknown world presets {unknown}; choose from {sorted(PRESETS)}")
    if args.world is not None and len(worlds) != 1:
        ap.error("--world DIR needs exactly one preset in --worlds")
    feature_sets = [f.strip() for f in args.features.split(",") if f.strip()]
    args.out.mkdir(parents=True, exist_ok=True)
    summaries: dict[str, dict[str, Any]] = {}
    rows: dict[str, dict[str, Any]] = {}
    configs: dict[str, Any] = {}
    cameras: dict[str, Any] = {}
    for preset in worlds:
        world = args.world or world_dir(preset, args.cache, args.seed)
        for feats in feature_sets:
            name = f"{preset}-{feats}"
            recon = recon_config(
                args.recon_preset, {} if feats == "default" else {"features": feats}
            )
            configs[name] = calibrate_config(recon)
            summaries[name] = run_variant(name, world, recon, args.out / "work" / name, args.out)
            ev = args.out / name / "eval.json"
            cameras[name] = json.loads(ev.read_text())["cameras"] if ev.is_file() else []
            rows[name] = count_row(summaries[name], cameras[name])
            log.info("%s: %s", name, rows[name])
    md = counts_table(rows)
    write_result(
        args.results or args.out,
        args.name,
        {"counts": rows, "variants": summaries, "cameras": cameras},
        md,
        config=configs,
        command=bench_command("failure_worlds", argv),
    )
    sys.stdout.write(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
