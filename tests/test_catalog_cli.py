"""``planetcal catalog ...`` and ``planetcal query``: help, exit codes, output formats, and the
issue's check (10,000 rows with 50 bad ones)."""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from planetcal.catalog.cameras import CAMERA_SCHEMA
from planetcal.catalog.db import ingest_run
from planetcal.catalog.parts import write_part
from planetcal.flows.cli import app
from planetcal.flows.cli_catalog import catalog_app
from planetcal.tasks.record import CalibrationRecord

LOOSE_SCHEMA = pa.schema([f.with_nullable(True) for f in CAMERA_SCHEMA])
WIDE = {"COLUMNS": "220"}  # rich folds long cells at 80 columns otherwise


def run(*args: str) -> Any:
    return CliRunner().invoke(app, list(args), env=WIDE)


def good(i: int) -> dict[str, Any]:
    return {
        "camera_id": f"c{i:05d}",
        "lat": -60.0 + (i % 1200) * 0.1,
        "lon": -170.0 + (i % 3400) * 0.1,
        "image_uri": f"https://cams.example.org/{i}.jpg" if i % 2 else f"frames/{i}.jpg",
        "providers": ["mapillary"] if i % 3 else None,
        "radius_m": 30.0 if i % 5 else None,
        "tags": {"district": str(i % 7)},
    }


# Ten kinds of bad row, five of each.
BAD_KINDS: list[tuple[dict[str, Any], str]] = [
    ({"camera_id": "c00000"}, "duplicate camera_id"),
    ({"camera_id": "has space"}, "characters outside"),
    ({"camera_id": None}, "camera_id is missing"),
    ({"lat": 91.5}, "outside [-90, 90]"),
    ({"lon": -180.01}, "outside [-180, 180]"),
    ({"image_uri": None}, "image_uri is missing"),
    ({"image_uri": "htp:/broken"}, "image_uri"),
    ({"lat": math.nan}, "not finite"),
    ({"heading_deg": math.inf}, "not finite"),
    ({"providers": ["mapillary", "flickr"]}, "unknown provider"),
]


def big_catalog(path: Path) -> dict[int, str]:
    """10,000 rows, 50 bad; returns bad row index -> expected reason fragment."""
    rows = [good(i) for i in range(10_000)]
    expected: dict[int, str] = {}
    for k in range(50):
        i = 137 + k * 197  # spread over the file, never row 0 (the duplicates' original)
        change, reason = BAD_KINDS[k % len(BAD_KINDS)]
        if change.get("camera_id") == "has space":
            change = {"camera_id": f"has space {k}"}
        rows[i] = {**rows[i], **change}
        expected[i] = reason
    pq.write_table(pa.Table.from_pylist(rows, schema=LOOSE_SCHEMA), path)
    return expected


def test_help_on_every_command() -> None:
    assert run("--help").exit_code == 0
    for args in (
        ["catalog"],
        ["catalog", "validate"],
        ["catalog", "import"],
        ["catalog", "migrate"],
        ["catalog", "ingest"],
        ["catalog", "example"],
        ["query"],
    ):
        res = run(*args, "--help")
        assert res.exit_code == 0, (args, res.output)
        assert "Usage" in res.output
    assert {c.name for c in catalog_app.registered_commands} >= {"validate", "import"}


def test_validate_exit_codes(tmp_path: Path) -> None:
    ok = tmp_path / "ok.parquet"
    assert run("catalog", "example", str(ok)).exit_code == 0
    res = run("catalog", "validate", str(ok))
    assert res.exit_code == 0, res.output
    assert "8 rows: 8 good, 0 bad" in res.output
    res = run("catalog", "validate", str(tmp_path / "missing.parquet"))
    assert res.exit_code == 2 and "does not exist" in res.output
    cols = tmp_path / "cols.parquet"
    pq.write_table(pa.table({"camera_id": ["a"]}), cols)
    res = run("catalog", "validate", str(cols))
    assert res.exit_code == 2 and "lacks required column" in res.output


def test_ten_thousand_rows_fifty_bad(tmp_path: Path) -> None:
    path, db = tmp_path / "big.parquet", tmp_path / "c.duckdb"
    expected = big_catalog(path)

    res = run("catalog", "validate", str(path))
    assert res.exit_code == 1
    assert "10000 rows: 9950 good, 50 bad" in res.output
    reported = {
        int(m.group(1)): m.group(2) for m in re.finditer(r"│\s*(\d+)\s*│[^│]*│([^│]*)│", res.output)
    }
    assert set(reported) == set(expected)
    for i, reason in expected.items():
        assert reason in reported[i], (i, reported[i], reason)
    for k in range(1, 50, 10):
        assert f"has space {k}" in res.output

    res = run("catalog", "import", str(path), "--db", str(db))
    assert res.exit_code == 1, res.output
    assert "9950 new, 0 updated" in res.output
    res = run("query", "SELECT count(*) AS n FROM cameras", "--db", str(db), "--format", "json")
    assert res.exit_code == 0 and json.loads(res.stdout) == [{"n": 9950}]


