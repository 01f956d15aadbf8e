"""Fraction of a site model's 3D points on moving objects, before and after the
consistency filter (planetcal.tasks.sfm.masks), on a synthetic world.

    .venv/bin/python -m benchmarks.reconstruction_dynamic --world DIR --site-dir SITE_DIR

The synthetic world's static geometry is rebuilt from its config and seed (the same
generator call the world used), and a point counts as "off the static scene" (on a moving
car or pedestrian, or a bad triangulation) when it lies more than ``--tol`` metres from
every static surface. Kept points are ``points.ply``; the filter's removals are
``points_removed.ply``; before = kept + removed. Writes ``reconstruction_dynamic.json``
and ``.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (  # noqa: E402
    RESULTS_DIR,
    bench_command,
    code_version,
    machine_info,
    markdown_table,
    write_result,
)
from planetcal.tasks.geo import EnuFrame  # noqa: E402
from planetcal.tasks.sfm.georegister import GeoRegistrationConfig, register_to_enu  # noqa: E402
from planetcal.tasks.sfm.site_model import SiteModel  # noqa: E402


def read_ply_xyz(path: Path) -> np.ndarray:
    """Points (N, 3) of a PLY written by planetcal.tasks.sfm.site_model.write_ply."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(
        next(
            ln.split()[2]
            for ln in data[:end].decode().splitlines()
            if ln.startswith("element vertex")
        )
    )
    rec = np.frombuffer(
        data[end:],
        dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
        count=n,
    )
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)


def static_distance(world: Path, site_index: int, p_in_gt_enu: np.ndarray) -> np.ndarray:
    """Distance (N,) in metres from points to the site's static geometry."""
    import open3d as o3d

    from planetcal.tasks.simulate import preset_config
    from planetcal.tasks.simulate.scene import build_site

    gt = json.loads((world / "ground_truth.json").read_text())
    cfg = preset_config(gt["preset"], seed=gt["seed"])
    site_gt = gt["sites"][site_index]
    srng = np.random.default_rng([cfg.seed, site_index, 7])
    site = build_site(site_gt["site_id"], site_gt["kind"], cfg, srng)
    scene = o3d.t.geometry.RaycastingScene()
    for m in site.meshes:
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(m.triangles, np.uint32)),
        )
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(p_in_gt_enu, np.float32)))
    return np.asarray(d.numpy(), dtype=np.float64)


def markdown(res: dict[str, Any]) -> str:
    """The result as a Markdown table: points off the static scene, before and after."""
    rows = [
        ["before the filter", res["points_before"], res["off_static_before"],
         100 * res["fraction_before"]],
        ["after the filter", res["points_after"], res["off_static_after"],
         100 * res["fraction_after"]],
    ]  # fmt: skip
    return (
        "# Points on moving objects, before and after the consistency filter\n\n"
        f"Site model `{res['site_dir']}`; a point is off the static scene when it lies more "
        f"than {res['tolerance_m']} m from every static surface.\n\n"
        + markdown_table(["points", "count", "off the static scene", "share %"], rows, digits=1)
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", type=Path, required=True)
    ap.add_argument("--site-dir", type=Path, required=True)
    ap.add_argument("--site-index", type=int, default=0)
    ap.add_argument("--tol", type=float, default=0.3)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    model = SiteModel.load(args.site_dir)
    gt = json.loads((args.world / "ground_truth.json").read_text())["sites"][args.site_index]
    o = gt["origin"]
    gt_frame = EnuFrame(o["lat"], o["lon"], o["alt"])
    kept = read_ply_xyz(args.site_dir / "points.ply")
    rp = args.site_dir / "points_removed.ply"
    removed = read_ply_xyz(rp) if rp.is_file() else np.zeros((0, 3))

    # Take the GPS error out: align the model's panorama centres to the true ones first
    # (a similarity about the known vertical), so distances measure the geometry only.
    true = {p["name"]: np.array(p["position_enu"]) for p in gt["panoramas"]}
    est = {
        img.name.split("/", 1)[1]: np.asarray(img.projection_center()).ravel()
        for img in model.reconstruction.images.values()
        if img.has_pose and img.name.startswith("v00/")
    }
    names = sorted(n for n in est if n in true)
    e_gt = gt_frame.enu_from_ecef(model.frame.ecef_from_enu(np.array([est[n] for n in names])))
    fit = register_to_enu(
        e_gt,
        np.array([true[n] for n in names]),
        np.array([0.0, 0.0, 1.0]),
        GeoRegistrationConfig(per_run_bias=False),
    )
    if not fit.ok:
        raise SystemExit(f"cannot align the model to the ground truth: {fit.reason}")
    fit.enu_from_model.t[2] += float(
        np.median(np.array([true[n] for n in names])[:, 2] - fit.enu_from_model.apply(e_gt)[:, 2])
    )

    def to_gt(p: np.ndarray) -> np.ndarray:
        if not len(p):
            return p
        return fit.enu_from_model.apply(gt_frame.enu_from_ecef(model.frame.ecef_from_enu(p)))

    d_kept = static_distance(args.world, args.site_index, to_gt(kept))
    d_removed = (
        static_distance(args.world, args.site_index, to_gt(removed))
        if len(removed)
        else np.zeros(0)
    )
    off_kept = int(np.sum(d_kept > args.tol))
    off_removed = int(np.sum(d_removed > args.tol))
    before_n = len(kept) + len(removed)
    res = {
        "site_dir": str(args.site_dir),
        "tolerance_m": args.tol,
        "points_before": before_n,
        "points_after": len(kept),
        "off_static_before": off_kept + off_removed,
        "off_static_after": off_kept,
        "fraction_before": (off_kept + off_removed) / max(1, before_n),
        "fraction_after": off_kept / max(1, len(kept)),
        "machine": machine_info(),
    }
    sys.stdout.write(json.dumps({k: v for k, v in res.items() if k != "machine"}) + "\n")
    write_result(
        args.out, "reconstruction_dynamic", res, markdown(res),
        command=bench_command("reconstruction_dynamic", argv),
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
