"""``planetcal report``: one static HTML page of a run from the catalog, with the inspect
pictures of every camera in a folder beside it (``<page name>_files/``).

A run is a ``runs`` row (``planetcal run``, or an ingested ``planetcal calibrate``) or,
for a catalog whose calibrations came without one, the run ids of ``calibrations``;
``latest`` is the one started last. Frames are found as ``planetcal inspect`` finds
them, or in ``--frames DIR`` as ``<camera_id>.jpg`` / ``.png``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import typer

from planetcal.flows.cli_inspect import (
    DB_HELP,
    camera_inliers,
    camera_rows,
    camera_sources,
    load_truth,
    open_db,
    query_rows,
    record_from_row,
)
from planetcal.flows.cli_options import EXIT_OK, fail
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


def pick_run(con: Any, run: str) -> tuple[str, dict[str, Any] | None]:
    """(run id, its ``runs`` row or None) for ``run`` (an id or ``latest``); exit 2 when the
    catalog has no such run."""
    if run == "latest":
        rows = query_rows(con, "SELECT * FROM runs ORDER BY started_at DESC NULLS LAST, run_id DESC "
                     "LIMIT 1", [])  # fmt: skip
        if rows:
            return str(rows[0]["run_id"]), rows[0]
        ids = query_rows(con, "SELECT run_id, max(created_at) AS t FROM calibrations GROUP BY run_id "
                    "ORDER BY t DESC NULLS LAST, run_id DESC LIMIT 1", [])  # fmt: skip
        if not ids:
            fail("the catalog has no runs and no calibrations: run `planetcal run` first")
        return str(ids[0]["run_id"]), None
    rows = query_rows(con, "SELECT * FROM runs WHERE run_id = ?", [run])
    n = query_rows(con, "SELECT count(*) AS n FROM calibrations WHERE run_id = ?", [run])[0]["n"]
    if not rows and not n:
        fail(f"run {run!r} is not in the catalog (see `planetcal query --db DB "
             "\"SELECT run_id, started_at FROM runs\"`), or give --run latest")  # fmt: skip
    return run, rows[0] if rows else None


def _frame_in(folder: Path | None, camera_id: str) -> Path | None:
    if folder is None:
        return None
    for ext in (".jpg", ".jpeg", ".png"):
        p = folder / f"{camera_id}{ext}"
        if p.is_file():
            return p
    return None


def report_cmd(
    db: Path = typer.Option(..., "--db", help=DB_HELP, dir_okay=False),
    run: str = typer.Option("latest", "--run", help="Run id, or latest."),
    out: Path = typer.Option(Path("report.html"), "--out", help="The HTML page to write."),
    frames: Path | None = typer.Option(
        None,
        "--frames",
        help="Folder of frames named <camera_id>.jpg or .png, for cameras "
        "the catalog has no frame of (calibrate).",
        file_okay=False,
    ),  # fmt: skip
    range_m: float = typer.Option(30.0, "--range", help="Grid and bird's-eye range, metres."),
) -> None:
    """Write one static HTML page of a run: summary, map, distributions, a card per camera."""
    from planetcal.tasks.export.overlay import InspectConfig, inspect_camera
    from planetcal.tasks.export.report import CameraCard, render_report

    if not range_m > 0:
        fail(f"--range must be a positive number of metres, got {range_m}")
    if frames is not None and not frames.is_dir():
        fail(f"--frames {frames} is not a folder")
    if out.suffix.lower() not in (".html", ".htm"):
        fail(f"--out {out} must name an .html file")
    con = open_db(db)
    try:
        run_id, run_row = pick_run(con, run)
        recs = [record_from_row(r) for r in query_rows(
            con, "SELECT * FROM calibrations WHERE run_id = ? ORDER BY camera_id", [run_id])]  # fmt: skip
        cams = camera_rows(con)
        inliers = {r.camera_id: camera_inliers(con, r) for r in recs}
    finally:
        con.close()
    assets = out.with_name(out.stem + "_files")
    cfg = InspectConfig(range_m=range_m)
    cards: list[CameraCard] = []
    for rec in recs:
        cam = cams.get(rec.camera_id)
        src = camera_sources(cam, _frame_in(frames, rec.camera_id))
        note = "" if src.frame is not None else f"no frame: {src.why_no_frame}"
        overlay = birdseye = None
        summary: list[str] = []
        try:
            inl, inl_note = inliers[rec.camera_id]
            res = inspect_camera(
                rec, src.frame, assets, cfg, load_truth(src.ground_truth, rec.camera_id),
                inliers=inl, inliers_note=inl_note,
            )  # fmt: skip
            overlay = _rel(res.overlay, out)
            birdseye = _rel(res.birdseye, out) if res.birdseye is not None else None
            summary = res.summary_txt.read_text("utf-8").splitlines()
            note = "; ".join(x for x in (note, res.note) if x)
        except ValueError as e:  # one camera's unreadable frame must not lose the page
            note = "; ".join(x for x in (note, f"no pictures: {e}") if x)
        cards.append(CameraCard(
            rec, overlay, birdseye, summary, note,
            lat=cam.get("lat") if cam else None, lon=cam.get("lon") if cam else None,
            heading_deg=cam.get("heading_deg") if cam else None,
        ))  # fmt: skip
    page = render_report(out, run_row or {"run_id": run_id}, cards)
    typer.echo(f"wrote {page} ({len(cards)} cameras of run {run_id}; pictures in {assets})")
    raise typer.Exit(EXIT_OK)


def _rel(path: Path, page: Path) -> str:
    """``path`` relative to the page's folder, with forward slashes (a URL path)."""
    return Path(os.path.relpath(path.resolve(), page.resolve().parent)).as_posix()


def register(app: typer.Typer) -> None:
    app.command("report")(report_cmd)
