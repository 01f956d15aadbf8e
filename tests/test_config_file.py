"""Configuration from TOML files and ``--set``: parsing, precedence, the errors that name
the key and what it allows, the written config read back, and the config hash of a run
without overrides left as it was."""

from __future__ import annotations

import dataclasses
import inspect
import json
import tomllib
from pathlib import Path

import pytest

from planetcal.tasks.config import config_hash
from planetcal.tasks.config_file import (
    CalibrateOptions,
    ConfigError,
    Overrides,
    RunOptions,
    apply_overrides,
    calibrate_config,
    calibration_sections,
    dumps_toml,
    flatten,
    load_config_file,
    parse_set,
    parse_value,
    resolve,
    section_doc,
    write_resolved,
)


def _resolve(*sets: str, file: Path | None = None, preset: str | None = None) -> dict:
    return resolve(RunOptions(), Overrides.from_cli(file, sets), preset)


def test_values_parse_as_toml_else_as_bare_strings() -> None:
    assert parse_value("1") == 1 and parse_value("2.5") == 2.5 and parse_value("true") is True
    assert parse_value('"sift"') == "sift" and parse_value("sift") == "sift"
    assert parse_value("[1.0, 0.5]") == [1.0, 0.5]
    assert parse_value('{name = "sift"}') == {"name": "sift"}
    assert parse_set("localization.ransac_restarts=2") == ("localization.ransac_restarts", 2)
    assert parse_set("a.b = x=y") == ("a.b", "x=y")
    for bad in ("localization.top_k", "top_k=3", "=3"):
        with pytest.raises(ConfigError):
            parse_set(bad)


def test_overrides_reach_every_section_and_nested_config() -> None:
    s = _resolve(
        "localization.ransac_restarts=2",
        "reconstruction.features.name=sift",
        'reconstruction.features.name="xfeat"',  # later wins
        "ground_plane.max_tilt_deg=5",
        "gates.min_inliers=41",
        "selection.providers=mapillary",
        "localization.frame_max_keypoints=none",
        "localization.frame_scales=[1.0, 0.5]",
        "run.site_retries=3",
        "reconstruction.features={max_keypoints = 1024}",
    )
    assert s["localization"].ransac_restarts == 2
    assert s["reconstruction"].features.name == "xfeat"
    assert s["reconstruction"].features.max_keypoints == 1024
    assert s["reconstruction"].ground.max_tilt_deg == 5.0  # an int given to a float field
    assert isinstance(s["reconstruction"].ground.max_tilt_deg, float)
    assert s["gates"].min_inliers == 41 and s["run"].site_retries == 3
    assert s["selection"].providers == ("mapillary",)
    assert s["localization"].frame_max_keypoints is None
    assert s["localization"].frame_scales == (1.0, 0.5)


