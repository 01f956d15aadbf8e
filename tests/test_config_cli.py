"""Configuration as users expect, on the command line: ``--config`` and ``--set`` on every
command that calibrates (exit 2 naming a bad key or value), the resolved config written
beside the outputs, one store shared by ``reconstruct``, ``calibrate`` and ``run``,
``--format``, ``planetcal env``, help texts without reStructuredText, and logs of one line
per record.

The reconstruction and localization children are replaced by fakes that count their
calls: what is tested is which command reuses what another built."""

from __future__ import annotations

import csv
import io
import json
import logging
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from flows_fixtures import textured_jpeg
from typer.testing import CliRunner

import planetcal.tasks.pipeline.children as children
from planetcal.catalog.cameras import write_cameras
from planetcal.flows.cli import app
from planetcal.tasks.record import CalibrationRecord

LAT, LON = 40.0, -80.0


def _invoke(*args: str) -> Any:
    return CliRunner().invoke(app, list(args))


def _one_line(text: str) -> str:
    return " ".join(text.split())


@pytest.fixture
def imagery(tmp_path: Path) -> Path:
    """A local-provider folder of two photos 5-6 m from the camera."""
    root = tmp_path / "imagery"
    rows = [("a.jpg", LAT + 0.00004, LON), ("b.jpg", LAT, LON + 0.00007)]
    for i, (name, _, _) in enumerate(rows):
        textured_jpeg(root / "images" / name, 20 + i, (640, 480))
    with (root / "images.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "lat", "lon", "camera_type"])
        w.writerows((n, la, lo, "perspective") for n, la, lo in rows)
    return root


class FakeChildren:
    """Stands in for the reconstruction and localization child processes."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[str] = []
        self.localize_cfgs: list[Any] = []
        monkeypatch.setattr(children, "run_child", self)

    def __call__(self, mode: str, request: dict[str, Any], timeout_s: float, work: Path,
                 child_log: Path | None = None, deadline: Any = None) -> Any:  # fmt: skip
        self.calls.append(mode)
        if mode == "reconstruct":
            out = Path(request["out_dir"])
            (out / "sparse").mkdir(parents=True)
            (out / "site.json").write_text(json.dumps({"status": "ok"}))
            (out / "sparse" / "points3D.bin").write_bytes(b"points")
            return {"status": "ok", "reason": "", "stats": {"images_total": len(request["images"])}}
        assert mode == "localize"
        self.localize_cfgs.append(request["cfg"])
        cam = request["camera"]
        return CalibrationRecord(
            camera_id=cam.camera_id, run_id=request["run_id"], status="accepted", num_inliers=321,
            created_at="2026-01-01T00:00:00+00:00",
        )  # fmt: skip


# -- --set / --config on every command --------------------------------------------------


def _commands(tmp_path: Path, imagery: Path) -> dict[str, list[str]]:
    frame = textured_jpeg(tmp_path / "frame.jpg", 5)
    cat = write_cameras([{"camera_id": "c0", "lat": LAT, "lon": LON, "image_uri": str(frame)}],
                        tmp_path / "cams.parquet")  # fmt: skip
    db = str(tmp_path / "r.duckdb")
    return {
        "run": ["run", "--catalog", str(cat), "--db", db, "--no-progress"],
        "serve": ["serve", "--catalog", str(cat), "--db", db],
        "demo": ["demo", "--out", str(tmp_path / "demo")],
        "calibrate": ["calibrate", "--image", str(frame), "--lat", str(LAT), "--lon", str(LON),
                      "--provider", "local", "--imagery", str(imagery), "--out", str(tmp_path / "o")],
        "reconstruct": ["reconstruct", "--imagery", str(imagery), "--out", str(tmp_path / "site")],
    }  # fmt: skip


@pytest.mark.parametrize("command", ["run", "serve", "demo", "calibrate", "reconstruct"])
def test_bad_keys_and_values_exit_2_naming_them(
    command: str, tmp_path: Path, imagery: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = FakeChildren(monkeypatch)
    base = _commands(tmp_path, imagery)[command]
    section = "reconstruction" if command == "reconstruct" else "localization"
    key = "reconstruction.no_such" if command == "reconstruct" else "localization.no_such"
    res = _invoke(*base, "--set", f"{key}=1")
    assert res.exit_code == 2, res.output
    msg = _one_line(res.output)
    assert f"unknown config key '{key}'" in msg and f"known keys of {section}" in msg
    res = _invoke(*base, "--set", "reconstruction.features.name=surf")
    assert res.exit_code == 2 and "'aliked', 'xfeat', 'sift'" in _one_line(res.output)
    res = _invoke(*base, "--set", "nosuch.x=1")
    assert res.exit_code == 2 and "unknown config section 'nosuch'" in _one_line(res.output)
    (tmp_path / "bad.toml").write_text("[localization\n")
    res = _invoke(*base, "--config", str(tmp_path / "bad.toml"))
    assert res.exit_code == 2 and "not valid TOML" in _one_line(res.output)
    if command != "serve":
        res = _invoke(*base, "--features", "surf")
        assert res.exit_code == 2 and "--features must be one of" in _one_line(res.output)
    assert fake.calls == []  # nothing ran
    assert not (tmp_path / "demo").exists() and not (tmp_path / "r.duckdb").exists()


def test_calibrate_needs_a_provider_named(tmp_path: Path) -> None:
    frame = textured_jpeg(tmp_path / "frame.jpg", 5)
    res = _invoke("calibrate", "--image", str(frame), "--lat", "1", "--lon", "2",
                  "--out", str(tmp_path / "o"))  # fmt: skip
    msg = _one_line(res.output)
    assert res.exit_code == 2 and "--provider" in msg and "local" in msg and "mapillary" in msg
    assert not (tmp_path / "o").exists()


def test_run_options_come_from_config_and_set(tmp_path: Path) -> None:
    """The run's own section: the dry run groups the cameras by run.max_gap_m from the
    file, unless --set says otherwise."""
    rows = [{"camera_id": f"c{i}", "lat": LAT + i * 0.0002, "lon": LON, "image_uri": "x.jpg"}
            for i in range(3)]  # fmt: skip
    cat = write_cameras(rows, tmp_path / "c.parquet")
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[run]\nmax_gap_m = 5.0\n")
    base = ["run", "--catalog", str(cat), "--db", str(tmp_path / "d.duckdb"), "--dry-run"]
    plan = json.loads(_invoke(*base, "--config", str(cfg), "--format", "json").stdout)
    assert len(plan["sites"]) == 3
    res = _invoke(*base, "--config", str(cfg), "--set", "run.max_gap_m=100", "-f", "json")
    assert len(json.loads(res.stdout)["sites"]) == 1
    assert not (tmp_path / "d.duckdb").exists()


def test_options_given_reach_the_flow_over_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import planetcal.flows.cli_run as cli_run

    seen: list[dict[str, Any]] = []

    def fake_flow(params: dict[str, Any], *args: Any, **kwargs: Any) -> dict[str, Any]:
        seen.append(params)
        raise SystemExit(0)

    monkeypatch.setattr(cli_run, "run_flow", fake_flow)
    cat = write_cameras([{"camera_id": "c0", "lat": LAT, "lon": LON, "image_uri": "x.jpg"}],
                        tmp_path / "c.parquet")  # fmt: skip
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[run]\nsite_retries = 4\nmax_age_days = 7\nall_cameras = false\n")
    base = ["run", "--catalog", str(cat), "--db", str(tmp_path / "d.duckdb"), "--config", str(cfg)]
    assert _invoke(*base).exit_code == 0
    assert (seen[-1]["site_retries"], seen[-1]["max_age_days"], seen[-1]["all_cameras"]) == (
        4, 7.0, False)  # fmt: skip
    res = _invoke(*base, "--retries", "0", "--all", "--providers", "mapillary",
                  "--features", "xfeat", "--preset", "small", "--store", "memory://x")  # fmt: skip
    assert res.exit_code == 0, res.output
    p = seen[-1]
    assert (p["site_retries"], p["max_age_days"], p["all_cameras"]) == (0, 7.0, True)
    assert p["default_providers"] == ["mapillary"] and p["reconstruction_preset"] == "small"
    assert p["config"] == [["reconstruction.features.name", "xfeat"]] and p["store"] == "memory://x"
    json.dumps(p)  # a flow's parameters must be JSON-able (deployments hold them)
    _invoke(*base, "--retries", "0", "--set", "run.site_retries=2")
    assert seen[-1]["site_retries"] == 2  # --set beats the option
    res = _invoke(*base, "--out", str(tmp_path / "old"))
    assert res.exit_code == 0 and seen[-1]["store"] == str(tmp_path / "old")
    assert "--out is deprecated" in res.output


# -- one store for every command --------------------------------------------------------


def test_a_site_built_by_one_command_is_reused_by_the_others(
    tmp_path: Path, imagery: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from planetcal.tasks.config import config_hash
    from planetcal.tasks.pipeline.site_task import SiteJobConfig, resolve_config

    fake = FakeChildren(monkeypatch)
    store = tmp_path / "store"
    res = _invoke("reconstruct", "--imagery", str(imagery), "--out", str(tmp_path / "site"),
                  "--store", str(store), "-f", "json")  # fmt: skip
    assert res.exit_code == 0, res.output
    built = json.loads(res.stdout)
    assert not built["cached"] and built["store_key"].startswith("sites/")
    assert (tmp_path / "site" / "site.json").is_file()
    assert tomllib.loads((tmp_path / "site" / "config.toml").read_text())["reconstruction"]
    assert fake.calls == ["reconstruct"]

    frame = textured_jpeg(tmp_path / "frame.jpg", 5)
    cal = ["calibrate", "--image", str(frame), "--lat", str(LAT), "--lon", str(LON),
           "--provider", "local", "--imagery", str(imagery), "--store", str(store),
           "--set", "localization.ransac_restarts=2", "--camera-id", "cam"]  # fmt: skip
    res = _invoke(*cal, "--out", str(tmp_path / "one"))
    assert res.exit_code == 0, res.output
    assert fake.calls == ["reconstruct", "localize"]  # the model came from the store
    # The override reached the localization, and the record carries its hash.
    assert fake.localize_cfgs[0].calibrate.localization.ransac_restarts == 2
    rec = json.loads((tmp_path / "one" / "cam.json").read_text())
    used = resolve_config(SiteJobConfig(calibrate=fake.localize_cfgs[0].calibrate))
    assert rec["config_hash"] == config_hash(used.calibrate)
    written = tomllib.loads((tmp_path / "one" / "config.toml").read_text())
    assert written["localization"]["ransac_restarts"] == 2
    assert written["calibrate"]["search_radius_m"] == 40.0

    # Another --out: neither the site nor the calibration is computed again.
    res = _invoke(*cal, "--out", str(tmp_path / "two"), "-f", "json")
    assert res.exit_code == 0, res.output
    assert fake.calls == ["reconstruct", "localize"]
    again = json.loads(res.stdout)["record"]
    assert again["num_inliers"] == 321 and again["config_hash"] == rec["config_hash"]
    assert (tmp_path / "two" / "config.toml").is_file()
    # And a second reconstruct finds its model in the store.
    res = _invoke("reconstruct", "--imagery", str(imagery), "--out", str(tmp_path / "site"),
                  "--store", str(store), "-f", "json")  # fmt: skip
    assert res.exit_code == 0 and json.loads(res.stdout)["cached"]
    assert fake.calls == ["reconstruct", "localize"]


def test_the_default_store_is_planetcal_store(
    tmp_path: Path, imagery: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    FakeChildren(monkeypatch)
    monkeypatch.setenv("PLANETCAL_STORE", str(tmp_path / "shared"))
    res = _invoke("reconstruct", "--imagery", str(imagery), "--out", str(tmp_path / "s"),
                  "-f", "json")  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["store"] == str((tmp_path / "shared").resolve())
    assert list((tmp_path / "shared" / "sites").iterdir())


# -- formats, env, help, logs -----------------------------------------------------------


def test_format_on_the_listing_commands(tmp_path: Path) -> None:
    rows = [{"camera_id": "c0", "lat": LAT, "lon": LON, "image_uri": "x.jpg"},
            {"camera_id": "c1", "lat": LAT + 0.01, "lon": LON, "image_uri": "y.jpg"}]  # fmt: skip
    cat = str(write_cameras(rows, tmp_path / "c.parquet"))
    doc = json.loads(_invoke("catalog", "validate", cat, "--format", "json").stdout)
    assert doc["good"] == 2 and doc["errors"] == []
    sites = list(csv.DictReader(io.StringIO(_invoke("catalog", "sites", cat, "-f", "csv").stdout)))
    assert len(sites) == 2 and {"site_id", "n_cameras"} <= set(sites[0])
    plan = _invoke("catalog", "plan", cat, "--format", "csv").stdout
    assert plan.splitlines()[0] == "workers,wall_s,worker_hours,cost_usd"
    assert "## Run plan" in _invoke("catalog", "plan", cat, "--format", "markdown").stdout
    names = {r["name"] for r in json.loads(_invoke("providers", "list", "-f", "json").stdout)}
    assert {"local", "mapillary"} <= names


def test_env_lists_every_variable_with_secrets_redacted(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MAPILLARY_TOKEN", "MLY|secret-token-for-env")
    monkeypatch.setenv("PLANETCAL_ORT_THREADS", "3")
    res = _invoke("env", "--format", "json")
    assert res.exit_code == 0, res.output
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert rows["MAPILLARY_TOKEN"]["value"] == "<set>" and rows["MAPILLARY_TOKEN"]["secret"]
    assert rows["PLANETCAL_ORT_THREADS"]["value"] == "3"
    for name in ("PLANETCAL_MODELS", "PLANETCAL_ALLOWED_HOSTS", "PLANETCAL_STORE",
                 "PLANETCAL_GSV_ACCEPT_TERMS", "PANORAMAX_URL", "GOOGLE_MAPS_API_KEY"):  # fmt: skip
        assert rows[name]["description"], name
    table = _invoke("env")
    assert table.exit_code == 0 and "secret-token-for-env" not in table.output
    assert "MAPILLARY_TOKEN" in table.output


def test_the_code_reads_its_variables_through_the_settings(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from planetcal.tasks.imagery.frames import FrameConfig
    from planetcal.tasks.sfm.features.models import models_dir, ort_threads

    monkeypatch.setenv("PLANETCAL_ALLOWED_HOSTS", "127.0.0.1, localhost")
    monkeypatch.setenv("PLANETCAL_ORT_THREADS", "3")
    monkeypatch.setenv("PLANETCAL_MODELS", str(tmp_path / "m"))
    assert FrameConfig().allowed_hosts == ("127.0.0.1", "localhost")
    assert ort_threads() == 3 and models_dir() == tmp_path / "m"


def _commands_of(group: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    for name, cmd in getattr(group, "commands", {}).items():
        out.append((*prefix, name))
        out += _commands_of(cmd, (*prefix, name))
    return out


def test_help_texts_show_no_restructuredtext() -> None:
    import typer.main

    rst = re.compile(r"``|:(func|class|mod|data|meth|attr):")
    commands = _commands_of(typer.main.get_command(app))
    assert ("run",) in commands and ("catalog", "plan") in commands and ("env",) in commands
    for cmd in [(), *commands]:
        res = _invoke(*cmd, "--help")
        assert res.exit_code == 0, (cmd, res.output)
        assert not rst.search(res.output), (cmd, res.output)


def test_logs_written_to_a_file_are_one_line_per_record(tmp_path: Path) -> None:
    from planetcal.tasks.log import file_handler, get_logger

    log = get_logger("test.one_line")
    handler = file_handler(tmp_path / "run.log")
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    try:
        log.info("a message %s", "x" * 200)
        log.warning("two\nlines")
        try:
            raise ValueError("boom")
        except ValueError:
            log.exception("failed")
    finally:
        log.removeHandler(handler)
        handler.close()
    lines = (tmp_path / "run.log").read_text().splitlines()
    assert len(lines) == 3
    assert lines[0].endswith("x" * 200) and "planetcal.test.one_line" in lines[0]
    assert "two | lines" in lines[1]
    assert "failed | Traceback" in lines[2] and "ValueError: boom" in lines[2]
