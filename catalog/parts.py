"""Parquet parts: how a run's results leave a worker.

DuckDB allows one writer process, so Dask workers never open the database: they write
their rows with :func:`write_part` as Parquet files under ``RUN_DIR/parts/<table>/``, and
one flow step ingests them (:func:`planetcal.catalog.db.ingest_run`). This module imports
no DuckDB. The part schemas match the DuckDB tables' columns.

Every part has a manifest entry, ``RUN_DIR/parts/.manifest/<table>/<part>.json`` (its
sha256 and row count), written right after the part by the same writer: an ingest checks
that every part a writer finished is still there, unchanged, so a run folder that lost a
part is refused instead of replacing the run's rows with fewer. One file per part, not
one shared list, because parts are written by many processes at once.
"""

from __future__ import annotations

import json
import os
import re
import types
import typing
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from planetcal.catalog._atomic import atomic_write
from planetcal.tasks.config import file_sha256
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.record import RECORD_FIELDS, CalibrationRecord

PART_TABLES: tuple[str, ...] = (
    "calibrations", "metrics", "imagery", "view_checks", "traffic_crossings", "traffic_counts",
)  # fmt: skip
"""Tables a run writes as Parquet parts."""

MANIFEST_DIR = ".manifest"
"""The folder under ``RUN_DIR/parts`` that holds one manifest entry per part (its leading
dot keeps it out of the part listing)."""

NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,200}")
_TS = pa.timestamp("us", tz="UTC")
_SCALARS: dict[Any, pa.DataType] = {
    int: pa.int32(),
    float: pa.float64(),
    str: pa.string(),
    bool: pa.bool_(),
}


def _arrow_type(name: str, hint: Any) -> pa.DataType:
    """The part column type of a :class:`CalibrationRecord` field, from its annotation
    (``X | None`` -> X, ``list[X]`` -> list<X>). ``created_at`` is an ISO string in the
    record and a UTC timestamp in the table."""
    if name == "created_at":
        return _TS
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        if len(args) != 1:
            raise TypeError(f"CalibrationRecord.{name}: cannot store {hint!r}")
        return _arrow_type(name, args[0])
    if typing.get_origin(hint) is list:
        return pa.list_(_arrow_type(name, args[0]))
    if typing.get_origin(hint) is typing.Literal:
        return pa.string()
    if hint in _SCALARS:
        return _SCALARS[hint]
    # A new kind of field needs a decision here and a migration for its column.
    raise TypeError(f"CalibrationRecord.{name}: no part column type for {hint!r}")


_RECORD_HINTS = typing.get_type_hints(CalibrationRecord)


PART_SCHEMAS: dict[str, pa.Schema] = {
    "calibrations": pa.schema([(n, _arrow_type(n, _RECORD_HINTS[n])) for n in RECORD_FIELDS]),
    "metrics": pa.schema(
        [
            ("run_id", pa.string()),
            ("camera_id", pa.string()),
            ("name", pa.string()),
            ("value", pa.float64()),
        ]
    ),
    "imagery": pa.schema(
        [
            ("provider", pa.string()),
            ("image_id", pa.string()),
            ("lat", pa.float64()),
            ("lon", pa.float64()),
            ("alt", pa.float64()),
            ("captured_at", _TS),
            ("camera_type", pa.string()),
            ("heading_deg", pa.float64()),
            ("pitch_deg", pa.float64()),
            ("roll_deg", pa.float64()),
            ("sequence_id", pa.string()),
            ("licence", pa.string()),
            ("attribution", pa.string()),
            ("run_id", pa.string()),
            ("site_id", pa.string()),
            ("camera_id", pa.string()),
        ]
    ),
    # planetcal.tasks.watch: one row per camera per watch run.
    "view_checks": pa.schema(
        [("run_id", pa.string()), ("camera_id", pa.string()), ("checked_at", _TS)]
        + [
            (n, pa.string())
            for n in (
                "outcome",
                "reason",
                "frame_sha256",
                "reference_run_id",
                "reference_frame_sha256",
                "preset_run_id",
            )
        ]
        + [("rotation_deg", pa.float64()), ("zoom_ratio", pa.float64())]
        + [(n, pa.int32()) for n in ("n_features", "n_matches", "n_inliers")]
        + [
            (n, pa.float64())
            for n in (
                "residual_px",
                "cpu_s",
                "derived_qw",
                "derived_qx",
                "derived_qy",
                "derived_qz",
                "derived_tx",
                "derived_ty",
                "derived_tz",
                "derived_heading_deg",
                "derived_tilt_deg",
                "derived_roll_deg",
            )
        ]
    ),  # fmt: skip
    # planetcal.tasks.traffic.catalog: speed-trap crossings and their counts per period.
    "traffic_crossings": pa.schema(
        [(n, pa.string()) for n in ("run_id", "camera_id", "trap_id")]
        + [
            ("track_id", pa.int32()),
            ("t", _TS),
            ("t_s", pa.float64()),
            ("direction", pa.int32()),
            ("lane", pa.int32()),
        ]
        + [(n, pa.float64()) for n in ("speed_mps", "speed_sigma_mps", "heading_deg", "offset_m")]
        + [("calibration_run_id", pa.string()), ("source", pa.string())]
    ),  # fmt: skip
    "traffic_counts": pa.schema(
        [(n, pa.string()) for n in ("run_id", "camera_id", "trap_id")]
        + [
            ("direction", pa.int32()),
            ("period_start", _TS),
            ("period_s", pa.float64()),
            ("n_crossings", pa.int32()),
        ]
        + [(n, pa.float64()) for n in ("mean_speed_mps", "median_speed_mps", "p85_speed_mps")]
    ),  # fmt: skip
}
"""Arrow schemas of the Parquet parts, matching the DuckDB tables' columns."""

