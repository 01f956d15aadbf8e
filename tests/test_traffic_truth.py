"""Traffic measured on a clip of the synthetic world against its ground truth (issue 31):
trap speeds against crossings.parquet, the share of crossings measured, no crossing of a
parked vehicle, doubles and false crossings counted, the same from a loopback HLS stream,
and the calibration taken from an exported OpenCV file."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from planetcal.flows.cli import app
from planetcal.tasks.export.opencv import record_from_opencv, write_opencv_json, write_opencv_yaml
from planetcal.tasks.ground.measure import ground_to_pixel, pixel_to_ground
from planetcal.tasks.simulate.traffic import TrafficConfig as ClipConfig
from planetcal.tasks.simulate.traffic_video import render_traffic
from planetcal.tasks.traffic.config import TrafficConfig
from planetcal.tasks.traffic.measure import TrafficResult, measure_traffic
from planetcal.tasks.traffic.traps import Crossing
from planetcal.tasks.traffic.truth import (
    Trajectories,
    score_crossings,
    true_crossings,
    truth_record_of_clip,
    truth_trap_specs,
    vehicle_of_track,
)
from tests.hls_server import hls_stream
from tests.synth_cache import synth_world

CAMERA = "s00-nairobi-cam01"  # the tiny world's camera along its main road
# JPEG frames (quality 92): the tracking floor. The same clip as H.264 (crf 18) measured
# 2.5-3.7 % off on its two crossings against 0.4 % from the JPEGs: the codec's smoothing moves
# the bottom edge of the foreground mask, so the video clip checks the stream path only.
CLIP = ClipConfig(seed=1, fps=25.0, duration_s=8.0, width=480, container="frames")


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("traffic-truth") / "clip"
    render_traffic(synth_world("tiny", 0), CAMERA, out, CLIP)
    return out


@pytest.fixture(scope="module")
def video_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("traffic-video") / "clip"
    render_traffic(synth_world("tiny", 0), CAMERA, out, replace(CLIP, container="mp4"))
    return out


@pytest.fixture(scope="module")
def measured(clip: Path, tmp_path_factory: pytest.TempPathFactory) -> TrafficResult:
    rec = truth_record_of_clip(clip)
    out = tmp_path_factory.mktemp("traffic-out")
    return measure_traffic(str(clip / "frames"), rec, out, TrafficConfig(),
                           truth_trap_specs(clip))  # fmt: skip


@pytest.fixture(scope="module")
def measured_video(video_clip: Path, tmp_path_factory: pytest.TempPathFactory) -> TrafficResult:
    rec = truth_record_of_clip(video_clip)
    out = tmp_path_factory.mktemp("traffic-video-out")
    return measure_traffic(str(video_clip / "video.mp4"), rec, out, TrafficConfig(),
                           truth_trap_specs(video_clip))  # fmt: skip


def test_truth_record_projects_the_trajectories_onto_the_vehicles(clip: Path) -> None:
    """The record rebuilt from clip.json maps road points to pixels and back exactly, and
    the vehicles it sees are inside the frame."""
    rec = truth_record_of_clip(clip)
    truth = Trajectories.read(clip)
    en = np.c_[truth.en, np.zeros(len(truth.en))]
    uv = ground_to_pixel(rec, en)
    inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] > 0) & (uv[:, 0] < rec.width)
    inside &= (uv[:, 1] > 0) & (uv[:, 1] < (rec.height or 0))
    assert inside.sum() > 100
    back = pixel_to_ground(rec, uv[inside])
    assert np.abs(back[:, :2] - truth.en[inside]).max() < 1e-6


def test_trap_speeds_against_the_truth(clip: Path, measured: TrafficResult) -> None:
    score = score_crossings(measured.crossings, measured.tracks, clip)
    d = score.to_dict()
    assert score.matched >= 2, d
    # The tracking floor, true calibration: speeds within 1 % of the truth, none off 2 %.
    assert d["speed_error_median"] < 0.01 and d["speed_error_p95"] < 0.02, d
    assert score.false == 0 and score.doubles == 0 and score.parked == 0, d
    # Matched crossings are of the right vehicle: within a vehicle's length of the front's
    # crossing time (the contact point is the rear of a receding vehicle).
    assert np.all(np.abs(score.dt_s) < 1.5), score.dt_s
    # The trap nearest the frame's bottom is crossed while the box is cut by the frame's
    # edge (dropped by the detector), so only the farther trap's crossings are all read.
    far = json.loads((clip / "traps.json").read_text())[-1]["trap_id"]
    truth_far = [r for r in true_crossings(clip) if r["trap_id"] == far]
    got_far = [m for m, _, _ in score.pairs if m.trap_id == far]
    assert len(got_far) == len(truth_far) > 0


def test_no_crossing_by_a_parked_vehicle(clip: Path, measured: TrafficResult) -> None:
    truth = Trajectories.read(clip)
    assert truth.parked.any()  # the world has parked vehicles in this camera's view
    vehicles = {g.track_id: vehicle_of_track(g, truth) for g in measured.tracks}
    parked_tracks = [t for t, v in vehicles.items() if v is not None and truth.is_parked(v)]
    assert not parked_tracks
    assert all(vehicles.get(c.track_id) is not None for c in measured.crossings)


def test_doubles_and_false_crossings_are_counted(clip: Path, measured: TrafficResult) -> None:
    score = score_crossings(measured.crossings, measured.tracks, clip)
    assert score.pairs
    first, _, _ = score.pairs[0]
    again = replace(first, t_s=first.t_s + 0.4)
    ghost = Crossing(first.trap_id, 999_999, 1.0, 9.0, None, 1, 0.0, 0.5)
    worse = score_crossings([*measured.crossings, again, ghost], measured.tracks, clip)
    assert worse.doubles == 1 and worse.false == 1 and worse.matched == score.matched


def test_measure_from_a_loopback_hls_stream(video_clip: Path, measured_video: TrafficResult,
                                            tmp_path: Path) -> None:  # fmt: skip
    rec = truth_record_of_clip(video_clip)
    with hls_stream(video_clip / "video.mp4", tmp_path / "hls") as url:
        live = measure_traffic(url, rec, tmp_path / "out", TrafficConfig(),
                               truth_trap_specs(video_clip))  # fmt: skip
    assert live.frames == measured_video.frames == int(CLIP.duration_s * CLIP.fps)
    assert live.fps == pytest.approx(25.0)
    a = sorted((c.trap_id, round(c.t_s, 2), round(c.speed_mps, 2)) for c in live.crossings)
    b = sorted((c.trap_id, round(c.t_s, 2), round(c.speed_mps, 2))
               for c in measured_video.crossings)  # fmt: skip
    assert a == b and a  # the stream carries the same frames as the file
    score = score_crossings(live.crossings, live.tracks, video_clip)
    assert score.matched >= 2 and score.false == 0 and score.doubles == 0
    assert float(np.max(score.rel_error)) < 0.05  # H.264: see CLIP


def test_opencv_export_carries_pose_and_road_plane(clip: Path, tmp_path: Path) -> None:
    import cv2

    rec = replace(truth_record_of_clip(clip), focal_sigma_px=2.5, position_sigma_m=0.3)
    yaml = write_opencv_yaml(rec, tmp_path / "cam.opencv.yaml")
    js = write_opencv_json(rec, tmp_path / "cam.opencv.json")
    fs = cv2.FileStorage(str(yaml), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("dist_coeffs").mat()
    rvec, t = fs.getNode("rvec_cam_from_enu").mat(), fs.getNode("t_cam_from_enu").mat()
    fs.release()
    # OpenCV projects ENU road points where planetcal does (OpenCV pixel centres at 0).
    p = np.array([[3.0, 10.0, 0.0], [-2.0, 18.0, 0.0], [6.0, 25.0, 0.0]])
    uv_cv = cv2.projectPoints(p, rvec, t, K, dist)[0].reshape(-1, 2) + 0.5
    assert np.allclose(uv_cv, ground_to_pixel(rec, p), atol=1e-6)
    for path in (yaml, js):
        back = record_from_opencv(path)
        assert back.status == "accepted" and back.camera_id == rec.camera_id
        assert back.focal_sigma_px == pytest.approx(2.5)
        uv = ground_to_pixel(rec, p)
        assert np.allclose(pixel_to_ground(back, uv), p, atol=1e-6)
    old = tmp_path / "old.opencv.json"
    doc = json.loads(js.read_text())
    old.write_text(json.dumps({k: doc[k] for k in ("camera_matrix", "dist_coeffs",
                                                   "image_width", "image_height")}))  # fmt: skip
    with pytest.raises(ValueError, match="no pose and road plane"):
        record_from_opencv(old)


def test_cli_measures_with_an_opencv_file(video_clip: Path, measured_video: TrafficResult,
                                          tmp_path: Path) -> None:  # fmt: skip
    clip, measured = video_clip, measured_video
    yaml = write_opencv_yaml(truth_record_of_clip(clip), tmp_path / "cam.opencv.yaml")
    args = ["traffic", "measure", "--video", str(clip / "video.mp4"), "--opencv", str(yaml),
            "--out", str(tmp_path / "out"), "--format", "json"]  # fmt: skip
    for spec in truth_trap_specs(clip):
        args += ["--trap", spec]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    got = sorted(c["speed_mps"] for c in doc["crossings"])  # printed to 3 decimals
    want = sorted(c.speed_mps for c in measured.crossings)
    assert len(got) == len(want) > 0 and np.allclose(got, want, atol=1e-3)
    res = CliRunner().invoke(app, ["traffic", "measure", "--video", str(clip / "video.mp4"),
                                   "--opencv", str(tmp_path / "nope.yaml"), "--out",
                                   str(tmp_path / "o2")])  # fmt: skip
    assert res.exit_code == 2 and "error:" in res.output and "does not exist" in res.output
