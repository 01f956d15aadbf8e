"""``planetcal export``: calibrations from the results catalog in the formats other tools
read.

* ``opencv``: ``OUT/<camera_id>.opencv.yaml`` (``cv2.FileStorage``) and ``.opencv.json``;
* ``colmap``: ``OUT/<site_id>/`` a COLMAP text model of each site with its traffic
  cameras registered in it (the site model is found through the run's folder; ``--store``
  where it lives elsewhere);
* ``geojson``: ``OUT/cameras.geojson``, camera points and view footprints (RFC 7946).

Only accepted calibrations are exported unless ``--include-rejected``; failed cameras
have none. Exit codes: 0 written, 1 nothing to export, 2 bad input.
"""

from __future__ import annotations

import enum
from collections import defaultdict
from pathlib import Path

import typer

from planetcal.flows.cli_options import EXIT_FAILURE, EXIT_OK, fail, store_option
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


class ExportFormat(enum.StrEnum):
    opencv = "opencv"
    colmap = "colmap"
    geojson = "geojson"


def export_cmd(
    db: Path = typer.Option(..., "--db", help="Results catalog (planetcal run --db)."),
    fmt: ExportFormat = typer.Option(..., "--format", "-f", help="opencv, colmap or geojson."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    cameras: list[str] = typer.Option([], "--camera", help="Camera id (repeatable; default all)."),
    run: str | None = typer.Option(
        None, "--run", help="Run id (default: each camera's latest accepted calibration)."
    ),
    include_rejected: bool = typer.Option(
        False, "--include-rejected", help="Also export rejected calibrations."
    ),
    range_m: float = typer.Option(
        60.0, "--range", min=1.0, help="GeoJSON footprint range on the road, metres."
    ),
    store: str | None = store_option(),
) -> None:
    """Export calibrations: OpenCV YAML/JSON, a COLMAP model of each site, or GeoJSON."""
    from planetcal.tasks.export.catalog import CatalogLookupError, catalog_records

    if not db.is_file():
        fail(f"--db {db} does not exist; write one with `planetcal run --db`")
    try:
        recs = catalog_records(db, cameras, run)
    except CatalogLookupError as e:
        fail(str(e))
    wanted = ("accepted", "rejected") if include_rejected else ("accepted",)
    chosen = [r for r in recs if r.status in wanted and r.fx is not None]
    for r in recs:
        if r not in chosen:
            log.info("camera %s not exported: %s %s", r.camera_id, r.status, r.reason)
    if not chosen:
        fail("no calibration to export (only accepted ones unless --include-rejected)",
             EXIT_FAILURE)  # fmt: skip
    try:
        files = _export(fmt, chosen, db, out, range_m, store)
    except (CatalogLookupError, ValueError, OSError) as e:
        fail(str(e))
    for f in files:
        typer.echo(str(f))
    raise typer.Exit(EXIT_OK)


def _export(fmt: ExportFormat, recs: list, db: Path, out: Path, range_m: float,
            store: str | None) -> list[Path]:  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    if fmt is ExportFormat.opencv:
        from planetcal.tasks.export.opencv import write_opencv_json, write_opencv_yaml

        files: list[Path] = []
        for r in recs:
            files.append(write_opencv_yaml(r, out / f"{r.camera_id}.opencv.yaml"))
            files.append(write_opencv_json(r, out / f"{r.camera_id}.opencv.json"))
        return files
    if fmt is ExportFormat.geojson:
        from planetcal.tasks.export.geojson import write_geojson

        return [write_geojson(recs, out / "cameras.geojson", range_m)]
    from planetcal.tasks.export.catalog import site_dir_of
    from planetcal.tasks.export.colmap import write_colmap_model

    by_site: dict[Path, list] = defaultdict(list)
    for r in recs:
        by_site[site_dir_of(db, r, store)].append(r)
    dirs: list[Path] = []
    for site_dir, site_recs in by_site.items():
        name = site_recs[0].site_id or site_dir.name
        dirs.append(write_colmap_model(site_dir, site_recs, out / str(name)))
    return dirs


def register(app: typer.Typer) -> None:
    app.command("export")(export_cmd)
