"""`planetcal run`, `serve` and the ingest given input they cannot use answer in one
`error:` line, before Prefect or Dask start, and leave nothing behind (issue 29, items 6
and 9)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from planetcal.catalog.cameras import write_cameras
from planetcal.catalog.db import IngestError, ingest_run, open_catalog
from planetcal.catalog.parts import write_part
from planetcal.catalog.run_state import run_lock
from planetcal.flows.cli import app
from planetcal.tasks.record import CalibrationRecord

REPO = Path(__file__).resolve().parents[2]
CLI = "import sys; from planetcal.flows.cli import main; sys.argv[0] = 'planetcal'; main()"


def one_error_line(output: str) -> str:
    """The output's one `error:` line; the rest may only be planetcal's own log lines (no
    traceback, no Prefect or Dask lines)."""
    lines = [ln for ln in output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1, output
    others = [ln for ln in lines if ln not in errors]
    assert all(" planetcal." in ln for ln in others), output
    assert "Traceback" not in output
    return errors[0]


def invoke(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args), env={"COLUMNS": "400"})
    return res.exit_code, res.output


@pytest.fixture
def catalog(tmp_path: Path) -> Path:
    rows = [{"camera_id": "cam0", "lat": 40.0, "lon": -80.0, "image_uri": "cam0.jpg"}]
    return Path(write_cameras(rows, tmp_path / "cams.parquet"))


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])  # closed again when the block ends


def test_run_on_a_csv_catalog_is_one_line(tmp_path: Path) -> None:
    csv = tmp_path / "cams.csv"
    csv.write_text("camera_id,lat,lon,image_uri\ncam0,40,-80,cam0.jpg\n")
    code, out = invoke("run", "--catalog", str(csv), "--db", str(tmp_path / "c.duckdb"),
                       "--store", str(tmp_path / "store"))  # fmt: skip
    assert code == 2
    assert "cams.csv" in one_error_line(out)
    assert not (tmp_path / "store" / "runs").exists()


def test_dask_address_to_a_closed_port_is_one_line_and_leaves_no_run(
    tmp_path: Path, catalog: Path
) -> None:
    address = f"tcp://127.0.0.1:{closed_port()}"
    t0 = time.monotonic()
    code, out = invoke("run", "--catalog", str(catalog), "--db", str(tmp_path / "c.duckdb"),
                       "--store", str(tmp_path / "store"), "--dask-address", address)  # fmt: skip
    assert code == 2 and time.monotonic() - t0 < 30
    line = one_error_line(out)
    assert "cannot reach the Dask scheduler" in line and address in line
    # No run was started, so none is left marked running.
    assert not list((tmp_path / "store").glob("runs/*/state.json"))


@pytest.mark.parametrize("option", ["--store", "--out"])
def test_store_that_is_a_file_is_one_line(tmp_path: Path, catalog: Path, option: str) -> None:
    f = tmp_path / "a-file"
    f.write_text("not a folder\n")
    code, out = invoke("run", "--catalog", str(catalog), "--db", str(tmp_path / "c.duckdb"),
                       option, str(f))  # fmt: skip
    assert code == 2
    assert "is a file" in one_error_line(out).replace(str(f), "F")
    assert f.read_text() == "not a folder\n"


def test_db_that_is_not_duckdb_is_one_line(tmp_path: Path, catalog: Path) -> None:
    db = tmp_path / "c.duckdb"
    db.write_text("hello\n")
    code, out = invoke("run", "--catalog", str(catalog), "--db", str(db),
                       "--store", str(tmp_path / "store"))  # fmt: skip
    assert code == 2 and "not a DuckDB database" in one_error_line(out)
    assert db.read_text() == "hello\n"


def test_a_second_run_into_a_held_db_refuses_in_one_line(tmp_path: Path, catalog: Path) -> None:
    """Another process holds the run lock: `planetcal run` refuses at once, naming since when,
    and the catalog is untouched."""
    db = tmp_path / "c.duckdb"
    open_catalog(db).close()
    before = db.read_bytes()
    args = ["run", "--catalog", str(catalog), "--db", str(db), "--store", str(tmp_path / "s")]
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "400"}
    env.pop("PREFECT_API_URL", None)
    with run_lock(db, "run-held-by-the-test"):
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-c", CLI, *args], capture_output=True,
                              text=True, env=env, timeout=120)  # fmt: skip
        took = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr
    line = one_error_line(proc.stdout + proc.stderr)
    assert "another run holds" in line and "since" in line and "run-held-by-the-test" in line
    assert took < 60
    assert db.read_bytes() == before


def test_serve_without_a_prefect_server_refuses(
    tmp_path: Path, catalog: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: None}):
        code, out = invoke("serve", "--catalog", str(catalog), "--db", str(tmp_path / "c.duckdb"))
    assert code == 2 and "PREFECT_API_URL" in one_error_line(out)


def test_serve_validates_the_catalog_first(tmp_path: Path) -> None:
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: "http://127.0.0.1:9/api"}):
        code, out = invoke("serve", "--catalog", str(tmp_path / "missing.parquet"),
                           "--db", str(tmp_path / "c.duckdb"))  # fmt: skip
    assert code == 2 and "does not exist" in one_error_line(out)


class _DiskFullConnection:
    """A DuckDB connection whose COMMIT fails the way a full disk makes it fail: DuckDB
    has already ended the transaction, so a ROLLBACK after it raises "no transaction".
    (A real full file system needs a mount this test cannot make.)"""

    def __init__(self, con: duckdb.DuckDBPyConnection) -> None:
        self._con = con

    def execute(self, sql: str, *args: object) -> object:
        if sql == "COMMIT":
            self._con.execute("ROLLBACK")
            raise duckdb.IOException(
                'Could not write file "catalog.duckdb.wal": No space left on device'
            )
        return self._con.execute(sql, *args)

    def __getattr__(self, name: str) -> object:
        return getattr(self._con, name)


def test_disk_full_during_ingest_names_the_cause(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import planetcal.catalog.db as dbmod

    db = tmp_path / "catalog.duckdb"
    open_catalog(db).close()
    run = tmp_path / "run-full"
    recs = [CalibrationRecord(camera_id=f"c{i}", run_id="run-full", status="failed",
                              reason="x") for i in range(3)]  # fmt: skip
    write_part(run, "calibrations", recs, "site0")
    real_open = dbmod.open_catalog
    monkeypatch.setattr(dbmod, "open_catalog", lambda *a, **k: _DiskFullConnection(
        real_open(*a, **k)))  # fmt: skip
    with pytest.raises(IngestError) as err:
        ingest_run(db, run, {"run_id": "run-full", "status": "finished"})
    msg = str(err.value)
    assert "No space left on device" in msg and "nothing written" in msg
    assert "no transaction" not in msg and "\n" not in msg
    monkeypatch.undo()
    con = duckdb.connect(str(db), read_only=True)
    try:
        assert con.execute("SELECT count(*) FROM calibrations").fetchall() == [(0,)]
        assert con.execute("SELECT count(*) FROM runs").fetchall() == [(0,)]
    finally:
        con.close()
