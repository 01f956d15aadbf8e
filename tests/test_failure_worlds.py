"""The worlds of issue 34 (sites unlike the project's own): a symmetric crossroads with
repetitive plain facades, capture runs with their own GPS sigma and capture height, the
capture height in the imagery metadata or not; the existing presets unchanged. Layouts
are drawn without rendering (``world_layout``); the end-to-end test is slow."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from planetcal.tasks.simulate import preset_config
from planetcal.tasks.simulate.captures import gps_bias, gps_jitter
from planetcal.tasks.simulate.config import PRESETS, SynthConfig
from planetcal.tasks.simulate.plain_facades import PLAIN_STYLES, plain_facade
from planetcal.tasks.simulate.scene import build_site
from planetcal.tasks.simulate.world import world_layout

NEW_PRESETS = ("crossroads", "crossroads32", "phone", "phone-nometa")


def _layout(preset: str, tmp_path: Path, **overrides: Any) -> tuple[list[dict[str, str]], dict]:
    out = tmp_path / preset
    world_layout(preset_config(preset, **overrides), out)
    with (out / "imagery" / "images.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    return rows, json.loads((out / "ground_truth.json").read_text())


def _building_boxes(cfg: SynthConfig) -> set[tuple[float, ...]]:
    """Footprints and heights of a crossroads' buildings, site frame, rounded to 1 cm."""
    site = build_site("s", "crossroads", cfg, np.random.default_rng(5))
    boxes = set()
    for m in site.meshes:
        if m.kind != "building":
            continue
        v = m.vertices @ site.enu_from_site  # ENU -> site frame
        lo, hi = v.min(axis=0), v.max(axis=0)
        if hi[2] - lo[2] < 1e-6:
            continue  # a roof
        boxes.add(tuple(np.round([lo[0], lo[1], hi[0], hi[1], hi[2]], 2)))
    return boxes


def _mapped(boxes: set[tuple[float, ...]], f: Any) -> set[tuple[float, ...]]:
    out = set()
    for x0, y0, x1, y1, h in boxes:
        (ax, ay), (bx, by) = f(x0, y0), f(x1, y1)
        out.add(tuple(np.round([min(ax, bx), min(ay, by), max(ax, bx), max(ay, by), h], 2)))
    return out


def test_crossroads_is_mirror_symmetric() -> None:
    cfg = PRESETS["crossroads"]
    boxes = _building_boxes(cfg)
    assert len(boxes) >= 12
    # Mirror across either road, across the diagonal, and the quarter turn: the same walls.
    for f in (
        lambda x, y: (-x, y),
        lambda x, y: (x, -y),
        lambda x, y: (y, x),
        lambda x, y: (-y, x),
    ):
        assert _mapped(boxes, f) == boxes
    site = build_site("s", "crossroads", cfg, np.random.default_rng(5))
    assert site.roads[0].width == site.roads[1].width == site.roads[2].width
    # Every static mesh (poles, trees, signs too) has its copy a quarter turn away, except
    # the road surface with its markings and the parked cars.
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    kept = [m for m in site.meshes if m.kind in ("building", "pole", "tree", "sign")]
    centres = {tuple(np.round((m.vertices @ site.enu_from_site).mean(0), 2)) for m in kept}
    turned = {tuple(np.round(np.array(c) @ R.T, 2)) for c in centres}
    assert turned == centres


def test_repetitive_facades_repeat_one_module() -> None:
    cfg = PRESETS["crossroads"]
    site = build_site("s", "crossroads", cfg, np.random.default_rng(5))
    walls = [m for m in site.meshes if m.kind == "building" and np.ptp(m.vertices[:, 2]) > 1]
    # Many walls, few distinct textures: the modules of a row share theirs.
    assert len({m.texture for m in walls}) * 3 <= len(walls)
    plain = preset_config("standard", facade_family="plain", facade_repeat=False)
    walls_p = [
        m
        for m in build_site("s", "intersection", plain, np.random.default_rng(5)).meshes
        if m.kind == "building" and np.ptp(m.vertices[:, 2]) > 1
    ]
    assert len({m.texture for m in walls_p}) * 2 >= len(walls_p)  # a front and a back each


