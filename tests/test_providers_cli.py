"""``planetcal providers list`` and ``planetcal providers search``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from planetcal.flows.cli import app


def test_list_table_shows_credentials_and_opt_in(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MAPILLARY_TOKEN", "MLY|cli|secret-token-for-cli")
    monkeypatch.delenv("GOOGLE_MAPS_API_KEY", raising=False)
    monkeypatch.delenv("PLANETCAL_GSV_ACCEPT_TERMS", raising=False)
    res = CliRunner().invoke(app, ["providers", "list"])
    assert res.exit_code == 0, res.output
    lines = {
        line.split("│")[1].strip(): line for line in res.output.splitlines() if line.count("│") > 4
    }
    assert {"local", "synthetic", "mapillary", "gsv", "bing", "panoramax"} <= set(lines)
    assert (
        "yes (MAPILLARY_TOKEN" in lines["mapillary"] and "no (GOOGLE_MAPS_API_KEY" in lines["gsv"]
    )
    assert "not enabled" in res.output and "not needed" in lines["local"]
    assert "secret-token-for-cli" not in res.output
    js = json.loads(CliRunner().invoke(app, ["providers", "list", "--format", "json"]).stdout)
    gsv = next(d for d in js if d["name"] == "gsv")
    assert (
        gsv["opt_in"] is True and gsv["enabled"] is False and gsv["credentials_configured"] is False
    )


def test_search_local_folder(shared_data: Path) -> None:
    args = [
        "providers",
        "search",
        "local",
        "--lat",
        "55.698166",
        "--lon",
        "13.195388",
        "--imagery",
        str(shared_data / "opensfm-lund"),
        "--max-images",
        "3",
        "--format",
        "json",
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["records"][0]["image_id"] == "01.jpg" and len(out["selection"]["selected"]) == 3


def test_search_errors_exit_1(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app,
        ["providers", "search", "local", "--lat", "0", "--lon", "0", "--imagery", str(tmp_path)],
    )
    assert res.exit_code == 1 and "no images/" in res.output
    res = CliRunner().invoke(app, ["providers", "search", "nosuch", "--lat", "0", "--lon", "0"])
    assert res.exit_code == 1 and "unknown imagery provider" in res.output
    res = CliRunner().invoke(app, ["providers", "--help"])
    assert res.exit_code == 0 and "list" in res.output and "search" in res.output
