"""``planetcal traffic measure`` on a synthetic video (record file), and its one-line errors."""

from __future__ import annotations

from pathlib import Path

from ground_fixtures import make_record
from traffic_fixtures import two_lane_scene, write_clip
from typer.testing import CliRunner

from planetcal.flows.cli import app


def test_traffic_measure_on_a_video(tmp_path: Path) -> None:
    rec = make_record(roll_deg=0.0)
    (tmp_path / "rec.json").write_text(rec.to_json())
    video = write_clip(rec, tmp_path / "clip", two_lane_scene(rec), seconds=6.0, as_video=True)
    res = CliRunner().invoke(app, ["traffic", "measure", "--video", str(video), "--record",
                                   str(tmp_path / "rec.json"), "--out", str(tmp_path / "out"),
                                   "--format", "json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    import json

    doc = json.loads(res.stdout)
    assert len(doc["crossings"]) == 4
    assert all(5.0 < c["speed_mps"] < 20.0 for c in doc["crossings"])
    assert (tmp_path / "out" / "heatmap_birdseye.png").is_file()


def test_traffic_measure_errors_are_one_line(tmp_path: Path) -> None:
    rec = make_record(roll_deg=0.0)
    (tmp_path / "rec.json").write_text(rec.to_json())
    base = ["traffic", "measure", "--record", str(tmp_path / "rec.json"), "--out", str(tmp_path)]
    res = CliRunner().invoke(app, [*base, "--video", str(tmp_path / "missing.mp4")])
    assert res.exit_code == 2 and "error:" in res.output and "does not exist" in res.output
    (tmp_path / "frames").mkdir()
    res = CliRunner().invoke(app, [*base, "--video", str(tmp_path), "--trap", "x:1,2"])
    assert res.exit_code == 2 and "is not a trap" in res.output
    bad = make_record(status="rejected", roll_deg=0.0)
    (tmp_path / "rej.json").write_text(bad.to_json())
    res = CliRunner().invoke(app, ["traffic", "measure", "--record", str(tmp_path / "rej.json"),
                                   "--out", str(tmp_path), "--video", str(tmp_path)])  # fmt: skip
    assert res.exit_code == 1 and "rejected" in res.output
