"""The paper's ablation: reconstruction errors for N panoramas, with and without the
panoramic (rig) constraint, on a synthetic world's site.

    .venv/bin/python -m benchmarks.reconstruction_ablation [--world DIR] [--site ID]
        [--n 2,4,8,12] [--preset small] [--features sift] [--out benchmarks/results]

For each N (up to the panoramas the site has) the N panoramas nearest the site's centre
are reconstructed twice (rig on/off). Figures against ground_truth.json: views
registered, panorama centre RMSE (m, horizontal), scale error (pairwise centre distances,
%), road-plane normal error (deg) and camera-height error (m), and wall time. Writes
``reconstruction_ablation.json``, ``.md`` and a ``.png`` plot (when matplotlib is there).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import (  # noqa: E402
    RESULTS_DIR,
    bench_command,
    code_version,
    machine_info,
    markdown_table,
    write_result,
)
from planetcal.tasks.evaluate.metrics import evaluate_site  # noqa: E402
from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider  # noqa: E402
from planetcal.tasks.log import configure, get_logger  # noqa: E402
from planetcal.tasks.sfm.config import PRESETS  # noqa: E402
from planetcal.tasks.sfm.features.base import FeatureConfig  # noqa: E402
from planetcal.tasks.sfm.reconstruct import reconstruct_site  # noqa: E402
from planetcal.tasks.sfm.site_model import SiteModel  # noqa: E402

log = get_logger("benchmarks.reconstruction_ablation")


def evaluate(site_dir: Path, gt_site: dict[str, Any]) -> dict[str, Any]:
    """Compare a site model with the ground truth of its site (planetcal.tasks.evaluate.metrics.evaluate_site)."""
    return evaluate_site(SiteModel.load(site_dir), gt_site)


def _default_world() -> Path:
    from benchmarks.common import cached_world
    from planetcal.tasks.simulate import preset_config

    dest = REPO / "build" / "bench" / "worlds" / "ablation-tiny12"
    return cached_world(preset_config("tiny", n_panoramas=12), dest)[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--world",
        type=Path,
        default=None,
        help="world folder (default: the tiny preset with 12 panoramas, generated once under "
        "build/bench/worlds/ablation-tiny12)",
    )
    ap.add_argument("--site", default=None)
    ap.add_argument("--n", default="2,4,8,12")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--features", default="sift")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    ap.add_argument(
        "--keep", type=Path, default=None, help="keep the site models under this folder"
    )
    args = ap.parse_args(argv)
    configure(logging.INFO)
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    if args.world is None:
        args.world = _default_world()
    gt = json.loads((args.world / "ground_truth.json").read_text())
    sites = {s["site_id"]: s for s in gt["sites"]}
    site = sites[args.site] if args.site else gt["sites"][0]
    names = {p["name"] for p in site["panoramas"]}
    records = [r for r in SyntheticProvider(args.world).records if r.image_id in names]
    centre = np.mean([p["position_enu"] for p in site["panoramas"]], axis=0)
    pos = {p["name"]: np.array(p["position_enu"]) for p in site["panoramas"]}
    records.sort(key=lambda r: float(np.linalg.norm(pos[r.image_id][:2] - centre[:2])))
    base = PRESETS[args.preset]
    base = base.with_(features=FeatureConfig(**{**base.features.__dict__, "name": args.features}))
    rows: list[dict[str, Any]] = []
    for n in [int(x) for x in args.n.split(",")]:
        if n > len(records):
            log.warning("skipping N=%d: site %s has %d panoramas", n, site["site_id"], len(records))
            continue
        for rig in (True, False):
            cfg = base.with_(use_rig=rig)
            with tempfile.TemporaryDirectory() as tmp:
                tag = f"n{n}_{'rig' if rig else 'norig'}"
                sdir = args.keep / tag if args.keep else Path(tmp) / "site"
                t = time.perf_counter()
                reconstruct_site([(r, Path(str(r.uri))) for r in records[:n]], sdir, cfg)
                wall = time.perf_counter() - t
                row = {"n": n, "rig": rig, "wall_s": wall, **evaluate(sdir, site)}
            rows.append(row)
            log.info("%s", json.dumps(row))
    doc = {
        "world": str(args.world),
        "site": site["site_id"],
        "preset": args.preset,
        "features": args.features,
        "machine": machine_info(),
        "rows": rows,
    }
    headers = [
        "N",
        "rig",
        "status",
        "views reg.",
        "centre RMSE m",
        "scale err %",
        "normal err deg",
        "height err m",
        "time s",
    ]
    table = [
        [
            r["n"],
            "yes" if r["rig"] else "no",
            r["status"],
            f"{r['views_registered']}/{r['views_total']}",
            r.get("centre_rmse_horizontal_m"),
            r.get("scale_error_pct"),
            r.get("plane_normal_error_deg"),
            r.get("capture_height_error_m"),
            r["wall_s"],
        ]
        for r in rows
    ]
    write_result(
        args.out,
        "reconstruction_ablation",
        doc,
        f"# Reconstruction ablation ({site['site_id']}, {args.features}, preset {args.preset})\n\n"
        + markdown_table(headers, table, digits=2),
        config=base,
        command=bench_command("reconstruction_ablation", argv),
    )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib not installed: no plot")
        return 0
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for rig, style in ((True, "o-"), (False, "s--")):
        sel = [r for r in rows if r["rig"] == rig and r["status"] == "ok"]
        ns = [r["n"] for r in sel]
        label = "rig" if rig else "no rig"
        axes[0].plot(
            ns, [r["views_registered"] / max(1, r["views_total"]) for r in sel], style, label=label
        )
        axes[1].plot(ns, [abs(r.get("scale_error_pct", np.nan)) for r in sel], style, label=label)
        axes[2].plot(
            ns, [r.get("centre_rmse_horizontal_m", np.nan) for r in sel], style, label=label
        )
    for ax, title in zip(
        axes, ("views registered", "|scale error| %", "centre RMSE m"), strict=True
    ):
        ax.set_xlabel("panoramas N")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    fig.savefig(args.out / "reconstruction_ablation.png", dpi=100)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
