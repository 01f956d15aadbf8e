"""Synthetic traffic (issue 31): vehicles keep to their lanes and speed range, parked ones
never move, rendered vehicles lie where their truth boxes project, trap crossings agree
with the trajectories, clips are deterministic by seed, and the clip plays as HLS."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from planetcal.flows.cli import app
from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.imagery.frame_checks import FrameConfig
from planetcal.tasks.imagery.streams import grab_stream_frame
from planetcal.tasks.simulate.roads import Road, markings
from planetcal.tasks.simulate.scene import Site
from planetcal.tasks.simulate.traffic import TrafficConfig, simulate_traffic, states_at
from planetcal.tasks.simulate.traffic_video import render_traffic
from tests.hls_server import hls_stream
from tests.synth_cache import synth_world

CAMERA = "s00-nairobi-cam01"  # the tiny world's camera that looks along the main road
SMALL = TrafficConfig(seed=3, fps=8.0, duration_s=2.0, width=320, container="frames")


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("traffic") / "clip"
    render_traffic(synth_world("tiny", 0), CAMERA, out, SMALL)
    return out


def _rows(path: Path) -> dict[str, np.ndarray]:
    t = pq.read_table(path)
    return {name: np.asarray(t.column(name).to_pylist()) for name in t.column_names}


def test_files_and_columns(clip: Path) -> None:
    meta = json.loads((clip / "clip.json").read_text())
    assert (meta["width"], meta["height"], meta["fps"]) == (320, 180, 8.0)
    frames = sorted((clip / "frames").glob("*.jpg"))
    assert len(frames) == meta["n_frames"] == 16
    assert cv2.imread(str(frames[0])).shape == (180, 320, 3)
    tr = _rows(clip / "trajectories.parquet")
    for col in (
        "frame",
        "t_s",
        "vehicle_id",
        "kind",
        "length_m",
        "width_m",
        "height_m",
        "e_m",
        "n_m",
        "u_m",
        "lat",
        "lon",
        "heading_deg",
        "speed_mps",
        "lane",
        "parked",
        "visible_fraction",
    ):
        assert col in tr, col
    assert set(tr["kind"]) <= {"motorbike", "car", "van", "bus", "lorry"}
    assert ((tr["visible_fraction"] >= 0) & (tr["visible_fraction"] <= 1)).all()
    assert (tr["visible_fraction"] > 0.5).sum() > 20  # vehicles are in view
    traps = json.loads((clip / "traps.json").read_text())
    assert traps and {"trap_id", "a_enu", "b_enu", "a_wgs84", "b_wgs84"} <= set(traps[0])


def test_vehicles_in_lanes_and_speed_range(clip: Path) -> None:
    meta = json.loads((clip / "clip.json").read_text())
    tr = _rows(clip / "trajectories.parquet")
    lanes = meta["lanes"]
    p = np.stack([tr["e_m"], tr["n_m"]], axis=1)
    moving = ~tr["parked"]
    for i in np.flatnonzero(moving):
        lane = lanes[tr["lane"][i]]
        assert lane["driven"]
        # Inside the carriageway half of its direction (a lane change crosses lanes).
        same = [
            ln
            for ln in lanes
            if ln["road"] == lane["road"] and ln["direction"] == lane["direction"]
        ]
        a, b = np.asarray(same[0]["centre_enu"])[:, :2]
        axis = (b - a) / np.linalg.norm(b - a)
        rel = [p[i] - np.asarray(ln["centre_enu"])[0, :2] for ln in same]
        lat = [float(axis[0] * r[1] - axis[1] * r[0]) for r in rel]
        assert min(abs(x) - ln["width_m"] / 2 for x, ln in zip(lat, same, strict=True)) <= 1e-6
    lo, hi = SMALL.speed_range_mps
    assert (tr["speed_mps"] >= 0).all() and (tr["speed_mps"] <= hi + 1e-9).all()
    assert tr["speed_mps"][moving].max() > 5.0
    # Parked vehicles: zero speed, never move.
    assert tr["parked"].any()
    assert (tr["speed_mps"][tr["parked"]] == 0).all()
    for vid in np.unique(tr["vehicle_id"][tr["parked"]]):
        m = tr["vehicle_id"] == vid
        assert np.ptp(tr["e_m"][m]) == 0 and np.ptp(tr["n_m"][m]) == 0


def _hull_pixels(meta: dict, row: dict) -> np.ndarray:
    """Pixel corners (8, 2) of a vehicle's truth box, and whether all project validly."""
    intr = CameraIntrinsics.from_dict(meta["intrinsics"])
    R = np.asarray(meta["cam_from_enu"]["R"])
    t = np.asarray(meta["cam_from_enu"]["t"])
    up = np.asarray(meta["road_plane_enu"]["normal"])
    h = np.radians(row["heading_deg"])
    fwd = np.array([np.sin(h), np.cos(h), 0.0])
    left = np.cross(up, fwd)
    c = np.array([row["e_m"], row["n_m"], row["u_m"]])
    pts = [
        c + sx * row["length_m"] / 2 * fwd + sy * row["width_m"] / 2 * left + z * up
        for sx in (-1, 1)
        for sy in (-1, 1)
        for z in (0.0, row["height_m"])
    ]
    uv, ok = intr.project(np.asarray(pts) @ R.T + t)
    assert ok.all()
    return uv


