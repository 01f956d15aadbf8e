"""Traffic measurements as catalog parts: one ``traffic_crossings`` row per crossing and
one ``traffic_counts`` row per camera, trap, direction and period (count, mean, median and
85th percentile speed), written by workers as Parquet parts under the run folder
(:func:`planetcal.catalog.parts.write_part`) and ingested with the run's other parts in one
transaction (:func:`planetcal.catalog.db.ingest_run`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.catalog.parts import write_part
from planetcal.tasks.traffic.traps import Crossing


def crossing_part_rows(
    run_id: str, camera_id: str, crossings: Sequence[Crossing], start: datetime,
    calibration_run_id: str | None = None, source: str | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """``traffic_crossings`` rows; ``start`` is the wall-clock time of the clip's first
    frame (UTC), so ``t`` = ``start`` + ``t_s``."""
    return [{
        "run_id": run_id, "camera_id": camera_id, "trap_id": c.trap_id,
        "track_id": int(c.track_id), "t": start + timedelta(seconds=c.t_s), "t_s": c.t_s,
        "direction": int(c.direction), "lane": c.lane, "speed_mps": c.speed_mps,
        "speed_sigma_mps": c.speed_sigma_mps, "heading_deg": c.heading_deg,
        "offset_m": c.offset_m, "calibration_run_id": calibration_run_id, "source": source,
    } for c in crossings]  # fmt: skip


def count_rows(
    run_id: str, camera_id: str, crossings: Sequence[Crossing], start: datetime,
    period_s: float, duration_s: float, trap_ids: Sequence[str] = (),
) -> list[dict[str, Any]]:  # fmt: skip
    """``traffic_counts`` rows: per trap (those of ``trap_ids`` too, with no crossing),
    direction (+1 and -1) and whole period of ``period_s`` seconds from ``start`` covering
    ``duration_s`` seconds of video, the number of crossings and their mean, median and
    85th percentile speed (NULL where none)."""
    if period_s <= 0:
        raise ValueError(f"traffic period must be > 0 s, got {period_s}")
    n_periods = max(1, math.ceil(duration_s / period_s - 1e-9))
    speeds: dict[tuple[str, int, int], list[float]] = defaultdict(list)
    for c in crossings:
        k = min(int(c.t_s // period_s), n_periods - 1)
        speeds[(c.trap_id, int(c.direction), k)].append(c.speed_mps)
    traps = sorted(set(trap_ids) | {c.trap_id for c in crossings})
    rows: list[dict[str, Any]] = []
    for trap in traps:
        for direction in (1, -1):
            for k in range(n_periods):
                s = np.asarray(speeds.get((trap, direction, k), []), dtype=np.float64)
                rows.append({
                    "run_id": run_id, "camera_id": camera_id, "trap_id": trap,
                    "direction": direction, "period_start": start + timedelta(seconds=k * period_s),
                    "period_s": float(period_s), "n_crossings": len(s),
                    "mean_speed_mps": float(s.mean()) if len(s) else None,
                    "median_speed_mps": float(np.median(s)) if len(s) else None,
                    "p85_speed_mps": float(np.percentile(s, 85)) if len(s) else None,
                })  # fmt: skip
    return rows


def write_traffic_parts(
    run_dir: Path, run_id: str, camera_id: str, crossings: Sequence[Crossing], start: datetime,
    period_s: float, duration_s: float, trap_ids: Sequence[str] = (),
    calibration_run_id: str | None = None, source: str | None = None,
) -> list[Path]:  # fmt: skip
    """Both parts of one camera (named after it) under ``run_dir``; returns their paths."""
    return [
        write_part(run_dir, "traffic_crossings",
                   crossing_part_rows(run_id, camera_id, crossings, start, calibration_run_id,
                                      source), camera_id),
        write_part(run_dir, "traffic_counts",
                   count_rows(run_id, camera_id, crossings, start, period_s, duration_s,
                              trap_ids), camera_id),
    ]  # fmt: skip