@pytest.mark.parametrize(
    ("item", "names"),
    [
        ("localization.no_such=1", ["'localization.no_such'", "known keys of localization", "top_k"]),
        ("nosuch.x=1", ["unknown config section 'nosuch'", "localization", "ground_plane", "run"]),
        ("ground_plane.zz=1", ["'ground_plane.zz'", "reconstruction.ground", "max_tilt_deg"]),
        ("reconstruction.features.name=surf", ["reconstruction.features.name", "'surf'",
                                               "'aliked', 'xfeat', 'sift'"]),
        ("localization.top_k=abc", ["localization.top_k", "'abc'", "expected int"]),
        ("localization.top_k=1.5", ["localization.top_k", "1.5", "expected int"]),
        ("run.offline=3", ["run.offline", "3", "expected bool"]),
        ("reconstruction.cut.num_views=0", ["reconstruction.cut.num_views", "num_views must be >= 1"]),
        ("localization.top_k.x=1", ["localization.top_k", "has no fields"]),
        ("reconstruction.features=sift", ["reconstruction.features", "not a table"]),
    ],
)  # fmt: skip
def test_errors_name_the_key_the_value_and_what_is_allowed(item: str, names: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        _resolve(item)
    msg = str(info.value)
    assert "\n" not in msg
    for n in names:
        assert n in msg, msg


def test_precedence_set_over_options_over_file_over_preset(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        '[reconstruction.features]\nname = "aliked"\nmax_keypoints = 999\n'
        "[localization]\ntop_k = 7\nransac_restarts = 3\n[run]\nmax_age_days = 5\n"
    )
    preset_only = _resolve(preset="small")
    assert preset_only["reconstruction"].features.name == "sift"
    with_file = _resolve(file=cfg, preset="small")
    assert with_file["reconstruction"].features.name == "aliked"  # the file beats the preset
    assert with_file["reconstruction"].cut == preset_only["reconstruction"].cut  # the rest stays
    o = Overrides.from_cli(cfg, ["localization.top_k=9"], [("localization.ransac_restarts", 4)])
    s = resolve(RunOptions(), o)
    assert s["localization"].top_k == 9  # --set beats the file
    assert s["localization"].ransac_restarts == 4  # an option given beats the file
    assert s["run"].max_age_days == 5.0
    assert Overrides.from_doc(o.to_doc()) == o  # JSON-able, for the flow's parameters
    assert json.loads(json.dumps(o.to_doc())) == o.to_doc()


def test_bad_config_files_exit_with_the_reason(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config_file(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("[localization\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config_file(tmp_path / "bad.toml")
    (tmp_path / "c.json").write_text('{"localization": {"top_k": 4}}')
    assert flatten(load_config_file(tmp_path / "c.json")) == [("localization.top_k", 4)]


def test_written_config_reads_back_to_the_same_sections(tmp_path: Path) -> None:
    s = _resolve("localization.frame_max_keypoints=none", "localization.ransac_restarts=2",
                 preset="small")  # fmt: skip
    text = dumps_toml(section_doc(s), ["a header"])
    assert text.startswith("# a header\n")
    doc = tomllib.loads(text)
    assert doc["localization"]["frame_max_keypoints"] == "none"
    assert doc["reconstruction"]["features"]["name"] == "sift"
    again = apply_overrides(
        {**calibration_sections(), "run": RunOptions()}, flatten(doc),
        {"ground_plane": ("reconstruction", "ground")},
    )  # fmt: skip
    assert again == s
    path = write_resolved(tmp_path / "config.toml", s)
    assert _resolve(file=path) == s
    write_resolved(tmp_path / "config.json", s)
    assert _resolve(file=tmp_path / "config.json") == s


def test_no_overrides_hash_as_before() -> None:
    """Records and runs keep their config hashes: without overrides the calibration config
    is None (the site job's defaults), with a preset what the flow made before."""
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig
    from planetcal.tasks.sfm.config import PRESETS

    assert calibrate_config(_resolve()) is None
    assert calibrate_config(_resolve("localization.top_k=15")) is None  # the default value
    small = calibrate_config(_resolve(preset="small"), "small")
    assert small == CalibrateConfig(reconstruction=PRESETS["small"])
    assert config_hash(small) == config_hash(CalibrateConfig(reconstruction=PRESETS["small"]))
    sel = calibrate_config(_resolve("selection.max_images=8"))
    assert sel.selection.max_images == 8 and sel.reconstruction is None
    loc = calibrate_config(_resolve("localization.ransac_restarts=2"))
    assert loc == CalibrateConfig(localization=dataclasses.replace(
        CalibrateConfig().localization, ransac_restarts=2))  # fmt: skip


def test_the_options_sections_match_their_commands_defaults() -> None:
    from planetcal.flows.recalibrate import recalibrate
    from planetcal.tasks.pipeline.sites import DEFAULT_MAX_GAP_M

    params = inspect.signature(recalibrate.fn).parameters
    opts = RunOptions()
    assert opts.max_gap_m == DEFAULT_MAX_GAP_M
    for f in dataclasses.fields(RunOptions):
        if f.name == "providers":  # empty: the site job's own, as the flow's None
            assert opts.providers == () and params["default_providers"].default is None
        else:
            assert getattr(opts, f.name) == params[f.name].default, f.name
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig

    assert CalibrateOptions().search_radius_m == CalibrateConfig().search_radius_m
