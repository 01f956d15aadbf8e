"""The README's reliability figures are the suite's own: they match the last result of
``benchmarks/reliability_suite.py``, and that result covers every case the suite has now
(rerun the benchmark after adding a case)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
RESULT = REPO / "benchmarks" / "results" / "reliability_suite.json"
COLUMNS = ("cases", "clear_errors", "promised_behaviour", "broken", "hangs")
RERUN = "run `python -m benchmarks.reliability_suite` and copy its figures into the README"


def readme_figures() -> dict[str, int]:
    """The figures row of the README's "Reliability" section (the table under it)."""
    text = (REPO / "README.md").read_text("utf-8")
    section = text.split("\n## Reliability\n", 1)[1].split("\n## ", 1)[0]
    head = next(ln for ln in section.splitlines() if ln.startswith("| cases tried"))
    lines = section.splitlines()
    at = lines.index(head) + 2
    if at >= len(lines) or not lines[at].startswith("|"):
        pytest.fail(f"the README's Reliability table has no figures row; {RERUN}")
    row = lines[at]
    cells = [c.strip() for c in row.strip("|").split("|")]
    return dict(zip(COLUMNS, (int(c.replace(",", "")) for c in cells), strict=True))


def load_result() -> dict[str, Any]:
    if not RESULT.is_file():
        pytest.fail(f"{RESULT.name} is missing; {RERUN}")
    return dict(json.loads(RESULT.read_text("utf-8")))


def test_readme_figures_are_the_suites_result() -> None:
    result = load_result()
    figures = result["figures"]
    assert readme_figures() == {k: figures[k] for k in COLUMNS}
    assert figures["broken"] == 0 and figures["hangs"] == 0


def test_the_result_covers_every_case_of_the_suite() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "tests/reliability", "--collect-only", "-q",
         f"--ignore={Path(__file__).relative_to(REPO)}", "-p", "no:cacheprovider"],
        cwd=str(REPO), capture_output=True, text=True, timeout=300,
    ).stdout  # fmt: skip
    collected = {ln.strip() for ln in out.splitlines() if re.match(r"tests/reliability/\S+::", ln)}
    counted = set(load_result()["cases"])
    assert collected == counted, f"{sorted(collected ^ counted)}: {RERUN}"
