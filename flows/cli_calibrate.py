"""``planetcal calibrate`` (one camera, end to end) and ``planetcal evaluate`` (the paper's
metrics against a synthetic world's ground truth).

``calibrate`` runs the same site job as ``planetcal run`` (a site of one camera) against
the store every command shares, so that a site model or a calibration one of them built
is reused by the others; the record, the OpenCV files and the resolved configuration
(``config.toml``) go to ``--out``.

Exit codes: 0 accepted, 1 rejected or failed (the reason is printed), 2 bad usage.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import typer

from planetcal.flows.cli_options import (
    EXIT_FAILURE,
    EXIT_OK,
    IMAGERY_HELP,
    PROVIDER_HELP,
    OutputFormat,
    check_features,
    config_option,
    emit_json,
    emit_rows,
    fail,
    features_option,
    format_option,
    given,
    overrides_or_exit,
    resolve_or_exit,
    set_option,
    store_option,
)
from planetcal.tasks.config_file import (
    CALIBRATION_SECTIONS,
    CalibrateOptions,
    calibrate_config,
    resolved_header,
    write_resolved,
)
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


def _provider_names() -> str:
    from planetcal.tasks.imagery.providers.registry import list_providers

    return ", ".join(i.name for i in list_providers())


def _new_run_id() -> str:
    import uuid

    return f"calibrate-{datetime.now(UTC):%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex[:6]}"


def calibrate_cmd(
    ctx: typer.Context,
    image: Path = typer.Option(..., "--image", help="The camera's still frame (JPEG/PNG)."),
    lat: float = typer.Option(..., "--lat", help="Camera latitude from the catalog, degrees."),
    lon: float = typer.Option(..., "--lon", help="Camera longitude from the catalog, degrees."),
    provider: str | None = typer.Option(None, "--provider", help="Required. " + PROVIDER_HELP),
    imagery: Path | None = typer.Option(None, "--imagery", help=IMAGERY_HELP),
    out: Path = typer.Option(..., "--out", help="Output folder for the record and its config."),
    store: str | None = store_option(),
    camera_id: str = typer.Option("", "--camera-id", help="Camera id (default: frame name)."),
    features: str | None = features_option(),
    preset: str | None = typer.Option(
        None, "--preset", help="Reconstruction preset: default, paper, fast or small."
    ),
    radius_m: float = typer.Option(40.0, "--radius", help="Imagery search radius, metres."),
    run_id: str | None = typer.Option(
        None, "--run-id", help="Run id written into the record (default: a new one)."
    ),
    config: Path | None = config_option(),
    sets: list[str] = set_option(),
    fmt: OutputFormat = format_option(),
) -> None:
    """Calibrate one camera: imagery -> site model -> localization -> gates -> record."""
    from planetcal.tasks.export.opencv import write_opencv_json, write_opencv_yaml
    from planetcal.tasks.imagery.providers.base import ProviderError
    from planetcal.tasks.imagery.providers.registry import open_provider
    from planetcal.tasks.pipeline.calibrate import write_record

    if provider is None:
        fail(
            "name the imagery provider with --provider (one of "
            f"{_provider_names()}; --provider local --imagery DIR for a folder of your own)"
        )
    if not image.is_file():
        fail(f"--image {image} does not exist")
    check_features(features)
    try:
        # Opened here only to report a bad name or folder before any work; the site job
        # opens its own. Options a provider's class does not take are not passed.
        open_provider(provider, root=imagery)
    except (ProviderError, KeyError, ValueError, TypeError) as e:
        fail(str(e))
    pairs: list[tuple[str, Any]] = []
    if given(ctx, "radius_m"):
        pairs.append(("calibrate.search_radius_m", radius_m))
    if features is not None:
        pairs.append(("reconstruction.features.name", features))
    overrides = overrides_or_exit(config, sets, pairs)
    sections = resolve_or_exit(CalibrateOptions(), overrides, preset, "calibrate")
    options: CalibrateOptions = sections["calibrate"]
    cal = calibrate_config(
        {k: sections[k] for k in CALIBRATION_SECTIONS}, preset, options.search_radius_m
    )
    cid = camera_id or image.stem
    rid = run_id or _new_run_id()
    rec = _calibrate(cid, image, lat, lon, provider, imagery, store, rid, cal, options)
    out.mkdir(parents=True, exist_ok=True)
    path = write_record(rec, out)
    write_resolved(out / "config.toml", sections, resolved_header(sections, cal))
    files = [str(path), str(out / "config.toml")]
    if rec.fx is not None:
        write_opencv_yaml(rec, out / f"{cid}.opencv.yaml")
        write_opencv_json(rec, out / f"{cid}.opencv.json")
        files += [str(out / f"{cid}.opencv.yaml"), str(out / f"{cid}.opencv.json")]
    _print_record(rec, files, fmt)
    raise typer.Exit(EXIT_OK if rec.status == "accepted" else EXIT_FAILURE)


def _calibrate(
    cid: str,
    image: Path,
    lat: float,
    lon: float,
    provider: str,
    imagery: Path | None,
    store: str | None,
    run_id: str,
    cal: Any,
    options: CalibrateOptions,
) -> Any:
    """The camera's record from the site job of a one-camera site in the shared store."""
    from planetcal.tasks.pipeline.one_camera import calibrate_single_camera
    from planetcal.tasks.pipeline.site_task import SiteTransientError

    try:
        return calibrate_single_camera(
            cid, image, lat, lon, provider, run_id, imagery=imagery, store=store,
            calibrate_cfg=cal, radius_m=options.search_radius_m, offline=options.offline,
            reconstruct_timeout_s=options.reconstruct_timeout_s,
            localize_timeout_s=options.localize_timeout_s,
        )  # fmt: skip
    except SiteTransientError as e:
        fail(f"{cid}: {e} (try again later)", EXIT_FAILURE)


