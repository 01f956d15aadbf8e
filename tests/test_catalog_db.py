"""The DuckDB results catalog: migrations, parts, atomic idempotent ingest, read-only query."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import duckdb
import pyarrow.parquet as pq
import pytest

from planetcal.catalog.cameras import CameraRow
from planetcal.catalog.db import (
    MIGRATIONS,
    SCHEMA_VERSION,
    CatalogDBError,
    IngestError,
    QueryRefused,
    SchemaOutdatedError,
    SchemaTooNewError,
    import_cameras,
    ingest_run,
    list_parts,
    migrate,
    open_catalog,
    query,
    schema_version,
)
from planetcal.catalog.example import example_cameras
from planetcal.catalog.parts import PART_SCHEMAS, imagery_row, remove_part, write_part
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.record import RECORD_FIELDS, CalibrationRecord

REPO = Path(__file__).resolve().parents[1]
TABLES = ("schema_version", "cameras", "runs", "calibrations", "metrics", "imagery")
T0 = datetime(2026, 12, 1, 12, 0, tzinfo=UTC)


def snapshot(db: Path) -> dict[str, list[str]]:
    """Every table's rows, order-independent, for "nothing changed" checks."""
    con = duckdb.connect(str(db), read_only=True)
    try:
        out = {}
        for t in TABLES:
            names = {r[0] for r in con.execute("SHOW TABLES").fetchall()}
            if t in names:
                out[t] = sorted(repr(r) for r in con.execute(f"SELECT * FROM {t}").fetchall())
        return out
    finally:
        con.close()


def record(cam: str, run: str, status: str = "accepted", **kw: Any) -> CalibrationRecord:
    base: dict[str, Any] = dict(
        fx=1000.0,
        fy=1001.0,
        cx=480.0,
        cy=270.0,
        k1=-0.1,
        ground_homography=[float(i) for i in range(9)],
        imagery_ids=["p1", "p2"],
        imagery_dates=["2024-05-01"],
        created_at=T0.isoformat(),
        config_hash="abc",
    )
    base.update(kw)
    return CalibrationRecord(camera_id=cam, run_id=run, status=status, **base)  # type: ignore[arg-type]


def make_run(run_dir: Path, run: str, n: int, prefix: str = "cam", split: int = 2) -> None:
    recs = [
        record(f"{prefix}-{i}", run, "accepted" if i % 3 else "rejected", reason="")
        for i in range(n)
    ]
    for k in range(split):
        write_part(run_dir, "calibrations", recs[k::split], f"site{k}")
    write_part(
        run_dir,
        "metrics",
        [{"run_id": run, "camera_id": r.camera_id, "name": "inliers", "value": 50.0} for r in recs],
        "site0",
    )
    img = ImageryRecord("synthetic", "p1", 40.0, -79.9, 270.0, captured_at=T0)
    write_part(run_dir, "imagery", [imagery_row(img, run, "s0", recs[0].camera_id)], "site0")


def test_calibrations_columns_are_the_record_fields(tmp_path: Path) -> None:
    con = open_catalog(tmp_path / "c.duckdb")
    try:
        cols = con.execute("DESCRIBE calibrations").fetchall()
        assert tuple(c[0] for c in cols) == RECORD_FIELDS
        types = {c[0]: c[1] for c in cols}
        assert types["ground_homography"] == "DOUBLE[]"
        assert types["imagery_ids"] == types["imagery_dates"] == "VARCHAR[]"
        assert types["width"] == "INTEGER" and types["fx"] == "DOUBLE"
        names = {r[0] for r in con.execute("SHOW TABLES").fetchall()}
        assert names >= set(TABLES) | {"latest_calibrations"}
        assert schema_version(con) == SCHEMA_VERSION == len(MIGRATIONS) >= 2
    finally:
        con.close()
    assert tuple(PART_SCHEMAS["calibrations"].names) == RECORD_FIELDS


_DUCKDB_OF_ARROW = {
    "int32": "INTEGER",
    "double": "DOUBLE",
    "string": "VARCHAR",
    "timestamp[us, tz=UTC]": "TIMESTAMP WITH TIME ZONE",
    "list<item: double>": "DOUBLE[]",
    "list<item: string>": "VARCHAR[]",
}


def test_part_schemas_match_the_tables(tmp_path: Path) -> None:
    con = open_catalog(tmp_path / "c.duckdb")
    try:
        for table, schema in PART_SCHEMAS.items():
            cols = con.execute(f"DESCRIBE {table}").fetchall()
            assert [c[0] for c in cols] == schema.names, table
            for f, c in zip(schema, cols, strict=True):
                assert _DUCKDB_OF_ARROW[str(f.type)] == c[1], (table, f.name)
    finally:
        con.close()


