"""``planetcal traffic run``: cameras of a catalog measured per camera, a camera without an
accepted calibration skipped with that reason, a camera whose video fails isolated, the
crossings and per-period counts ingested all-or-nothing and queryable with SQL, and a
resumed run that does not measure a camera twice."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from ground_fixtures import make_record
from traffic_fixtures import two_lane_scene, write_clip
from typer.testing import CliRunner

from planetcal.catalog.cameras import CameraRow, write_cameras
from planetcal.catalog.db import ingest_run, query
from planetcal.catalog.parts import write_part
from planetcal.flows.cli import app
from planetcal.tasks.traffic.catalog import count_rows
from planetcal.tasks.traffic.traps import Crossing

CAL_RUN = "run-20261201T000000Z-abc123"


@pytest.fixture(scope="module")
def harness() -> Iterator[None]:
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield


def _setup(tmp: Path) -> tuple[Path, Path]:
    """A camera catalog of three cameras and a results catalog in which cam0 and cam1 are
    calibrated (cam1's video is missing) and cam2 is not."""
    rec = make_record("cam0", run_id=CAL_RUN, roll_deg=0.0)
    video = write_clip(rec, tmp / "clip", two_lane_scene(rec), seconds=6.0, as_video=True)
    rows = [
        CameraRow("cam0", 40.4433, -79.9436, str(video)),
        CameraRow("cam1", 40.4434, -79.9436, str(tmp / "missing.avi")),
        CameraRow("cam2", 40.4435, -79.9436, str(video)),
    ]
    catalog = tmp / "cameras.parquet"
    write_cameras(rows, catalog)
    db = tmp / "catalog.duckdb"
    run_dir = tmp / "cal" / CAL_RUN
    write_part(run_dir, "calibrations", [rec, make_record("cam1", run_id=CAL_RUN)], "s0")
    ingest_run(db, run_dir, {"run_id": CAL_RUN, "status": "finished",
                             "started_at": "2026-12-01T00:00:00+00:00"})  # fmt: skip
    return catalog, db


def test_count_rows_per_trap_direction_and_period() -> None:
    from datetime import UTC, datetime

    start = datetime(2026, 12, 1, tzinfo=UTC)
    cs = [Crossing("a", 1, t, v, None, d, 0.0, 1.0)
          for t, v, d in ((1.0, 10.0, 1), (2.0, 14.0, 1), (61.0, 8.0, -1))]  # fmt: skip
    rows = count_rows("r", "cam", cs, start, 60.0, 90.0, ["a", "b"])
    assert len(rows) == 2 * 2 * 2  # traps a, b x directions x two periods
    first = next(r for r in rows if r["trap_id"] == "a" and r["direction"] == 1
                 and r["period_start"] == start)  # fmt: skip
    assert first["n_crossings"] == 2 and first["mean_speed_mps"] == 12.0
    late = [r for r in rows if r["trap_id"] == "a" and r["direction"] == -1 and r["n_crossings"]]
    assert len(late) == 1 and (late[0]["period_start"] - start).total_seconds() == 60.0
    assert all(r["n_crossings"] == 0 and r["median_speed_mps"] is None
               for r in rows if r["trap_id"] == "b")  # fmt: skip
    with pytest.raises(ValueError, match="period"):
        count_rows("r", "cam", cs, start, 0.0, 90.0)


def test_traffic_run_measures_skips_isolates_and_ingests(tmp_path: Path, harness: None) -> None:
    from prefect.task_runners import ThreadPoolTaskRunner

    from planetcal.flows.traffic import traffic

    catalog, db = _setup(tmp_path)
    flow = traffic.with_options(task_runner=ThreadPoolTaskRunner(max_workers=2))
    summary = flow(str(catalog), str(db), duration_s=6.0, runs_dir=str(tmp_path / "runs"),
                   period_s=3.0)  # fmt: skip
    by_cam = {c["camera_id"]: c for c in summary["cameras"]}
    assert by_cam["cam0"]["status"] == "measured" and by_cam["cam0"]["crossings"] == 4
    assert by_cam["cam1"]["status"] == "failed" and "does not exist" in by_cam["cam1"]["reason"]
    assert by_cam["cam2"] == {**by_cam["cam2"], "status": "skipped",
                              "reason": "no accepted calibration"}  # fmt: skip
    rows = query(db, "SELECT camera_id, trap_id, speed_mps, calibration_run_id "
                     "FROM traffic_crossings ORDER BY t").to_pylist()  # fmt: skip
    assert len(rows) == 4 and {r["camera_id"] for r in rows} == {"cam0"}
    assert all(5.0 < r["speed_mps"] < 20.0 and r["calibration_run_id"] == CAL_RUN for r in rows)
    counts = query(db, "SELECT sum(n_crossings) AS n, count(*) AS k FROM traffic_counts "
                       "WHERE camera_id = 'cam0'").to_pylist()[0]  # fmt: skip
    assert counts["n"] == 4 and counts["k"] == 1 * 2 * 2  # one trap, 2 directions, 2 periods
    # The SQL CLI reads the same rows.
    res = CliRunner().invoke(app, ["query", "SELECT count(*) AS n FROM traffic_crossings",
                                   "--db", str(db), "--format", "json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)[0]["n"] == 4
    # Resuming the run: cam0 is done and not measured again; the ingest is unchanged.
    run_dir = Path(summary["run_dir"])
    done = run_dir / "cameras" / "cam0" / "done.json"
    stamp = done.stat().st_mtime_ns
    again = flow(str(catalog), str(db), duration_s=6.0, runs_dir=str(tmp_path / "runs"),
                 period_s=3.0, resume_run_id=summary["run_id"])  # fmt: skip
    assert done.stat().st_mtime_ns == stamp
    assert {c["camera_id"]: c["status"] for c in again["cameras"]}["cam0"] == "measured"
    assert query(db, "SELECT count(*) AS n FROM traffic_crossings").to_pylist()[0]["n"] == 4


def test_traffic_run_cli_errors_are_one_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["traffic", "run", "--catalog", str(tmp_path / "no.parquet"),
                                   "--db", str(tmp_path / "no.duckdb")])  # fmt: skip
    assert res.exit_code == 2 and "error:" in res.output and "does not exist" in res.output