def test_query_formats_and_refusal(tmp_path: Path) -> None:
    cat, db = tmp_path / "ex.parquet", tmp_path / "c.duckdb"
    run("catalog", "example", str(cat))
    assert run("catalog", "import", str(cat), "--db", str(db)).exit_code == 0
    sql = "SELECT camera_id, providers, tags, imported_at FROM cameras ORDER BY camera_id"

    res = run("query", sql, "--db", str(db), "--format", "json")
    rows = json.loads(res.stdout)
    assert len(rows) == 8 and rows[0]["providers"] == ["local"]
    assert rows[0]["tags"]["city"] == "pittsburgh" and rows[0]["imported_at"].endswith("+00:00")

    nan = "SELECT 'nan'::DOUBLE AS x, [1.0, 'inf'::DOUBLE] AS xs"
    res = run("query", nan, "--db", str(db), "--format", "json")
    assert json.loads(res.stdout, parse_constant=lambda c: pytest.fail(c)) == [
        {"x": None, "xs": [1.0, None]}
    ]
    assert run("query", nan, "--db", str(db), "-f", "csv").stdout.splitlines()[1] == (
        'nan,"[1.0, Infinity]"'
    )

    res = run("query", sql, "--db", str(db), "--format", "csv")
    table = list(csv.DictReader(io.StringIO(res.stdout)))
    assert [r["camera_id"] for r in table] == [r["camera_id"] for r in rows]
    assert json.loads(table[0]["tags"]) == rows[0]["tags"]

    res = run("query", sql, "--db", str(db))
    assert res.exit_code == 0 and "pgh.fifth-craig-e" in res.stdout and "8 row(s)" in res.stdout

    out = tmp_path / "q.parquet"
    assert run("query", sql, "--db", str(db), "-f", "parquet").exit_code == 2  # needs --out
    assert run("query", sql, "--db", str(db), "-f", "parquet", "--out", str(out)).exit_code == 0
    assert pq.read_table(out).num_rows == 8

    res = run("query", "DELETE FROM cameras", "--db", str(db))
    assert res.exit_code == 2 and "refused" in res.output
    res = run("query", "SELECT count(*) AS n FROM cameras", "--db", str(db), "-f", "csv")
    assert res.stdout.splitlines() == ["n", "8"]
    assert run("query", "SELEC nonsense", "--db", str(db)).exit_code == 2
    assert run("query", "SELECT 1", "--db", str(tmp_path / "none.duckdb")).exit_code == 2
    assert run("query", "SELECT 1", "--db", str(db), "--format", "xml").exit_code == 2


def test_migrate_and_ingest_commands(tmp_path: Path) -> None:
    db, rdir = tmp_path / "c.duckdb", tmp_path / "run"
    res = run("catalog", "migrate", "--db", str(db))
    assert res.exit_code == 0 and "schema version 2" in res.output
    write_part(rdir, "calibrations", [CalibrationRecord("a", "r9", "failed", reason="x")], "p")
    (rdir / "run.json").write_text(json.dumps({"run_id": "r9"}))
    res = run("catalog", "ingest", str(rdir), "--db", str(db))
    assert res.exit_code == 0 and "run r9 ingested: calibrations 1" in res.output
    res = run("catalog", "ingest", str(rdir), "--db", str(db))
    assert res.exit_code == 0 and "already ingested" in res.output
    (rdir / "run.json").write_text("{}")
    assert run("catalog", "ingest", str(rdir), "--db", str(db)).exit_code == 2
    assert ingest_run(db, rdir, {"run_id": "r9"}).skipped


@pytest.mark.parametrize("bad", ["[bold]x", "a/b"])
def test_ids_are_printed_literally(tmp_path: Path, bad: str) -> None:
    path = tmp_path / "c.parquet"
    rows = [good(0), {**good(1), "camera_id": bad}]
    pq.write_table(pa.Table.from_pylist(rows, schema=LOOSE_SCHEMA), path)
    res = run("catalog", "validate", str(path))
    assert res.exit_code == 1 and bad in res.output
