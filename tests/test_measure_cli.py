"""``planetcal measure`` on catalogs and record files: positions, distances with their
uncertainty, and the one-line errors."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
import typer
from ground_fixtures import make_catalog, make_record
from typer.testing import CliRunner

from planetcal.flows import cli_measure
from planetcal.tasks.camera import CameraIntrinsics

PINHOLE = CameraIntrinsics(960, 540, 500.0, 500.0, 480.0, 270.0)


def cli() -> typer.Typer:
    app = typer.Typer()
    app.callback()(lambda: None)
    cli_measure.register(app)
    return app


def down(camera_id: str, status: str = "accepted", **kw):
    return make_record(camera_id, status=status, cam=PINHOLE, heading_deg=0.0, tilt_deg=90.0,
                       roll_deg=0.0, centre_enu=(0.0, 0.0, 10.0), **kw)  # fmt: skip


@pytest.fixture
def db(tmp_path: Path) -> Path:
    recs = [down("cam0"), down("cam1", "rejected"), make_record("lvl", cam=PINHOLE, tilt_deg=10.0),
            make_record("bad", status="failed", reason="frame: cannot read", fx=None)]  # fmt: skip
    return make_catalog(tmp_path, recs, with_site=False)[0]


def measure(*args: str):
    return CliRunner().invoke(cli(), ["measure", *args])


def test_positions_and_distance_with_uncertainty(db):
    res = measure("--camera", "cam0", "--db", str(db), "--pixels", "480,270 580,270 580,370",
                  "--format", "json")  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    pts = doc["points"]
    assert [p["point"] for p in pts] == [1, 2, 3]
    assert pts[0]["east_m"] == pytest.approx(0.0, abs=1e-3)
    assert pts[1]["east_m"] == pytest.approx(2.0, abs=1e-3)
    assert pts[0]["lat"] == pytest.approx(40.4433, abs=1e-6)
    assert pts[0]["distance_from_previous_m"] is None
    assert pts[1]["distance_from_previous_m"] == pytest.approx(2.0, abs=1e-3)
    # focal sigma 2 px of 500, position sigma 5 cm of 10 m: about 2 * 0.0064 m.
    assert 0.008 < pts[1]["sigma_m"] < 0.02
    assert doc["total_distance_m"] == pytest.approx(4.0, abs=2e-3)
    table = measure("--camera", "cam0", "--db", str(db), "--pixels", "480,270 580,270 580,370")
    assert table.exit_code == 0 and "total along the points: 4.000 m" in table.output
    rows = list(
        csv.DictReader(
            io.StringIO(
                measure(
                    "--camera", "cam0", "--db", str(db), "--pixels", "480,270;580,270", "-f", "csv"
                ).stdout
            )
        )
    )
    assert float(rows[1]["distance_from_previous_m"]) == pytest.approx(2.0, abs=1e-3)


def test_rejected_camera_says_why_and_force_measures(db):
    res = measure("--camera", "cam1", "--db", str(db), "--pixels", "480,270 580,270")
    assert res.exit_code == 1
    assert "rejected (inliers: 12 < 40)" in res.output and "--force" in res.output
    res = measure("--camera", "cam1", "--db", str(db), "--pixels", "480,270 580,270",
                  "--force", "-f", "json")  # fmt: skip
    assert res.exit_code == 0
    assert json.loads(res.stdout)["points"][1]["distance_from_previous_m"] == pytest.approx(
        2.0, abs=1e-3
    )
    res = measure("--camera", "bad", "--db", str(db), "--pixels", "1,1")
    assert res.exit_code == 1 and "failed (frame: cannot read)" in res.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--camera", "nope", "--pixels", "1,1"], "'nope' has no calibration"),
        (["--camera", "cam0", "--pixels", "1,1 2"], "'2' is not a pixel"),
        (["--camera", "cam0", "--pixels", "1000,10"], "outside the 960x540 frame"),
        (["--camera", "lvl", "--pixels", "480,400 480,20"], "(480, 20) at or above the horizon"),
    ],
)
def test_bad_input_is_one_error_line(db, args, message):
    res = measure("--db", str(db), *args)
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output


def test_record_file_from_calibrate(tmp_path):
    from planetcal.tasks.pipeline.calibrate import write_record

    path = write_record(down("camF"), tmp_path)
    res = measure("--record", str(path), "--pixels", "480,270 480,370", "-f", "json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["total_distance_m"] == pytest.approx(2.0, abs=1e-3)
    res = measure("--record", str(path), "--camera", "other", "--pixels", "1,1")
    assert res.exit_code == 2 and "is camera 'camF'" in res.output
    res = measure("--pixels", "1,1")
    assert res.exit_code == 2 and "exactly one of --db" in res.output


@pytest.mark.parametrize("command", ["measure", "export"])
def test_commands_are_on_the_planetcal_cli(command):
    from planetcal.flows.cli import app

    res = CliRunner().invoke(app, [command, "--help"])
    assert res.exit_code == 0 and "--db" in res.output
