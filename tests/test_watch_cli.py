"""``planetcal watch`` on the command line (issue 32): help, durations, one-line errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from planetcal.flows.cli import app
from planetcal.flows.cli_watch import seconds_of


def _invoke(*args: str) -> Any:
    return CliRunner().invoke(app, list(args))


def _error_lines(result: Any) -> list[str]:
    return [ln for ln in result.output.splitlines() if ln.strip()]


def test_help_names_the_options() -> None:
    result = _invoke("watch", "--help")
    assert result.exit_code == 0, result.output
    for opt in ("--catalog", "--db", "--every", "--store", "--json"):
        assert opt in result.output


@pytest.mark.parametrize(("text", "seconds"), [("90s", 90.0), ("15m", 900.0), ("2h", 7200.0),
                                              ("1.5d", 129600.0), (" 5 m ", 300.0)])  # fmt: skip
def test_durations(text: str, seconds: float) -> None:
    assert seconds_of(text) == seconds


@pytest.mark.parametrize("text", ["15", "0m", "-5m", "15 minutes", "m", ""])
def test_bad_durations(text: str) -> None:
    with pytest.raises(ValueError, match="--every"):
        seconds_of(text)


def test_bad_every_is_one_error_line(tmp_path: Path) -> None:
    result = _invoke("watch", "--catalog", str(tmp_path / "c.parquet"), "--db",
                     str(tmp_path / "r.duckdb"), "--every", "fortnightly")  # fmt: skip
    assert result.exit_code == 2
    lines = _error_lines(result)
    assert len(lines) == 1 and lines[0].startswith("error: --every 'fortnightly'")
    assert "15m" in lines[0] and "Traceback" not in result.output


def test_missing_catalog_is_one_error_line(tmp_path: Path) -> None:
    missing = tmp_path / "nope.parquet"
    result = _invoke("watch", "--catalog", str(missing), "--db", str(tmp_path / "r.duckdb"))
    assert result.exit_code == 2
    lines = _error_lines(result)
    assert len(lines) == 1 and lines[0].startswith("error: camera catalog")
    assert "nope.parquet" in " ".join(result.output.split())


def test_missing_database_is_one_error_line(tmp_path: Path) -> None:
    from planetcal.catalog.cameras import CameraRow, write_cameras

    cat = tmp_path / "cameras.parquet"
    write_cameras([CameraRow("cam-1", 40.0, -80.0, str(tmp_path / "f.jpg"))], cat)
    result = _invoke("watch", "--catalog", str(cat), "--db", str(tmp_path / "r.duckdb"))
    assert result.exit_code == 2
    text = " ".join(result.output.split())
    assert text.startswith("error: catalog database") and "planetcal run" in text
