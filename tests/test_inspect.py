"""``planetcal inspect`` and its drawings (issue 30, item 2), on the synthetic ``tiny``
world: the truth cameras as calibration records, so every drawn pixel has an exact place,
and one real `planetcal calibrate` (slow) through the catalog."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from planetcal.tasks.export.overlay import (
    HORIZON_COLOUR,
    MAJOR_COLOUR,
    TRUTH_COLOUR,
    InspectConfig,
    birdseye_pixel,
    birdseye_window,
    draw_birdseye,
    draw_overlay,
    foot_point,
    grid_polylines,
    inspect_camera,
    truth_from_ground_truth,
)
from planetcal.tasks.ground.measure import road_view
from planetcal.tasks.record import CalibrationRecord, quat_wxyz_from_matrix

RUN_ID = "run-20261201T000000Z-abc123"


def world() -> Path:
    from synth_cache import synth_world

    return synth_world("tiny", 0)


def ground_truth() -> dict[str, Any]:
    return json.loads((world() / "ground_truth.json").read_text())


def truth(camera_id: str) -> CalibrationRecord:
    rec = truth_from_ground_truth(ground_truth(), camera_id)
    assert rec is not None
    return rec


def frame(camera_id: str) -> np.ndarray:
    img = cv2.imread(str(world() / "cameras" / f"{camera_id}.jpg"))
    assert img is not None
    return img


def truth_catalog(tmp: Path) -> Path:
    """A catalog as `planetcal run` leaves it for the tiny world: its cameras imported, and
    a run with cam00 accepted (its true calibration) and cam01 failed with a reason."""
    from planetcal.catalog.cameras import read_cameras
    from planetcal.catalog.db import import_cameras, ingest_run
    from planetcal.catalog.parts import write_part

    db = tmp / "catalog.duckdb"
    import_cameras(db, read_cameras(world() / "cameras.parquet"), str(world() / "cameras.parquet"))
    good = replace(truth("s00-nairobi-cam00"), run_id=RUN_ID, num_inliers=412,
                   inlier_ratio=0.61, reprojection_error_px=0.9, focal_sigma_px=3.1,
                   position_sigma_m=0.2, matched_views=5, site_id="s00")  # fmt: skip
    bad = CalibrationRecord("s00-nairobi-cam01", RUN_ID, "failed",
                            reason="localization error: too few matches (12 < 30)")  # fmt: skip
    run_dir = tmp / "runs" / RUN_ID
    write_part(run_dir, "calibrations", [good, bad], "s00")
    ingest_run(db, run_dir, {"run_id": RUN_ID, "status": "finished",
                             "started_at": "2026-12-01T00:00:00+00:00",
                             "finished_at": "2026-12-01T00:02:05+00:00"})  # fmt: skip
    return db


def _mask(img: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - np.array(colour)) <= tol, axis=2)


def test_major_grid_lines_are_drawn_where_the_road_points_project() -> None:
    rec = truth("s00-nairobi-cam00")
    cfg = InspectConfig(range_m=20.0)
    img = draw_overlay(frame(rec.camera_id), rec, cfg)
    view = road_view(rec)
    centre = np.round(foot_point(view)[:2] / 5.0) * 5.0
    hits = total = 0
    for _label, _pts, uv in grid_polylines(view, centre, cfg.range_m, cfg.major_step_m):
        ok = np.isfinite(uv).all(axis=1)
        for u, v in uv[ok][::4]:
            # Below the legend banner and inside the frame.
            if 60 <= v < img.shape[0] - 2 and 2 <= u < img.shape[1] - 2:
                total += 1
                x, y = int(u - 0.5), int(v - 0.5)
                hits += _mask(img[y - 1 : y + 2, x - 1 : x + 2], MAJOR_COLOUR).any()
    assert total > 100
    # Labels and crossing minor lines cover a few samples; the rest must be orange.
    assert hits / total > 0.9, (hits, total)


def test_truth_grid_hides_under_a_perfect_calibration_and_shows_under_a_wrong_one() -> None:
    rec = truth("s00-nairobi-cam00")
    img = frame(rec.camera_id)
    same = _mask(draw_overlay(img, rec, InspectConfig(), truth=rec), TRUTH_COLOUR, 60).sum()
    wrong = replace(rec, fx=rec.fx * 0.8, fy=rec.fy * 0.8)  # type: ignore[operator]
    off = _mask(draw_overlay(img, wrong, InspectConfig(), truth=rec), TRUTH_COLOUR, 60).sum()
    assert off > 2000 and same < 0.1 * off, (same, off)


def test_horizon_of_a_level_camera_lies_at_its_tilt() -> None:
    """A distortion-free camera 6 m above the road, tilted 5 degrees down, no roll: the
    horizon is the row cy - fy tan(5 deg)."""
    from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation

    base = truth("s00-nairobi-cam00")
    R = world_from_cam_rotation(30.0, 5.0, 0.0).T
    t = -R @ np.array([0.0, 0.0, 6.0])
    frame_enu = EnuFrame(base.enu_origin_lat, base.enu_origin_lon, base.enu_origin_alt)  # type: ignore[arg-type]
    R_e, t_e = frame_enu.cam_from_ecef(R, t)
    qw, qx, qy, qz = quat_wxyz_from_matrix(R_e)
    rec = replace(base, k1=0.0, k2=0.0, p1=0.0, p2=0.0, qw=qw, qx=qx, qy=qy, qz=qz,
                  tx=t_e[0], ty=t_e[1], tz=t_e[2])  # fmt: skip
    img = draw_overlay(np.zeros((rec.height, rec.width, 3), np.uint8), rec)  # type: ignore[arg-type]
    v_true = rec.cy - rec.fy * np.tan(np.radians(5.0))  # type: ignore[operator]
    col = _mask(img[:, rec.width // 2 - 40 : rec.width // 2 - 38], HORIZON_COLOUR, 30)  # type: ignore[operator]
    rows = np.flatnonzero(col.any(axis=1))
    assert len(rows) and abs(rows.mean() + 0.5 - v_true) < 2.0, (rows, v_true)


def test_birdseye_shows_each_road_marker_where_the_frame_sees_it() -> None:
    """Each ground-truth marker point: the bird's-eye pixel at its east/north holds the
    frame's colour at its pixel (resampling through the calibration)."""
    gt = ground_truth()
    cam = next(c for c in gt["cameras"] if c["camera_id"] == "s00-nairobi-cam00")
    rec = truth(cam["camera_id"])
    img = frame(rec.camera_id)
    cfg = InspectConfig(range_m=25.0, birdseye_size_px=500)
    bev = draw_birdseye(img, rec, cfg)
    assert bev.shape == (500, 500, 3)
    centre, half = birdseye_window(road_view(rec), 25.0)
    assert 5.0 < half <= 25.0
    diffs = []
    for mp in cam["marker_pairs"]:
        for px, enu in ((mp["a_px"], mp["a_enu"]), (mp["b_px"], mp["b_enu"])):
            col, row = birdseye_pixel(np.array(enu[:2]), centre, half, 500)
            if not (40 < col < 460 and 60 < row < 440):
                continue
            a = bev[round(row) - 1 : round(row) + 2, round(col) - 1 : round(col) + 2].mean(
                axis=(0, 1)
            )
            u, v = int(px[0]), int(px[1])
            b = img[v - 1 : v + 2, u - 1 : u + 2].mean(axis=(0, 1))
            diffs.append(float(np.abs(a - b).max()))
    assert len(diffs) >= 6
    assert np.median(diffs) < 25, diffs


