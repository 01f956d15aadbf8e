"""The paper's ablation: reconstruction errors for N panoramas, with and without the
panoramic (rig) constraint, on a synthetic world's site.

    .venv/bin/python benchmarks/reconstruction_ablation.py --world DIR [--site ID]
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
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import RESULTS_DIR, machine_info, markdown_table, write_json, write_markdown  # noqa: E402
from tasks.features.base import FeatureConfig  # noqa: E402
from tasks.geo import EnuFrame  # noqa: E402
from tasks.providers.synthetic import SyntheticProvider  # noqa: E402
from tasks.reconstruct import PRESETS, reconstruct_site  # noqa: E402
from tasks.site_model import SiteModel  # noqa: E402


def evaluate(site_dir: Path, gt_site: dict[str, Any]) -> dict[str, Any]:
    """Compare a site model with the ground truth of its site (frames reconciled via ECEF)."""
    model = SiteModel.load(site_dir)
    out: dict[str, Any] = {"status": model.status, "reason": model.reason}
    st = model.stats
    out["views_registered"] = st.get("views_registered", 0)
    out["views_total"] = st.get("views_total", 0)
    if model.status != "ok":
        return out
    o = gt_site["origin"]
    gt_frame = EnuFrame(o["lat"], o["lon"], o["alt"])
    true = {p["name"]: np.array(p["position_enu"]) for p in gt_site["panoramas"]}
    est: dict[str, list[np.ndarray]] = {}
    rec = model.reconstruction
    for img in rec.images.values():
        if img.has_pose and img.name.startswith("v"):
            est.setdefault(img.name.split("/", 1)[1], []).append(
                np.asarray(img.projection_center()).ravel()
            )
    names = sorted(n for n in est if n in true)
    E_site = np.array([np.mean(est[n], axis=0) for n in names])
    E = gt_frame.enu_from_ecef(model.frame.ecef_from_enu(E_site))
    T = np.array([true[n] for n in names])
    out["centre_rmse_m"] = float(np.sqrt(np.mean(np.sum((E - T)[:, :2] ** 2, axis=1))))
    if len(names) >= 2:
        i, j = np.triu_indices(len(names), 1)
        r = np.linalg.norm(E[i] - E[j], axis=1) / np.linalg.norm(T[i] - T[j], axis=1)
        out["scale_error_pct"] = float(100 * (np.median(r) - 1))
    n, d = model.plane
    n_gt = np.array(gt_site["road_plane_enu"]["normal"])
    out["normal_error_deg"] = float(np.degrees(np.arccos(min(1.0, float(n @ n_gt)))))
    out["camera_height_error_m"] = float(np.median(E_site @ n + d) - np.median(T[:, 2]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", type=Path, required=True)
    ap.add_argument("--site", default=None)
    ap.add_argument("--n", default="2,4,8,12")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--features", default="sift")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    ap.add_argument(
        "--keep", type=Path, default=None, help="keep the site models under this folder"
    )
    args = ap.parse_args(argv)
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
            print(f"skipping N={n}: site {site['site_id']} has {len(records)} panoramas")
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
            print(json.dumps(row))
    doc = {
        "world": str(args.world),
        "site": site["site_id"],
        "preset": args.preset,
        "features": args.features,
        "machine": machine_info(),
        "rows": rows,
    }
    write_json(args.out / "reconstruction_ablation.json", doc)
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
            r.get("centre_rmse_m"),
            r.get("scale_error_pct"),
            r.get("normal_error_deg"),
            r.get("camera_height_error_m"),
            r["wall_s"],
        ]
        for r in rows
    ]
    write_markdown(
        args.out / "reconstruction_ablation.md",
        f"# Reconstruction ablation ({site['site_id']}, {args.features}, preset {args.preset})\n\n"
        + markdown_table(headers, table, digits=2)
        + "\n",
    )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot")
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
        axes[2].plot(ns, [r.get("centre_rmse_m", np.nan) for r in sel], style, label=label)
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
