"""Learned-feature speed on the CPU (onnxruntime): ALIKED-n16 + LightGlue, XFeat + LighterGlue.

Times, per image, extraction at ``--resize-max`` (default 1024 px, the Lund photos are
1024x768) and, per pair of consecutive photos, matching at ``--keypoints`` (default 2048;
adaptive depth/width as the run time uses it, and full depth for comparison), in wall-clock and
process CPU seconds (the dev box is shared: wall time alone overstates the cost when others
compete for the cores), and optionally the time ``planetcal models build`` takes.

    .venv/bin/python -m benchmarks.features_speed [--images 4] [--repeats 2] [--build]

Writes benchmarks/results/features_speed.json and .md. Needs the models built.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.common import (
    REPO,
    RESULTS_DIR,
    load_note,
    machine_info,
    markdown_table,
    write_json,
    write_markdown,
)

LUND = Path("/work/shared/data/opensfm-lund/images")


def _images(folder: Path, n: int) -> list[np.ndarray]:
    paths = sorted(folder.glob("*.jpg"))[:n]
    if len(paths) < 2:
        raise SystemExit(f"need at least 2 JPEG photos in {folder}")
    return [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]


def _timed(fn: Any) -> tuple[Any, float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def bench_set(
    kind: str, images: list[np.ndarray], keypoints: int, resize_max: int, repeats: int
) -> dict[str, Any]:
    from tasks.features import learned
    from tasks.features.base import FeatureConfig

    cfg = FeatureConfig(name=kind, max_keypoints=keypoints, resize_max=resize_max)  # type: ignore[arg-type]
    if kind == "aliked":
        ex: Any = learned.AlikedExtractor(cfg)
        matcher: Any = learned.LightGlueMatcher(cfg)
        full: Any = learned.LightGlueMatcher(cfg, adaptive=False)
    else:
        ex, matcher = learned.XFeatExtractor(cfg), learned.LighterGlueMatcher(cfg)
        full = learned.LighterGlueMatcher(cfg, adaptive=False)
    ex.extract(images[0])  # warm-up: first-run allocations
    ext_wall, ext_cpu, feats = [], [], []
    for _ in range(repeats):
        feats = []
        for img in images:
            f, w, c = _timed(lambda img=img: ex.extract(img))
            feats.append(f)
            ext_wall.append(w)
            ext_cpu.append(c)
    matcher.match(feats[0], feats[1])
    m_wall, m_cpu, n_matches = [], [], []
    pairs = list(zip(feats[:-1], feats[1:], strict=True))
    for _ in range(repeats):
        for f0, f1 in pairs:
            m, w, c = _timed(lambda f0=f0, f1=f1: matcher.match(f0, f1))
            m_wall.append(w)
            m_cpu.append(c)
            n_matches.append(len(m))
    full.match(feats[0], feats[1])
    f_wall, f_cpu, f_matches = [], [], []
    for f0, f1 in pairs:
        m, w, c = _timed(lambda f0=f0, f1=f1: full.match(f0, f1))
        f_wall.append(w)
        f_cpu.append(c)
        f_matches.append(len(m))
    return {
        "full_depth_match_wall_s": statistics.median(f_wall),
        "full_depth_match_cpu_s": statistics.median(f_cpu),
        "full_depth_matches_mean": float(np.mean(f_matches)),
        "extractor": ex.name,
        "matcher": matcher.name,
        "image_size": list(feats[0].image_size),
        "keypoints_mean": float(np.mean([len(f) for f in feats])),
        "extract_wall_s": statistics.median(ext_wall),
        "extract_cpu_s": statistics.median(ext_cpu),
        "match_wall_s": statistics.median(m_wall),
        "match_cpu_s": statistics.median(m_cpu),
        "matches_mean": float(np.mean(n_matches)),
        "images": len(images),
        "pairs": len(pairs),
        "repeats": repeats,
    }


def bench_build() -> dict[str, Any]:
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=4, help="Lund photos to use (>= 2)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--keypoints", type=int, default=2048)
    ap.add_argument("--resize-max", type=int, default=1024)
    ap.add_argument("--folder", type=Path, default=LUND)
    ap.add_argument("--build", action="store_true", help="also time `planetcal models build`")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)

    from tasks.features.models import models_available, ort_threads

    for kind in ("aliked", "xfeat"):
        if not models_available(kind):
            raise SystemExit("models are not built: run `planetcal models build` first")
    images = _images(args.folder, args.images)
    info = machine_info()
    before = info.get("load_avg_1_5_15")
    results = {
        kind: bench_set(kind, images, args.keypoints, args.resize_max, args.repeats)
        for kind in ("aliked", "xfeat")
    }
    build = bench_build() if args.build else None
    after = [round(x, 2) for x in os.getloadavg()]
    report = {
        "machine": info,
        "ort_threads": ort_threads(),
        "load_after": after,
        "load_note": load_note(before, after, info.get("cpu_count")),
        "results": results,
        "build": build,
    }
    out_json = write_json(args.out / "features_speed.json", report)
    rows = [
        [
            f"{r['extractor']} + {r['matcher']}",
            "x".join(map(str, r["image_size"])),
            r["keypoints_mean"],
            r["extract_wall_s"],
            r["extract_cpu_s"],
            r["match_wall_s"],
            r["match_cpu_s"],
            r["matches_mean"],
            r["full_depth_match_cpu_s"],
            r["full_depth_matches_mean"],
        ]
        for r in results.values()
    ]
    md = [
        "# Learned features on the CPU (onnxruntime)\n",
        f"{info.get('cpu_count')}-core CPU dev box, {report['ort_threads']} intra-op threads; "
        f"{report['load_note']}. Medians over {args.images} images / "
        f"{args.images - 1} pairs x {args.repeats} repeats.\n",
        markdown_table(
            [
                "features",
                "image px",
                "keypoints",
                "extract s (wall)",
                "extract s (CPU)",
                "match s/pair (wall)",
                "match s/pair (CPU)",
                "matches",
                "full-depth match s/pair (CPU)",
                "full-depth matches",
            ],
            rows,
            digits=2,
        ),
    ]
    if build:
        md.append(
            f"\n`planetcal models build` (both sets): {build['build_wall_s']:.1f} s wall, "
            f"{build['build_cpu_s']:.1f} s CPU.\n"
        )
    write_markdown(args.out / "features_speed.md", "\n".join(md))
    sys.stdout.write(f"wrote {out_json}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
