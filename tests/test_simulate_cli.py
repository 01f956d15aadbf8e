"""``planetcal synth``: bad input fails naming the parameter; output is never silently
overwritten; a small world is written in the public format."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import piexif
import pytest
from typer.testing import CliRunner

from planetcal.flows.cli import app
from planetcal.tasks.simulate import OutputExistsError, generate_world, preset_config

runner = CliRunner()


def _run(*args: str):
    return runner.invoke(app, ["synth", *args])


def test_help() -> None:
    r = _run("--help")
    assert r.exit_code == 0
    assert "--preset" in r.output and "--overwrite" in r.output


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--preset", "nonsense"], "nonsense"),
        (["--preset", "tiny", "--hfov-deg", "0:90"], "camera_hfov_deg"),
        (["--preset", "tiny", "--hfov-deg", "40:180"], "camera_hfov_deg"),
        (["--preset", "tiny", "--hfov-deg", "-10"], "camera_hfov_deg"),
        (["--preset", "tiny", "--camera-height-m", "-2:5"], "camera_height_m"),
        (["--preset", "tiny", "--panoramas", "0"], "n_panoramas"),
        (["--preset", "tiny", "--pano-width", "0"], "pano_width"),
        (["--preset", "tiny", "--sites", "0"], "n_sites"),
    ],
)
def test_bad_input_names_the_parameter(tmp_path: Path, args: list[str], names: str) -> None:
    out = tmp_path / "w"
    r = _run("--out", str(out), *args)
    assert r.exit_code == 2, r.output
    assert names in r.output
    assert not out.exists()


def test_unknown_preset_lists_the_choices() -> None:
    with pytest.raises(ValueError, match="synthcutc"):
        preset_config("nope")


def test_small_world_and_no_silent_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "w"
    args = [
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--seed",
        "3",
        "--panoramas",
        "2",
        "--pano-width",
        "256",
        "--cameras",
        "1:1",
        "--photos",
        "1",
    ]
    r = _run(*args)
    assert r.exit_code == 0, r.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 3 and len(manifest["sites"]) == 1
    gt = json.loads((out / "ground_truth.json").read_text())
    assert len(gt["cameras"]) == 1 and len(gt["sites"][0]["panoramas"]) == 2
    assert len(list((out / "imagery" / "images").glob("*.jpg"))) == 3
    # The perspective photo: a CSV row and EXIF GPS as a phone writes it.
    with (out / "imagery" / "images.csv").open() as f:
        rows = {r["name"]: r for r in csv.DictReader(f)}
    photo = gt["sites"][0]["street_photos"][0]
    row = rows[photo["name"]]
    assert row["camera_type"] == "perspective"
    exif = piexif.load(str(out / "imagery" / "images" / photo["name"]))
    lat_dms = exif["GPS"][piexif.GPSIFD.GPSLatitude]
    lat = sum(n / d / 60**i for i, (n, d) in enumerate(lat_dms))
    sign = -1 if exif["GPS"][piexif.GPSIFD.GPSLatitudeRef] == b"S" else 1
    assert sign * lat == pytest.approx(float(row["lat"]), abs=1e-6)
    assert photo["reported"]["lat"] == pytest.approx(float(row["lat"]), abs=1e-7)
    assert exif["Exif"][piexif.ExifIFD.FocalLengthIn35mmFilm] > 0
    assert (out / "cameras" / f"{gt['cameras'][0]['camera_id']}.jpg").is_file()
    before = (out / "ground_truth.json").read_bytes()
    # Existing world: refused without --overwrite, untouched.
    r = _run(*args)
    assert r.exit_code == 2 and "--overwrite" in r.output
    assert (out / "ground_truth.json").read_bytes() == before
    # With --overwrite the same seed gives the same world.
    r = _run(*args, "--overwrite")
    assert r.exit_code == 0, r.output
    assert json.loads((out / "ground_truth.json").read_text())["cameras"] == gt["cameras"]


def test_overwrite_refuses_a_folder_that_is_not_a_world(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    with pytest.raises(OutputExistsError, match="not empty"):
        generate_world(preset_config("tiny"), out)
    with pytest.raises(OutputExistsError, match="refusing"):
        generate_world(preset_config("tiny"), out, overwrite=True)
    assert (out / "thesis.tex").read_text() == "precious"


def test_presets_are_what_the_issue_asks() -> None:
    import numpy as np

    from planetcal.tasks.simulate.config import PRESETS
    from planetcal.tasks.simulate.world import _cam_counts

    assert set(PRESETS) == {"tiny", "easy", "standard", "hard", "synthcutc", "crossroads",
                            "crossroads32", "phone", "phone-nometa"}  # fmt: skip
    std, hard, cutc = preset_config("standard"), preset_config("hard"), preset_config("synthcutc")
    assert std.pano_width == 4096 and std.n_panoramas == 8 and std.n_cameras == (2, 5)
    assert (std.gps_sigma_h_m, std.gps_sigma_v_m, std.heading_sigma_deg) == (1.5, 3.0, 2.0)
    assert hard.n_panoramas < std.n_panoramas and hard.gps_independent
    assert hard.k1[1] < std.k1[1] and hard.lighting_gap > std.lighting_gap
    assert hard.n_moving_cars[0] > std.n_moving_cars[0]
    assert cutc.n_sites == 6 and cutc.cameras_total == 20 and cutc.seed == 2024
    assert set(cutc.site_kinds) == {"intersection", "straight", "t_junction"}
    assert cutc.road_width_m == (8.0, 25.0)
    counts = _cam_counts(cutc, np.random.default_rng(cutc.seed))
    assert sum(counts) == 20 and min(counts) >= 2 and max(counts) <= 5
