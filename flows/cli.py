"""The ``planetcal`` command line. Each command group lives in its own ``flows/cli_*.py``
module, which registers itself on ``app`` through ``register(app)``; what the commands
share (options, formats, errors) is in ``flows/cli_options.py``."""

from __future__ import annotations

import importlib
import logging
import sys

import typer

# Exit codes scripts can rely on: 0 ok, 1 the command ran and found problems (bad rows,
# failed cameras), 2 bad arguments or input that cannot be read.
from planetcal.flows.cli_options import EXIT_FAILURE as EXIT_FAILURE
from planetcal.flows.cli_options import EXIT_OK as EXIT_OK
from planetcal.flows.cli_options import EXIT_USAGE as EXIT_USAGE
from planetcal.tasks import __version__
from planetcal.tasks.log import configure

app = typer.Typer(
    name="planetcal",
    help="Calibrate traffic cameras from street-level imagery.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)

COMMAND_MODULES: tuple[str, ...] = (
    "planetcal.flows.cli_catalog",
    "planetcal.flows.cli_catalog_lists",
    "planetcal.flows.cli_run",
    "planetcal.flows.cli_synth",
    "planetcal.flows.cli_calibrate",
    "planetcal.flows.cli_providers",
    "planetcal.flows.cli_reconstruct",
    "planetcal.flows.cli_models",
    "planetcal.flows.cli_env",
    "planetcal.flows.cli_measure",
    "planetcal.flows.cli_export",
    "planetcal.flows.cli_inspect",
    "planetcal.flows.cli_report",
    "planetcal.flows.cli_traffic",
    "planetcal.flows.cli_watch",
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"planetcal {__version__}")
        raise typer.Exit(EXIT_OK)


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging."),
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    configure(logging.DEBUG if verbose else logging.INFO)


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


def main() -> None:
    sys.exit(app())
