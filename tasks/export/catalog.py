"""What the exports and ``measure`` read from the results catalog: records by camera or
run, and the site model folder a record was localized in.

A record names its run and site; the run's row in ``runs`` gives the run folder
(``<store>/runs/<run_id>``), whose per-site marker ``sites/<site_id>.json`` names the
site model's store key (``sites/<hash>``). The catalog is opened read-only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

from planetcal.tasks.record import CalibrationRecord


class CatalogLookupError(ValueError):
    """A camera, run or site model the catalog does not lead to; the message says how."""


def catalog_records(
    db: str | os.PathLike[str],
    camera_ids: Sequence[str] = (),
    run_id: str | None = None,
) -> list[CalibrationRecord]:
    """One record per camera: of run ``run_id``, else each camera's latest accepted record
    (its latest of any status when it has none accepted); only ``camera_ids`` when given.

    Raises :class:`CatalogLookupError` for a missing database, an unknown run or camera.
    """
    from planetcal.tasks.evaluate.metrics import records_from_db

    path = Path(db)
    try:
        recs = records_from_db(path, run_id)
    except ValueError as e:
        raise CatalogLookupError(str(e)) from e
    if run_id is not None and not recs:
        raise CatalogLookupError(f"run {run_id!r} has no calibrations in {path}")
    if not camera_ids:
        return recs
    by_id = {r.camera_id: r for r in recs}
    unknown = [c for c in camera_ids if c not in by_id]
    if unknown:
        where = f"run {run_id!r}" if run_id is not None else str(path)
        raise CatalogLookupError(
            f"camera {', '.join(repr(c) for c in unknown)} has no calibration in {where} "
            "(see `planetcal catalog query` for the cameras it holds)"
        )
    return [by_id[c] for c in camera_ids]


def run_dir_of(db: str | os.PathLike[str], run_id: str) -> Path | None:
    """The run folder the catalog's ``runs`` row records (None when it has none)."""
    import duckdb

    con = duckdb.connect(str(db), read_only=True)
    try:
        row = con.execute("SELECT run_dir FROM runs WHERE run_id = ?", [run_id]).fetchone()
    finally:
        con.close()
    return Path(row[0]) if row and row[0] else None


def site_dir_of(
    db: str | os.PathLike[str], rec: CalibrationRecord, store: str | None = None
) -> Path:
    """The local folder of the site model ``rec`` was localized in.

    ``store`` (a folder or fsspec URL) is where the site model lives when it is not beside
    the run folder (a remote store, or a store moved since the run). Raises
    :class:`CatalogLookupError` saying what is missing.
    """
    if not rec.site_id:
        raise CatalogLookupError(f"record of camera {rec.camera_id!r} names no site")
    run_dir = run_dir_of(db, rec.run_id)
    if run_dir is None:
        raise CatalogLookupError(
            f"run {rec.run_id!r} of camera {rec.camera_id!r} has no run folder"
        )
    marker = run_dir / "sites" / f"{rec.site_id}.json"
    if not marker.is_file():
        raise CatalogLookupError(
            f"site marker {marker} of camera {rec.camera_id!r} is missing: the run folder "
            "was moved or cleaned"
        )
    key = json.loads(marker.read_text()).get("site_model_key")
    if not key:
        raise CatalogLookupError(f"site {rec.site_id!r} of run {rec.run_id!r} has no site model")
    if store is not None:
        from planetcal.tasks.pipeline.store import open_store

        return open_store(store).local_dir(str(key))
    site_dir = run_dir.parent.parent / str(key)
    if not (site_dir / "site.json").is_file():
        raise CatalogLookupError(
            f"site model {key} of camera {rec.camera_id!r} is not in {run_dir.parent.parent}: "
            "give the store that holds it with --store"
        )
    return site_dir
