"""``planetcal providers ...``: the registered imagery providers.

* ``planetcal providers list``: name, class, whether credentials are configured, opt-in.
* ``planetcal providers search NAME --lat --lon``: what a provider finds around a point,
  and which images :func:`planetcal.tasks.imagery.providers.selection.select_imagery`
  would use.

Exit codes: 0 ok, 1 the command ran and found problems (a provider that cannot be
imported, a search that failed), 2 bad usage.
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from planetcal.flows.cli_options import IMAGERY_HELP, OutputFormat, emit_rows, format_option
from planetcal.tasks.imagery.providers.base import ProviderError
from planetcal.tasks.imagery.providers.registry import list_providers, open_provider
from planetcal.tasks.imagery.providers.selection import SelectionConfig, select_imagery_report

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

providers_app = typer.Typer(
    name="providers", help="Street-level imagery providers.", no_args_is_help=True
)


def _console() -> Console:
    return Console(highlight=False, soft_wrap=False, width=220)


@providers_app.command("list")
def list_cmd(fmt: OutputFormat = format_option()) -> None:
    """List the providers registered under the entry-point group planetcal.providers."""
    infos = list_providers()
    if fmt is not OutputFormat.table:
        rows = [dict(i.__dict__) for i in infos]
        for r in rows:
            r["credential_env"] = list(r["credential_env"])
        emit_rows(rows, fmt)
    else:
        table = Table(title="planetcal imagery providers")
        table.add_column("name", no_wrap=True)
        table.add_column("class", overflow="fold")
        table.add_column("credentials", overflow="fold")
        table.add_column("opt-in", overflow="fold")
        table.add_column("package", no_wrap=True)
        for i in infos:
            if i.load_error:
                cred = f"[red]cannot import: {i.load_error}[/red]"
            elif i.credentials_configured is None:
                cred = "not needed"
            else:
                cred = (
                    "yes" if i.credentials_configured else "no"
                ) + f" ({' or '.join(i.credential_env)})"
                if not i.credentials_required:
                    cred = "optional: " + cred
            if i.opt_in:
                opt = f"yes ({i.opt_in_env}=1: {'enabled' if i.enabled else 'not enabled'})"
            else:
                opt = "no"
            table.add_row(i.name, i.target, cred, opt, i.distribution or "")
        _console().print(table)
    if any(i.load_error for i in infos):
        raise typer.Exit(EXIT_FAILURE)


@providers_app.command("search")
def search_cmd(
    name: str = typer.Argument(..., help="Provider name (see `planetcal providers list`)."),
    lat: float = typer.Option(..., help="Latitude, degrees WGS84."),
    lon: float = typer.Option(..., help="Longitude, degrees WGS84."),
    radius_m: float = typer.Option(40.0, "--radius", help="Search radius in metres."),
    imagery: Path | None = typer.Option(None, "--imagery", help=IMAGERY_HELP),
    cache_dir: Path | None = typer.Option(None, help="Cache folder for network providers."),
    offline: bool = typer.Option(False, "--offline", help="Answer from the cache only."),
    max_images: int = typer.Option(12, help="Selection cap."),
    fmt: OutputFormat = format_option(),
) -> None:
    """Search one provider around a point and show the selection."""
    try:
        provider = open_provider(name, root=imagery, cache_dir=cache_dir, offline=offline or None)
        records = provider.search(lat, lon, radius_m)
    except ProviderError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_FAILURE) from None
    except TypeError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_USAGE) from None
    rep = select_imagery_report(
        records, lat, lon, SelectionConfig(radius_m=radius_m, max_images=max_images)
    )
    chosen = {r.image_id for r in rep.selected}
    rows = [
        {
            "image": r.image_id,
            "type": r.camera_type,
            "lat": f"{r.lat:.6f}",
            "lon": f"{r.lon:.6f}",
            "heading": "" if r.heading_deg is None else f"{r.heading_deg:.1f}",
            "captured": r.captured_at.isoformat() if r.captured_at else "",
            "used": "yes" if r.image_id in chosen else "",
        }
        for r in records
    ]
    if fmt is OutputFormat.table:
        table = Table(title=f"{name}: {len(records)} images within {radius_m:g} m")
        for col in ("image", "type", "lat", "lon", "heading", "captured", "used"):
            table.add_column(col)
        for row in rows:
            table.add_row(*row.values())
        _console().print(table)
        return
    doc = {"records": [r.to_dict() for r in records], "selection": rep.to_dict()}
    emit_rows(rows, fmt, json_doc=doc)


def register(app: typer.Typer) -> None:
    app.add_typer(providers_app, name="providers")