def _sample(name: str, i: int) -> Any:
    """A distinct non-NULL value of the right type for record field ``name``."""
    kind = str(PART_SCHEMAS["calibrations"].field(name).type)
    if kind == "list<item: double>":
        return [0.5 + i] * 9
    if kind == "list<item: string>":
        return [f"img-{i}", "img-b"]
    if kind == "int32":
        return 7 + i
    if kind == "double":
        return 1.25 + i
    return f"v{i}"


def test_every_record_field_round_trips(tmp_path: Path) -> None:
    db, run = tmp_path / "c.duckdb", tmp_path / "run"
    row = {name: _sample(name, i) for i, name in enumerate(RECORD_FIELDS)}
    row.update(status="accepted", created_at=T0.isoformat())
    full = CalibrationRecord.from_row(row)
    write_part(run, "calibrations", [full], "one")
    ingest_run(db, run, {"run_id": full.run_id})
    back = query(db, "SELECT * FROM calibrations").to_pylist()[0]
    assert back.pop("created_at") == T0
    expected = full.to_row()
    del expected["created_at"]
    assert back == expected


def test_v1_database_is_migrated_on_open(tmp_path: Path) -> None:
    db = tmp_path / "old.duckdb"
    con = duckdb.connect(str(db))
    assert migrate(con, target=1) == 1
    con.execute("INSERT INTO runs (run_id, status) VALUES ('r-old', 'done')")
    con.execute(
        "INSERT INTO calibrations (camera_id, run_id, status, fx, created_at) "
        "VALUES ('a', 'r-old', 'accepted', 900.0, TIMESTAMPTZ '2025-01-01 00:00:00+00')"
    )
    assert "imagery" not in {r[0] for r in con.execute("SHOW TABLES").fetchall()}
    con.close()
    with pytest.raises(SchemaOutdatedError, match="planetcal catalog migrate"):
        open_catalog(db, read_only=True)

    con = open_catalog(db)
    try:
        assert schema_version(con) == SCHEMA_VERSION
        versions = con.execute("SELECT version, name FROM schema_version ORDER BY 1").fetchall()
        assert [v for v, _ in versions] == list(range(1, SCHEMA_VERSION + 1))
        run_cols = [c[0] for c in con.execute("DESCRIBE runs").fetchall()]
        assert "parts_sha256" in run_cols and "ingested_at" in run_cols
        assert con.execute("SELECT count(*) FROM imagery").fetchall() == [(0,)]
        latest = con.execute("SELECT camera_id, run_id, fx FROM latest_calibrations").fetchall()
        assert latest == [("a", "r-old", 900.0)]
    finally:
        con.close()
    # Migrated databases take ingests like new ones.
    make_run(tmp_path / "run", "r-new", 3)
    ingest_run(db, tmp_path / "run", {"run_id": "r-new"})
    assert query(db, "SELECT count(*) AS n FROM calibrations").column("n").to_pylist() == [4]


def test_newer_database_is_refused_and_left_alone(tmp_path: Path) -> None:
    db = tmp_path / "new.duckdb"
    open_catalog(db).close()
    con = duckdb.connect(str(db))
    con.execute("INSERT INTO schema_version VALUES (99, 'future', now())")
    con.close()
    before = snapshot(db)
    for read_only in (False, True):
        with pytest.raises(SchemaTooNewError, match=r"schema version 99.*upgrade planetcal"):
            open_catalog(db, read_only=read_only)
    with pytest.raises(SchemaTooNewError):
        query(db, "SELECT 1")
    with pytest.raises(SchemaTooNewError):
        import_cameras(db, example_cameras())
    assert snapshot(db) == before


def test_foreign_database_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "other.duckdb"
    con = duckdb.connect(str(db))
    con.execute("CREATE TABLE stuff (x INTEGER)")
    con.close()
    with pytest.raises(CatalogDBError, match="not a planetcal catalog"):
        open_catalog(db)
    with pytest.raises(CatalogDBError, match="does not exist"):
        open_catalog(tmp_path / "missing.duckdb", read_only=True)


def test_import_cameras_upserts(tmp_path: Path) -> None:
    db = tmp_path / "c.duckdb"
    rows = example_cameras()
    assert import_cameras(db, rows, catalog_uri=str(tmp_path / "ex.parquet")).inserted == 8
    moved = [CameraRow(**{**rows[0].to_row(), "providers": ("mapillary",), "lat": 41.0})]
    extra = [CameraRow("new.cam", 1.0, 2.0, "x.jpg")]
    res = import_cameras(db, moved + extra)
    assert (res.inserted, res.updated) == (1, 1)
    out = query(db, "SELECT * FROM cameras ORDER BY camera_id").to_pylist()
    assert len(out) == 9
    first = next(r for r in out if r["camera_id"] == rows[0].camera_id)
    assert first["lat"] == 41.0 and first["providers"] == ["mapillary"]
    tagged = next(r for r in out if r["camera_id"] == rows[1].camera_id)
    assert dict(tagged["tags"]) == rows[1].tags
    assert tagged["catalog_uri"] == str((tmp_path / "ex.parquet").resolve())


