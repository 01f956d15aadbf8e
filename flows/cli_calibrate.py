"""``planetcal calibrate`` (one camera, end to end) and ``planetcal evaluate`` (the paper's
metrics against a synthetic world's ground truth)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import typer

from planetcal.tasks.log import get_logger

log = get_logger(__name__)

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def _recon_config(features: str | None) -> Any:
    """The reconstruction config, with the feature choice applied if given."""
    if features is None:
        return None
    from planetcal.tasks.sfm.reconstruct import ReconstructionConfig

    cfg = ReconstructionConfig()
    return cfg.with_(features=dataclasses.replace(cfg.features, name=features))  # type: ignore[arg-type]


def calibrate_cmd(
    image: Path = typer.Option(..., "--image", help="The camera's still frame (JPEG/PNG)."),
    lat: float = typer.Option(..., "--lat", help="Camera latitude from the catalog, degrees."),
    lon: float = typer.Option(..., "--lon", help="Camera longitude from the catalog, degrees."),
    provider: str = typer.Option(
        "synthetic",
        "--provider",
        help="Any registered imagery provider (planetcal providers list): synthetic, local, ...",
    ),
    imagery: Path | None = typer.Option(
        None, "--imagery", help="Imagery folder, for folder-based providers (local, synthetic)."
    ),
    out: Path = typer.Option(..., "--out", help="Output folder for the record and work files."),
    camera_id: str = typer.Option("", "--camera-id", help="Camera id (default: frame name)."),
    features: str | None = typer.Option(None, "--features", help="aliked, xfeat or sift."),
    radius_m: float = typer.Option(40.0, "--radius", help="Imagery search radius, metres."),
    run_id: str = typer.Option("adhoc", "--run-id", help="Run id written into the record."),
) -> None:
    """Calibrate one camera: imagery -> site model -> localization -> gates -> record."""
    from planetcal.tasks.export.opencv import write_opencv_json, write_opencv_yaml
    from planetcal.tasks.imagery.providers.base import ProviderError
    from planetcal.tasks.imagery.providers.registry import open_provider
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig, calibrate_camera, write_record

    if not image.is_file():
        typer.echo(f"--image {image} does not exist", err=True)
        raise typer.Exit(EXIT_USAGE)
    try:
        # Options a provider's class does not take (root for HTTP ones) are not passed.
        prov = open_provider(provider, root=imagery)
    except (ProviderError, KeyError, ValueError, TypeError) as e:
        typer.echo(str(e), err=True)
        raise typer.Exit(EXIT_USAGE) from e
    if features is not None and features not in ("aliked", "xfeat", "sift"):
        typer.echo(f"--features must be aliked, xfeat or sift, got {features!r}", err=True)
        raise typer.Exit(EXIT_USAGE)
    cfg = CalibrateConfig(search_radius_m=radius_m, reconstruction=_recon_config(features))
    cid = camera_id or image.stem
    rec = calibrate_camera(cid, image, lat, lon, prov, out / "work", cfg, run_id=run_id)
    path = write_record(rec, out)
    typer.echo(f"{cid}: {rec.status}{' (' + rec.reason + ')' if rec.reason else ''}")
    typer.echo(f"record: {path}")
    if rec.fx is not None:
        write_opencv_yaml(rec, out / f"{cid}.opencv.yaml")
        write_opencv_json(rec, out / f"{cid}.opencv.json")
        typer.echo(
            f"fx={rec.fx:.1f} fy={rec.fy:.1f} cx={rec.cx:.1f} cy={rec.cy:.1f} "
            f"k1={rec.k1:.4f} k2={rec.k2:.4f} p1={rec.p1:.5f} p2={rec.p2:.5f}"
        )
        typer.echo(
            f"lat={rec.lat:.7f} lon={rec.lon:.7f} alt={rec.alt:.2f} heading={rec.heading_deg:.1f} "
            f"tilt={rec.tilt_deg:.1f} roll={rec.roll_deg:.1f} height={rec.camera_height_m}"
        )
    raise typer.Exit(EXIT_OK if rec.status == "accepted" else EXIT_FAILURE)


def evaluate_cmd(
    ground_truth: Path = typer.Option(..., "--ground-truth", help="ground_truth.json."),
    db: Path | None = typer.Option(None, "--db", help="DuckDB catalog with calibrations."),
    run: str | None = typer.Option(None, "--run", help="Run id (default: latest per camera)."),
    records: Path | None = typer.Option(None, "--records", help="Folder of record JSON files."),
    out: Path = typer.Option(Path("eval.json"), "--out", help="Output JSON (Markdown beside)."),
    include_rejected: bool = typer.Option(False, help="Also score rejected cameras."),
) -> None:
    """The paper's metrics: intrinsic % errors, ground distances, pose errors, coverage."""
    from planetcal.tasks.evaluate.metrics import evaluate, records_from_db, records_from_dir

    if (db is None) == (records is None):
        typer.echo("give exactly one of --db CATALOG.duckdb or --records DIR", err=True)
        raise typer.Exit(EXIT_USAGE)
    try:
        recs = records_from_db(db, run) if db is not None else records_from_dir(records)  # type: ignore[arg-type]
        report = evaluate(ground_truth, recs, include_rejected=include_rejected)
    except ValueError as e:
        typer.echo(str(e), err=True)
        raise typer.Exit(EXIT_USAGE) from e
    report.write_json(out)
    md = out.with_suffix(".md")
    md.write_text(report.to_markdown())
    typer.echo(report.to_markdown())
    typer.echo(f"wrote {out} and {md}")
    s = report.summary
    typer.echo(json.dumps({k: s[k] for k in ("num_cameras", "num_accepted", "num_evaluated")}))
    raise typer.Exit(EXIT_OK)


def register(app: typer.Typer) -> None:
    app.command("calibrate")(calibrate_cmd)
    app.command("evaluate")(evaluate_cmd)
