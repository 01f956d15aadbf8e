"""What the ``planetcal`` commands share: one option per concept, the configuration
options, the output formats and the one-line errors.

Every command that takes a calibration config has ``--config FILE.toml`` and ``--set
section.field=value`` (repeatable), resolved by :mod:`planetcal.tasks.config_file`:
``--set`` beats the command's own options given on the command line, which beat
``--config``, which beats the preset and the defaults. Every command that lists or
reports has ``--format table|json|csv``.
"""

from __future__ import annotations

import csv
import enum
import io
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from planetcal.tasks.config_file import ConfigError, Overrides, resolve

EXIT_OK = 0
EXIT_FAILURE = 1  # the command ran and found problems (bad rows, failed cameras)
EXIT_USAGE = 2  # bad arguments or input that cannot be read

FEATURES = ("aliked", "xfeat", "sift")

CONFIG_HELP = (
    "TOML file of config sections (localization, gates, reconstruction, ground_plane, "
    "selection and the command's own), e.g. a config.toml written by an earlier run."
)
SET_HELP = (
    "Override one config value, e.g. --set localization.ransac_restarts=2 or --set "
    "reconstruction.features.name=sift (repeatable; beats --config and the options)."
)
STORE_HELP = (
    "Artifact store shared by every command (site models, calibrations, run folders): "
    "a folder or an fsspec URL such as s3://bucket/planetcal. Default: $PLANETCAL_STORE, "
    "else ~/.cache/planetcal/store."
)
FEATURES_HELP = "Features of the site model and the frame: aliked, xfeat or sift."
PROVIDER_HELP = "Imagery provider (see planetcal providers list): local, mapillary, ..."
IMAGERY_HELP = "Imagery folder, for the folder providers (local, synthetic)."


class OutputFormat(enum.StrEnum):
    """How a command that lists or reports prints: a table for people, JSON or CSV."""

    table = "table"
    json = "json"
    csv = "csv"


def format_option(default: OutputFormat = OutputFormat.table) -> Any:
    return typer.Option(default, "--format", "-f", help="Output format: table, json or csv.")


def config_option() -> Any:
    return typer.Option(None, "--config", help=CONFIG_HELP, dir_okay=False)


def set_option() -> Any:
    return typer.Option([], "--set", help=SET_HELP, metavar="SECTION.FIELD=VALUE")


def store_option() -> Any:
    return typer.Option(None, "--store", help=STORE_HELP)


def features_option() -> Any:
    return typer.Option(None, "--features", help=FEATURES_HELP)


def stdout() -> Console:
    # Created per call so the console writes to the stream in place now (tests swap it).
    return Console(highlight=False, soft_wrap=False)


def stderr() -> Console:
    return Console(stderr=True, highlight=False, soft_wrap=True)


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code`` (2: usage)."""
    stderr().print(Text(f"error: {message}", style="bold red"))
    raise typer.Exit(code)


def given(ctx: typer.Context, name: str) -> bool:
    """Whether the option ``name`` (the parameter's name) was given on the command line
    (or by its environment variable), not left at its default."""
    source = ctx.get_parameter_source(name)
    # By name: typer hands over its own copy of click (typer._click), with its own enum.
    return getattr(source, "name", None) in ("COMMANDLINE", "ENVIRONMENT")


def check_features(features: str | None) -> None:
    if features is not None and features not in FEATURES:
        fail(f"--features must be one of {', '.join(FEATURES)}, got {features!r}")


def overrides_or_exit(
    config: Path | None, sets: Sequence[str], options: Sequence[tuple[str, Any]] = ()
) -> Overrides:
    """The overrides of ``--config``, the command's own ``options`` and ``--set``, or exit 2
    with the reason."""
    try:
        return Overrides.from_cli(config, sets, options)
    except ConfigError as e:
        fail(str(e))


def resolve_or_exit(
    options: Any | None,
    overrides: Overrides,
    preset: str | None = None,
    options_name: str = "run",
) -> dict[str, Any]:
    """Every config section of a command (:func:`planetcal.tasks.config_file.resolve`),
    or exit 2 naming the bad key and what it allows."""
    try:
        return resolve(options, overrides, preset, options_name)
    except ConfigError as e:
        fail(str(e))


# -- output ------------------------------------------------------------------------------


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}" if math.isfinite(value) else str(value)
    if isinstance(value, dict | list | tuple):
        return json.dumps(value, ensure_ascii=False, default=str)
    return str(value)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def emit_json(doc: Any) -> None:
    """``doc`` as one JSON document on stdout (NaN and infinities as null)."""
    sys.stdout.write(json.dumps(_json_safe(doc), ensure_ascii=False, default=str) + "\n")


def emit_rows(
    rows: Sequence[Mapping[str, Any]],
    fmt: OutputFormat,
    title: str | None = None,
    columns: Sequence[str] | None = None,
    json_doc: Any = None,
) -> None:
    """Rows (dicts with the same keys) as a rich table, a JSON list (or ``json_doc``
    when given) or CSV with a header, on stdout."""
    cols = list(columns) if columns is not None else (list(rows[0]) if rows else [])
    if fmt is OutputFormat.json:
        emit_json(json_doc if json_doc is not None else [dict(r) for r in rows])
        return
    if fmt is OutputFormat.csv:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in cols])
        sys.stdout.write(buf.getvalue())
        return
    table = Table(title=title, show_header=True)
    for c in cols:
        table.add_column(c, overflow="fold")
    for r in rows:
        table.add_row(*(Text(_cell(r.get(c))) for c in cols))
    stdout().print(table)
