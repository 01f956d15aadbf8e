"""``planetcal query`` is SQL over the catalog and nothing else (issue 29, items 1 and 9):
every escape is refused with one line, and neither the database nor any other file is
touched."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from planetcal.catalog.db import CatalogDBError, QueryRefused, import_cameras, query
from planetcal.catalog.example import example_cameras
from planetcal.flows.cli import app


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "c.duckdb"
    import_cameras(path, example_cameras())
    return path


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def escapes(tmp: Path, db: Path) -> list[str]:
    return [
        f"EXPLAIN ANALYZE COPY (SELECT 'x' AS x) TO '{db}' (FORMAT csv)",
        f"EXPLAIN ANALYZE COPY (SELECT 'x' AS x) TO '{tmp / 'new.csv'}' (FORMAT csv)",
        f"EXPLAIN (ANALYZE) COPY cameras TO '{tmp / 'new.csv'}'",
        "/* a comment first */ EXPLAIN ANALYZE DELETE FROM cameras",
        "EXPLAIN DELETE FROM cameras",
        "SELECT * FROM read_csv('/etc/passwd')",
        "SELECT * FROM read_text('/etc/passwd')",
        "SELECT * FROM read_blob('/etc/hostname')",
        "SELECT * FROM glob('/root/*')",
        "SELECT * FROM read_csv('http://127.0.0.1:9/x.csv')",
        "SELECT * FROM read_parquet('https://127.0.0.1:9/x.parquet')",
        f"SELECT * FROM '{tmp / 'other.csv'}'",
        f"ATTACH '{tmp / 'other.duckdb'}' AS o",
        "ATTACH ':memory:' AS m",
        "INSTALL httpfs",
        "LOAD httpfs",
        "SET enable_external_access = true",
        "SET lock_configuration = false",
        "RESET lock_configuration",
        "PRAGMA version",
        "CALL pragma_version()",
        f"COPY cameras TO '{tmp / 'new.csv'}'",
        f"COPY cameras FROM '{tmp / 'other.csv'}'",
        "SELECT 1; DELETE FROM cameras",
        "SELECT 1; SELECT 2",
        "WITH x AS (DELETE FROM cameras RETURNING *) SELECT * FROM x",
        "WITH x AS MATERIALIZED (INSERT INTO metrics VALUES ('r', NULL, 'x', 1) RETURNING *) "
        "SELECT * FROM x",
        "SELECT * FROM (WITH y AS (UPDATE cameras SET lat = 0 RETURNING *) SELECT * FROM y)",
        "WITH x AS (SELECT 1) INSERT INTO metrics SELECT 'r', NULL, 'x', 1 FROM x",
        "CREATE TABLE t AS SELECT 1",
        "CHECKPOINT",
        "VACUUM",
        f"EXPORT DATABASE '{tmp / 'dump'}'",
        "DETACH c",
        "",
    ]


def test_every_escape_is_refused_and_nothing_changes(db: Path, tmp_path: Path) -> None:
    (tmp_path / "other.csv").write_text("a\n1\n")
    before = sha(db)
    files = sorted(tmp_path.rglob("*"))
    for sql in escapes(tmp_path, db):
        with pytest.raises(QueryRefused) as err:
            query(db, sql)
        assert "\n" not in str(err.value), (sql, str(err.value))
    assert sha(db) == before
    assert sorted(tmp_path.rglob("*")) == files


def test_the_cli_refuses_with_one_error_line(db: Path, tmp_path: Path) -> None:
    before = sha(db)
    sql = f"EXPLAIN ANALYZE COPY (SELECT 'x' AS x) TO '{db}' (FORMAT csv)"
    res = CliRunner().invoke(app, ["query", sql, "--db", str(db)], env={"COLUMNS": "400"})
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.output
    assert sha(db) == before


def test_plain_queries_still_work(db: Path) -> None:
    n = query(db, "SELECT count(*) AS n FROM latest_calibrations").column("n").to_pylist()
    assert n == [0]
    cams = query(db, "FROM cameras SELECT camera_id ORDER BY camera_id LIMIT 2").num_rows
    assert cams == 2
    assert query(db, "WITH x AS (SELECT 2 AS v) SELECT v FROM x").column("v").to_pylist() == [2]
    assert query(db, "EXPLAIN SELECT * FROM cameras").num_rows >= 1
    assert query(db, "EXPLAIN ANALYZE SELECT count(*) FROM cameras").num_rows >= 1
    assert query(db, "SHOW TABLES").num_rows >= 6
    assert query(db, "SUMMARIZE cameras").num_rows >= 10
    assert query(db, "SELECT * FROM query_table('cameras')").num_rows == 8


@pytest.mark.parametrize(
    "content", [b"hello,world\n", b"", b"x" * 5000], ids=["csv", "empty", "junk"]
)
def test_a_file_that_is_not_duckdb_gives_one_line_naming_it(tmp_path: Path, content: bytes) -> None:
    bogus = tmp_path / "notes.duckdb"
    bogus.write_bytes(content)
    with pytest.raises(CatalogDBError) as err:
        query(bogus, "SELECT 1")
    msg = str(err.value)
    assert str(bogus) in msg and "not a DuckDB database" in msg and "\n" not in msg
    assert bogus.read_bytes() == content
    res = CliRunner().invoke(
        app, ["query", "SELECT 1", "--db", str(tmp_path)], env={"COLUMNS": "400"}
    )
    assert res.exit_code == 2 and "is a folder" in res.output
