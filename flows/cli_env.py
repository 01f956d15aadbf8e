"""``planetcal env``: the environment variables planetcal reads, with their current values
(secrets redacted) and what each does (:mod:`planetcal.tasks.settings`)."""

from __future__ import annotations

import typer
from rich.table import Table
from rich.text import Text

from planetcal.flows.cli_options import OutputFormat, emit_rows, format_option, stdout


def env_command(fmt: OutputFormat = format_option()) -> None:
    """List the environment variables planetcal reads, their values and their meaning.

    Secrets (provider tokens and keys) show as <set>, never their value.
    """
    from planetcal.tasks.settings import describe

    rows = [
        {"name": v.name, "value": v.value, "secret": v.secret, "description": v.description}
        for v in describe()
    ]
    if fmt is not OutputFormat.table:
        emit_rows(rows, fmt, columns=["name", "value", "secret", "description"])
        return
    table = Table(title="planetcal environment", show_lines=False)
    table.add_column("variable", no_wrap=True)
    table.add_column("value", overflow="fold")
    table.add_column("meaning", overflow="fold")
    for r in rows:
        value = Text("unset", style="dim") if r["value"] is None else Text(str(r["value"]))
        table.add_row(Text(str(r["name"])), value, Text(str(r["description"])))
    stdout().print(table)


def register(app: typer.Typer) -> None:
    """Add ``env`` to ``app``."""
    app.command("env")(env_command)
