"""Benchmark: the recalibrate flow on the same synthetic catalog with 1 and 2 Dask workers.

For each worker count the flow runs from scratch (fresh database and artifact store, so
every site model is reconstructed) on a LocalCluster of that many single-threaded worker
processes; then the last store is run again with ``all_cameras`` to measure a re-run whose
site models all come from the cache. Writes ``scaling.json`` into ``--out`` (default
benchmarks/results; with the per-stage figures the planner reads from a folder of results,
``planetcal plan --benchmarks DIR``: ``reconstruct_s_per_site``, ``localize_s_per_camera``,
``frame_s_per_camera``, ``imagery_s_per_site``, ``overhead_s_per_site``) and ``scaling.md``
with a prediction for 100 workers and 10,000 cameras.

    .venv/bin/python -m benchmarks.scaling [--preset tiny --sites 2 --workers 1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the dash wheel shadows "benchmarks"
    sys.path.insert(0, str(REPO))

from benchmarks.common import (  # noqa: E402
    RESULTS_DIR,
    bench_command,
    code_version,
    load_note,
    machine_info,
    markdown_table,
    meta_line,
    write_markdown,
    write_result,
)

STAGE_METRICS = {
    "reconstruct_s_per_site": "site.reconstruct_s",
    "imagery_s_per_site": ("site.search_s", "site.fetch_s"),
    "frame_s_per_camera": "site.frames_s",
    "localize_s_per_camera": "site.localize_s",
}


def world_for(preset: str, sites: int, seed: int) -> Path:
    """The benchmark's synthetic world (generated once under build/bench/)."""
    from benchmarks.common import cached_world
    from planetcal.tasks.simulate import preset_config

    dest = REPO / "build" / "bench" / f"scaling-{preset}-{sites}-{seed}"
    return cached_world(preset_config(preset, seed=seed, n_sites=sites), dest)[0]


def run_once(
    catalog: Path, work: Path, workers: int, preset: str, all_cameras: bool = True
) -> dict[str, Any]:
    from planetcal.flows.recalibrate import make_task_runner, recalibrate

    flow = recalibrate.with_options(task_runner=make_task_runner(workers=workers, threads=1))
    t0 = time.perf_counter()
    summary: dict[str, Any] = flow(
        catalog=str(catalog),
        db=str(work / "catalog.duckdb"),
        store=str(work / "store"),
        all_cameras=all_cameras,
        reconstruction_preset=preset,
        resume=False,
    )
    summary["wall_s"] = time.perf_counter() - t0
    return summary


def stage_figures(db: Path, run_id: str, n_cameras: int, n_sites: int) -> dict[str, float]:
    """Mean per-site / per-camera stage seconds of one run, from its metrics rows."""
    from planetcal.catalog.db import query

    rows = query(
        db, f"SELECT name, sum(value) AS total FROM metrics WHERE run_id = '{run_id}' GROUP BY 1"
    ).to_pylist()
    total = {r["name"]: float(r["total"]) for r in rows}
    sites = max(n_sites, 1)
    cams = max(n_cameras, 1)
    return {
        "reconstruct_s_per_site": total.get("site.reconstruct_s", 0.0) / sites,
        "imagery_s_per_site": (total.get("site.search_s", 0.0) + total.get("site.fetch_s", 0.0))
        / sites,
        "frame_s_per_camera": total.get("site.frames_s", 0.0) / cams,
        "localize_s_per_camera": total.get("site.localize_s", 0.0) / cams,
    }


