"""``planetcal inspect``: pictures of one camera's calibration from the catalog (the frame
with a road grid, horizon and north arrow; a bird's-eye view; a text summary).

Where things are found: the calibration in the DuckDB catalog (``--run`` or the latest
accepted, else the newest of any status); the frame at the ``cameras`` row's
``image_uri`` (relative to its ``catalog_uri``), as ``planetcal run`` imports it, or at
``--image`` (the only way for a catalog of ``planetcal calibrate``, which has no cameras
row); a synthetic world's ``ground_truth.json`` beside the camera catalog, or
``--ground-truth``; the localization's inliers in the run folder (the ``runs`` row's
``run_dir``), at :func:`planetcal.tasks.pipeline.site_task.inliers_key`. The readers here
are shared with ``planetcal report``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from planetcal.flows.cli_options import EXIT_FAILURE, EXIT_OK, fail
from planetcal.tasks.log import get_logger
from planetcal.tasks.record import CalibrationRecord

if TYPE_CHECKING:
    from planetcal.tasks.localization.result import InlierSet

log = get_logger(__name__)

DB_HELP = "DuckDB catalog database of `planetcal run` or an ingested `planetcal calibrate`."


@dataclass(frozen=True)
class CameraSources:
    """Where one camera's frame and ground truth are, when known."""

    frame: Path | None
    ground_truth: Path | None
    why_no_frame: str = ""


def query_rows(con: Any, sql: str, params: list[Any]) -> list[dict[str, Any]]:
    cur = con.execute(sql, params)
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r, strict=True)) for r in cur.fetchall()]


def record_from_row(row: dict[str, Any]) -> CalibrationRecord:
    # Times come back as datetimes; the record holds them as ISO 8601 text.
    out = {k: v.isoformat() if hasattr(v, "isoformat") else v for k, v in row.items()}
    return CalibrationRecord.from_row(out)


def open_db(db: Path) -> Any:
    """A read-only connection to the catalog, or exit 2 with the reason."""
    from planetcal.catalog.db import CatalogDBError, open_catalog

    try:
        return open_catalog(db, read_only=True)
    except CatalogDBError as e:
        fail(str(e))


def camera_record(con: Any, camera_id: str, run_id: str | None) -> CalibrationRecord | None:
    """The camera's calibration of ``run_id``, else its latest accepted one, else its newest
    of any status (the order of the ``latest_calibrations`` view); None when it has none."""
    if run_id is not None:
        rows = query_rows(con, "SELECT * FROM calibrations WHERE camera_id = ? AND run_id = ?",
                     [camera_id, run_id])  # fmt: skip
    else:
        rows = query_rows(con, "SELECT * FROM latest_calibrations WHERE camera_id = ?", [camera_id])
        if not rows:
            rows = query_rows(
                con,
                "SELECT c.* FROM calibrations c LEFT JOIN runs r USING (run_id) "
                "WHERE c.camera_id = ? ORDER BY c.created_at DESC NULLS LAST, "
                "r.started_at DESC NULLS LAST, c.run_id DESC LIMIT 1",
                [camera_id],
            )
    return record_from_row(rows[0]) if rows else None


def camera_rows(con: Any) -> dict[str, dict[str, Any]]:
    """The ``cameras`` table by camera id (empty for a catalog without one)."""
    return {r["camera_id"]: r for r in query_rows(con, "SELECT * FROM cameras", [])}


def _local(uri: str | None, base: str | None) -> Path | None:
    """A local path of ``uri`` (relative ones against the folder of ``base``), or None for
    URLs and empty values."""
    if not uri or "://" in uri:
        return None
    p = Path(uri)
    if not p.is_absolute() and base and "://" not in base:
        p = Path(base).parent / p
    return p


def camera_sources(
    cam_row: dict[str, Any] | None, image: Path | None = None, ground_truth: Path | None = None
) -> CameraSources:
    """Where the frame and ground truth of a camera are (``image`` / ``ground_truth``
    override the catalog's)."""
    gt = ground_truth
    if gt is None and cam_row is not None:
        base = _local(cam_row.get("catalog_uri"), None)
        if base is not None and (base.parent / "ground_truth.json").is_file():
            gt = base.parent / "ground_truth.json"
    if image is not None:
        return CameraSources(image, gt)
    if cam_row is None:
        return CameraSources(None, gt, "the catalog has no cameras row for it: give --image")
    frame = _local(cam_row.get("image_uri"), cam_row.get("catalog_uri"))
    if frame is None:
        return CameraSources(None, gt, f"its frame {cam_row.get('image_uri')} is not a local file")
    if not frame.is_file():
        return CameraSources(None, gt, f"its frame {frame} does not exist")
    return CameraSources(frame, gt)


