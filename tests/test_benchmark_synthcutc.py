"""The synthcutc accuracy benchmark end to end on the tiny world (slow): it reconstructs,
calibrates, scores cameras and site models, and writes its tables."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


@pytest.mark.slow
def test_synthcutc_benchmark_on_the_tiny_world(tmp_path: Path) -> None:
    from benchmarks import synthcutc
    from tests.synth_cache import synth_world

    world = synth_world("tiny", 0)
    out = tmp_path / "bench"
    argv = ["--variants", "sift", "--world", str(world), "--recon-preset", "small",
            "--max-sites", "1", "--out", str(out)]  # fmt: skip
    assert synthcutc.main(argv) == 0
    summary = json.loads((out / "sift" / "summary.json").read_text())
    gt = json.loads((world / "ground_truth.json").read_text())
    site_id = gt["sites"][0]["site_id"]
    n_cams = sum(c["site_id"] == site_id for c in gt["cameras"])
    assert summary["num_cameras"] == n_cams
    assert len(summary["cameras"]) == n_cams
    truth = summary["sites"][site_id]["truth"]
    # The site model against the truth: registered, scale within the 1 % target
    # with margin for SfM's run-to-run differences, a level road near the right height.
    assert truth["views_registered"] >= 0.95 * truth["views_total"]
    assert abs(truth["scale_error_pct"]) < 2.0
    assert truth["plane_normal_error_deg"] < 0.5
    assert abs(truth["capture_height_error_m"]) < 0.1
    # Cameras: every localized one has an in-site position error beside the absolute one.
    ev = json.loads((out / "sift" / "eval.json").read_text())
    localized = [c for c in ev["cameras"] if c["localized"]]
    assert localized, summary["cameras"]
    for c in localized:
        assert c["position_error_in_site_m"] is not None
        assert c["position_error_in_site_m"] <= c["position_error_m"] + 5.0
    table = (out / "results.md").read_text()
    assert "pos in site median m" in table and "site models" in table
    assert site_id in table
    # The result: every variant's summary and per-camera errors, with the run's meta.
    result = json.loads((out / "results.json").read_text())
    assert set(result) == {"meta", "variants", "cameras"}
    assert result["variants"]["sift"]["num_cameras"] == n_cams
    assert len(result["cameras"]["sift"]) == n_cams
    assert set(result["meta"]["config_hash"]) == {"sift"}
    assert str(tmp_path) not in json.dumps(result) and str(world) not in table


def test_config_overrides_keep_tuple_values_whole() -> None:
    import argparse

    from benchmarks.common import config_overrides
    from planetcal.tasks.localization.config import LocalizationConfig

    ap = argparse.ArgumentParser()
    got = config_overrides(
        "top_k=20, fallback_prescreen_features=('aliked', 'xfeat'),"
        "refine_thresholds_px=(10.0, 4.0)",
        LocalizationConfig,
        "--localization",
        ap,
    )
    assert got == {"top_k": 20, "fallback_prescreen_features": ("aliked", "xfeat"),
                   "refine_thresholds_px": (10.0, 4.0)}  # fmt: skip
    with pytest.raises(SystemExit):
        config_overrides("no_such_field=1", LocalizationConfig, "--localization", ap)


def test_reconstruction_overrides_reach_the_site_config() -> None:
    import argparse

    from benchmarks.common import config_overrides
    from benchmarks.synthcutc import recon_config
    from planetcal.tasks.sfm.config import ReconstructionConfig

    ap = argparse.ArgumentParser()
    got = config_overrides(
        "ba_global_growth_ratio=2.0, verification_min_trials=20",
        ReconstructionConfig,
        "--reconstruction",
        ap,
    )
    cfg = recon_config("default", {"features": "sift", **got})
    assert cfg.ba_global_growth_ratio == 2.0 and cfg.verification_min_trials == 20
    assert cfg.features.name == "sift"
    with pytest.raises(SystemExit):
        config_overrides("growth=2", ReconstructionConfig, "--reconstruction", ap)


def test_site_speed_reconstruction_overrides_reach_its_site_config() -> None:
    from benchmarks.site_speed import parse_args, recon_config

    args = parse_args(["--reconstruction", "ba_local_max_refinements=1,verification_min_trials=20"])
    assert args.reconstruction == {"ba_local_max_refinements": 1, "verification_min_trials": 20}
    cfg = recon_config("default", "sift", args.reconstruction)
    assert cfg.ba_local_max_refinements == 1 and cfg.verification_min_trials == 20
    # Not the defaults, so the assertions above can only pass through the override.
    assert recon_config("default", "sift").verification_min_trials != 20
    assert parse_args([]).reconstruction == {}
    with pytest.raises(SystemExit):
        parse_args(["--reconstruction", "refinements=2"])


def test_pair_matcher_confidence_reaches_the_site_config() -> None:
    import argparse

    from benchmarks.common import matcher_confidence_arg, tuned_recon_config

    got = matcher_confidence_arg("xfeat:0.95:0.95, aliked:0.9:-1")
    assert got == (("xfeat", 0.95, 0.95), ("aliked", 0.9, -1.0))
    cfg = tuned_recon_config("default", {"features": "xfeat", "pair_matcher_confidence": got})
    assert cfg.pair_matcher_confidence == got and cfg.features.name == "xfeat"
    for bad in ("xfeat:0.95", "xfeat:high:0.9"):
        with pytest.raises(argparse.ArgumentTypeError, match="NAME:DEPTH:WIDTH"):
            matcher_confidence_arg(bad)