def test_rendered_vehicles_lie_on_their_truth_boxes(clip: Path, tmp_path: Path) -> None:
    # The same clip without moving traffic is the background.
    empty = tmp_path / "empty"
    render_traffic(
        synth_world("tiny", 0),
        CAMERA,
        empty,
        TrafficConfig(**{**SMALL.__dict__, "flow_veh_per_h": 0.0}),
    )
    meta = json.loads((clip / "clip.json").read_text())
    tr = _rows(clip / "trajectories.parquet")
    checked = 0
    for k in (0, 7, 15):
        img = cv2.imread(str(clip / "frames" / f"{k:06d}.jpg")).astype(int)
        bg = cv2.imread(str(empty / "frames" / f"{k:06d}.jpg")).astype(int)
        # Both clips draw the same sensor noise: what differs is what was drawn.
        changed = np.abs(img - bg).max(axis=2) > 10
        union = np.zeros(changed.shape, np.uint8)
        for i in np.flatnonzero((tr["frame"] == k) & ~tr["parked"] & (tr["visible_fraction"] > 0)):
            row = {key: v[i] for key, v in tr.items()}
            uv = _hull_pixels(meta, row)
            mask = np.zeros(changed.shape, np.uint8)
            cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
            union |= mask
            if row["visible_fraction"] >= 0.95 and mask.sum() >= 40:
                # A whole vehicle in view: its box's pixels are drawn anew.
                assert changed[mask > 0].mean() > 0.5, (k, row["vehicle_id"])
                checked += 1
        # No vehicle pixel outside every truth box (shadows aside: they fall on the road
        # beside the box, so only changes well inside no box and far from all count).
        far = cv2.dilate(union, np.ones((41, 41), np.uint8)) == 0
        assert changed[far].sum() == 0, k
    assert checked >= 3


def test_crossings_agree_with_trajectories(clip: Path) -> None:
    tr = _rows(clip / "trajectories.parquet")
    cross = _rows(clip / "crossings.parquet")
    traps = {t["trap_id"]: t for t in json.loads((clip / "traps.json").read_text())}
    assert len(cross["t_s"]) >= 2
    for i in range(len(cross["t_s"])):
        trap = traps[cross["trap_id"][i]]
        fwd = np.asarray(trap["forward_enu"])[:2]
        m = tr["vehicle_id"] == cross["vehicle_id"][i]
        order = np.argsort(tr["t_s"][m])
        t = tr["t_s"][m][order]
        p = np.stack([tr["e_m"][m], tr["n_m"][m]], axis=1)[order]
        d = cross["direction"][i]
        front = (p - np.asarray(trap["a_enu"])[:2]) @ fwd * d + tr["length_m"][m][0] / 2
        k = np.flatnonzero((front[:-1] < 0) & (front[1:] >= 0))
        assert len(k) == 1
        k = int(k[0])
        w = -front[k] / (front[k + 1] - front[k])
        t_interp = t[k] + w * (t[k + 1] - t[k])
        assert abs(t_interp - cross["t_s"][i]) < 0.01
        v = tr["speed_mps"][m][order]
        assert abs(v[k] + w * (v[k + 1] - v[k]) - cross["speed_mps"][i]) < 0.3
        assert cross["lane"][i] == tr["lane"][m][order][k]


