"""A run folder that lost a part is refused at ingest, and the catalog keeps what it had
(issue 29, item 7)."""

from __future__ import annotations

from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from planetcal.catalog.db import IngestError, ingest_run, query
from planetcal.catalog.parts import (
    manifest_entry_of,
    manifest_entry_path,
    read_manifest,
    write_part,
)
from planetcal.flows.cli import app
from planetcal.tasks.record import CalibrationRecord


def snapshot(db: Path) -> dict[str, list[str]]:
    con = duckdb.connect(str(db), read_only=True)
    try:
        return {
            t: sorted(repr(r) for r in con.execute(f"SELECT * FROM {t}").fetchall())
            for t in ("runs", "calibrations", "metrics", "imagery")
        }
    finally:
        con.close()


def make_run(run_dir: Path, run_id: str, sites: int = 4, per_site: int = 6) -> None:
    for s in range(sites):
        recs = [
            CalibrationRecord(camera_id=f"s{s}-c{i}", run_id=run_id, status="accepted", fx=1000.0)
            for i in range(per_site)
        ]
        write_part(run_dir, "calibrations", recs, f"site{s}")
        write_part(
            run_dir,
            "metrics",
            [{"run_id": run_id, "name": "site.n_images", "value": 8.0}],
            f"site{s}",
        )
    (run_dir / "run.json").write_text(f'{{"run_id": "{run_id}", "status": "finished"}}')


@pytest.fixture
def ingested(tmp_path: Path) -> tuple[Path, Path]:
    db, run = tmp_path / "c.duckdb", tmp_path / "run"
    make_run(run, "r1")
    assert ingest_run(db, run).rows["calibrations"] == 24
    return db, run


def test_manifest_lists_every_part(tmp_path: Path) -> None:
    make_run(tmp_path, "r1", sites=2)
    assert sorted(read_manifest(tmp_path)) == [
        ("calibrations", "site0.parquet"), ("calibrations", "site1.parquet"),
        ("metrics", "site0.parquet"), ("metrics", "site1.parquet"),
    ]  # fmt: skip
    assert read_manifest(tmp_path)[("calibrations", "site0.parquet")]["rows"] == 6
    part = tmp_path / "parts" / "metrics" / "site1.parquet"
    assert manifest_entry_of(part) == manifest_entry_path(tmp_path, "metrics", "site1")
    assert manifest_entry_of(tmp_path / "logs" / "site1.log") is None


def test_a_deleted_part_is_refused_and_rows_stay(ingested: tuple[Path, Path]) -> None:
    db, run = ingested
    before = snapshot(db)
    (run / "parts" / "calibrations" / "site2.parquet").unlink()
    with pytest.raises(IngestError, match=r"incomplete.*calibrations/site2\.parquet") as err:
        ingest_run(db, run)
    assert "\n" not in str(err.value)
    assert snapshot(db) == before
    n = query(db, "SELECT count(*) AS n FROM calibrations").column("n").to_pylist()
    assert n == [24]
    # The CLI says the same in one error line, exit 2.
    res = CliRunner().invoke(
        app, ["catalog", "ingest", str(run), "--db", str(db)], env={"COLUMNS": "400"}
    )
    assert res.exit_code == 2 and res.output.startswith("error:") and "incomplete" in res.output
    assert snapshot(db) == before


def test_a_wiped_parts_folder_is_refused(ingested: tuple[Path, Path]) -> None:
    db, run = ingested
    before = snapshot(db)
    import shutil

    shutil.rmtree(run / "parts")
    with pytest.raises(IngestError, match="holds no parts"):
        ingest_run(db, run)
    assert snapshot(db) == before


def test_a_part_changed_behind_its_writers_back_is_refused(ingested: tuple[Path, Path]) -> None:
    db, run = ingested
    before = snapshot(db)
    part = run / "parts" / "calibrations" / "site1.parquet"
    other = run / "parts" / "calibrations" / "site0.parquet"
    part.write_bytes(other.read_bytes())
    with pytest.raises(IngestError, match="differ from what their writer recorded"):
        ingest_run(db, run)
    assert snapshot(db) == before


def test_a_rewritten_site_is_ingested(ingested: tuple[Path, Path]) -> None:
    # A site re-run through write_part replaces its part and its manifest entry together.
    db, run = ingested
    write_part(
        run,
        "calibrations",
        [CalibrationRecord(camera_id="s1-c0", run_id="r1", status="failed")],
        "site1",
    )
    assert ingest_run(db, run).rows["calibrations"] == 19
    assert manifest_entry_path(run, "calibrations", "site1").is_file()


def test_a_run_folder_without_manifest_is_still_ingested(tmp_path: Path) -> None:
    # Run folders written before parts had manifests.
    db, run = tmp_path / "c.duckdb", tmp_path / "run"
    make_run(run, "r0", sites=2)
    import shutil

    shutil.rmtree(run / "parts" / ".manifest")
    assert ingest_run(db, run).rows["calibrations"] == 12
