"""Benchmark results: ``write_result`` adds ``meta`` and names no folder of the machine, and
every result kept in ``benchmarks/results`` has its Markdown, a commit and no such path."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from benchmarks.common import (
    REPO,
    RESULTS_DIR,
    bench_command,
    code_version,
    meta_line,
    strip_machine_paths,
    write_result,
)


def test_write_result_adds_meta_and_makes_paths_relative(tmp_path: Path) -> None:
    from planetcal.tasks.config import config_hash
    from planetcal.tasks.sfm.config import PRESETS

    out = tmp_path / "results"
    data = {
        "meta": {"stale": True},  # replaced, not merged
        "world": str(REPO / "build" / "bench" / "worlds" / "standard-0"),
        "model": str(out / "sites" / "s00"),
        "note": f"read {Path('/opt/elsewhere/data/lund')} and fx / fy, 1/2, sites/*",
    }
    cfg = PRESETS["default"]
    js, md = write_result(
        out, "x", data, "# X\n\nWorld: `" + data["world"] + "`\n", config={"sift": cfg},
        command=bench_command("site_speed", ["--world", data["world"]]),
    )  # fmt: skip
    doc = json.loads(js.read_text())
    assert list(doc)[0] == "meta" and "stale" not in doc["meta"]
    meta = doc["meta"]
    assert meta["config_hash"] == {"sift": config_hash(cfg)}
    assert meta["machine"]["cores"] >= 1 and meta["machine"]["gpu"] == "none"
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", meta["date"])
    assert meta["commit"] == code_version()
    assert doc["model"] == "sites/s00"
    assert doc["note"] == "read .../lund and fx / fy, 1/2, sites/*"
    # Outside the checkout the output folder cannot reach the world by a relative path.
    if not str(out).startswith(str(REPO)):
        assert doc["world"] == ".../standard-0"
    text = md.read_text()
    assert str(REPO) not in js.read_text() and str(REPO) not in text
    assert text.startswith("# X\n") and text.rstrip().endswith(meta_line(meta))
    assert "python -m benchmarks.site_speed --world" in text


def test_a_path_inside_the_checkout_is_relative_to_the_output_folder() -> None:
    world = REPO / "build" / "bench" / "worlds" / "standard-0"
    got = strip_machine_paths({"w": str(world), "l": [f"at {world}/x.json"]}, RESULTS_DIR)
    assert got == {
        "w": "../../build/bench/worlds/standard-0",
        "l": ["at ../../build/bench/worlds/standard-0/x.json"],
    }


def test_code_version_is_the_checkouts_commit() -> None:
    version = code_version()
    if version is None:
        pytest.skip("not a git checkout")
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", version)


def _kept_results() -> list[Path]:
    return sorted(RESULTS_DIR.glob("*.json"))


def test_every_kept_result_has_meta_markdown_and_no_machine_path() -> None:
    results = _kept_results()
    assert results, "benchmarks/results holds no result"
    assert len(list(RESULTS_DIR.iterdir())) <= 60, "one result per benchmark, not a diary"
    machine_path = re.compile(r"(?<![\w.~/-])/(?:work|tmp|home|root|Users)/")
    for path in results:
        doc = json.loads(path.read_text())
        meta = doc.get("meta")
        assert meta, path.name
        assert re.fullmatch(r"[0-9a-f]{7,40}(-dirty)?", str(meta["commit"])), path.name
        for key in ("config_hash", "machine", "date", "command"):
            assert key in meta, (path.name, key)
        assert meta["machine"]["gpu"] == "none", path.name
        md = path.with_suffix(".md")
        assert md.is_file(), f"{path.name} has no Markdown"
        for text in (path.read_text(), md.read_text()):
            assert not machine_path.search(text), path.name
            assert not re.search(r"(?i)session \d", text), path.name
        assert "Measured at commit" in md.read_text(), md.name