@pytest.mark.parametrize("style", PLAIN_STYLES)
def test_plain_facades_are_seeded_and_flatter_than_the_procedural_ones(style: str) -> None:
    from planetcal.tasks.simulate.facades import facade

    a = plain_facade(8.0, 12.0, np.random.default_rng(3), 0.025, style)
    b = plain_facade(8.0, 12.0, np.random.default_rng(3), 0.025, style)
    assert a.shape == (480, 320, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)

    def busy(img: np.ndarray) -> float:
        g = img.astype(np.float32).mean(axis=2)
        return float(np.mean(np.abs(np.diff(g, axis=1)) > 8))

    detailed = np.mean([busy(facade(8.0, 12.0, np.random.default_rng(s))) for s in range(3)])
    assert busy(a) < detailed
    with pytest.raises(ValueError, match="style"):
        plain_facade(8.0, 12.0, np.random.default_rng(0), 0.025, "marble")


def test_per_run_gps_sigma_and_height_follow_the_config(tmp_path: Path) -> None:
    cfg = PRESETS["crossroads32"]
    assert cfg.run_gps_sigma_m(1) == (3.0, 4.0) and cfg.run_gps_sigma_m(4) == (0.5, 1.0)
    # The bias and jitter of each run have its sigma (split by the jitter fraction).
    f = cfg.gps_jitter_fraction
    rng = np.random.default_rng(0)
    for run, (sh, sv) in enumerate(zip(cfg.gps_run_sigma_h_m, cfg.gps_run_sigma_v_m, strict=True)):
        bias = np.array([gps_bias(cfg, rng, run) for _ in range(4000)])
        jit = np.array([gps_jitter(cfg, rng, run) for _ in range(4000)])
        want_b = np.array([sh, sh, sv]) * np.sqrt(1 - f * f)
        np.testing.assert_allclose(bias.std(axis=0), want_b, rtol=0.06)
        np.testing.assert_allclose(jit.std(axis=0), np.array([sh, sh, sv]) * f, rtol=0.06)
    rows, gt = _layout("crossroads32", tmp_path)
    site = gt["sites"][0]
    runs = {r["capture_run"]: r for r in site["capture_runs"]}
    assert sorted(runs) == [0, 1, 2, 3]
    for r, run in runs.items():
        assert (run["gps_sigma_h_m"], run["gps_sigma_v_m"]) == cfg.run_gps_sigma_m(r)
    # Reported minus true position: each run's mean error is its bias, within its jitter.
    from planetcal.tasks.geo import EnuFrame

    o = site["origin"]
    frame = EnuFrame(o["lat"], o["lon"], o["alt"])
    for r, run in runs.items():
        panos = [p for p in site["panoramas"] if p["capture_run"] == r]
        err = np.array(
            [
                frame.enu_from_wgs84(
                    p["reported"]["lat"], p["reported"]["lon"], p["reported"]["alt"]
                )[0]
                - np.array(p["position_enu"])
                for p in panos
            ]
        )
        jitter_h = run["gps_sigma_h_m"] * f
        assert np.all(np.abs(err[:, :2].mean(0) - run["gps_bias_enu_m"][:2]) < 4 * jitter_h)
    # A phone run 1.4 m up and a car's mast 2.5 m, cycled over the runs (level site: z).
    _, gt2 = _layout("crossroads", tmp_path, pano_run_height_m=(2.5, 1.4))
    for p in gt2["sites"][0]["panoramas"]:
        want = (2.5, 1.4)[p["capture_run"] % 2]
        assert p["capture_height_m"] == want
        assert p["position_enu"][2] == pytest.approx(want, abs=1e-9)


