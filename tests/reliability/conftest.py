"""The fault-injection suite's ledger: what each case promised and how it ended.

Each case is counted once it has run: ``error`` when its test checks for a refusal (it
uses ``pytest.raises`` or asserts an ``error:`` line or exit code 2), ``behaviour``
otherwise (the normal result, a resumed run, nothing left behind). A failed case counts
as a ``hang`` when pytest-timeout stopped it, else as ``broken`` (a traceback, a wrong
answer, or data lost: every case also checks what was committed). With
``PLANETCAL_RELIABILITY_LEDGER=FILE`` the ledger is written to FILE as JSON at the end of
the session (``benchmarks/reliability_suite.py`` does this for the README's figures).
"""

from __future__ import annotations

import inspect
import json
import os
import re
from pathlib import Path
from typing import Any

import pytest

LEDGER_ENV = "PLANETCAL_RELIABILITY_LEDGER"
# How a test checks for a refusal (its source is read once per case).
_ERROR_CHECKS = re.compile(
    r"pytest\.raises\(|one_error_line\(|\"error:\"|exit_code == 2|returncode == 2|code == 2"
)

_cases: dict[str, dict[str, Any]] = {}


def case_kind(item: pytest.Item) -> str:
    """``error`` or ``behaviour``: what the case promises (see the module docstring)."""
    fn = getattr(item, "function", None)
    try:
        src = inspect.getsource(fn) if fn is not None else ""
    except (OSError, TypeError):
        src = ""
    return "error" if _ERROR_CHECKS.search(src) else "behaviour"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    outcome = yield
    rep = outcome.get_result()
    if rep.when == "setup" and rep.skipped:
        _cases[item.nodeid] = {"kind": case_kind(item), "outcome": "skipped"}
        return
    if rep.when != "call" and not (rep.when == "setup" and rep.failed):
        return
    entry = {"kind": case_kind(item), "outcome": rep.outcome, "seconds": round(rep.duration, 2)}
    if rep.failed:
        text = str(rep.longrepr)
        entry["failure"] = "hang" if "Timeout" in text else "broken"
    _cases[item.nodeid] = entry


def ledger_figures(cases: dict[str, dict[str, Any]]) -> dict[str, int]:
    """The suite's figures from its ledger."""
    ran = [c for c in cases.values() if c["outcome"] != "skipped"]
    failed = [c for c in ran if c["outcome"] == "failed"]
    return {
        "cases": len(ran),
        "skipped": len(cases) - len(ran),
        "clear_errors": sum(1 for c in ran if c["kind"] == "error" and c["outcome"] == "passed"),
        "promised_behaviour": sum(
            1 for c in ran if c["kind"] == "behaviour" and c["outcome"] == "passed"
        ),
        "hangs": sum(1 for c in failed if c.get("failure") == "hang"),
        "broken": sum(1 for c in failed if c.get("failure") == "broken"),
    }


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    dest = os.environ.get(LEDGER_ENV)
    if not dest or not _cases:
        return
    doc = {"figures": ledger_figures(_cases), "cases": dict(sorted(_cases.items()))}
    Path(dest).write_text(json.dumps(doc, indent=2) + "\n", "utf-8")