def predict(
    figures: dict[str, float], efficiency: float, workers: int = 100, cameras: int = 10_000
) -> dict[str, Any]:
    """Wall time for ``cameras`` on ``workers``, with the site-size distribution of the
    real US camera list (the site-grouping benchmark's result) scaled to ``cameras``."""
    from planetcal.tasks.pipeline.plan import makespan_s

    dist = {1: 5185, 2: 358, 3: 195, 4: 44, 5: 2, 6: 1, 7: 4, 8: 34}  # 6,978 cameras
    grouping = RESULTS_DIR / "site_grouping.json"
    if grouping.is_file():
        dist = {
            int(k): int(v) for k, v in json.loads(grouping.read_text())["cameras_per_site"].items()
        }
    n_in = sum(k * v for k, v in dist.items())
    scale = cameras / n_in
    per_site = figures["reconstruct_s_per_site"] + figures["imagery_s_per_site"]
    per_cam = figures["frame_s_per_camera"] + figures["localize_s_per_camera"]
    durations: list[float] = []
    for k, v in dist.items():
        durations += [per_site + k * per_cam] * round(v * scale)
    n_sites = len(durations)
    ideal = makespan_s(durations, workers)
    wall = ideal / max(efficiency, 1e-6)
    return {
        "workers": workers,
        "cameras": cameras,
        "sites": n_sites,
        "cameras_per_site_mean": cameras / n_sites,
        "worker_hours": sum(durations) / 3600.0,
        "wall_s_ideal": ideal,
        "wall_s": wall,
        "cameras_per_hour": cameras / wall * 3600.0,
        "rerun_wall_s": makespan_s(
            [k * per_cam for k, v in dist.items() for _ in range(round(v * scale))], workers
        )
        / max(efficiency, 1e-6),
    }


