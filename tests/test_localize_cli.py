"""The calibrate and evaluate commands: help, bad usage, evaluation of a records folder."""

from __future__ import annotations

import json

import numpy as np
import typer
from typer.testing import CliRunner

from planetcal.flows.cli_calibrate import register
from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.localization.result import LocalizationResult
from planetcal.tasks.pipeline.calibrate import build_record, write_record
from planetcal.tasks.record import quat_wxyz_from_matrix


def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        pass

    register(app)
    return app


def test_help_and_bad_usage(tmp_path):
    runner = CliRunner()
    app = _app()
    for cmd in ("calibrate", "evaluate"):
        r = runner.invoke(app, [cmd, "--help"])
        assert r.exit_code == 0 and "--out" in r.output
    r = runner.invoke(
        app,
        [
            "evaluate",
            "--ground-truth",
            str(tmp_path / "gt.json"),
            "--out",
            str(tmp_path / "e.json"),
        ],
    )
    assert r.exit_code == 2  # neither --db nor --records
    r = runner.invoke(app, ["calibrate", "--image", str(tmp_path / "none.jpg"), "--lat", "1", "--lon", "2",
                            "--provider", "local", "--imagery", str(tmp_path),
                            "--out", str(tmp_path / "o")])  # fmt: skip
    assert r.exit_code == 2 and "does not exist" in r.output


def test_evaluate_records_folder(tmp_path):
    frame = EnuFrame(52.52, 13.40, 34.0)
    cam = CameraIntrinsics(960, 540, 500.0, 500.0, 480.0, 270.0)
    R = world_from_cam_rotation(0.0, 90.0, 0.0).T
    t = -R @ np.array([0.0, 0.0, 10.0])
    R_e, t_e = frame.cam_from_ecef(R, t)
    gt = {"cameras": [{
        "camera_id": "c0", "site_id": "s0", "intrinsics": cam.to_dict(),
        "cam_from_ecef": {"qvec_wxyz": quat_wxyz_from_matrix(R_e), "t": t_e.tolist()},
        "marker_pairs": [{"a_px": [480, 270], "b_px": [580, 270], "distance_m": 2.0}],
    }]}  # fmt: skip
    (tmp_path / "gt.json").write_text(json.dumps(gt))

    class Site:
        plane = (np.array([0.0, 0.0, 1.0]), 0.0)

    Site.frame = frame  # type: ignore[attr-defined]
    res = LocalizationResult(ok=True, width=960, height=540, intrinsics=cam.with_(fx=510.0),
                             R_cam_from_enu=R, t_cam_from_enu=t)  # fmt: skip
    write_record(build_record("c0", "r1", res, Site(), "accepted", []), tmp_path / "recs")
    r = CliRunner().invoke(_app(), ["evaluate", "--ground-truth", str(tmp_path / "gt.json"),
                                    "--records", str(tmp_path / "recs"), "--out", str(tmp_path / "e.json")])  # fmt: skip
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "e.json").read_text())["summary"]
    assert abs(s["intrinsics_mean_pct_error"]["fx"] - 2.0) < 1e-9
    assert s["num_accepted"] == 1
    assert "| run |" in (tmp_path / "e.md").read_text()


def test_evaluate_from_the_duckdb_catalog(tmp_path):
    from planetcal.catalog.db import ingest_run
    from planetcal.catalog.parts import write_part
    from planetcal.tasks.evaluate.metrics import records_from_db

    frame = EnuFrame(52.52, 13.40, 34.0)
    cam = CameraIntrinsics(960, 540, 500.0, 500.0, 480.0, 270.0)
    R = world_from_cam_rotation(0.0, 90.0, 0.0).T
    t = -R @ np.array([0.0, 0.0, 10.0])

    class Site:
        plane = (np.array([0.0, 0.0, 1.0]), 0.0)

    Site.frame = frame  # type: ignore[attr-defined]
    res = LocalizationResult(ok=True, width=960, height=540, intrinsics=cam.with_(fx=505.0),
                             R_cam_from_enu=R, t_cam_from_enu=t)  # fmt: skip
    rec = build_record("c0", "r1", res, Site(), "accepted", [])
    run_dir = tmp_path / "run"
    write_part(run_dir, "calibrations", [rec], "part-0")
    db = tmp_path / "cat.duckdb"
    ingest_run(db, run_dir, {"run_id": "r1"})
    back = records_from_db(db, "r1")
    assert (
        len(back) == 1
        and back[0].fx == 505.0
        and back[0].ground_homography == rec.ground_homography
    )
    assert [r.camera_id for r in records_from_db(db)] == ["c0"]  # latest_calibrations view
    assert records_from_db(db, "other") == []
