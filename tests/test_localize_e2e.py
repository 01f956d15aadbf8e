"""End to end on the `tiny` synthetic world: imagery -> site model -> calibration -> evaluation."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from planetcal.tasks.evaluate.metrics import evaluate
from planetcal.tasks.pipeline.calibrate import CalibrateConfig, calibrate_camera


@pytest.mark.slow
def test_tiny_world_end_to_end(tmp_path):
    from synth_cache import synth_world

    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider
    from planetcal.tasks.sfm.config import PRESETS

    world = synth_world("tiny", 0)
    gt = json.loads((world / "ground_truth.json").read_text())
    catalog = {r["camera_id"]: r for r in pq.read_table(world / "cameras.parquet").to_pylist()}
    provider = SyntheticProvider(world)
    cfg = CalibrateConfig(reconstruction=PRESETS["small"])
    records = []
    for cam in gt["cameras"]:
        row = catalog[cam["camera_id"]]
        size = (cam["intrinsics"]["width"], cam["intrinsics"]["height"])
        rec = calibrate_camera(
            cam["camera_id"], world / cam["image"], row["lat"], row["lon"], provider,
            tmp_path / "work", cfg, run_id="e2e", expected_size=size,
        )  # fmt: skip
        records.append(rec)
    # The cameras share the site: one reconstruction, the second camera reuses it.
    assert len([p for p in (tmp_path / "work" / "sites").iterdir() if p.is_dir()]) == 1
    # Every camera got through the pipeline: gated (accepted or rejected), none failed.
    for rec in records:
        assert rec.status in ("accepted", "rejected"), (rec.camera_id, rec.reason)
        assert rec.config_hash and rec.imagery_ids and rec.enu_origin_lat is not None
        if rec.status == "rejected":
            assert rec.reason  # the gates say why
    report = evaluate(gt, records)
    s = report.summary
    assert s["num_cameras"] == len(gt["cameras"]) == s["num_records"]
    # Accepted cameras passed gates that bound their quality; hold them to it.
    for cam_eval in report.cameras:
        if cam_eval.status == "accepted":
            assert cam_eval.pct_error["fx"] is not None and cam_eval.pct_error["fx"] < 5.0
            assert cam_eval.position_error_m is not None and cam_eval.position_error_m < 3.0
