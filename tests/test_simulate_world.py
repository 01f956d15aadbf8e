"""The synthetic world's output (tiny preset): format, ground truth consistency, marker
pairs that re-project from their ENU points, GPS noise as reported."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from planetcal.catalog.cameras import read_cameras
from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, heading_tilt_roll_from_world_from_cam
from planetcal.tasks.simulate.markers import MIN_OFF_AXIS_PAIRS, choose_marker_pairs, off_axis_pairs
from tests.synth_cache import synth_world

PANO_COLUMNS = [
    "name",
    "lat",
    "lon",
    "alt",
    "camera_type",
    "heading_deg",
    "pitch_deg",
    "roll_deg",
    "fx",
    "fy",
    "cx",
    "cy",
    "captured_at",
    # The capture camera's height above the road, as a provider that knows its vehicle.
    "capture_height_m",
    "capture_height_sigma_m",
]


@pytest.fixture(scope="module")
def world() -> Path:
    return synth_world("tiny", 0)


@pytest.fixture(scope="module")
def gt(world: Path) -> dict:
    return json.loads((world / "ground_truth.json").read_text())


def test_folder_layout_and_manifest(world: Path, gt: dict) -> None:
    manifest = json.loads((world / "manifest.json").read_text())
    assert manifest["version"] == 1 and manifest["preset"] == "tiny" and manifest["seed"] == 0
    assert manifest["sites"] == [s["site_id"] for s in gt["sites"]]
    assert len(manifest["sites"]) == 1
    assert (world / "imagery" / "images.csv").is_file()
    assert gt["version"] == 1 and gt["preset"] == "tiny" and gt["seed"] == 0


def test_images_csv_is_a_local_provider_folder(world: Path, gt: dict) -> None:
    with (world / "imagery" / "images.csv").open() as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == PANO_COLUMNS
        rows = list(reader)
    assert len(rows) == 6
    site = gt["sites"][0]
    truth = {p["name"]: p for p in site["panoramas"]}
    for row in rows:
        img = cv2.imread(str(world / "imagery" / "images" / row["name"]))
        assert img is not None and img.shape == (1024, 2048, 3)
        assert row["camera_type"] == "spherical"
        p = truth[row["name"]]
        assert float(row["capture_height_m"]) == p["capture_height_m"] == 2.5
        rep = p["reported"]
        assert float(row["lat"]) == pytest.approx(rep["lat"], abs=1e-7)
        assert float(row["heading_deg"]) == pytest.approx(rep["heading_deg"], abs=1e-3)
        assert p["position_enu"][2] == pytest.approx(2.5)
    # Reported GPS differs from the truth by metres, not kilometres, and not zero.
    frame = EnuFrame(site["origin"]["lat"], site["origin"]["lon"], site["origin"]["alt"])
    errs = []
    for p in site["panoramas"]:
        r = p["reported"]
        e = frame.enu_from_wgs84(r["lat"], r["lon"], r["alt"])[0] - np.array(p["position_enu"])
        errs.append(e)
        t = frame.enu_from_wgs84(p["lat"], p["lon"], p["alt"])[0]
        np.testing.assert_allclose(t, p["position_enu"], atol=1e-3)
    errs_a = np.array(errs)
    assert 0.0 < np.abs(errs_a[:, :2]).max() < 10.0
    assert np.abs(errs_a[:, 2]).max() < 20.0
    # Panoramas along the street are 4-10 m apart within a capture run.
    runs: dict[int, list] = {}
    for p in site["panoramas"]:
        runs.setdefault(p["capture_run"], []).append(np.array(p["position_enu"]))
    for pos in runs.values():
        steps = np.linalg.norm(np.diff(np.array(pos), axis=0), axis=1)
        assert ((steps > 3.9) & (steps < 10.1)).all()


def test_camera_catalog(world: Path, gt: dict) -> None:
    cat = read_cameras(world / "cameras.parquet")
    assert cat.ok, cat.errors
    assert {r.camera_id for r in cat.rows} == {c["camera_id"] for c in gt["cameras"]}
    table = pq.read_table(world / "cameras.parquet")
    assert {"camera_id", "lat", "lon", "image_uri", "imagery_uri", "providers", "tags"} <= set(
        table.column_names
    )
    for row in cat.rows:
        assert row.providers == ("synthetic",)
        assert row.imagery_uri == "imagery" and row.radius_m == 40.0 and row.enabled
        assert row.image_uri == f"cameras/{row.camera_id}.jpg"
        assert row.tags["site_id"] == gt["sites"][0]["site_id"]
        assert Path(cat.resolve(row.image_uri)).is_file()
        truth = next(c for c in gt["cameras"] if c["camera_id"] == row.camera_id)
        # Catalog positions are approximate, within a few metres of the truth.
        frame = EnuFrame(truth["lat"], truth["lon"], truth["alt"])
        off = frame.enu_from_wgs84(row.lat, row.lon, truth["alt"])[0]
        assert np.linalg.norm(off[:2]) < 10.0


def test_camera_ground_truth_is_consistent(world: Path, gt: dict) -> None:
    site = gt["sites"][0]
    frame = EnuFrame(site["origin"]["lat"], site["origin"]["lon"], site["origin"]["alt"])
    assert site["road_plane_enu"] == {"normal": [0.0, 0.0, 1.0], "d": 0.0}
    assert len(gt["cameras"]) == 2
    for cam in gt["cameras"]:
        intr = CameraIntrinsics.from_dict(cam["intrinsics"])
        assert (intr.width, intr.height) == (960, 540)
        assert intr.is_monotonic_in_frame()
        assert abs(intr.cx - 480) <= 0.03 * 960 + 1e-9 and abs(intr.cy - 270) <= 0.03 * 540 + 1e-9
        assert 40.0 <= intr.hfov_deg <= 100.0
        img = cv2.imread(str(world / cam["image"]))
        assert img is not None and img.shape == (540, 960, 3)
        R = np.array(cam["cam_from_enu"]["R"])
        t = np.array(cam["cam_from_enu"]["t"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        centre = -R.T @ t
        assert 4.0 <= cam["height_above_road_m"] <= 12.0
        assert centre[2] == pytest.approx(cam["height_above_road_m"])
        np.testing.assert_allclose(
            frame.enu_from_wgs84(cam["lat"], cam["lon"], cam["alt"])[0], centre, atol=1e-3
        )
        h, tilt, roll = heading_tilt_roll_from_world_from_cam(R.T)
        assert (h, tilt, roll) == pytest.approx(
            (cam["heading_deg"], cam["tilt_deg"], cam["roll_deg"])
        )
        assert 10.0 <= tilt <= 50.0
        # cam_from_ecef is the same pose: an ENU point maps to the same camera point.
        w, x, y, z = cam["cam_from_ecef"]["qvec_wxyz"]
        R_e = Rotation.from_quat([x, y, z, w]).as_matrix()
        t_e = np.array(cam["cam_from_ecef"]["t"])
        p_enu = np.array([5.0, -3.0, 0.0])
        p_ecef = frame.ecef_from_enu(p_enu)[0]
        np.testing.assert_allclose(R_e @ p_ecef + t_e, R @ p_enu + t, atol=1e-3)


def test_marker_pairs_reproject_from_their_enu_points(gt: dict) -> None:
    for cam in gt["cameras"]:
        intr = CameraIntrinsics.from_dict(cam["intrinsics"])
        R = np.array(cam["cam_from_enu"]["R"])
        t = np.array(cam["cam_from_enu"]["t"])
        pairs = cam["marker_pairs"]
        assert len(pairs) >= 8, cam["camera_id"]
        for pr in pairs:
            for key in ("a", "b"):
                p = np.array(pr[f"{key}_enu"])
                assert p[2] == pytest.approx(0.0, abs=1e-9)  # on the road plane
                uv, valid = intr.project((R @ p + t)[None])
                assert valid[0]
                np.testing.assert_allclose(uv[0], pr[f"{key}_px"], atol=1e-6)
                assert 0 <= uv[0, 0] <= intr.width and 0 <= uv[0, 1] <= intr.height
                # The pixel's own ray passes through the point (no fold-over ghost).
                ray = intr.ray_from_pixel(uv)[0]
                d = R @ p + t
                assert np.degrees(np.arccos(np.clip(ray @ d / np.linalg.norm(d), -1, 1))) < 1e-4
            dist = np.linalg.norm(np.array(pr["a_enu"]) - np.array(pr["b_enu"]))
            assert pr["distance_m"] == pytest.approx(dist)
            assert pr["distance_m"] >= 1.5


def test_marker_pixels_sit_on_painted_marking_edges(world: Path, gt: dict) -> None:
    """Marker points are corners of white road markings: around each pixel the frame shows
    both paint (bright) and asphalt (dark)."""
    for cam in gt["cameras"]:
        bgr = cv2.imread(str(world / cam["image"]))
        assert bgr is not None, cam["image"]
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(float)
        contrast = []
        for pr in cam["marker_pairs"]:
            for key in ("a_px", "b_px"):
                u, v = (int(c) for c in pr[key])
                win = img[max(0, v - 3) : v + 4, max(0, u - 3) : u + 4]
                contrast.append(np.percentile(win, 95) - np.percentile(win, 5))
        # Most corners show a clear paint/asphalt step (a few may be small or shadowed).
        assert np.median(contrast) > 25.0, (cam["camera_id"], np.round(contrast, 1))


@pytest.mark.parametrize("kind", ["straight", "t_junction"])
def test_every_site_kind_gives_cameras_with_marker_pairs(tmp_path: Path, kind: str) -> None:
    """Straight streets and T-junctions (synthcutc mixes them) place cameras that see at
    least 8 genuine marker pairs. Small images and coarse textures keep this quick."""
    from planetcal.tasks.simulate import generate_world, preset_config

    cfg = preset_config(
        "tiny",
        seed=5,
        site_kinds=(kind,),
        n_panoramas=2,
        pano_width=128,
        n_cameras=(2, 2),
        camera_sizes=((320, 180),),
        texel_m=0.08,
        road_width_m=(8.0, 25.0),
    )
    summary = generate_world(cfg, tmp_path / kind)
    gt = json.loads((tmp_path / kind / "ground_truth.json").read_text())
    assert gt["sites"][0]["kind"] == kind
    assert summary.n_cameras == 2
    yaw = np.radians(gt["sites"][0]["yaw_deg"])  # the site's x axis (the straight road) in ENU
    along = np.array([np.cos(yaw), np.sin(yaw)])
    for cam in gt["cameras"]:
        assert len(cam["marker_pairs"]) >= 8
        assert 4.0 <= cam["height_above_road_m"] <= 12.0
        # Not all along one line: some pairs run across the main direction ...
        assert off_axis_pairs(cam["marker_pairs"]) >= MIN_OFF_AXIS_PAIRS, cam["camera_id"]
        if kind == "straight":
            # ... and on a straight street some run across the road itself (the crossing).
            d = np.array([np.subtract(p["b_enu"][:2], p["a_enu"][:2]) for p in cam["marker_pairs"]])
            cos = np.abs(d @ along) / np.linalg.norm(d, axis=1)
            assert np.sum(cos < np.cos(np.radians(45.0))) >= 2, (cam["camera_id"], cos)


def test_a_sloped_site_tilts_the_road_plane_and_everything_on_it(tmp_path: Path) -> None:
    """site_slope_deg tilts the road plane (ground truth normal and all the geometry with
    it); pano_tilt_sigma_deg leaves panoramas off level while images.csv reports them level."""
    from planetcal.tasks.simulate import generate_world, preset_config

    cfg = preset_config(
        "tiny", seed=3, n_panoramas=3, pano_width=128, n_cameras=(2, 2),
        camera_sizes=((320, 180),), texel_m=0.08, site_slope_deg=(4.0, 6.0),
        pano_tilt_sigma_deg=0.5,
    )  # fmt: skip
    generate_world(cfg, tmp_path / "w")
    gt = json.loads((tmp_path / "w" / "ground_truth.json").read_text())
    site = gt["sites"][0]
    n = np.asarray(site["road_plane_enu"]["normal"])
    assert np.linalg.norm(n) == pytest.approx(1.0)
    assert 4.0 - 1e-6 <= np.degrees(np.arccos(n[2])) <= 6.0 + 1e-6
    for pano in site["panoramas"]:
        # The capture camera stands 2.5 m above the road, along its normal.
        assert n @ np.asarray(pano["position_enu"]) == pytest.approx(2.5, abs=1e-9)
    tilts = [abs(p[k]) for p in site["panoramas"] for k in ("pitch_deg", "roll_deg")]
    assert 0.0 < max(tilts) < 3.0
    with open(tmp_path / "w" / "imagery" / "images.csv") as f:
        rows = list(csv.DictReader(f))
    assert {(r["pitch_deg"], r["roll_deg"]) for r in rows} == {("0.0", "0.0")}
    for cam in gt["cameras"]:
        R, t = np.asarray(cam["cam_from_enu"]["R"]), np.asarray(cam["cam_from_enu"]["t"])
        assert cam["height_above_road_m"] == pytest.approx(float(n @ (-R.T @ t)))
        assert 4.0 <= cam["height_above_road_m"] <= 12.0
        for pair in cam["marker_pairs"]:
            for key in ("a_enu", "b_enu"):
                assert abs(n @ np.asarray(pair[key])) < 1e-9  # markings lie on the road


def test_marker_pairs_spread_over_directions() -> None:
    """Points on two parallel lane lines: pairs along the lines and across them, not only
    along (the lines hold many more along-line candidates than across-line ones)."""
    xs = np.arange(0.0, 40.0, 3.0)
    pts = np.concatenate(
        [
            np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1),
            [[10.0, 3.5, 0.0], [25.0, 3.5, 0.0]],
        ]
    )
    uv = pts[:, :2] * 40.0  # any image positions well apart
    pairs = choose_marker_pairs(pts, uv, np.random.default_rng(0), 12)
    assert len(pairs) == 12
    d = np.array([np.subtract(p["b_enu"], p["a_enu"]) for p in pairs])
    across = np.abs(d[:, 1]) / np.linalg.norm(d, axis=1) > np.sin(np.radians(30.0))
    assert across.sum() >= 3  # both across-line points used twice, at several angles
    assert off_axis_pairs(pairs) >= 3
    # Collinear points give only collinear pairs, and off_axis_pairs says so.
    line = choose_marker_pairs(pts[:-2], uv[:-2], np.random.default_rng(0), 12)
    assert len(line) >= 8 and off_axis_pairs(line) == 0
    # Each point serves in at most two pairs.
    keys = [tuple(p[k]) for p in pairs for k in ("a_enu", "b_enu")]
    assert max(keys.count(k) for k in set(keys)) <= 2
