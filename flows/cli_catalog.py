"""``planetcal catalog ...`` (camera catalog and results database) and ``planetcal query``.

Exit codes: 0 ok, 1 the command ran and found bad rows, 2 the input cannot be used (a file
that cannot be read, a refused or failing query, bad options).
"""

from __future__ import annotations

import csv
import datetime as dt
import decimal
import enum
import io
import json
import math
import sys
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from planetcal.catalog.cameras import (
    SHOWN_ERRORS,
    CameraCatalog,
    CatalogFileError,
    error_summary,
    read_cameras,
    write_error_report,
)
from planetcal.catalog.db import (
    SCHEMA_VERSION,
    CatalogDBError,
    import_cameras,
    ingest_run,
    migrate,
    open_catalog,
    query,
    schema_version,
)
from planetcal.catalog.example import write_example_catalog
from planetcal.flows.cli_options import OutputFormat, emit_rows, format_option

# Same values as planetcal.flows.cli (not imported from there: planetcal.flows.cli imports this module).
EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

catalog_app = typer.Typer(
    name="catalog",
    help="Check and import camera catalogs; manage the DuckDB results catalog.",
    no_args_is_help=True,
)
"""The ``catalog`` command group; other modules may add commands to it."""

PATH_HELP = "Parquet camera catalog: a local path or an fsspec URL (s3://, memory://, ...)."
DB_HELP = "DuckDB catalog database file."


def _stdout() -> Console:
    # Created per call so the console writes to the stream in place now (tests swap it).
    return Console(highlight=False, soft_wrap=False)


def _stderr() -> Console:
    return Console(stderr=True, highlight=False, soft_wrap=True)


def _fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    _stderr().print(Text(f"error: {message}", style="bold red"))
    return typer.Exit(code)


def _read(path: str) -> CameraCatalog:
    try:
        return read_cameras(path)
    except CatalogFileError as exc:
        raise _fail(str(exc)) from exc


def _report(cat: CameraCatalog, console: Console, report: Path | None = None) -> None:
    """The first bad rows as a table, a summary by column, and a one-line count; every bad
    row goes to ``report`` (a CSV file), and to ``<catalog>.errors.csv`` in the current
    folder when there are more than the table shows."""
    if cat.errors:
        shown = cat.errors[:SHOWN_ERRORS]
        more = len(cat.errors) - len(shown)
        title = f"{len(cat.errors)} bad row(s) in {cat.source}" + (
            f" (the first {len(shown)})" if more else ""
        )
        table = Table(title=title, show_lines=False)
        table.add_column("row", justify="right", no_wrap=True)
        table.add_column("camera_id", overflow="fold")
        table.add_column("reason", overflow="fold")
        table.add_column("fix", overflow="fold")
        for e in shown:
            cid = Text("<missing>", style="dim") if e.camera_id is None else Text(e.camera_id[:128])
            table.add_row(str(e.row), cid, Text(e.reason), Text("; ".join(f for f in e.fixes if f)))
        console.print(table)
        by_field = ", ".join(f"{k} {v}" for k, v in error_summary(cat.errors).items())
        console.print(Text(f"bad rows by column: {by_field}"))
        if report is None and more:
            report = Path(f"{Path(str(cat.source)).stem}.errors.csv")
        if report is not None:
            write_error_report(cat.errors, report)
            console.print(Text(f"all {len(cat.errors)} bad rows written to {report}"))
    style = "red" if cat.errors else "green"
    console.print(
        Text(
            f"{cat.n_rows} rows: {len(cat.rows)} good, {len(cat.errors)} bad",
            style=style,
        )
    )


def _emit_report(
    cat: CameraCatalog, fmt: OutputFormat, extra: dict[str, Any] | None = None
) -> None:
    """The bad rows as JSON (with the counts) or CSV (row, camera_id, reason)."""
    rows = [{"row": e.row, "camera_id": e.camera_id, "reason": e.reason} for e in cat.errors]
    doc = {
        "source": str(cat.source),
        "rows": cat.n_rows,
        "good": len(cat.rows),
        "bad": len(cat.errors),
        "errors": rows,
        **(extra or {}),
    }
    emit_rows(rows, fmt, columns=["row", "camera_id", "reason"], json_doc=doc)


@catalog_app.command("validate")
def validate_command(
    path: str = typer.Argument(..., help=PATH_HELP),
    fmt: OutputFormat = format_option(),
    report: Path | None = typer.Option(
        None,
        "--report",
        help="Write every bad row (row, camera_id, fields, reason, fix) to "
        "this CSV file (default with more than 50 bad rows: <catalog>.errors.csv here).",
    ),
) -> None:
    """Check a camera catalog: the first bad rows with their reason and fix, a summary, and
    the full list in a CSV report.

    Exit 0 when all rows are good, 1 when any row is bad, 2 when the file cannot be read or
    lacks a required column."""
    cat = _read(path)
    if fmt is OutputFormat.table:
        _report(cat, _stdout(), report)
    else:
        _emit_report(cat, fmt)
    raise typer.Exit(EXIT_FAILURE if cat.errors else EXIT_OK)


@catalog_app.command("import")
def import_command(
    path: str = typer.Argument(..., help=PATH_HELP),
    db: Path = typer.Option(..., "--db", help=DB_HELP),
    fmt: OutputFormat = format_option(),
) -> None:
    """Import (upsert by camera_id) the good rows of a camera catalog; report the bad ones.

    Exit 0 when all rows were imported, 1 when bad rows were skipped, 2 when the file or the
    database cannot be used."""
    cat = _read(path)
    try:
        result = import_cameras(db, cat)
    except CatalogDBError as exc:
        raise _fail(str(exc)) from exc
    if fmt is not OutputFormat.table:
        _emit_report(cat, fmt, {"inserted": result.inserted, "updated": result.updated})
        raise typer.Exit(EXIT_FAILURE if cat.errors else EXIT_OK)
    console = _stdout()
    _report(cat, console)
    console.print(
        Text(f"imported into {db}: {result.inserted} new, {result.updated} updated cameras")
    )
    raise typer.Exit(EXIT_FAILURE if cat.errors else EXIT_OK)