REQUIRED_PART_COLUMNS: dict[str, tuple[str, ...]] = {
    "calibrations": ("camera_id", "run_id", "status"),
    "metrics": ("run_id", "name"),
    "imagery": ("provider", "image_id", "run_id"),
    "view_checks": ("run_id", "camera_id", "checked_at", "outcome"),
    "traffic_crossings": (
        "run_id",
        "camera_id",
        "trap_id",
        "track_id",
        "t",
        "t_s",
        "direction",
        "speed_mps",
    ),
    "traffic_counts": (
        "run_id",
        "camera_id",
        "trap_id",
        "direction",
        "period_start",
        "period_s",
        "n_crossings",
    ),
}
"""Part columns that may not be NULL (NOT NULL in the DDL): checked where parts are written."""

_STATUSES = ("accepted", "rejected", "failed")


def utc_timestamp(value: Any, where: str) -> datetime | None:
    if value is None:
        return None
    if isinstance(value, str):
        try:
            value = datetime.fromisoformat(value)
        except ValueError as exc:
            raise ValueError(f"{where}: not an ISO 8601 time ({value!r})") from exc
    if not isinstance(value, datetime):
        raise ValueError(f"{where}: not a time ({value!r})")
    # Naive times are taken as UTC: every planetcal stage writes UTC.
    return value if value.tzinfo else value.replace(tzinfo=UTC)


def imagery_row(
    record: ImageryRecord, run_id: str, site_id: str | None, camera_id: str | None
) -> dict[str, Any]:
    """An ``imagery`` part row for one image a run used."""
    return {
        "provider": record.provider,
        "image_id": record.image_id,
        "lat": record.lat,
        "lon": record.lon,
        "alt": record.alt,
        "captured_at": record.captured_at,
        "camera_type": record.camera_type,
        "heading_deg": record.heading_deg,
        "pitch_deg": record.pitch_deg,
        "roll_deg": record.roll_deg,
        "sequence_id": record.sequence_id,
        "licence": record.licence,
        "attribution": record.attribution,
        "run_id": run_id,
        "site_id": site_id,
        "camera_id": camera_id,
    }


