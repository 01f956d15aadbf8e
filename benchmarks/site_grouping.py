"""Benchmark: grouping a country-scale camera list into sites
(planetcal.tasks.pipeline.sites.group_sites).

Imports OpenTrafficCamMap's USA.json (7,029 cameras; ``--source``, by default
``../shared/data/opentrafficcammap`` beside the checkout), groups the imported cameras
``--repeat`` times and writes the timings and the cameras-per-site distribution to
``site_grouping.json`` and ``.md`` in ``--out`` (default benchmarks/results).

    .venv/bin/python -m benchmarks.site_grouping
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import (
    RESULTS_DIR,
    bench_command,
    code_version,
    machine_info,
    markdown_table,
    write_result,
)
from planetcal.catalog.importers import import_list
from planetcal.tasks.pipeline.sites import cameras_per_site, group_sites

REPO = Path(__file__).resolve().parents[1]
USA = REPO.parent / "shared" / "data" / "opentrafficcammap" / "USA.json"


def markdown(result: dict[str, Any]) -> str:
    """The result as Markdown: the timings, and the sites by their number of cameras."""
    head = markdown_table(
        ["cameras", "sites", "group median ms wall", "group median ms CPU", "import ms"],
        [[result["cameras"], result["sites"], 1000 * result["group_s_median"],
          1000 * result["group_cpu_s_median"], 1000 * result["import_s"]]],
        digits=0,
    )  # fmt: skip
    sizes = markdown_table(
        ["cameras per site", "sites"], [[k, v] for k, v in result["cameras_per_site"].items()]
    )
    return (
        f"# Site grouping: {result['source']}\n\n{head}\n"
        f"Sites by their number of cameras:\n\n{sizes}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, default=USA)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR, help="folder of the result files")
    args = ap.parse_args(argv)
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)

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
    result: dict[str, Any] = {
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
    write_result(
        args.out, "site_grouping", result, markdown(result),
        command=bench_command("site_grouping", argv),
    )  # fmt: skip
    sys.stdout.write(
        f"| site grouping | {result['cameras']:,} cameras -> {result['sites']:,} sites | "
        f"median {result['group_s_median'] * 1000:.0f} ms wall, "
        f"{result['group_cpu_s_median'] * 1000:.0f} ms CPU (import {import_s * 1000:.0f} ms) |\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
