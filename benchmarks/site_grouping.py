"""Benchmark: grouping a country-scale camera list into sites (tasks.sites.group_sites).

Imports OpenTrafficCamMap's USA.json (7,029 cameras) from ../shared/data, groups the
imported cameras ``--repeat`` times and writes the timings and the cameras-per-site
distribution to ``benchmarks/results/site_grouping.json`` and a Markdown line to stdout.

    .venv/bin/python -m benchmarks.site_grouping
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from benchmarks.common import machine_info, write_json
from planetcal.catalog.importers import import_list
from planetcal.tasks.pipeline.sites import cameras_per_site, group_sites

REPO = Path(__file__).resolve().parents[1]
USA = REPO.parent / "shared" / "data" / "opentrafficcammap" / "USA.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, default=USA)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument(
        "--out", type=Path, default=REPO / "benchmarks" / "results" / "site_grouping.json"
    )
    args = ap.parse_args()

    t0 = time.perf_counter()
    report = import_list("opentrafficcammap", args.source)
    import_s = time.perf_counter() - t0
    times = []
    cpu = []
    sites = []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        sites = group_sites(report.rows)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    result = {
        "benchmark": "site_grouping",
        "machine": machine_info(),
        "source": str(args.source.name),
        "entries": report.total,
        "cameras": len(report.rows),
        "import_s": round(import_s, 4),
        "group_s_median": round(statistics.median(times), 4),
        "group_s_min": round(min(times), 4),
        # CPU time is less disturbed than wall time on a shared, loaded machine.
        "group_cpu_s_median": round(statistics.median(cpu), 4),
        "sites": len(sites),
        "cameras_per_site": {str(k): v for k, v in cameras_per_site(sites).items()},
    }
    write_json(args.out, result)
    print(  # noqa: T201 - a benchmark's report for people
        f"| site grouping | {result['cameras']:,} cameras -> {result['sites']:,} sites | "
        f"median {result['group_s_median'] * 1000:.0f} ms wall, "
        f"{result['group_cpu_s_median'] * 1000:.0f} ms CPU (import {import_s * 1000:.0f} ms) |"
    )


if __name__ == "__main__":
    main()
