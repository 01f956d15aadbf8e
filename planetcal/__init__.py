"""planetcal: calibrate traffic cameras anywhere on Earth from street-level imagery.

The public API, for use from Python (the planetcal command does the same at scale):

    calibrate_camera  one camera's frame and position -> a calibration record
                      (intrinsics, distortion, pose, road plane, quality figures,
                      accepted or rejected with the reason)
    build_site        the metric, geo-registered site model around a position
    open_results      the DuckDB results catalog of `planetcal run`, read-only
    ground_points     pixels of a calibrated frame -> points on the road (ENU metres)
    ground_distance   the distance on the road between two pixels, in metres

The pipeline lives in planetcal.tasks (plain functions by domain), planetcal.flows
(Prefect flows and the CLI), planetcal.catalog (camera and results catalogs) and
planetcal.infra (cluster specs). Heavy libraries (pycolmap, onnxruntime, open3d) load
only when a function needs them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from planetcal.tasks import __version__

if TYPE_CHECKING:
    import duckdb
    import numpy as np
    from numpy.typing import NDArray

    from planetcal.tasks.record import CalibrationRecord
    from planetcal.tasks.sfm.site_model import SiteModel

__all__ = [
    "__version__",
    "build_site",
    "calibrate_camera",
    "ground_distance",
    "ground_points",
    "open_results",
]


def _provider(provider: str, imagery: str | os.PathLike[str] | None) -> Any:
    from planetcal.tasks.imagery.providers.registry import open_provider

    return open_provider(provider, root=Path(imagery) if imagery is not None else None)


def _calibrate_config(features: str | None, radius_m: float) -> Any:
    import dataclasses

    from planetcal.tasks.pipeline.calibrate import CalibrateConfig
    from planetcal.tasks.sfm.config import ReconstructionConfig

    recon = None
    if features is not None:
        base = ReconstructionConfig()
        recon = base.with_(features=dataclasses.replace(base.features, name=features))  # type: ignore[arg-type]
    return CalibrateConfig(search_radius_m=radius_m, reconstruction=recon)


def calibrate_camera(
    frame: str | os.PathLike[str],
    lat: float,
    lon: float,
    *,
    provider: str,
    out: str | os.PathLike[str],
    imagery: str | os.PathLike[str] | None = None,
    camera_id: str | None = None,
    features: str | None = None,
    radius_m: float = 40.0,
) -> CalibrationRecord:
    """Calibrate one traffic camera from its still frame and catalog position.

    Args:
        frame: the camera's still frame (JPEG or PNG).
        lat, lon: the camera's WGS84 position from its catalog, degrees.
        provider: an imagery provider name (``planetcal providers list``), e.g. ``local``.
        out: work folder; site models and calibrations are cached in it by content hash.
        imagery: the folder of a folder-based provider (``local``, ``synthetic``).
        camera_id: the id written into the record (default: the frame's file stem).
        features: ``aliked``, ``xfeat`` or ``sift`` (default: the configured default).
        radius_m: imagery search radius around the camera, metres.

    Returns:
        The :class:`~planetcal.tasks.record.CalibrationRecord`; its ``status`` is
        ``accepted``, ``rejected`` (``reason`` says which gates) or ``failed``. Never raises
        for the camera's own failure.
    """
    from planetcal.tasks.pipeline.calibrate import calibrate_camera as _calibrate

    path = Path(frame)
    cfg = _calibrate_config(features, radius_m)
    prov = _provider(provider, imagery)
    return _calibrate(camera_id or path.stem, path, lat, lon, prov, Path(out), cfg)


def build_site(
    lat: float,
    lon: float,
    *,
    provider: str,
    out: str | os.PathLike[str],
    imagery: str | os.PathLike[str] | None = None,
    features: str | None = None,
    radius_m: float = 40.0,
) -> SiteModel:
    """Build (or reuse from ``out``) the geo-registered site model around (lat, lon).

    Imagery within ``radius_m`` is searched, selected and fetched from ``provider``, cut
    into perspective views, reconstructed with the rig constraint and registered to ECEF.
    Raises :class:`ValueError` when no imagery is found there.
    """
    from planetcal.tasks.imagery.providers.selection import select_imagery
    from planetcal.tasks.pipeline.calibrate import build_or_load_site

    cfg = _calibrate_config(features, radius_m)
    prov = _provider(provider, imagery)
    chosen = select_imagery(prov.search(lat, lon, radius_m), lat, lon, cfg.selection)
    if not chosen:
        raise ValueError(
            f"no street-level imagery from provider {provider!r} within {radius_m} m of "
            f"({lat:.6f}, {lon:.6f}): widen radius_m or add imagery"
        )
    dest = Path(out) / "imagery"
    images = [(r, Path(prov.fetch(r, dest))) for r in chosen]
    site, _ = build_or_load_site(images, Path(out), cfg.reconstruction, origin=None)
    return site


def open_results(db: str | os.PathLike[str]) -> duckdb.DuckDBPyConnection:
    """Open a results catalog (``planetcal run --db``) read-only, for SQL.

    Tables ``cameras``, ``runs``, ``calibrations``, ``metrics``, ``imagery`` and the view
    ``latest_calibrations``; see docs/formats.md.
    """
    from planetcal.catalog.db import open_catalog

    return open_catalog(db, read_only=True)


def ground_points(record: CalibrationRecord, pixels: Any) -> NDArray[np.float64]:
    """Road points (N, 3), in the site's ENU metres, of pixels (N, 2) of the record's frame.

    Pixels are as in the camera's own (distorted) frame, centres at +0.5. Rows are NaN
    where a pixel's ray does not meet the road (at or above the horizon). Raises
    :class:`ValueError` for a record without intrinsics, pose or road plane.
    """
    from planetcal.tasks.ground.homography import ground_points_from_record

    return ground_points_from_record(record, pixels)


def ground_distance(record: CalibrationRecord, a: Any, b: Any) -> float:
    """Distance on the road (metres) between pixels ``a`` and ``b`` (each ``(u, v)``).

    Raises :class:`ValueError` when either pixel does not look at the road.
    """
    import numpy as np

    p = ground_points(record, np.array([a, b], dtype=np.float64))
    if not np.isfinite(p).all():
        raise ValueError(f"pixels {a} and {b}: one does not meet the road (above the horizon)")
    return float(np.linalg.norm(p[0] - p[1]))
