"""The ``planetcal`` command line. Each command group lives in its own ``flows/cli_*.py``
module, which registers itself on :data:`app` through ``register(app)``."""

from __future__ import annotations

import importlib
import logging
import sys

import typer

from tasks import __version__
from tasks.log import configure

app = typer.Typer(
    name="planetcal",
    help="Calibrate traffic cameras from street-level imagery.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)

# Exit codes scripts can rely on.
EXIT_OK = 0
EXIT_FAILURE = 1  # the command ran and found problems (bad rows, failed cameras)
EXIT_USAGE = 2  # bad arguments or input that cannot be read

COMMAND_MODULES: tuple[str, ...] = (
    "flows.cli_catalog",
    "flows.cli_catalog_lists",
    "flows.cli_run",
    "flows.cli_synth",
    "flows.cli_calibrate",
    "flows.cli_providers",
    "flows.cli_reconstruct",
    "flows.cli_models",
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