def _print_record(rec: Any, files: list[str], fmt: OutputFormat) -> None:
    if fmt is OutputFormat.json:
        emit_json({"record": rec.to_row(), "files": files})
        return
    if fmt is OutputFormat.csv:
        emit_rows([rec.to_row()], fmt)
        return
    typer.echo(f"{rec.camera_id}: {rec.status}{' (' + rec.reason + ')' if rec.reason else ''}")
    typer.echo(f"record: {files[0]}  (config: {files[1]})")
    if rec.fx is not None:
        typer.echo(
            f"fx={rec.fx:.1f} fy={rec.fy:.1f} cx={rec.cx:.1f} cy={rec.cy:.1f} "
            f"k1={rec.k1:.4f} k2={rec.k2:.4f} p1={rec.p1:.5f} p2={rec.p2:.5f}"
        )
        typer.echo(
            f"lat={rec.lat:.7f} lon={rec.lon:.7f} alt={rec.alt:.2f} heading={rec.heading_deg:.1f} "
            f"tilt={rec.tilt_deg:.1f} roll={rec.roll_deg:.1f} height={rec.camera_height_m}"
        )


def evaluate_cmd(
    ground_truth: Path = typer.Option(..., "--ground-truth", help="ground_truth.json."),
    db: Path | None = typer.Option(None, "--db", help="DuckDB catalog with calibrations."),
    run: str | None = typer.Option(None, "--run", help="Run id (default: latest per camera)."),
    records: Path | None = typer.Option(None, "--records", help="Folder of record JSON files."),
    out: Path = typer.Option(Path("eval.json"), "--out", help="Output JSON (Markdown beside)."),
    include_rejected: bool = typer.Option(False, help="Also score rejected cameras."),
    fmt: OutputFormat = format_option(),
) -> None:
    """The paper's metrics: intrinsic % errors, ground distances, pose errors, coverage."""
    from planetcal.tasks.evaluate.metrics import evaluate, records_from_db, records_from_dir

    if (db is None) == (records is None):
        fail("give exactly one of --db CATALOG.duckdb or --records DIR")
    try:
        recs = records_from_db(db, run) if db is not None else records_from_dir(records)  # type: ignore[arg-type]
        report = evaluate(ground_truth, recs, include_rejected=include_rejected)
    except ValueError as e:
        fail(str(e))
    report.write_json(out)
    md = out.with_suffix(".md")
    md.write_text(report.to_markdown())
    s = report.summary
    if fmt is OutputFormat.json:
        emit_json(s)
    elif fmt is OutputFormat.csv:
        emit_rows([{"metric": k, "value": v} for k, v in _flat(s).items()], fmt)
    else:
        typer.echo(report.to_markdown())
        for c in report.cameras:
            if c.status != "accepted":
                typer.echo(f"{c.camera_id}: {c.status}" + (f" ({c.reason})" if c.reason else ""))
        typer.echo(f"wrote {out} and {md}")
        typer.echo(json.dumps({k: s[k] for k in ("num_cameras", "num_accepted", "num_evaluated")}))
    raise typer.Exit(EXIT_OK)


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested summary figures as ``a.b`` keys."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def register(app: typer.Typer) -> None:
    app.command("calibrate")(calibrate_cmd)
    app.command("evaluate")(evaluate_cmd)