def test_failed_record_gets_a_banner_and_a_summary(tmp_path: Path) -> None:
    rec = CalibrationRecord("s00-nairobi-cam01", "r1", "failed", reason="frame: not_image")
    out = inspect_camera(rec, world() / "cameras" / "s00-nairobi-cam01.jpg", tmp_path)
    assert not out.drawable and out.birdseye is None and "has no width" in out.note
    assert "reason: frame: not_image" in out.summary_txt.read_text()
    img = cv2.imread(str(out.overlay))
    assert img is not None and img[:20].mean() < img[100:].mean()  # the dark banner


def test_inspect_cli_writes_the_pictures_and_summary(tmp_path: Path) -> None:
    from planetcal.flows.cli import app

    db = truth_catalog(tmp_path)
    out = tmp_path / "insp"
    res = CliRunner().invoke(app, ["inspect", "s00-nairobi-cam00", "--db", str(db), "--out",
                                   str(out), "--range", "20"])  # fmt: skip
    assert res.exit_code == 0, res.output
    for name in ("overlay.png", "birdseye.png", "summary.txt", "summary.json"):
        assert (out / f"s00-nairobi-cam00_{name}").is_file(), name
    text = (out / "s00-nairobi-cam00_summary.txt").read_text()
    assert "status accepted" in text and "± 3.1" in text and "inliers 412" in text
    js = json.loads((out / "s00-nairobi-cam00_summary.json").read_text())
    assert js["truth_drawn"] is True  # ground_truth.json found beside the camera catalog
    img = cv2.imread(str(out / "s00-nairobi-cam00_overlay.png"))
    assert _mask(img, MAJOR_COLOUR).sum() > 3000

    failed = CliRunner().invoke(app, ["inspect", "s00-nairobi-cam01", "--db", str(db),
                                      "--out", str(out)])  # fmt: skip
    assert failed.exit_code == 1 and "too few matches" in failed.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["nope"], "camera 'nope' has no calibration"),
        (["s00-nairobi-cam00", "--run", "run-x"], "no calibration in run run-x"),
        (["s00-nairobi-cam00", "--range", "0"], "--range must be a positive"),
        (["s00-nairobi-cam00", "--image", "missing.jpg"], "--image missing.jpg does not exist"),
    ],
)
def test_inspect_cli_errors_are_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    from planetcal.flows.cli import app

    db = truth_catalog(tmp_path)
    res = CliRunner().invoke(app, ["inspect", *args, "--db", str(db), "--out", str(tmp_path)])
    assert res.exit_code == 2, res.output
    assert "error: " in res.output and message in res.output, res.output
    assert "Traceback" not in res.output


