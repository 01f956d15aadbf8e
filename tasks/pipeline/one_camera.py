"""One camera calibrated exactly as ``planetcal run`` would: a one-camera site job in the
shared artifact store, so a site model or calibration built here is reused by ``run`` and
by every other command (and the other way round)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Any

from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.site_job import run_site_job
from planetcal.tasks.pipeline.site_task import (
    CameraTask,
    SiteJobConfig,
    SiteTask,
    site_marker_key,
)
from planetcal.tasks.pipeline.sites import group_sites
from planetcal.tasks.pipeline.store import ArtifactStore, open_store
from planetcal.tasks.record import CalibrationRecord

log = get_logger(__name__)


def calibrate_single_camera(
    camera_id: str,
    frame: Path,
    lat: float,
    lon: float,
    provider: str,
    run_id: str,
    *,
    imagery: Path | None = None,
    store: str | ArtifactStore | None = None,
    calibrate_cfg: Any = None,
    radius_m: float = 40.0,
    offline: bool = False,
    reconstruct_timeout_s: float = 3600.0,
    localize_timeout_s: float = 600.0,
) -> CalibrationRecord:
    """The record of one camera (``frame`` a local path, lat/lon degrees, ``radius_m`` the
    imagery search radius in metres) from the site job of a one-camera site.

    ``store`` is a folder, an fsspec URL, an open store or None for the shared default;
    ``calibrate_cfg`` a :class:`~planetcal.tasks.pipeline.calibrate.CalibrateConfig` or None
    for the defaults. A named ``run_id`` is calibrated again (its site marker is dropped).
    Raises :class:`~planetcal.tasks.pipeline.site_task.SiteTransientError` when a provider
    is unavailable; the camera's own failures come back as its record.
    """
    import pyarrow.parquet as pq

    cam = CameraTask(
        camera_id=camera_id,
        lat=lat,
        lon=lon,
        image_uri=str(Path(frame).resolve()),
        radius_m=radius_m,
        providers=(provider,),
        imagery_uri=str(Path(imagery).resolve()) if imagery is not None else None,
    )
    # The site as `planetcal run` makes it for this camera alone (its centre computed the
    # same way), so that both find the same imagery and the same cached site model.
    (plan,) = group_sites([cam])
    site = SiteTask(plan.site_id, plan.lat, plan.lon, plan.radius_m, (cam,))
    job = SiteJobConfig(
        default_providers=(provider,),
        calibrate=calibrate_cfg,
        offline=offline,
        reconstruct_timeout_s=reconstruct_timeout_s,
        localize_timeout_s=localize_timeout_s,
    )
    art = store if isinstance(store, ArtifactStore) else open_store(store)
    art.delete(site_marker_key(run_id, site.site_id))
    result = run_site_job(site, art, run_id, job)
    (row,) = pq.read_table(result.parts[0]).to_pylist()
    log.info("camera %s: run folder %s", camera_id, art.uri(f"runs/{run_id}"))
    # The part stores times as timestamps; the record holds them as ISO 8601 text.
    row = {k: v.isoformat() if isinstance(v, datetime) else v for k, v in row.items()}
    return CalibrationRecord.from_row(row)