@catalog_app.command("migrate")
def migrate_command(db: Path = typer.Option(..., "--db", help=DB_HELP)) -> None:
    """Create the database or bring its schema up to this planetcal's version."""
    try:
        con = open_catalog(db)
    except CatalogDBError as exc:
        raise _fail(str(exc)) from exc
    try:
        version = migrate(con, path=str(db))
        assert version == schema_version(con) == SCHEMA_VERSION
    finally:
        con.close()
    _stdout().print(Text(f"{db}: schema version {version}"))


@catalog_app.command("ingest")
def ingest_command(
    run_dir: Path = typer.Argument(
        ..., help="Run folder with parts/<table>/*.parquet and run.json."
    ),
    db: Path = typer.Option(..., "--db", help=DB_HELP),
) -> None:
    """Ingest a run's Parquet parts in one transaction (a no-op if already ingested)."""
    try:
        result = ingest_run(db, run_dir)
    except CatalogDBError as exc:
        raise _fail(str(exc)) from exc
    counts = ", ".join(f"{k} {v}" for k, v in result.rows.items())
    verb = "already ingested" if result.skipped else "ingested"
    _stdout().print(Text(f"run {result.run_id} {verb}: {counts}"))


@catalog_app.command("example")
def example_command(
    out: Path = typer.Argument(..., help="Where to write the example catalog (.parquet)."),
) -> None:
    """Write the small bundled example camera catalog (8 cameras in Pittsburgh)."""
    write_example_catalog(out)
    _stdout().print(Text(f"wrote {out}"))


class QueryFormat(enum.StrEnum):
    """A query's result: a table, CSV, JSON, or a Parquet file."""

    table = "table"
    csv = "csv"
    json = "json"
    parquet = "parquet"


def _plain(value: Any, dtype: pa.DataType, json_safe: bool) -> Any:
    """An Arrow value (as ``to_pylist`` gives it) as plain Python; ``json_safe`` turns
    NaN and infinities (which JSON lacks) into None."""
    if value is None:
        return None
    if pa.types.is_map(dtype):
        return {str(k): _plain(v, dtype.item_type, json_safe) for k, v in value}
    if pa.types.is_list(dtype) or pa.types.is_large_list(dtype):
        return [_plain(v, dtype.value_type, json_safe) for v in value]
    if pa.types.is_struct(dtype):
        return {f.name: _plain(value.get(f.name), f.type, json_safe) for f in dtype}
    if json_safe and isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dt.datetime | dt.date | dt.time):
        return value.isoformat()
    if isinstance(value, dt.timedelta):
        return value.total_seconds()
    if isinstance(value, decimal.Decimal):
        return float(value)
    if isinstance(value, bytes):
        return value.hex()
    return value


def _records(result: pa.Table, json_safe: bool = True) -> list[dict[str, Any]]:
    types = {f.name: f.type for f in result.schema}
    return [
        {k: _plain(v, types[k], json_safe) for k, v in row.items()} for row in result.to_pylist()
    ]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict | list):
        return json.dumps(value, ensure_ascii=False)
    return str(value)


def query_command(
    sql: str = typer.Argument(..., help="One read-only SQL statement (SELECT ...)."),
    db: Path = typer.Option(..., "--db", help=DB_HELP),
    format: QueryFormat = typer.Option(
        QueryFormat.table, "--format", "-f", help="Output format: table, json, csv or parquet."
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Write to this file instead of stdout (required for parquet)."
    ),
) -> None:
    """Run a read-only SQL query on the results catalog.

    Tables: cameras, runs, calibrations, metrics, imagery, schema_version; view
    latest_calibrations. Writes (DELETE, UPDATE, COPY, ATTACH, ...) are refused with exit 2."""
    if format is QueryFormat.parquet and out is None:
        raise _fail("--format parquet needs --out FILE")
    try:
        result = query(db, sql)
    except CatalogDBError as exc:
        raise _fail(str(exc)) from exc
    if format is QueryFormat.parquet:
        assert out is not None
        pq.write_table(result, out)
        _stderr().print(Text(f"wrote {result.num_rows} rows to {out}"))
        return
    if format is QueryFormat.table:
        console = Console(file=out.open("w", encoding="utf-8")) if out else _stdout()
        table = Table(show_lines=False)
        for name in result.column_names:
            table.add_column(name, overflow="fold")
        for rec in _records(result, json_safe=False):
            table.add_row(*(Text(_cell(v)) for v in rec.values()))
        console.print(table)
        console.print(Text(f"{result.num_rows} row(s)", style="dim"))
        if out:
            console.file.close()
        return
    buf = io.StringIO()
    if format is QueryFormat.csv:
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(result.column_names)
        for rec in _records(result, json_safe=False):
            writer.writerow([_cell(v) for v in rec.values()])
    else:
        json.dump(_records(result), buf, ensure_ascii=False, indent=None)
        buf.write("\n")
    if out:
        out.write_text(buf.getvalue(), encoding="utf-8")
    else:
        sys.stdout.write(buf.getvalue())


def register(app: typer.Typer) -> None:
    """Add the ``catalog`` group and the top-level ``query`` command to ``app``."""
    app.add_typer(catalog_app, name="catalog")
    app.command("query")(query_command)