def test_capture_height_metadata_on_and_off(tmp_path: Path) -> None:
    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider

    for preset, on in (("phone", True), ("phone-nometa", False)):
        out = tmp_path / preset
        world_layout(preset_config(preset), out)
        with (out / "imagery" / "images.csv").open(newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            assert ("capture_height_m" in (reader.fieldnames or [])) is on
        # Stand-in pixels (the provider reads only their size): 2:1 panoramas.
        import cv2

        for r in rows:
            cv2.imwrite(
                str(out / "imagery" / "images" / r["name"]), np.zeros((32, 64, 3), np.uint8)
            )
        recs = SyntheticProvider(out).records
        assert len(recs) == len(rows) == PRESETS[preset].n_panoramas
        for rec in recs:
            if on:
                assert rec.extra["capture_height_m"] == pytest.approx(1.4)
                assert rec.extra["capture_height_sigma_m"] == pytest.approx(
                    PRESETS[preset].capture_height_sigma_m
                )
            else:
                assert "capture_height_m" not in rec.extra
                assert "capture_height_sigma_m" not in rec.extra


def test_existing_presets_emit_their_capture_height(tmp_path: Path) -> None:
    rows, gt = _layout("tiny", tmp_path)
    assert {r["capture_height_m"] for r in rows} == {"2.500"}
    assert all(p["capture_height_m"] == 2.5 for p in gt["sites"][0]["panoramas"])


def _layout_digest(preset: str, tmp_path: Path) -> str:
    """sha256 (16 hex) of a preset's images.csv (the columns of before issue 34), ground
    truth (without the config and the keys issue 34 added) and camera catalog."""
    import pyarrow.parquet as pq

    out = tmp_path / f"digest-{preset}"
    world_layout(preset_config(preset), out)
    with (out / "imagery" / "images.csv").open(newline="") as f:
        old_columns = ("name", "lat", "lon", "alt", "camera_type", "heading_deg", "pitch_deg",
                       "roll_deg", "fx", "fy", "cx", "cy", "captured_at")  # fmt: skip
        rows = [{k: r[k] for k in old_columns} for r in csv.DictReader(f)]
    gt = json.loads((out / "ground_truth.json").read_text())
    for k in ("config", "config_hash"):
        gt.pop(k)
    for s in gt["sites"]:
        s.pop("capture_runs")
        for p in s["panoramas"]:
            p.pop("capture_height_m")
    cams = pq.read_table(out / "cameras.parquet").to_pylist()
    payload = json.dumps([rows, gt, cams], sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


@pytest.mark.parametrize(
    ("preset", "digest"),
    # Drawn before the issue-34 options existed: the new options leave these worlds as
    # they were (a deliberate change of a world updates its figure here).
    [("tiny", "0049f995394ef848"), ("standard", "6727a22ec8c4a291")],
)
def test_existing_presets_keep_their_layout(preset: str, digest: str, tmp_path: Path) -> None:
    assert _layout_digest(preset, tmp_path) == digest


def test_new_presets_are_valid_and_deterministic(tmp_path: Path) -> None:
    for name in NEW_PRESETS:
        cfg = PRESETS[name]
        assert cfg.preset == name and cfg.pano_width == 2048
        assert {w for w, _ in cfg.camera_sizes} == {1920} and cfg.n_cameras == (2, 3)
    assert PRESETS["phone"].run_height_m(0) == 1.4 and PRESETS["phone"].capture_height_in_metadata
    assert not PRESETS["phone-nometa"].capture_height_in_metadata
    a = tmp_path / "a"
    b = tmp_path / "b"
    world_layout(PRESETS["crossroads"], a)
    world_layout(PRESETS["crossroads"], b)
    for f in ("imagery/images.csv", "ground_truth.json", "cameras.parquet"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"site_kinds": ("roundabout",)}, "site_kinds"),
        ({"facade_family": "marble"}, "facade_family"),
        ({"pano_run_height_m": (2.5, 0.2)}, "pano_run_height_m"),
        ({"gps_run_sigma_h_m": (-1.0,)}, "gps_run_sigma_h_m"),
        ({"capture_height_sigma_m": 0.0}, "capture_height_sigma_m"),
    ],
)
def test_bad_new_options_are_refused(changes: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SynthConfig(**changes)


@pytest.mark.slow
def test_phone_world_keeps_its_ground_distances_within_1_pct(tmp_path: Path) -> None:
    """Issue 34: capture cameras 1.4 m up (in the metadata); a site code that took them to
    be 2.5 m up would scale the model wrong and every distance with it. The site's scale
    and the accepted cameras' ground distances (median signed error) stay within 1 %."""
    from benchmarks.synthcutc import recon_config, run_variant
    from tests.synth_cache import synth_world

    world = synth_world("phone", PRESETS["phone"].seed)
    summary = run_variant("phone", world, recon_config("default", {}), tmp_path / "work", tmp_path)
    ev = json.loads((tmp_path / "phone" / "eval.json").read_text())
    accepted = [c for c in ev["cameras"] if c["status"] == "accepted"]
    assert accepted, summary["cameras"]
    for site in summary["sites"].values():
        assert site["status"] == "ok", site
        assert abs(site["truth"]["scale_error_pct"]) < 1.0, site["truth"]
    # A wrong capture height scales every distance alike: their median shows it.
    errs = [100.0 * (dh - d) / dh for c in accepted for d, dh in c["distances"]]
    assert errs and abs(float(np.median(errs))) < 1.0, errs
