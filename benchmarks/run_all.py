"""Run the benchmark suite one after another (``make bench``).

Each benchmark writes its own JSON and Markdown under ``benchmarks/results/`` (synthcutc
under ``build/bench/synthcutc``; docs/benchmarks.md gives the command of each current
result).

    .venv/bin/python -m benchmarks.run_all [--suite quick|accuracy|all] [--only a,b]

``quick`` (minutes): site grouping, render speed, learned-feature speed. ``accuracy``
(about two hours on 2 cores): synthcutc with SIFT, no rig and hard; the site-speed table
against COLMAP's panorama pipeline; the Lund hold-out; the reconstruction ablation.
The benchmarks run in sequence because they time themselves: two at once on a 2-core
box would halve each other's figures. One failing benchmark does not stop the others;
the exit status says whether all passed, and ``build/bench/run_all.json`` lists each one's
status and wall time (a log of the run, not a result).
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from planetcal.tasks.log import configure, get_logger  # noqa: E402

log = get_logger("benchmarks.run_all")

QUICK: list[tuple[str, list[str]]] = [
    ("site_grouping", []),
    ("render_speed", []),
    ("features_speed", []),
]
ACCURACY: list[tuple[str, list[str]]] = [
    ("synthcutc", ["--variants", "sift,no-rig,hard", "--features", "sift"]),
    ("site_speed", ["--features", "sift"]),
    ("lund_holdout", ["--features", "sift"]),
    ("reconstruction_ablation", []),
]
SUITES = {"quick": QUICK, "accuracy": ACCURACY, "all": QUICK + ACCURACY}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", choices=sorted(SUITES), default="quick")
    ap.add_argument("--only", default="", help="comma list of benchmark names of the suite")
    ap.add_argument("--out", type=Path, default=REPO / "build" / "bench" / "run_all.json")
    args = ap.parse_args(argv)
    configure(logging.INFO)
    plan = SUITES[args.suite]
    if args.only:
        wanted = {n.strip() for n in args.only.split(",") if n.strip()}
        unknown = wanted - {n for n, _ in plan}
        if unknown:
            ap.error(
                f"not in suite {args.suite!r}: {sorted(unknown)}; it has {[n for n, _ in plan]}"
            )
        plan = [(n, a) for n, a in plan if n in wanted]
    results = []
    for name, extra in plan:
        cmd = [sys.executable, "-m", f"benchmarks.{name}", *extra]
        log.info("benchmark %s: %s", name, " ".join(cmd))
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, cwd=REPO)
        wall = time.perf_counter() - t0
        log.info("benchmark %s: exit %d after %.0f s", name, rc, wall)
        results.append({"benchmark": name, "args": extra, "exit_code": rc, "wall_s": wall})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"suite": args.suite, "results": results}, indent=2))
    failed = [r["benchmark"] for r in results if r["exit_code"] != 0]
    if failed:
        log.error("benchmarks failed: %s (see their output above)", failed)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