def render(result: dict[str, Any]) -> str:
    """The benchmark's Markdown report from its JSON result."""
    w = result["world"]
    rerun = result["cached_rerun"]
    figures = result
    table = markdown_table(
        [
            "workers",
            "cameras",
            "sites",
            "accepted",
            "seconds",
            "cameras/hour",
            "speed-up",
            "efficiency",
        ],
        [
            [
                r["workers"],
                r["cameras"],
                r["sites"],
                r["counts"].get("accepted", 0),
                r["seconds"],
                r["cameras_per_hour"],
                r["speedup"],
                r["efficiency"],
            ]
            for r in result["runs"]
        ],  # fmt: skip
        digits=2,
    )
    p = result["prediction_100_workers_10000_cameras"]
    return (
        f"## Scaling: recalibrate flow, {w['preset']} world x {w['sites']} sites\n\n"
        + table
        + f"\nRe-run of every camera on the same store ({rerun['workers']} workers): "
        f"{rerun['seconds']:.1f} s = {100 * result['cached_rerun']['fraction_of_first']:.0f} % "
        f"of the first run ({rerun['site_models_cached']} models from the cache, "
        f"{rerun['site_models_built']} rebuilt"
        + (
            ": their content keys (imagery ids + reconstruction config hash) changed "
            "between the runs, e.g. the reconstruction code's config gained a field"
            if rerun["site_models_built"]
            else ""
        )
        + ").\n\n"
        f"Per-stage figures (1 worker): reconstruction {figures['reconstruct_s_per_site']:.1f} s/site, "
        f"imagery {figures['imagery_s_per_site']:.1f} s/site, frame {figures['frame_s_per_camera']:.2f} s/camera, "
        f"localization {figures['localize_s_per_camera']:.1f} s/camera, overhead "
        f"{figures['overhead_s_per_site']:.1f} s/site.\n\n"
        f"Prediction for {p['cameras']:,} cameras on {p['workers']} workers: the US list's site sizes "
        f"give {p['sites']:,} sites ({p['cameras_per_site_mean']:.2f} cameras/site), "
        f"{p['worker_hours']:.0f} worker-hours; at the measured 2-worker efficiency "
        f"({result['runs'][-1]['efficiency']:.2f}) about {p['wall_s'] / 3600:.1f} h wall ({p['cameras_per_hour']:.0f} cameras/hour); "
        f"a re-run with cached site models about {p['rerun_wall_s'] / 3600:.1f} h. Sites are "
        "independent tasks, so the curve stays near-linear until the scheduler, the shared "
        "artifact store or the single ingest step become the bottleneck; most sites hold one "
        "camera, so reconstruction dominates and caching site models is what makes nightly "
        "re-runs cheap.\n\n"
        f"Machine: {result['load_note']}.\n"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--preset", default="tiny", help="synthetic world preset")
    ap.add_argument("--sites", type=int, default=2)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--workers", default="1,2", help="comma list of worker counts")
    ap.add_argument("--reconstruction", default="small", help="reconstruction preset")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    ap.add_argument(
        "--render-only", action="store_true", help="rewrite scaling.md from scaling.json"
    )
    args = ap.parse_args(argv)
    if args.render_only:
        result = json.loads((args.out / "scaling.json").read_text())
        meta = f"\n\n{meta_line(result['meta'])}" if "meta" in result else ""
        write_markdown(args.out / "scaling.md", render(result).rstrip("\n") + meta)
        return 0
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    counts = [int(w) for w in args.workers.split(",")]

    load_before = list(os.getloadavg())
    world = world_for(args.preset, args.sites, args.seed)
    catalog = world / "cameras.parquet"
    runs: list[dict[str, Any]] = []
    tmp_root = Path(tempfile.mkdtemp(prefix="planetcal-scaling-", dir=REPO / "build"))
    last_work = tmp_root
    try:
        for w in counts:
            work = tmp_root / f"w{w}"
            work.mkdir()
            s = run_once(catalog, work, w, args.reconstruction)
            figs = stage_figures(work / "catalog.duckdb", s["run_id"], s["cameras_due"], s["sites"])
            runs.append(
                {
                    "workers": w,
                    "cameras": s["cameras_due"],
                    "sites": s["sites"],
                    "counts": s["counts"],
                    "seconds": s["seconds"],
                    "wall_s": s["wall_s"],
                    "cameras_per_hour": s["cameras_due"] / s["seconds"] * 3600.0,
                    "site_models_built": s["site_models_built"],
                    "stages": figs,
                }
            )
            last_work = work
        rerun = run_once(catalog, last_work, counts[-1], args.reconstruction)
    finally:
        pass
    load_after = list(os.getloadavg())
    base = runs[0]
    for r in runs:
        r["speedup"] = r["cameras_per_hour"] / base["cameras_per_hour"]
        r["efficiency"] = r["speedup"] / (r["workers"] / base["workers"])
    figures = dict(base["stages"])
    figures["overhead_s_per_site"] = max(
        0.0,
        base["seconds"] / max(base["sites"], 1)
        - figures["reconstruct_s_per_site"]
        - figures["imagery_s_per_site"]
        - (figures["frame_s_per_camera"] + figures["localize_s_per_camera"])
        * base["cameras"]
        / max(base["sites"], 1),
    )
    eff = runs[-1]["efficiency"] if len(runs) > 1 else 1.0
    prediction = predict(figures, eff)
    result = {
        "benchmark": "scaling",
        "machine": machine_info(),
        "world": {"preset": args.preset, "sites": args.sites, "seed": args.seed},
        "reconstruction_preset": args.reconstruction,
        "runs": runs,
        "ratio_2_to_1": runs[-1]["cameras_per_hour"] / base["cameras_per_hour"]
        if len(runs) > 1
        else None,
        "cached_rerun": {
            "workers": counts[-1],
            "seconds": rerun["seconds"],
            "site_models_cached": rerun["site_models_cached"],
            "site_models_built": rerun["site_models_built"],
            "fraction_of_first": rerun["seconds"] / runs[-1]["seconds"],
        },
        **figures,
        "prediction_100_workers_10000_cameras": prediction,
        "load_note": load_note(load_before, load_after, os.cpu_count()),
    }
    md = render(result)
    write_result(
        args.out, "scaling", result, md, command=bench_command("scaling", argv),
    )  # fmt: skip
    sys.stdout.write(md)
    shutil.rmtree(tmp_root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