def test_write_part_is_checked_and_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = tmp_path / "run"
    with pytest.raises(ValueError, match="unknown part table"):
        write_part(run, "cameras", [], "x")
    with pytest.raises(ValueError, match="part name"):
        write_part(run, "metrics", [], "../escape")
    with pytest.raises(ValueError, match="unknown column.*vaule"):
        write_part(run, "metrics", [{"run_id": "r", "name": "n", "vaule": 1.0}], "p")
    with pytest.raises(ValueError, match="row 1: name missing"):
        write_part(run, "metrics", [{"run_id": "r", "name": "n"}, {"run_id": "r"}], "p")
    with pytest.raises(ValueError, match="status 'ok' is not one of"):
        write_part(run, "calibrations", [{"camera_id": "a", "run_id": "r", "status": "ok"}], "p")
    with pytest.raises(ValueError, match="ISO 8601"):
        write_part(run, "calibrations", [{"camera_id": "a", "run_id": "r", "status": "failed",
                                           "created_at": "yesterday"}], "p")  # fmt: skip
    # All-NULL columns keep their declared types.
    p = write_part(run, "calibrations", [CalibrationRecord("a", "r", "failed", reason="x")], "p")
    assert pq.read_schema(p) == PART_SCHEMAS["calibrations"]

    # A writer that dies half-way leaves neither a part nor a temp file.
    def boom(*a: Any, **k: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(pq, "write_table", boom)
    with pytest.raises(OSError, match="disk full"):
        write_part(run, "metrics", [{"run_id": "r", "name": "n", "value": 1.0}], "q")
    assert sorted(x.name for x in (run / "parts" / "metrics").iterdir()) == []
    assert list_parts(run)["calibrations"] == [p]


def test_ingest_is_complete_and_idempotent(tmp_path: Path) -> None:
    db, run = tmp_path / "c.duckdb", tmp_path / "run"
    make_run(run, "r1", 9)
    row = {"run_id": "r1", "status": "done", "started_at": T0.isoformat(), "config_json": {"a": 1}}
    first = ingest_run(db, run, row)
    assert not first.skipped
    assert {k: n for k, n in first.rows.items() if n} == {"calibrations": 9, "metrics": 9,
                                                          "imagery": 1}  # fmt: skip
    runs = query(db, "SELECT * FROM runs").to_pylist()
    assert len(runs) == 1
    r = runs[0]
    assert (r["n_cameras"], r["n_accepted"], r["n_rejected"], r["n_failed"]) == (9, 6, 3, 0)
    assert r["config_json"] == '{"a": 1}' and r["started_at"] == T0
    cal = query(db, "SELECT * FROM calibrations WHERE camera_id = 'cam-1'").to_pylist()[0]
    assert cal["ground_homography"] == [float(i) for i in range(9)]
    assert cal["imagery_ids"] == ["p1", "p2"] and cal["created_at"] == T0
    img = query(db, "SELECT * FROM imagery").to_pylist()[0]
    assert (img["provider"], img["image_id"], img["camera_id"]) == ("synthetic", "p1", "cam-0")

    before = snapshot(db)
    again = ingest_run(db, run, row)
    assert again.skipped and again.fingerprint == first.fingerprint
    assert snapshot(db) == before  # not even ingested_at moved

    # A changed run (a site rewritten with no cameras) replaces the run's rows instead of
    # adding to them. (A part deleted by hand is refused: tests/reliability.)
    write_part(run, "calibrations", [], "site1")
    third = ingest_run(db, run, row)
    assert not third.skipped and third.rows["calibrations"] == 5
    n = query(db, "SELECT count(*) AS n FROM calibrations WHERE run_id = 'r1'")
    assert n.column("n").to_pylist() == [5]
    assert query(db, "SELECT n_cameras FROM runs").column("n_cameras").to_pylist() == [5]


def test_ingest_reads_run_json_and_checks_parts(tmp_path: Path) -> None:
    db, run = tmp_path / "c.duckdb", tmp_path / "run"
    make_run(run, "r1", 4)
    with pytest.raises(IngestError, match="run.json does not exist"):
        ingest_run(db, run)
    (run / "run.json").write_text('{"run_id": "r1", "finished_at": "2026-12-01T13:00:00Z"}')
    assert ingest_run(db, run).rows["calibrations"] == 4
    before = snapshot(db)

    # A bad part anywhere in a run lands none of the run.
    run2 = tmp_path / "run2"
    make_run(run2, "r2", 4)
    write_part(run2, "metrics", [{"run_id": "r1", "name": "stray", "value": 0.0}], "zz")
    with pytest.raises(IngestError, match="other run"):
        ingest_run(db, run2, {"run_id": "r2"})
    remove_part(run2, "metrics", "zz")
    write_part(run2, "calibrations", [record("cam-0", "r2")], "dup")
    with pytest.raises(IngestError, match="calibrated twice.*cam-0"):
        ingest_run(db, run2, {"run_id": "r2"})
    with pytest.raises(IngestError, match="unknown key"):
        ingest_run(db, run2, {"run_id": "r2", "colour": "red"})
    (run2 / "parts" / "bogus").mkdir()
    with pytest.raises(IngestError, match="not a part table"):
        ingest_run(db, run2, {"run_id": "r2"})
    assert snapshot(db) == before


def test_latest_calibrations_view(tmp_path: Path) -> None:
    db = tmp_path / "c.duckdb"
    plan = [  # run, created offset (h), status per camera
        ("r1", 0, {"a": "accepted", "b": "failed", "c": "accepted"}),
        ("r2", 1, {"a": "accepted", "b": "failed", "c": "rejected"}),
        ("r3", 2, {"a": "rejected", "b": "failed"}),
    ]
    for run, hours, statuses in plan:
        when = (T0 + timedelta(hours=hours)).isoformat()
        recs = [
            record(cam, run, s, created_at=when, fx=1000.0 + hours) for cam, s in statuses.items()
        ]
        write_part(tmp_path / run, "calibrations", recs, "all")
        ingest_run(db, tmp_path / run, {"run_id": run, "started_at": when})
    latest = query(db, "SELECT camera_id, run_id, fx FROM latest_calibrations ORDER BY camera_id")
    assert latest.to_pylist() == [
        {"camera_id": "a", "run_id": "r2", "fx": 1001.0},
        {"camera_id": "c", "run_id": "r1", "fx": 1000.0},
    ]


def test_query_is_read_only(tmp_path: Path) -> None:
    db = tmp_path / "c.duckdb"
    import_cameras(db, example_cameras())
    before = snapshot(db)
    for sql in (
        "DELETE FROM cameras",
        "UPDATE cameras SET lat = 0",
        "DROP TABLE cameras",
        "INSERT INTO metrics VALUES ('r', NULL, 'x', 1)",
        f"COPY cameras TO '{tmp_path / 'x.csv'}'",
        f"ATTACH '{tmp_path / 'other.duckdb'}' AS o",
        "SELECT 1; DELETE FROM cameras",
        "SET threads = 1",
        "CREATE TABLE t AS SELECT 1",
    ):
        with pytest.raises(QueryRefused):
            query(db, sql)
    assert snapshot(db) == before
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "other.duckdb").exists()
    n = query(db, "SELECT count(*) AS n FROM cameras").column("n").to_pylist()
    assert n == [8]
    assert query(db, "WITH x AS (SELECT 2 AS v) SELECT v FROM x").column("v").to_pylist() == [2]
    assert query(db, "DESCRIBE cameras").num_rows >= 12
    with pytest.raises(CatalogDBError, match="query failed"):
        query(db, "SELECT * FROM no_such_table")


KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from planetcal.catalog.db import ingest_run

    db, run_dir, marker = sys.argv[1:4]

    def stall() -> None:
        # All rows are written but not committed: the parent kills us here.
        Path(marker).write_text("inside")
        time.sleep(120)

    ingest_run(db, run_dir, {"run_id": "r1", "status": "redo"}, before_commit=stall)
    """
)


def test_sigkill_mid_ingest_leaves_database_unchanged(tmp_path: Path) -> None:
    db, run = tmp_path / "c.duckdb", tmp_path / "run"
    import_cameras(db, example_cameras())
    make_run(run, "r1", 6)
    ingest_run(db, run, {"run_id": "r1", "status": "done"})
    before = snapshot(db)
    # The run is redone with many more cameras; its re-ingest dies inside the transaction
    # after deleting the old rows and inserting the new ones.
    for p in (run / "parts" / "calibrations").iterdir():
        p.unlink()
    make_run(run, "r1", 3000, prefix="redo", split=3)
    marker = tmp_path / "inside"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(db), str(run), str(marker)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert proc.poll() is None, f"ingest process exited early ({proc.returncode})"
            assert time.monotonic() < deadline, "ingest never reached the commit point"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert snapshot(db) == before
    # The database is healthy: the redo lands when ingested properly.
    done = ingest_run(db, run, {"run_id": "r1", "status": "redo"})
    assert done.rows["calibrations"] == 3000
    n = query(db, "SELECT count(*) AS n FROM calibrations WHERE camera_id LIKE 'redo-%'")
    assert n.column("n").to_pylist() == [3000]
