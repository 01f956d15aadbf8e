"""The watch flow end to end (issue 32): two calibrated synthetic cameras, one moved
between two watch runs and one left in place under dusk lighting; the due list of
``run --due view-changed`` holds exactly the moved one."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest

from planetcal.tasks.simulate.view_sequence import CameraPanoramas, make_view, rotation_of


@pytest.fixture(scope="module")
def panoramas() -> list[CameraPanoramas]:
    from planetcal.tasks.simulate import preset_config
    from planetcal.tasks.simulate.view_sequence import camera_panoramas

    return camera_panoramas(preset_config("tiny", seed=0), 2, width=2048)


@pytest.fixture(scope="module")
def harness() -> Iterator[None]:
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield


def _write(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def _calibration(pans: CameraPanoramas, frame: Path, run_id: str) -> dict:
    from scipy.spatial.transform import Rotation

    from planetcal.tasks.config import file_sha256
    from planetcal.tasks.geo import EnuFrame

    cam = pans.camera
    frame_enu = EnuFrame(-1.2921, 36.8219, 1650.0)
    R_cam_from_enu = cam.R_world_from_cam.T
    R, t = frame_enu.cam_from_ecef(R_cam_from_enu, -R_cam_from_enu @ cam.centre)
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    i = cam.intrinsics
    return {
        "camera_id": cam.camera_id, "run_id": run_id, "status": "accepted",
        "width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
        "k1": i.k1, "k2": i.k2, "p1": i.p1, "p2": i.p2, "qw": w, "qx": x, "qy": y, "qz": z,
        "tx": t[0], "ty": t[1], "tz": t[2], "lat": -1.2921, "lon": 36.8219, "alt": 1650.0,
        "frame_sha256": file_sha256(frame),
        "created_at": (datetime.now(UTC) - timedelta(days=1)).isoformat(),
    }  # fmt: skip


def test_moved_camera_is_due_and_relit_one_is_not(
    tmp_path: Path, panoramas: list[CameraPanoramas], harness: None
) -> None:
    from prefect.task_runners import ThreadPoolTaskRunner

    from planetcal.catalog.cameras import CameraRow, read_cameras, write_cameras
    from planetcal.catalog.db import ingest_run, query
    from planetcal.catalog.parts import write_part
    from planetcal.flows.due import DuePolicy, load_history, select_due
    from planetcal.flows.watch import watch

    rng = np.random.default_rng(3)
    frames = {p.camera.camera_id: tmp_path / f"{p.camera.camera_id}.jpg" for p in panoramas}
    for p in panoramas:
        _write(frames[p.camera.camera_id], make_view(p, np.eye(3), 1.0, rng).image)
    rows = [CameraRow(cid, -1.2921, 36.8219, str(f)) for cid, f in frames.items()]
    write_cameras(rows, tmp_path / "cameras.parquet")
    db = tmp_path / "results.duckdb"
    cal = tmp_path / "cal-run"
    write_part(cal, "calibrations", [_calibration(p, frames[p.camera.camera_id], "cal-1")
                                     for p in panoramas], "all")  # fmt: skip
    ingest_run(db, cal, {"run_id": "cal-1", "status": "finished"})
    flow = watch.with_options(task_runner=ThreadPoolTaskRunner(max_workers=2))
    store = str(tmp_path / "store")

    first = flow(str(tmp_path / "cameras.parquet"), str(db), store)
    assert first["counts"] == {"unchanged": 2}

    moved, relit = panoramas
    _write(frames[moved.camera.camera_id], make_view(moved, rotation_of(1.0, 0.5), 1.0, rng).image)
    _write(frames[relit.camera.camera_id], make_view(relit, np.eye(3), 1.0, rng, "dusk").image)
    second = flow(str(tmp_path / "cameras.parquet"), str(db), store)
    assert second["moved"] == [moved.camera.camera_id]

    checks = query(db, "SELECT camera_id, outcome, rotation_deg, derived_heading_deg "
                   f"FROM view_checks WHERE run_id = '{second['run_id']}' ORDER BY 1")  # fmt: skip
    by_cam = {r["camera_id"]: r for r in checks.to_pylist()}
    assert by_cam[moved.camera.camera_id]["rotation_deg"] == pytest.approx(1.118, abs=0.02)
    assert by_cam[moved.camera.camera_id]["derived_heading_deg"] is not None
    assert by_cam[relit.camera.camera_id]["outcome"] == "unchanged"

    cat = read_cameras(str(tmp_path / "cameras.parquet"))
    due = select_due(cat, load_history(db), DuePolicy(only=("view-changed",)))
    assert [(r.camera_id, why.split(" (")[0]) for r, why in due] == [
        (moved.camera.camera_id, "view changed")
    ]
    # Without the filter the relit camera's new bytes are not "frame changed" either: its
    # latest check saw the same view in exactly these bytes.
    everything = select_due(cat, load_history(db), DuePolicy())
    assert [r.camera_id for r, _ in everything] == [moved.camera.camera_id]


def test_dry_run_plans_the_calibrated_cameras(
    tmp_path: Path, panoramas: list[CameraPanoramas]
) -> None:
    """``watch --dry-run`` counts the cameras with an accepted calibration and their CPU
    cost from the benchmark's figure; it checks nothing."""
    import json

    from typer.testing import CliRunner

    from planetcal.catalog.cameras import CameraRow, write_cameras
    from planetcal.catalog.db import ingest_run, query
    from planetcal.catalog.parts import write_part
    from planetcal.flows.cli import app
    from planetcal.tasks.watch.config import CPU_S_PER_CHECK

    frames = {p.camera.camera_id: tmp_path / f"{p.camera.camera_id}.jpg" for p in panoramas}
    for p in panoramas:
        _write(
            frames[p.camera.camera_id], make_view(p, np.eye(3), 1.0, np.random.default_rng(0)).image
        )
    rows = [CameraRow(cid, -1.2921, 36.8219, str(f)) for cid, f in frames.items()]
    rows.append(CameraRow("never-calibrated", -1.2921, 36.8219, str(frames[rows[0].camera_id])))
    write_cameras(rows, tmp_path / "cameras.parquet")
    db = tmp_path / "results.duckdb"
    cal = tmp_path / "cal-run"
    write_part(cal, "calibrations", [_calibration(panoramas[0], frames[panoramas[0].camera.camera_id],
                                                  "cal-1")], "all")  # fmt: skip
    ingest_run(db, cal, {"run_id": "cal-1", "status": "finished"})
    res = CliRunner().invoke(app, ["watch", "--catalog", str(tmp_path / "cameras.parquet"),
                                   "--db", str(db), "--dry-run", "--json", "--workers", "2"])  # fmt: skip
    assert res.exit_code == 0, res.output
    plan = json.loads(res.stdout)
    assert plan["cameras"] == 1 and plan["cores"] == 2
    assert plan["cpu_s"] == pytest.approx(CPU_S_PER_CHECK)
    assert query(db, "SELECT count(*) AS n FROM view_checks").to_pylist() == [{"n": 0}]