def test_deterministic_by_seed(clip: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    render_traffic(synth_world("tiny", 0), CAMERA, again, SMALL)
    assert pq.read_table(again / "trajectories.parquet").equals(
        pq.read_table(clip / "trajectories.parquet")
    )
    for k in (0, 15):
        name = f"frames/{k:06d}.jpg"
        assert (again / name).read_bytes() == (clip / name).read_bytes()
    other = simulate_traffic(_straight_site(12.0), TrafficConfig(seed=4, duration_s=2.0))
    same = simulate_traffic(_straight_site(12.0), TrafficConfig(seed=4, duration_s=2.0))
    third = simulate_traffic(_straight_site(12.0), TrafficConfig(seed=5, duration_s=2.0))
    assert all(np.array_equal(other.states[v], same.states[v]) for v in other.states)
    assert set(other.states) != set(third.states) or any(
        not np.array_equal(other.states[v], third.states[v]) for v in other.states
    )


def _straight_site(width: float) -> Site:
    road = Road("x", width, -40.0, 40.0)
    _, _, lanes, _ = markings([road], "straight", width, width, np.random.default_rng(0))
    return Site("test", "straight", [road], 40.0, np.eye(3), lanes=lanes)


def test_car_following_braking_and_lane_changes() -> None:
    cfg = TrafficConfig(seed=1, duration_s=60.0, fps=10.0, flow_veh_per_h=900.0)
    hist = simulate_traffic(_straight_site(20.0), cfg)  # three lanes each way
    lane_changes = 0
    min_acc, max_acc = 0.0, 0.0
    for rows in hist.states.values():
        lane_changes += int(np.count_nonzero(np.diff(rows[:, 3])))
        acc = np.diff(rows[:, 1]) / hist.dt
        min_acc, max_acc = min(min_acc, acc.min(initial=0)), max(max_acc, acc.max(initial=0))
    assert lane_changes >= 3
    assert min_acc < -1.5 and max_acc > 0.5
    speeds = np.concatenate([r[:, 1] for r in hist.states.values()])
    assert speeds.max() > 20.0 and speeds[speeds > 0].min() < 3.0  # walking pace to fast
    # No two vehicles of one lane ever overlap (bumper to bumper gap stays positive).
    for step in range(0, hist.n_steps, 10):
        by_lane: dict[int, list] = {}
        for s in states_at(hist, step):
            if abs(s.yaw) < 1e-3 or abs(abs(s.yaw) - np.pi) < 1e-3:  # not mid lane change
                by_lane.setdefault(s.lane, []).append(s)
        for group in by_lane.values():
            group.sort(key=lambda s: s.xy[0])
            for a, b in zip(group, group[1:], strict=False):
                gap = b.xy[0] - a.xy[0] - (a.vehicle.length + b.vehicle.length) / 2
                assert gap > 0.0, (step, a.vehicle.vehicle_id, b.vehicle.vehicle_id)


def test_video_plays_as_hls(tmp_path: Path) -> None:
    out = tmp_path / "clip"
    clip = render_traffic(
        synth_world("tiny", 0), CAMERA, out, TrafficConfig(**{**SMALL.__dict__, "container": "mp4"})
    )
    assert clip.video.name == "video.mp4" and clip.video.stat().st_size > 0
    with hls_stream(clip.video, tmp_path / "hls") as url:
        frame = grab_stream_frame(url, FrameConfig())
    assert frame.shape == (180, 320, 3)
    first = cv2.VideoCapture(str(clip.video)).read()[1]
    assert np.abs(frame.astype(int) - first.astype(int)).mean() < 3.0


def test_cli_help_and_bad_camera(tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["synth", "traffic", "--help"])
    assert r.exit_code == 0 and "--camera" in r.output
    r = runner.invoke(
        app,
        [
            "synth",
            "traffic",
            "--world",
            str(synth_world("tiny", 0)),
            "--camera",
            "nope",
            "--out",
            str(tmp_path / "x"),
        ],
    )
    assert r.exit_code == 2 and "nope" in r.output
