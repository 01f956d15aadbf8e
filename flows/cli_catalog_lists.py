"""``planetcal catalog import-list | sites | plan``: public camera lists, sites, dry-run plans.

These commands join the ``catalog`` group of :mod:`planetcal.flows.cli_catalog`. Exit codes: 0 ok,
1 the command ran and found problems (rows rejected or bad), 2 the input cannot be used.
"""

from __future__ import annotations

import csv
import enum
import json
import time
from dataclasses import asdict
from pathlib import Path

import typer
from rich.console import Console
from rich.markdown import Markdown
from rich.table import Table
from rich.text import Text

from planetcal.catalog.cameras import (
    CatalogFileError,
    CatalogValidationError,
    read_cameras,
    write_cameras,
)
from planetcal.catalog.importers import IMPORTERS, ImportFileError, ImportReport, get_importer
from planetcal.flows.cli_catalog import EXIT_FAILURE, EXIT_OK, EXIT_USAGE, PATH_HELP, catalog_app
from planetcal.flows.cli_options import OutputFormat, emit_json, emit_rows, format_option
from planetcal.tasks.pipeline.plan import PlanConfig, RunPlan, plan_run, render_plan
from planetcal.tasks.pipeline.sites import (
    DEFAULT_MAX_GAP_M,
    DEFAULT_MAX_SPAN_M,
    cameras_per_site,
    group_sites,
)


def _stdout() -> Console:
    return Console(highlight=False, soft_wrap=False)


def _fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    Console(stderr=True, highlight=False, soft_wrap=True).print(
        Text(f"error: {message}", style="bold red")
    )
    return typer.Exit(code)


def _print_report(report: ImportReport, console: Console, show: int) -> None:
    table = Table(title=f"{report.importer}: {report.source}")
    table.add_column("outcome")
    table.add_column("entries", justify="right")
    counts = report.counts
    table.add_row("imported", f"{counts['imported']:,}")
    for key, value in counts.items():
        if key.startswith("rejected."):
            table.add_row(f"rejected: {key.split('.', 1)[1]}", f"{value:,}")
    table.add_row(Text("total", style="bold"), Text(f"{counts['total']:,}", style="bold"))
    console.print(table)
    if report.details:
        console.print(
            Text("details: " + ", ".join(f"{k} {v:,}" for k, v in report.details.items()))
        )
    if report.rejected and show:
        rej = Table(title=f"first {min(show, len(report.rejected))} rejected entries")
        rej.add_column("source", overflow="fold")
        rej.add_column("reason", overflow="fold")
        for r in report.rejected[:show]:
            rej.add_row(r.source_ref, r.reason)
        console.print(rej)


class PlanFormat(enum.StrEnum):
    """A plan as a rendered table, JSON, the cost table as CSV, or raw Markdown."""

    table = "table"
    json = "json"
    csv = "csv"
    markdown = "markdown"


def print_plan(plan: RunPlan, fmt: str) -> None:
    """A dry run's plan on stdout in the format ``fmt`` (a :class:`PlanFormat` value)."""
    if fmt == PlanFormat.markdown:
        typer.echo(render_plan(plan), nl=False)
    elif fmt == PlanFormat.json:
        emit_json(asdict(plan))
    elif fmt == PlanFormat.csv:
        emit_rows([asdict(e) for e in plan.estimates], OutputFormat.csv)
    else:
        _stdout().print(Markdown(render_plan(plan)))


@catalog_app.command("import-list")
def import_list_command(
    fmt: str = typer.Argument(..., help=f"List format: {', '.join(sorted(IMPORTERS))}."),
    source: Path = typer.Argument(..., help="The list file (e.g. OpenTrafficCamMap's USA.json)."),
    out: str = typer.Option(..., "--out", "-o", help="Camera catalog to write (.parquet)."),
    rejected: Path | None = typer.Option(
        None, "--rejected", help="Also write every rejected entry with its reason (CSV)."
    ),
    show: int = typer.Option(20, "--show", help="How many rejected entries to print."),
    out_format: OutputFormat = format_option(),
) -> None:
    """Import a public camera list into a camera catalog; report every entry not imported.

    Exit 0 when every entry was imported, 1 when some were rejected (the catalog is still
    written with the others), 2 when the list cannot be read."""
    try:
        importer = get_importer(fmt)
        report = importer.import_list(source)
    except (ValueError, ImportFileError) as exc:
        raise _fail(str(exc)) from exc
    try:
        write_cameras(report.rows, out)
    except (CatalogValidationError, OSError) as exc:
        raise _fail(f"cannot write {out}: {exc}") from exc
    if rejected is not None:
        rejected.parent.mkdir(parents=True, exist_ok=True)
        with rejected.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["source_ref", "code", "reason"])
            w.writerows((r.source_ref, r.code, r.reason) for r in report.rejected)
    if out_format is OutputFormat.table:
        console = _stdout()
        _print_report(report, console, show)
        console.print(Text(f"wrote {len(report.rows):,} cameras to {out}", style="green"))
    else:
        rows = [{"outcome": k, "entries": v} for k, v in report.counts.items()]
        doc = {
            "importer": report.importer,
            "source": str(report.source),
            "out": out,
            "counts": report.counts,
            "details": report.details,
            "rejected": [
                {"source_ref": r.source_ref, "code": r.code, "reason": r.reason}
                for r in report.rejected[:show]
            ],
        }
        emit_rows(rows, out_format, json_doc=doc)
    raise typer.Exit(EXIT_FAILURE if report.rejected else EXIT_OK)


