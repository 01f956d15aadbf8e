"""The speed benchmark's helpers, and an end-to-end smoke run on the tiny world (slow)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.colmap_peer import _umeyama
from benchmarks.common import (
    cached_world,
    fmt,
    load_note,
    machine_info,
    markdown_table,
    write_json,
    write_markdown,
)


def test_write_json_is_strict_and_atomic(tmp_path: Path) -> None:
    p = write_json(tmp_path / "r" / "x.json", {"a": float("nan"), "b": np.float32(1.5),
                                               "c": np.arange(3), "d": [math.inf, 2]})  # fmt: skip
    text = p.read_text()
    assert json.loads(text) == {"a": None, "b": 1.5, "c": [0, 1, 2], "d": [None, 2]}
    assert "NaN" not in text and "Infinity" not in text
    assert not list((tmp_path / "r").glob("*.tmp"))
    m = write_markdown(tmp_path / "r" / "x.md", "# t")
    assert m.read_text() == "# t\n"


def test_a_cached_world_is_regenerated_when_its_config_changed(tmp_path: Path) -> None:
    from planetcal.tasks.simulate import preset_config

    small = {"n_panoramas": 2, "pano_width": 128, "n_cameras": (1, 1),
             "camera_sizes": ((320, 180),), "texel_m": 0.08}  # fmt: skip
    cfg = preset_config("tiny", **small)
    dest, took = cached_world(cfg, tmp_path / "w")
    assert took > 0 and (dest / "manifest.json").is_file()
    assert cached_world(cfg, dest) == (dest, 0.0)
    # Another config (here: a sloped site) must not reuse the level world.
    sloped = cfg.with_(site_slope_deg=(2.0, 3.0))
    _, took = cached_world(sloped, dest)
    gt = json.loads((dest / "ground_truth.json").read_text())
    assert took > 0 and gt["sites"][0]["road_plane_enu"]["normal"][2] < 0.9995


def test_markdown_table_and_cells() -> None:
    t = markdown_table(["a", "b"], [[1.234, None], ["x", float("nan")]], digits=2)
    assert t.splitlines() == ["| a | b |", "|---|---|", "| 1.23 | – |", "| x | – |"]
    assert fmt(True) == "yes"
    with pytest.raises(ValueError, match="one cell per header"):
        markdown_table(["a"], [[1, 2]])


def test_machine_info_and_load_note() -> None:
    m = machine_info()
    assert m["cpu_count"] >= 1 and m["pycolmap_version"]
    assert "load average 3.0 before" in load_note([3.0, 1, 1], [2.0, 1, 1], 2)
    assert load_note(None, None, 2) == "machine load unknown"


def test_umeyama_recovers_a_similarity() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(8, 3)) * 10
    R = Rotation.from_euler("zyx", [30, 5, -3], degrees=True).as_matrix()
    dst = 2.5 * src @ R.T + np.array([100.0, -20.0, 3.0])
    s, R_est, t = _umeyama(src, dst)
    assert s == pytest.approx(2.5, rel=1e-9)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    np.testing.assert_allclose(t, [100.0, -20.0, 3.0], atol=1e-7)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_site_speed_end_to_end_on_tiny_world(tmp_path: Path) -> None:
    from benchmarks import site_speed
    from tests.synth_cache import synth_world

    world = synth_world("tiny", 0)
    out = tmp_path / "results"
    argv = [
        "--preset", "tiny", "--world", str(world), "--features", "sift",
        "--recon-preset", "small", "--max-panoramas", "3", "--views", "8", "--view-px", "384",
        "--max-keypoints", "1024", "--out", str(out), "--work", str(tmp_path / "work"),
    ]  # fmt: skip
    assert site_speed.main(argv) == 0
    doc = json.loads((out / "site_speed_sift.json").read_text())  # strict JSON
    assert doc["meta"]["config_hash"]["sift"] == doc["ours"]["sift"]["config_hash"]
    assert "--features sift" in doc["meta"]["command"] and str(tmp_path) not in json.dumps(doc)
    ours = doc["ours"]["sift"]
    assert ours["features_used"] == "sift"
    # The site's views are made on 2 threads: one phase row (its stages ran side by side).
    for stage in ("imagery", "views (threads)", "retrieval", "matching", "mapping",
                  "registration", "plane", "localization (all cameras)"):  # fmt: skip
        assert ours["stages"][stage]["wall_s"] > 0, stage
        assert ours["stages"][stage]["peak_rss_gib"] > 0.05, stage
    assert "extraction" not in ours["stages"]  # not timed twice
    assert ours["total_s"] >= sum(v["wall_s"] for v in ours["stages"].values()) * 0.95
    assert 0 < ours["peak_rss_gib"] < 8
    # 8 level views a panorama and the small preset's 4 tilted ones.
    assert ours["pairs"]["pairs"] > 0 and ours["views_total"] == 3 * (8 + 4)
    assert len(ours["cameras"]) == doc["n_cameras"] == 2
    assert ours["accuracy"]["num_cameras"] == 2
    # The re-run hits the site-model cache: the reconstruction is a small fraction.
    rr = doc["rerun"]
    assert rr["cached"] is True
    assert rr["reconstruct_fraction"] < 0.2
    assert 0 < rr["fraction"] < 1
    peer = doc["peer"]
    assert peer["views_total"] == 3 * 12
    for stage in ("cutting", "extraction", "matching", "mapping"):
        assert peer["stages"][stage]["wall_s"] > 0, stage
    assert "speedup_vs_peer" in doc["summary"]["sift"]
    ps = doc["pair_selection"]["variants"]
    assert ps["exhaustive"]["pairs"] == 3 * 2 // 2 * 12 * 12  # every cross-panorama pair
    assert ps["geometry+retrieval"]["pairs"] <= ps["exhaustive"]["pairs"]
    assert ps["retrieval only"]["pairs"] <= ps["geometry+retrieval"]["pairs"]
    # Views and matches of the SIFT run were reused, not recomputed.
    assert doc["pair_selection"]["views_reused"] is True
    assert doc["pair_selection"]["matches_reused"] == ps["geometry+retrieval"]["pairs"]
    assert ours["stages"]["model load"]["calls"] == 1
    uc = doc["unit_costs"]["sift"]
    assert uc["extract_s_per_view"] > 0 and uc["match_s_per_pair"] > 0 and uc["keypoints_mean"] > 0
    assert "sift (from the sift run)" in doc["summary"]["projected"]
    md = (out / "site_speed_sift.md").read_text()
    assert "## Seconds per stage" in md and "| **total** |" in md and "COLMAP peer" in md
    assert "## Pair selection" in md and "## Re-run" in md and "Measured at commit" in md


def test_lund_holdout_choice_exif_focal_and_pose_errors(shared_data: Path) -> None:
    from benchmarks.lund_holdout import (
        choose_holdouts,
        exif_focal,
        model_agreement,
        rotation_angle_deg,
    )

    names = [f"{i:02d}.jpg" for i in range(1, 30)]
    spread = ["03.jpg", "09.jpg", "15.jpg", "21.jpg", "27.jpg"]
    assert choose_holdouts(names, set(names), 5) == spread
    # Unregistered photos are passed over; the choice stays in capture order.
    picked = choose_holdouts(names, set(names) - {"03.jpg", "15.jpg"}, 5)
    assert len(picked) == 5 and "03.jpg" not in picked and picked == sorted(picked)
    f = exif_focal(shared_data / "opensfm-lund" / "images" / "01.jpg", 1024, 768)
    assert f["focal_px"] == pytest.approx(35 / 36 * 1024)
    assert f["focal_px_diagonal"] == pytest.approx(35 * 1280 / math.hypot(36, 24))
    R = Rotation.from_euler("z", 3.0, degrees=True).as_matrix()
    assert rotation_angle_deg(R, np.eye(3)) == pytest.approx(3.0)
    a = {"x": {"C": np.array([3.0, 4.0, 1.0])}, "y": {"C": np.zeros(3)}}
    b = {"x": {"C": np.zeros(3)}, "y": {"C": np.zeros(3)}, "z": {"C": np.ones(3)}}
    agree = model_agreement(a, b)
    assert agree["photos"] == 2 and agree["max_horizontal_m"] == pytest.approx(5.0)


def test_lund_holdout_alignment_is_fixed_by_orientations_on_a_straight_street() -> None:
    from benchmarks.lund_holdout import align_models, rotation_angle_deg

    rng = np.random.default_rng(1)
    R_true = Rotation.from_euler("zyx", [4.0, 1.0, -2.0], degrees=True).as_matrix()
    s_true, t_true = 1.05, np.array([2.0, -1.0, 0.5])
    ref, hold = {}, {}
    for i in range(6):  # centres on one line: a centre-only fit is free about it
        R_cam = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
        c = np.array([10.0 * i, 0.0, 1.5])
        hold[str(i)] = {"R": R_cam, "C": c}
        ref[str(i)] = {"R": R_cam @ R_true.T, "C": s_true * R_true @ c + t_true}
    fit, info = align_models(hold, ref)
    assert fit is not None
    s, R, t = fit
    assert s == pytest.approx(s_true) and rotation_angle_deg(R, R_true) < 1e-4
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    assert info["residual_max_m"] < 1e-9 and info["rotation_residual_max_deg"] < 1e-4


def test_make_bench_runs_benchmarks_that_exist():
    """`make bench` runs benchmarks.run_all; every benchmark it names must be a module
    with a main()."""
    import importlib

    from benchmarks import run_all

    names = {n for suite in run_all.SUITES.values() for n, _ in suite}
    for name in sorted(names):
        mod = importlib.import_module(f"benchmarks.{name}")
        assert callable(getattr(mod, "main", None)), name
    with pytest.raises(SystemExit):
        run_all.main(["--suite", "quick", "--only", "no-such-benchmark"])


BENCHMARKS = ("colmap_peer", "features_speed", "lund_holdout", "reconstruction_ablation",
              "reconstruction_dynamic", "render_speed", "road_level_replay", "run_all",
              "scaling", "site_grouping", "site_speed", "synthcutc")  # fmt: skip


@pytest.mark.parametrize("name", BENCHMARKS)
def test_every_benchmark_answers_help(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    import importlib

    mod = importlib.import_module(f"benchmarks.{name}")
    with pytest.raises(SystemExit) as exit_info:
        mod.main(["--help"])
    assert exit_info.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_lund_provenance_hashes_the_measured_packages() -> None:
    from benchmarks.lund_holdout import PROVENANCE_PACKAGES, _provenance

    prov = _provenance()
    assert set(prov["sha256"]) == set(PROVENANCE_PACKAGES)
    assert all(len(h) == 16 for h in prov["sha256"].values())