@pytest.mark.slow
def test_inspect_a_real_calibration_of_planetcal_calibrate(tmp_path: Path) -> None:
    """`planetcal calibrate` on the tiny world, its run ingested (no cameras row): inspect
    needs --image, then draws the estimate against the truth."""
    from planetcal.catalog.db import ingest_run
    from planetcal.flows.cli import app

    w = world()
    cam = next(c for c in ground_truth()["cameras"] if c["camera_id"] == "s00-nairobi-cam00")
    image = w / "cameras" / "s00-nairobi-cam00.jpg"
    store = tmp_path / "store"
    res = CliRunner().invoke(app, [
        "calibrate", "--image", str(image), "--lat", str(cam["lat"]), "--lon", str(cam["lon"]),
        "--camera-id", "s00-nairobi-cam00", "--provider", "synthetic", "--imagery",
        str(w / "imagery"), "--out", str(tmp_path / "cal"), "--store", str(store),
        "--preset", "small", "--features", "sift", "--run-id", "calibrate-test",
    ])  # fmt: skip
    assert res.exit_code in (0, 1), res.output
    db = tmp_path / "c.duckdb"
    ingest_run(db, store / "runs" / "calibrate-test", {"run_id": "calibrate-test"})
    out = tmp_path / "insp"
    args = ["inspect", "s00-nairobi-cam00", "--db", str(db), "--out", str(out)]
    no_frame = CliRunner().invoke(app, args)
    assert no_frame.exit_code == 2 and "give --image" in no_frame.output
    gt = str(w / "ground_truth.json")
    res = CliRunner().invoke(app, [*args, "--image", str(image), "--ground-truth", gt])
    rec = json.loads((tmp_path / "cal" / "s00-nairobi-cam00.json").read_text())
    if rec["fx"] is None:
        assert res.exit_code == 1, res.output
        return
    assert res.exit_code == 0, res.output
    img = cv2.imread(str(out / "s00-nairobi-cam00_overlay.png"))
    assert _mask(img, MAJOR_COLOUR).sum() > 2000 and _mask(img, TRUTH_COLOUR, 60).sum() > 200