def camera_inliers(con: Any, rec: CalibrationRecord) -> tuple[InlierSet | None, str]:
    """The localization inliers of ``rec`` from its run folder, else None and why (empty
    for a record without a camera, which has none to draw)."""
    from planetcal.tasks.export.overlay import INLIERS_NOT_KEPT
    from planetcal.tasks.localization.result import InlierSet
    from planetcal.tasks.pipeline.site_task import inliers_key, run_key

    if rec.fx is None:
        return None, ""
    rows = query_rows(con, "SELECT run_dir FROM runs WHERE run_id = ?", [rec.run_id])
    run_dir = rows[0]["run_dir"] if rows else None
    if not run_dir or "://" in str(run_dir):
        return None, INLIERS_NOT_KEPT
    path = Path(run_dir) / Path(inliers_key(rec.run_id, rec.camera_id)).relative_to(
        run_key(rec.run_id)
    )
    if not path.is_file():
        return None, INLIERS_NOT_KEPT
    try:
        return InlierSet.read(path), ""
    except ValueError as e:
        log.warning("camera %s: %s", rec.camera_id, e)
        return None, f"inliers unreadable: {path.name}"


def load_truth(path: Path | None, camera_id: str) -> CalibrationRecord | None:
    """The ground-truth camera of ``camera_id`` from a ``ground_truth.json``, or None."""
    from planetcal.tasks.export.overlay import truth_from_ground_truth

    if path is None:
        return None
    try:
        gt = json.loads(Path(path).read_text("utf-8"))
    except (OSError, ValueError) as e:
        fail(f"cannot read the ground truth {path}: {e}")
    return truth_from_ground_truth(gt, camera_id)


def inspect_cmd(
    camera: str = typer.Argument(..., help="Camera id."),
    db: Path = typer.Option(..., "--db", help=DB_HELP, dir_okay=False),
    out: Path = typer.Option(..., "--out", help="Output folder for the pictures and summary."),
    range_m: float = typer.Option(30.0, "--range", help="Grid and bird's-eye range, metres."),
    run: str | None = typer.Option(None, "--run", help="Run id (default: latest accepted)."),
    image: Path | None = typer.Option(
        None,
        "--image",
        help="The camera's frame, when the catalog has none (calibrate).",
        dir_okay=False,
    ),  # fmt: skip
    ground_truth: Path | None = typer.Option(
        None,
        "--ground-truth",
        help="A synthetic world's ground_truth.json (default: beside "
        "the camera catalog, if there).",
        dir_okay=False,
    ),  # fmt: skip
) -> None:
    """Draw one camera's calibration: road grid, horizon, north arrow, bird's-eye view."""
    from planetcal.tasks.export.overlay import InspectConfig, inspect_camera

    if not range_m > 0:
        fail(f"--range must be a positive number of metres, got {range_m}")
    if image is not None and not image.is_file():
        fail(f"--image {image} does not exist")
    con = open_db(db)
    try:
        rec = camera_record(con, camera, run)
        cams = camera_rows(con)
        inliers, inliers_note = camera_inliers(con, rec) if rec is not None else (None, "")
    finally:
        con.close()
    if rec is None:
        where = f"in run {run}" if run else "in any run"
        fail(f"camera {camera!r} has no calibration {where} in {db} (see `planetcal query "
             f"--db {db} \"SELECT DISTINCT camera_id FROM calibrations\"`)")  # fmt: skip
    src = camera_sources(cams.get(camera), image, ground_truth)
    if src.frame is None:
        fail(f"no frame for camera {camera!r}: {src.why_no_frame}")
    truth = load_truth(src.ground_truth, camera)
    try:
        res = inspect_camera(rec, src.frame, out, InspectConfig(range_m=range_m), truth,
                             inliers, inliers_note)  # fmt: skip
    except ValueError as e:
        fail(str(e))
    typer.echo(
        f"{camera}: {rec.status} (run {rec.run_id})" + (f": {rec.reason}" if rec.reason else "")
    )
    for p in (res.overlay, res.birdseye, res.summary_txt, res.summary_json):
        if p is not None:
            typer.echo(f"wrote {p}")
    if not res.drawable:
        typer.echo(f"no road grid or bird's-eye view: {res.note}")
    raise typer.Exit(EXIT_OK if res.drawable else EXIT_FAILURE)


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect_cmd)
