"""Every notebook under notebooks/ runs top to bottom (jupytext percent format is plain Python)."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

from tests.synth_cache import synth_world

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.py"))


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(notebook: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PLANETCAL_WORLD", str(synth_world("tiny", 0)))
    monkeypatch.delenv("PLANETCAL_RECORD", raising=False)
    runpy.run_path(str(notebook), run_name="__main__")


def test_there_is_a_notebook() -> None:
    assert NOTEBOOKS
