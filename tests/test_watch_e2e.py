"""Watch, then recalibrate what moved, end to end on the tiny world (issue 32, slow).

The world's cameras are calibrated for real by ``planetcal run``; an accepted one is then
watched three times: on its calibrated frame, unmoved under dusk lighting (not due), and
panned and tilted (due, with a derived pose). Its new frames are resampled from a
panorama rendered at the camera's centre (:mod:`planetcal.tasks.simulate.view_sequence`).
``planetcal run --due view-changed`` then recalibrates it alone, to its new heading.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import flows_fixtures
import numpy as np
import pytest
from flows_fixtures import LoopbackCluster

from planetcal.catalog.db import query

prefect_harness = flows_fixtures.prefect_harness
booting_cluster = flows_fixtures.booting_cluster
session_cluster = flows_fixtures.session_cluster


def _json_of(result: Any) -> dict[str, Any]:
    """The summary ``--json`` printed: the last stdout line that is a JSON object."""
    line = [ln for ln in result.stdout.splitlines() if ln.startswith("{")][-1]
    return json.loads(line)  # type: ignore[no-any-return]


@pytest.mark.slow
def test_moved_camera_is_due_and_recalibrated_relit_is_not(
    tmp_path: Path, prefect_harness: str, session_cluster: LoopbackCluster
) -> None:
    from synth_cache import synth_world
    from typer.testing import CliRunner

    from planetcal.catalog.cameras import read_cameras, write_cameras
    from planetcal.flows.cli import app
    from planetcal.flows.due import DuePolicy, load_history, select_due
    from planetcal.tasks.geo import heading_tilt_roll_from_world_from_cam
    from planetcal.tasks.simulate import preset_config
    from planetcal.tasks.simulate.view_sequence import camera_panoramas, make_view, rotation_of

    world = synth_world("tiny", 0)
    cat = read_cameras(world / "cameras.parquet")
    rows: list[dict[str, Any]] = []
    for r in cat.rows:
        frame = tmp_path / "frames" / f"{r.camera_id}.jpg"
        frame.parent.mkdir(exist_ok=True)
        shutil.copyfile(cat.resolve(r.image_uri), frame)
        row = r.to_row()
        row.update(image_uri=str(frame), imagery_uri=cat.resolve(r.imagery_uri or ""))
        rows.append(row)
    catalog = write_cameras(rows, tmp_path / "cams.parquet")
    db, store = tmp_path / "catalog.duckdb", tmp_path / "store"
    common = ["--catalog", str(catalog), "--db", str(db), "--store", str(store)]
    run = ["run", *common, "--dask-address", session_cluster.address, "--preset", "small",
           "--retries", "0"]  # fmt: skip
    cli = CliRunner()

    cli.invoke(app, run)
    cals = query(db, "SELECT camera_id, status, heading_deg FROM calibrations").to_pylist()
    accepted = sorted(r["camera_id"] for r in cals if r["status"] == "accepted")
    assert accepted, cals  # the gates may reject one of the two; one is enough here
    cid = accepted[0]
    frame = tmp_path / "frames" / f"{cid}.jpg"
    pans = {p.camera.camera_id: p for p in camera_panoramas(preset_config("tiny", seed=0), 2)}
    rng = np.random.default_rng(7)
    watch = ["watch", *common, "--dask-address", session_cluster.address, "--json"]

    def watch_once(R: np.ndarray, confounder: str) -> dict[str, Any]:
        img = make_view(pans[cid], R, 1.0, rng, confounder, noise_sigma=2.0).image
        cv2.imwrite(str(frame), np.ascontiguousarray(img[..., ::-1]))
        res = cli.invoke(app, watch)
        assert res.exit_code == 0, res.output
        summary = _json_of(res)
        rows = query(db, f"SELECT * FROM view_checks WHERE run_id = '{summary['run_id']}'")
        return {r["camera_id"]: r for r in rows.to_pylist()}[cid]

    first = cli.invoke(app, watch)  # the calibrated frame itself: keeps it as the reference
    assert first.exit_code == 0, first.output
    assert _json_of(first)["counts"] == {"unchanged": len(accepted)}
    # Unmoved under dusk lighting (a new frame, other bytes): unchanged, and not due.
    relit = watch_once(np.eye(3), "dusk")
    assert relit["outcome"] == "unchanged", relit
    cat = read_cameras(str(catalog))
    assert select_due(cat, load_history(db), DuePolicy(only=("view-changed",))) == []
    # Panned 2 deg and tilted 1 deg: moved, due, with a derived pose.
    R_move = rotation_of(2.0, 1.0)
    moved = watch_once(R_move, "")
    assert moved["outcome"] == "moved" and moved["derived_heading_deg"] is not None, moved
    due = select_due(cat, load_history(db), DuePolicy(only=("view-changed",)))
    assert [(r.camera_id, why.split(" (")[0]) for r, why in due] == [(cid, "view changed")]
    truth = json.loads((world / "ground_truth.json").read_text())
    cam_truth = next(c for c in truth["cameras"] if c["camera_id"] == cid)
    R_moved_from_enu = R_move @ np.asarray(cam_truth["cam_from_enu"]["R"], np.float64)
    turn = heading_tilt_roll_from_world_from_cam(R_moved_from_enu.T)[0] - cam_truth["heading_deg"]
    old_heading = next(r["heading_deg"] for r in cals if r["camera_id"] == cid)

    res = cli.invoke(app, [*run, "--due", "view-changed"])
    assert res.exit_code == 0, res.output
    latest = query(db, "SELECT r.run_id, c.camera_id, c.status, c.heading_deg, c.lat, c.lon "
                   "FROM calibrations c JOIN runs r USING (run_id) "
                   "WHERE r.status <> 'watch' ORDER BY r.started_at DESC").to_pylist()  # fmt: skip
    newest = [r for r in latest if r["run_id"] == latest[0]["run_id"]]
    assert [(r["camera_id"], r["status"]) for r in newest] == [(cid, "accepted")]
    # The recalibration turned as the truth did (its own error against the truth cancels
    # in the difference), and so did the derived pose at once.
    for new in (newest[0]["heading_deg"], moved["derived_heading_deg"]):
        assert abs((new - old_heading - turn + 180) % 360 - 180) < 0.5, (new, old_heading, turn)