def write_part(
    run_dir: str | os.PathLike[str],
    table: str,
    rows: Iterable[Mapping[str, Any] | CalibrationRecord],
    part_name: str,
) -> Path:
    """Write rows for ``table`` as ``RUN_DIR/parts/<table>/<part_name>.parquet``, atomically
    (temp file + rename), replacing a part of that name. Keys must be columns of the table
    (:data:`PART_SCHEMAS`); missing ones are NULL. Safe to call from any process."""
    if table not in PART_SCHEMAS:
        raise ValueError(f"unknown part table {table!r}; use one of {', '.join(PART_TABLES)}")
    name = part_name.removesuffix(".parquet")
    if not NAME_RE.fullmatch(name):
        raise ValueError(f"part name {part_name!r} must match [A-Za-z0-9_.-]{{1,200}}")
    schema = PART_SCHEMAS[table]
    columns = set(schema.names)
    ts_cols = [f.name for f in schema if f.type == _TS]
    clean: list[dict[str, Any]] = []
    for i, r in enumerate(rows):
        d = r.to_row() if isinstance(r, CalibrationRecord) else dict(r)
        unknown = sorted(set(d) - columns)
        if unknown:
            raise ValueError(
                f"{table} part {name!r} row {i}: unknown column(s) {', '.join(unknown)} "
                f"(columns: {', '.join(schema.names)})"
            )
        missing = [c for c in REQUIRED_PART_COLUMNS[table] if d.get(c) is None]
        if missing:
            raise ValueError(f"{table} part {name!r} row {i}: {', '.join(missing)} missing")
        if table == "calibrations" and d["status"] not in _STATUSES:
            raise ValueError(
                f"calibrations part {name!r} row {i}: status {d['status']!r} is not one of "
                f"{', '.join(_STATUSES)}"
            )
        for c in ts_cols:
            d[c] = utc_timestamp(d.get(c), f"{table} part {name!r} row {i} column {c}")
        clean.append(d)
    try:
        arrow = pa.Table.from_pylist(clean, schema=schema)
    except (pa.ArrowException, TypeError, ValueError) as exc:
        raise ValueError(f"{table} part {name!r}: rows do not fit the schema: {exc}") from exc
    dest = Path(run_dir) / "parts" / table / f"{name}.parquet"
    atomic_write(dest, lambda tmp: pq.write_table(arrow, tmp))
    entry = {"table": table, "part": dest.name, "sha256": file_sha256(dest), "rows": len(clean)}

    def write_entry(tmp: str) -> None:
        Path(tmp).write_text(json.dumps(entry, sort_keys=True), "utf-8")

    atomic_write(manifest_entry_path(run_dir, table, name), write_entry)
    return dest


def remove_part(run_dir: str | os.PathLike[str], table: str, part_name: str) -> None:
    """Delete a part and its manifest entry (a part deleted alone makes its run incomplete,
    and its ingest refused). Missing files are not an error."""
    name = part_name.removesuffix(".parquet")
    (Path(run_dir) / "parts" / table / f"{name}.parquet").unlink(missing_ok=True)
    manifest_entry_path(run_dir, table, name).unlink(missing_ok=True)


def manifest_entry_path(run_dir: str | os.PathLike[str], table: str, part_name: str) -> Path:
    """Where the manifest entry of part ``part_name`` of ``table`` lives (upload it with the
    part when the run folder is staged for a remote store)."""
    name = part_name.removesuffix(".parquet")
    return Path(run_dir) / "parts" / MANIFEST_DIR / table / f"{name}.json"


def manifest_entry_of(part: str | os.PathLike[str]) -> Path | None:
    """The manifest entry of a part file ``RUN_DIR/parts/<table>/<name>.parquet``; None for
    a path that is not a part."""
    path = Path(part)
    if path.suffix != ".parquet" or path.parent.name not in PART_SCHEMAS:
        return None
    if path.parent.parent.name != "parts":
        return None
    return manifest_entry_path(path.parent.parent.parent, path.parent.name, path.stem)


def read_manifest(run_dir: str | os.PathLike[str]) -> dict[tuple[str, str], dict[str, Any]]:
    """The manifest entries of a run, by (table, part file name); empty for a run folder
    written before parts had manifests. Raises ValueError for an unreadable entry."""
    root = Path(run_dir) / "parts" / MANIFEST_DIR
    out: dict[tuple[str, str], dict[str, Any]] = {}
    if not root.is_dir():
        return out
    for table in sorted(p for p in root.iterdir() if p.is_dir() and p.name in PART_SCHEMAS):
        for f in sorted(table.glob("*.json")):
            if f.name.startswith("."):
                continue
            try:
                entry = json.loads(f.read_text("utf-8"))
                key = (table.name, str(entry["part"]))
                out[key] = {"sha256": str(entry["sha256"]), "rows": int(entry["rows"])}
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"manifest entry {f} cannot be read: {exc}") from exc
    return out