@catalog_app.command("sites")
def sites_command(
    path: str = typer.Argument(..., help=PATH_HELP),
    max_gap_m: float = typer.Option(
        DEFAULT_MAX_GAP_M, help="Cameras closer than this (metres) share a site."
    ),
    max_span_m: float = typer.Option(
        DEFAULT_MAX_SPAN_M, help="Split sites wider than this (metres)."
    ),
    out: Path | None = typer.Option(None, "--out", help="Write the sites as JSON."),
    fmt: OutputFormat = format_option(),
) -> None:
    """Group a catalog's enabled cameras into sites and print cameras per site.

    Exit 0, 1 when the catalog has bad rows (they are left out), 2 when it cannot be read."""
    try:
        cat = read_cameras(path)
    except CatalogFileError as exc:
        raise _fail(str(exc)) from exc
    cams = [c for c in cat.rows if c.enabled]
    t0 = time.perf_counter()
    try:
        sites = group_sites(cams, max_gap_m=max_gap_m, max_span_m=max_span_m)
    except ValueError as exc:
        raise _fail(str(exc)) from exc
    elapsed = time.perf_counter() - t0
    if out is not None:
        out.write_text(json.dumps([asdict(s) for s in sites], indent=1))
    if fmt is not OutputFormat.table:
        cols = ["site_id", "lat", "lon", "radius_m", "n_cameras"]
        rows = [{c: getattr(s, c) for c in cols} for s in sites]
        emit_rows(rows, fmt, columns=cols, json_doc=[asdict(s) for s in sites])
        raise typer.Exit(EXIT_FAILURE if cat.errors else EXIT_OK)
    console = _stdout()
    table = Table(title=f"{len(cams):,} cameras in {len(sites):,} sites")
    table.add_column("cameras per site", justify="right")
    table.add_column("sites", justify="right")
    table.add_column("cameras", justify="right")
    for size, n in cameras_per_site(sites).items():
        table.add_row(str(size), f"{n:,}", f"{size * n:,}")
    console.print(table)
    if sites:
        widest = max(sites, key=lambda s: s.radius_m)
        console.print(
            Text(
                f"grouped in {elapsed * 1000:.0f} ms (gap {max_gap_m:g} m, span {max_span_m:g} m); "
                f"widest site {widest.site_id}: radius {widest.radius_m:.0f} m, "
                f"{widest.n_cameras} cameras"
            )
        )
    if cat.errors:
        console.print(
            Text(f"{len(cat.errors)} bad row(s) left out (see catalog validate)", style="red")
        )
    if out is not None:
        console.print(Text(f"wrote {len(sites):,} sites to {out}"))
    raise typer.Exit(EXIT_FAILURE if cat.errors else EXIT_OK)


@catalog_app.command("plan")
def plan_command(
    path: str = typer.Argument(..., help=PATH_HELP),
    workers: str = typer.Option("2,100,1000", help="Worker counts for the cost table."),
    usd_per_worker_hour: float = typer.Option(0.05, help="Price of one worker for an hour."),
    benchmarks: Path | None = typer.Option(
        None,
        help="Folder of benchmark results or a run folder (*.json); default: the figures shipped with planetcal.",
    ),
    figure: list[str] = typer.Option(
        [],
        "--figure",
        help="Override a timing figure, e.g. --figure reconstruct_s_per_site=420 (repeatable).",
    ),
    fmt: PlanFormat = typer.Option(
        PlanFormat.table,
        "--format",
        "-f",
        help="Output format: table, json, csv (the cost table) or markdown.",
    ),
) -> None:
    """What a run over this catalog would do and cost (nothing is fetched).

    Timing figures come from benchmark results, or from an earlier run's folder given as
    --benchmarks (its per-site results), else from stated defaults."""
    try:
        cat = read_cameras(path)
        counts = tuple(int(w) for w in workers.split(",") if w.strip())
        if not counts or min(counts) < 1:
            raise ValueError("--workers needs positive integers, e.g. 2,100,1000")
        overrides = []
        for item in figure:
            name, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"--figure {item!r}: expected NAME=SECONDS")
            overrides.append((name.strip(), float(value)))
        cfg = PlanConfig(
            workers=counts,
            usd_per_worker_hour=usd_per_worker_hour,
            benchmarks_dir=benchmarks,
            overrides=tuple(overrides),
        )
        plan = plan_run(cat.rows, cfg)
    except (CatalogFileError, ValueError) as exc:
        raise _fail(str(exc)) from exc
    print_plan(plan, fmt)
    if cat.errors:
        Console(stderr=True, highlight=False, soft_wrap=True).print(
            Text(f"{len(cat.errors)} bad row(s) left out of the plan", style="red")
        )
    raise typer.Exit(EXIT_FAILURE if cat.errors else EXIT_OK)


def register(app: typer.Typer) -> None:
    """The commands are on :data:`planetcal.flows.cli_catalog.catalog_app` already (decorators above);
    ``planetcal.flows.cli_catalog.register`` adds that group to ``app``."""
    del app
