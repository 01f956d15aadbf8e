"""The fault-injection suite's figures: cases tried, clear errors, hangs, broken cases.

Runs ``pytest tests/reliability`` with its ledger on (``tests/reliability/conftest.py``
says how each case is counted) and writes ``reliability_suite.json`` and ``.md`` to
``--out`` (default benchmarks/results); the README's "Reliability" figures are these, and
``tests/reliability/test_reliability_figures.py`` checks that they agree.

    .venv/bin/python -m benchmarks.reliability_suite
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS_DIR, bench_command, markdown_table, write_result

REPO = Path(__file__).resolve().parents[1]
SUITE = "tests/reliability"
# The check of the figures against this result is not a case of the suite it counts.
FIGURES_TEST = "tests/reliability/test_reliability_figures.py"
LEDGER_ENV = "PLANETCAL_RELIABILITY_LEDGER"


def markdown(result: dict[str, Any]) -> str:
    """The figures as a table, then the cases by file."""
    f = result["figures"]
    keys = ["cases", "clear_errors", "promised_behaviour", "hangs", "broken", "skipped"]
    head = markdown_table([k.replace("_", " ") for k in keys], [[f[k] for k in keys]])
    by_file: dict[str, int] = {}
    for nodeid in result["cases"]:
        name = nodeid.split("::")[0].rsplit("/", 1)[-1]
        by_file[name] = by_file.get(name, 0) + 1
    files = markdown_table(["file", "cases"], sorted(by_file.items()))
    return f"# Fault-injection suite\n\n{head}\n\n{files}\n"


def run_suite(extra: list[str]) -> dict[str, Any]:
    """Run the suite with its ledger on; returns the ledger (figures and cases)."""
    import os

    with tempfile.TemporaryDirectory() as tmp:
        ledger = Path(tmp) / "ledger.json"
        env = {**os.environ, LEDGER_ENV: str(ledger)}
        cmd = [sys.executable, "-m", "pytest", SUITE, f"--ignore={FIGURES_TEST}", "-q",
               "-p", "no:cacheprovider", *extra]  # fmt: skip
        subprocess.run(cmd, cwd=str(REPO), env=env, check=False)
        if not ledger.is_file():
            raise SystemExit("the suite wrote no ledger (did pytest collect it?)")
        return dict(json.loads(ledger.read_text("utf-8")))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args, extra = ap.parse_known_args(argv)
    result = run_suite(extra)
    js, md = write_result(args.out, "reliability_suite", result, markdown(result),
                          command=bench_command("reliability_suite", argv))  # fmt: skip
    sys.stdout.write(md.read_text())
    return 0 if not (result["figures"]["hangs"] or result["figures"]["broken"]) else 1


if __name__ == "__main__":
    sys.exit(main())
