"""Hostile camera catalogs (issue 29, items 8 and 10): every field bounded, each bad row
reported with its row, id, field and fix while the other rows run; a huge all-bad catalog
is judged in seconds and its full report written to a file."""

from __future__ import annotations

import csv
import time
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from planetcal.catalog.cameras import (
    CAMERA_SCHEMA,
    FIXES,
    REPORT_COLUMNS,
    error_summary,
    read_cameras,
    validate_rows,
    write_error_report,
)

PROVIDERS = frozenset({"synthetic", "local", "mapillary", "panoramax"})
LOOSE = pa.schema([f.with_nullable(True) for f in CAMERA_SCHEMA])


def good(i: int) -> dict[str, Any]:
    return {"camera_id": f"cam-{i}", "lat": 40.0, "lon": -79.9, "image_uri": f"f/{i}.jpg"}


@pytest.mark.parametrize(
    ("change", "field", "says"),
    [
        ({"camera_id": "."}, "camera_id", "starts with '.'"),
        ({"camera_id": ".."}, "camera_id", "starts with '.'"),
        ({"camera_id": "-rf"}, "camera_id", "starts with '-'"),
        ({"camera_id": ".hidden"}, "camera_id", "starts with '.'"),
        ({"image_uri": "f/" + "a" * 100_000 + ".jpg"}, "image_uri", "at most 2048"),
        ({"image_uri": "https://h/a\u202e.jpg"}, "image_uri", "control characters"),
        ({"imagery_uri": "d/" * 2000}, "imagery_uri", "at most 2048"),
        ({"name": "n" * 1_000_000}, "name", "1000000 characters long (at most 512)"),
        ({"name": "cam\x00era"}, "name", "control character U+0000"),
        ({"name": "exit \u202eevil"}, "name", "control character U+202E"),
        ({"name": "mark\u200f"}, "name", "control character U+200F"),
        ({"radius_m": 1e12}, "radius_m", "above 1000 m"),
        ({"radius_m": 0.0}, "radius_m", "not positive"),
        ({"radius_m": -5.0}, "radius_m", "not positive"),
        ({"heading_deg": 1e9}, "heading_deg", "outside [-360, 360]"),
        ({"tags": {"k": "v" * 5000}}, "tags", "at most 2048"),
        ({"tags": {"k\x07": "v"}}, "tags", "control character"),
        ({"tags": {f"k{i}": "v" for i in range(100)}}, "tags", "at most 64"),
        ({"providers": ["x" * 1000]}, "providers", "at most 512"),
    ],
)
def test_each_bound_is_reported_with_row_field_and_fix(
    change: dict[str, Any], field: str, says: str
) -> None:
    rows = [good(0), {**good(1), **change}, good(2)]
    ok, errors = validate_rows(rows, PROVIDERS)
    assert [r.camera_id for r in ok] == ["cam-0", "cam-2"]  # the other rows still run
    (err,) = errors
    assert err.row == 1 and err.camera_id == rows[1]["camera_id"]
    assert err.fields == (field,) and says in err.reason, err.reason
    assert err.fixes == (FIXES[field],)
    assert len(str(err)) < 400  # a huge value is not echoed whole


def test_bounds_that_hold_are_accepted() -> None:
    rows = [
        {**good(0), "radius_m": 1000.0, "heading_deg": 359.5, "name": "n" * 512},
        {**good(1), "heading_deg": -90.0, "image_uri": "f/" + "a" * 2040},
        {**good(2), "heading_deg": 360.0, "name": "Straße – Kreuzung 北"},
    ]
    ok, errors = validate_rows(rows, PROVIDERS)
    assert not errors
    # Compass headings are normalised to [0, 360); values inside stay exactly as written.
    assert [r.heading_deg for r in ok] == [359.5, 270.0, 0.0]


def test_huge_all_bad_catalog_is_fast_and_fully_reported(tmp_path: Path) -> None:
    n = 100_000
    table = pa.table(
        {
            "camera_id": [f"bad id {i}" if i % 2 else ".." for i in range(n)],
            "lat": [1e9] * n,
            "lon": [0.0] * n,
            "image_uri": ["ftp://h/x.jpg"] * n,
            "radius_m": [1e12] * n,
        }
    )
    path = tmp_path / f"{uuid.uuid4().hex}.parquet"
    pq.write_table(table, path)
    t0 = time.perf_counter()
    cat = read_cameras(path, providers=PROVIDERS)
    report = write_error_report(cat.errors, tmp_path / "errors.csv")
    summary = error_summary(cat.errors)
    elapsed = time.perf_counter() - t0
    assert not cat.rows and len(cat.errors) == n
    assert summary["camera_id"] == n and summary["lat"] == n and "lon" not in summary
    with report.open(newline="", encoding="utf-8") as f:
        lines = list(csv.reader(f))
    assert tuple(lines[0]) == REPORT_COLUMNS and len(lines) == n + 1
    assert lines[2][:3] == ["1", "bad id 1", "camera_id lat image_uri radius_m"]
    assert "at most 1000" in lines[2][4]
    assert elapsed < 15.0, elapsed  # a few seconds on a laptop; generous for a busy CI box
