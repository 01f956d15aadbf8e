"""Traffic: detector, ground tracks, traps, heatmap and the stage on a synthetic clip
whose vehicles' speeds are known."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from ground_fixtures import make_record
from traffic_fixtures import two_lane_scene, write_clip

from planetcal.tasks.ground.measure import ground_to_pixel, pixel_to_ground
from planetcal.tasks.traffic.config import DetectorConfig, TrafficConfig
from planetcal.tasks.traffic.detect import BackgroundSubtractionDetector
from planetcal.tasks.traffic.heatmap import accumulate, heatmap_geojson
from planetcal.tasks.traffic.lift import ground_track
from planetcal.tasks.traffic.measure import TrafficSourceError, measure_traffic
from planetcal.tasks.traffic.traps import Trap, parse_trap, track_crossings

REC = make_record(roll_deg=0.0)


def test_background_subtraction_boxes_a_moving_block_and_not_its_shadow() -> None:
    rng = np.random.default_rng(1)
    bg = (100 + rng.integers(-5, 5, (240, 320, 3))).astype(np.uint8)
    det = BackgroundSubtractionDetector(DetectorConfig(warmup_frames=5, downscale=1))
    boxes = None
    for _ in range(60):  # the empty road first: the model learns it
        assert len(det(bg.copy())) == 0
    for k in range(20):
        img = bg.copy()
        x = 40 + 8 * k
        img[100:140, x : x + 50] = (30, 30, 220)
        # A shadow: the same road, 35 % darker, below the block.
        img[140:160, x : x + 50] = (img[140:160, x : x + 50] * 0.65).astype(np.uint8)
        boxes = det(img)
    assert boxes is not None and len(boxes) == 1
    x0, y0, x1, y1 = boxes.xyxy[0]
    assert abs(x0 - (40 + 8 * 19)) <= 2 and abs(x1 - (90 + 8 * 19)) <= 2
    assert abs(y0 - 100) <= 2 and abs(y1 - 140) <= 3  # the shadow below is not in the box


def _pixels_of_track(speed: float, n: int = 50, fps: float = 25.0) -> np.ndarray:
    t = np.arange(n) / fps
    p = np.c_[10 + 0.5 * speed * t, 25 + 0.866 * speed * t, np.zeros(n)]
    return ground_to_pixel(REC, p)


def test_ground_track_speed_from_exact_pixels() -> None:
    uv = _pixels_of_track(12.0)
    g = ground_track(REC, 7, np.arange(len(uv)), uv, 25.0, 0.8)
    assert g is not None and g.track_id == 7
    assert np.allclose(g.speed_mps, 12.0, rtol=1e-3)
    # A gap the tracker bridged is filled in, not left out.
    keep = np.r_[0:20, 25:50]
    g2 = ground_track(REC, 7, keep, uv[keep], 25.0, 0.8)
    assert g2 is not None and len(g2.t_s) == 50 and not g2.observed[20:25].any()


def test_trap_crossing_time_speed_and_direction() -> None:
    uv = _pixels_of_track(10.0)
    g = ground_track(REC, 1, np.arange(len(uv)), uv, 25.0, 0.8)
    assert g is not None
    # Across the path at 10 m travelled (t = 1 s): the path runs along (0.5, 0.866).
    centre = np.array([15.0, 25 + 8.66])
    across = np.array([-0.866, 0.5])
    trap = Trap("t", centre - 3 * across, centre + 3 * across, "enu")
    (c,) = track_crossings(REC, trap, g, 0.5, samples=32, edge_frames=5)
    assert c.t_s == pytest.approx(1.0, abs=1e-3)
    assert c.speed_mps == pytest.approx(10.0, rel=1e-3)
    # a -> b points to the vehicle's left, so it crosses from the left of a -> b to its right.
    assert c.direction == -1 and c.heading_deg == pytest.approx(30.0, abs=0.1)
    assert c.offset_m == pytest.approx(3.0, abs=0.01)
    assert c.speed_sigma_mps is not None and 0 < c.speed_sigma_mps < 0.5
    # The reverse trip crosses the other way.
    back = ground_track(REC, 2, np.arange(len(uv)), uv[::-1], 25.0, 0.8)
    assert back is not None
    assert track_crossings(REC, trap, back, 0.5, 32, 5)[0].direction == 1


def test_parse_trap_kinds_and_errors() -> None:
    assert parse_trap("auto", REC) is None
    t = parse_trap("a=enu:10,20;14,20", REC)
    assert t is not None and t.trap_id == "a" and t.length_m == pytest.approx(4.0)
    px = ground_to_pixel(REC, np.array([[10.0, 20.0, 0.0], [14.0, 20.0, 0.0]]))
    tp = parse_trap(f"px:{px[0, 0]},{px[0, 1]};{px[1, 0]},{px[1, 1]}", REC, 3)
    assert tp is not None and tp.trap_id == "trap3"
    assert np.allclose(tp.a_en, [10, 20], atol=1e-6) and np.allclose(tp.b_en, [14, 20], atol=1e-6)
    lla = t.to_dict(REC)
    tw = parse_trap(f"wgs84:{lla['a_wgs84'][0]},{lla['a_wgs84'][1]};"
                    f"{lla['b_wgs84'][0]},{lla['b_wgs84'][1]}", REC)  # fmt: skip
    assert tw is not None and np.allclose(tw.a_en, t.a_en, atol=0.01)
    with pytest.raises(ValueError, match="is not a trap"):
        parse_trap("line:1,2;3,4", REC)
    with pytest.raises(ValueError, match="span the carriageway"):
        parse_trap("enu:1,2;1.1,2", REC)


def test_heatmap_normalised_by_busiest_cell() -> None:
    uv = _pixels_of_track(5.0)
    g = ground_track(REC, 1, np.arange(len(uv)), uv, 25.0, 0.8)
    assert g is not None
    hm = accumulate([g, g], 0.5)
    assert hm.activity.max() == pytest.approx(1.0) and hm.activity.min() == 0.0
    assert int(hm.counts.sum()) == 2 * len(g.t_s)
    ms = hm.mean_speed_mps
    assert np.nanmax(np.abs(ms - 5.0)) < 0.05
    doc = heatmap_geojson(hm, REC)
    assert len(doc["features"]) == int((hm.counts > 0).sum())
    lon, lat = doc["features"][0]["geometry"]["coordinates"][0][0]
    assert abs(lat - 40.4433) < 0.01 and abs(lon + 79.9436) < 0.01


def test_measure_synthetic_clip_speeds_against_truth(tmp_path: Path) -> None:
    vehicles = two_lane_scene(REC)
    clip = write_clip(REC, tmp_path / "clip", vehicles, seconds=6.0)
    r = measure_traffic(str(clip), REC, tmp_path / "out", TrafficConfig())
    assert r.frames == 150 and r.fps == 25.0 and len(r.traps) == 1
    truth = sorted(v.speed_mps for v in vehicles)
    got = sorted(c.speed_mps for c in r.crossings)
    assert len(got) == len(truth)  # every vehicle once, no double crossings
    rel = np.abs(np.array(got) - truth) / truth
    assert rel.max() < 0.02, rel
    for name in ("tracks", "crossings", "traps", "heatmap_frame", "heatmap_birdseye",
                 "heatmap_geojson", "trap_auto"):  # fmt: skip
        assert r.files[name].is_file(), name
    tracks = pq.read_table(r.files["tracks"]).to_pylist()
    assert {"track_id", "t_s", "e_m", "n_m", "lat", "lon", "speed_mps"} <= set(tracks[0])
    assert len(pq.read_table(r.files["crossings"])) == len(got)
    # Every tracked point is on the road the vehicles drove: within the two lanes.
    en = np.array([[t["e_m"], t["n_m"]] for t in tracks])
    foot = pixel_to_ground(REC, ground_to_pixel(REC, np.array([[3.0, -2.0, 0.0]])))[0, :2]
    side = (en - foot) @ np.array([-0.866, 0.5])
    assert np.abs(side).max() < 3.6
    assert json.loads(r.files["traps"].read_text())[0]["source"] == "auto"


def test_measure_refuses_a_missing_source(tmp_path: Path) -> None:
    with pytest.raises(TrafficSourceError, match="does not exist"):
        measure_traffic(str(tmp_path / "nope.mp4"), REC, tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrafficSourceError, match="no .jpg/.png"):
        measure_traffic(str(tmp_path / "empty"), REC, tmp_path / "out")
