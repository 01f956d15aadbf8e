"""``planetcal measure``: positions on the road of a calibrated camera's pixels, and the
distances between them with their uncertainty.

The calibration comes from a results catalog (``--db``, as ``planetcal run`` writes it)
or from a record file (``--record``, as ``planetcal calibrate --out`` writes it). A
rejected calibration is refused with its reasons unless ``--force``: its figures failed
the quality gates, so its measurements may be wrong, but looking at them is how one
finds out by how much.

Exit codes: 0 measured, 1 the camera's calibration is rejected or failed, 2 bad input
(unknown camera, a pixel outside the frame or above the horizon, an unreadable file).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import typer

from planetcal.flows.cli_options import (
    EXIT_FAILURE,
    EXIT_OK,
    OutputFormat,
    emit_rows,
    fail,
    format_option,
    stderr,
)
from planetcal.tasks.record import CalibrationRecord

PIXELS_HELP = (
    'Pixels of the camera\'s own (distorted) frame, "u,v" pairs separated by spaces, e.g. '
    '"412.5,630 980,655"; pixel centres at +0.5, (0, 0) the top-left corner.'
)
_PAIR_RE = re.compile(r"^\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*$")


def parse_pixels(text: str) -> list[tuple[float, float]]:
    """``"u1,v1 u2,v2"`` (spaces or semicolons between pairs) -> [(u1, v1), (u2, v2)];
    ValueError naming the pair that is not two numbers."""
    pairs = [p for p in re.split(r"[\s;]+", text.strip()) if p]
    out: list[tuple[float, float]] = []
    for p in pairs:
        m = _PAIR_RE.match(p)
        try:
            if m is None:
                raise ValueError
            out.append((float(m.group(1)), float(m.group(2))))
        except ValueError:
            raise ValueError(
                f"--pixels: {p!r} is not a pixel; write u,v pairs like 412.5,630"
            ) from None
    if not out:
        raise ValueError('--pixels is empty; give u,v pairs like "412.5,630 980,655"')
    return out


def _record_from_file(path: Path) -> CalibrationRecord:
    try:
        row = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--record {path} cannot be read as a record JSON: {e}") from e
    if not isinstance(row, dict) or not {"camera_id", "run_id", "status"} <= set(row):
        raise ValueError(f"--record {path} is not a calibration record (planetcal calibrate --out)")
    return CalibrationRecord.from_row(row)


def load_record(
    camera: str | None, db: Path | None, record: Path | None, run: str | None
) -> CalibrationRecord:
    """The calibration to measure with (ValueError saying what is wrong)."""
    from planetcal.tasks.export.catalog import catalog_records

    if (db is None) == (record is None):
        raise ValueError("give exactly one of --db CATALOG.duckdb (with --camera) or --record FILE")
    if record is not None:
        rec = _record_from_file(record)
        if camera is not None and camera != rec.camera_id:
            raise ValueError(f"--record {record} is camera {rec.camera_id!r}, not {camera!r}")
        return rec
    if camera is None:
        raise ValueError("--camera ID is required with --db")
    assert db is not None
    if not db.is_file():
        raise ValueError(f"--db {db} does not exist; write one with `planetcal run --db`")
    (rec,) = catalog_records(db, [camera], run)
    return rec


def measure_rows(rec: CalibrationRecord, pixels: list[tuple[float, float]], samples: int,
                 seed: int) -> list[dict[str, Any]]:  # fmt: skip
    """One row per pixel: its road point (ENU metres, WGS84) and the distance from the
    previous pixel's with its sigma (metres)."""
    import numpy as np

    from planetcal.tasks.ground.measure import check_in_frame, pixel_to_ground, road_view
    from planetcal.tasks.ground.uncertainty import distance_estimates

    uv = check_in_frame(rec, np.array(pixels, dtype=np.float64))
    enu = pixel_to_ground(rec, uv)
    lla = road_view(rec).frame.wgs84_from_enu(enu)
    dists = distance_estimates(rec, uv, samples=samples, seed=seed)
    rows: list[dict[str, Any]] = []
    for i, ((u, v), p, g) in enumerate(zip(uv, enu, lla, strict=True)):
        d = dists[i - 1] if i else None
        rows.append({
            "point": i + 1, "u": float(u), "v": float(v),
            "east_m": round(float(p[0]), 3), "north_m": round(float(p[1]), 3),
            "up_m": round(float(p[2]), 3), "lat": round(float(g[0]), 8),
            "lon": round(float(g[1]), 8), "alt_m": round(float(g[2]), 3),
            "distance_from_previous_m": round(d.distance_m, 3) if d else None,
            "sigma_m": round(d.sigma_m, 3) if d and d.sigma_m is not None else None,
        })  # fmt: skip
    return rows


def measure_cmd(
    camera: str | None = typer.Option(None, "--camera", help="Camera id in the catalog."),
    db: Path | None = typer.Option(None, "--db", help="Results catalog (planetcal run --db)."),
    record: Path | None = typer.Option(
        None, "--record", help="A record JSON instead of --db (planetcal calibrate --out)."
    ),
    pixels: str = typer.Option(..., "--pixels", help=PIXELS_HELP),
    run: str | None = typer.Option(
        None, "--run", help="Run id (default: the camera's latest accepted calibration)."
    ),
    force: bool = typer.Option(False, "--force", help="Measure with a rejected calibration."),
    samples: int = typer.Option(256, "--samples", min=2, help="Samples for the uncertainty."),
    seed: int = typer.Option(0, "--seed", help="Seed of the uncertainty's sampling."),
    fmt: OutputFormat = format_option(),
) -> None:
    """Road positions (site ENU metres, WGS84) of pixels of a calibrated camera's frame and
    the distances between consecutive ones, with their 1-sigma uncertainty."""
    try:
        uv = parse_pixels(pixels)
        rec = load_record(camera, db, record, run)
    except ValueError as e:
        fail(str(e))
    why = f" ({rec.reason})" if rec.reason else ""
    if rec.status == "failed" or rec.fx is None:
        fail(f"camera {rec.camera_id!r} has no calibration in run {rec.run_id}: "
             f"{rec.status}{why}", EXIT_FAILURE)  # fmt: skip
    if rec.status == "rejected":
        if not force:
            fail(f"camera {rec.camera_id!r}: its calibration (run {rec.run_id}) was rejected"
                 f"{why}; measure with it anyway with --force", EXIT_FAILURE)  # fmt: skip
        stderr().print(f"warning: camera {rec.camera_id!r}: measuring with a rejected "
                       f"calibration{why}")  # fmt: skip
    try:
        rows = measure_rows(rec, uv, samples, seed)
    except ValueError as e:
        fail(str(e))
    total = sum(r["distance_from_previous_m"] or 0.0 for r in rows)
    doc = {"camera_id": rec.camera_id, "run_id": rec.run_id, "status": rec.status,
           "points": rows, "total_distance_m": round(total, 3)}  # fmt: skip
    title = f"{rec.camera_id} (run {rec.run_id}, {rec.status}): road points, site ENU metres"
    emit_rows(rows, fmt, title=title, json_doc=doc)
    if fmt is OutputFormat.table and len(rows) > 2:
        typer.echo(f"total along the points: {total:.3f} m")
    raise typer.Exit(EXIT_OK)


def register(app: typer.Typer) -> None:
    app.command("measure")(measure_cmd)
