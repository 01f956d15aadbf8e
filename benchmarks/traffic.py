"""Traffic measurement against synthetic ground truth (issue 31).

    python -m benchmarks.traffic [--seeds 1,2] [--duration 10] [--width 480]
        [--world build/test-cache/...] [--camera s00-nairobi-cam01] [--out benchmarks/results]

For each seed, one clip of the camera (JPEG frames) is rendered and measured with the
clip's true calibration, at the clip's true trap lines: trap speed error (median, 95th
percentile, bias), share of true crossings measured, double and false crossings,
crossings by parked vehicles, the heatmap's share of activity on the truth's driven lanes
and processing speed against real time on one core (OpenCV limited to one thread). The
planetcal-calibration column is left out: a real calibration of the world's camera is
not cheap here (a perturbed truth is not one), and the result says so.

Only the tiny world's main-road camera carries moving traffic in view, so that is the
default; a synthcutc world's camera works the same where one is cached (``--world``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import bench_command, fmt, markdown_table, write_result


def lane_share(
    heat_counts: Any, origin_en: Any, cell_m: float, lanes: list[dict[str, Any]]
) -> float:
    """Share of heatmap counts in cells whose centre lies on a driven lane (within half
    its width of its centre line)."""
    counts = np.asarray(heat_counts)
    if counts.sum() == 0:
        return float("nan")
    i, j = np.nonzero(counts)
    centres = np.column_stack(
        [origin_en[0] + (j + 0.5) * cell_m, origin_en[1] + (i + 0.5) * cell_m]
    )
    on = np.zeros(len(centres), dtype=bool)
    for ln in lanes:
        if not ln["driven"]:
            continue
        a, b = (np.asarray(p, dtype=np.float64)[:2] for p in ln["centre_enu"])
        d = b - a
        s = np.clip(((centres - a) @ d) / (d @ d), 0.0, 1.0)
        dist = np.linalg.norm(centres - (a + s[:, None] * d), axis=1)
        on |= dist <= ln["width_m"] / 2 + cell_m / 2
    return float(counts[i, j][on].sum() / counts.sum())


def measure_clip(world: Path, camera: str, seed: int, duration_s: float, width: int,
                 work: Path) -> dict[str, Any]:  # fmt: skip
    import cv2

    from planetcal.tasks.simulate.traffic import TrafficConfig as ClipConfig
    from planetcal.tasks.simulate.traffic_video import render_traffic
    from planetcal.tasks.traffic.config import TrafficConfig
    from planetcal.tasks.traffic.heatmap import accumulate
    from planetcal.tasks.traffic.measure import measure_traffic
    from planetcal.tasks.traffic.truth import (
        score_crossings,
        truth_record_of_clip,
        truth_trap_specs,
    )

    clip_dir = work / f"clip-{seed}-{width}"
    if clip_dir.exists():
        shutil.rmtree(clip_dir)
    cfg = ClipConfig(seed=seed, fps=25.0, duration_s=duration_s, width=width, container="frames")
    t0 = time.perf_counter()
    render_traffic(world, camera, clip_dir, cfg)
    render_s = time.perf_counter() - t0
    rec = truth_record_of_clip(clip_dir)
    cv2.setNumThreads(1)
    res = measure_traffic(str(clip_dir / "frames"), rec, work / f"out-{seed}-{width}",
                          TrafficConfig(), truth_trap_specs(clip_dir))  # fmt: skip
    score = score_crossings(res.crossings, res.tracks, clip_dir)
    meta = json.loads((clip_dir / "clip.json").read_text())
    hm = accumulate(res.tracks, 0.5)
    return {
        "seed": seed, "width": meta["width"], "height": meta["height"], "frames": res.frames,
        "render_s": render_s, "processing_s": res.processing_s,
        "real_time_factor": res.real_time_factor, "tracks": len(res.tracks),
        "heatmap_on_lanes": lane_share(hm.counts, hm.origin_en, hm.cell_m, meta["lanes"]),
        "rel_errors": score.rel_error.tolist(),
        "bias": [m.speed_mps / v - 1.0 for m, _, v in score.pairs],
        **score.to_dict(),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument(
        "--speed-width",
        type=int,
        default=960,
        help="width of one extra clip timed for processing speed (0: none)",
    )
    ap.add_argument("--world", type=Path, default=None)
    ap.add_argument("--camera", default="s00-nairobi-cam01")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args(argv)
    if args.world is None:
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from synth_cache import synth_world

        args.world = synth_world("tiny", 0)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = Path(tempfile.mkdtemp(prefix="bench-traffic-"))
    try:
        clips = [measure_clip(args.world, args.camera, int(s), args.duration, args.width, work)
                 for s in args.seeds.split(",")]  # fmt: skip
        speed = (measure_clip(args.world, args.camera, 1, min(args.duration, 8.0),
                              args.speed_width, work) if args.speed_width else None)  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)
    errs = np.array([e for c in clips for e in c["rel_errors"]])
    bias = np.array([b for c in clips for b in c["bias"]])
    true_n = sum(c["true_crossings"] for c in clips)
    measured = sum(c["measured"] for c in clips)
    total = {
        "crossings_true": true_n, "crossings_matched": int(len(errs)),
        "measured_share": len(errs) / true_n if true_n else None,
        "speed_error_median": float(np.median(errs)) if len(errs) else None,
        "speed_error_p95": float(np.percentile(errs, 95)) if len(errs) else None,
        "speed_bias_median": float(np.median(bias)) if len(bias) else None,
        "double_or_false_share": (sum(c["doubles"] + c["false"] for c in clips) / measured
                                  if measured else None),
        "parked_crossings": sum(c["parked"] for c in clips),
        "heatmap_on_lanes": float(np.nanmean([c["heatmap_on_lanes"] for c in clips])),
        "planetcal_calibration": "not measured: no real planetcal calibration of this "
                                 "camera is cheap to get here (a perturbed truth is not one)",
    }  # fmt: skip
    rows = [[c["seed"], f"{c['width']}x{c['height']}", c["true_crossings"], c["matched"],
             c["doubles"], c["false"], c["parked"],
             fmt(100 * c["speed_error_median"], 2) if c["speed_error_median"] is not None else "-",
             fmt(100 * c["speed_error_p95"], 2) if c["speed_error_p95"] is not None else "-",
             fmt(100 * c["heatmap_on_lanes"], 1), fmt(c["real_time_factor"], 1)]
            for c in [*clips, *([speed] if speed else [])]]  # fmt: skip
    md = "# Traffic against synthetic truth (true calibration)\n\n" + markdown_table(
        ["seed", "size", "true crossings", "matched", "doubles", "false", "parked",
         "speed err median %", "p95 %", "heatmap on lanes %", "x real time (1 core)"], rows,
    ) + (f"\n\nAll clips but the speed one: {len(errs)} of {true_n} true crossings measured; "
         f"speed error median {fmt(100 * (total['speed_error_median'] or 0), 2)} %, "
         f"95th percentile {fmt(100 * (total['speed_error_p95'] or 0), 2)} %, bias "
         f"{fmt(100 * (total['speed_bias_median'] or 0), 2)} %. With a planetcal "
         f"calibration: {total['planetcal_calibration']}.\n")  # fmt: skip
    cmd = bench_command("traffic", argv)
    write_result(args.out, "traffic", {"total": total, "clips": clips, "speed_clip": speed},
                 md, None, cmd)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
