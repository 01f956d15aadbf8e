"""planetcal: calibrate traffic cameras anywhere on Earth from street-level imagery.

The public API, for use from Python (the planetcal command does the same at scale):

    calibrate_camera  one camera's frame and position -> a calibration record
                      (intrinsics, distortion, pose, road plane, quality figures,
                      accepted or rejected with the reason)
    build_site        the metric, geo-registered site model around a position
    open_results      the DuckDB results catalog of `planetcal run`, read-only
    ground_points     pixels of a calibrated frame -> points on the road (ENU metres)
    ground_distance   the distance on the road between two pixels, in metres
    pixel_to_ground, pixel_to_wgs84, ground_to_pixel, horizon_line, road_area,
    image_to_ground_homography, distance_estimates, AboveHorizonError
                      the ground module (planetcal.tasks.ground): pixels <-> road <->
                      WGS84, areas, the horizon, distances with their uncertainty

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

# The ground module's names, loaded on first use (it needs numpy and pyproj).
_GROUND_API: dict[str, str] = {
    "AboveHorizonError": "planetcal.tasks.ground.measure",
    "distance_estimates": "planetcal.tasks.ground.uncertainty",
    "ground_to_pixel": "planetcal.tasks.ground.measure",
    "horizon_line": "planetcal.tasks.ground.measure",
    "image_to_ground_homography": "planetcal.tasks.ground.measure",
    "pixel_to_ground": "planetcal.tasks.ground.measure",
    "pixel_to_wgs84": "planetcal.tasks.ground.measure",
    "road_area": "planetcal.tasks.ground.measure",
}

__all__ = [
    "__version__",
    "build_site",
    "calibrate_camera",
    "ground_distance",
    "ground_points",
    "open_results",
    *sorted(_GROUND_API),
]


def __getattr__(name: str) -> Any:
    if name in _GROUND_API:
        import importlib

        return getattr(importlib.import_module(_GROUND_API[name]), name)
    raise AttributeError(f"module 'planetcal' has no attribute {name!r}")


def _calibrate_config(features: str | None, radius_m: float, preset: str | None) -> Any:
    import dataclasses

    from planetcal.tasks.pipeline.calibrate import CalibrateConfig
    from planetcal.tasks.sfm.config import PRESETS

    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown reconstruction preset {preset!r}; choose from {sorted(PRESETS)}")
    recon = PRESETS[preset] if preset is not None else None
    if features is not None:
        base = recon if recon is not None else PRESETS["default"]
        recon = base.with_(features=dataclasses.replace(base.features, name=features))  # type: ignore[arg-type]
    return CalibrateConfig(search_radius_m=radius_m, reconstruction=recon)


def calibrate_camera(
    frame: str | os.PathLike[str],
    lat: float,
    lon: float,
    *,
    provider: str,
    imagery: str | os.PathLike[str] | None = None,
    store: str | os.PathLike[str] | None = None,
    camera_id: str | None = None,
    features: str | None = None,
    preset: str | None = None,
    radius_m: float = 40.0,
    run_id: str = "api",
) -> CalibrationRecord:
    """Calibrate one traffic camera from its still frame and catalog position, exactly as
    ``planetcal run`` would (the same site job, the same store).

    Args:
        frame: the camera's still frame (JPEG or PNG).
        lat, lon: the camera's WGS84 position from its catalog, degrees.
        provider: an imagery provider name (``planetcal providers list``), e.g. ``local``.
        imagery: the folder of a folder-based provider (``local``, ``synthetic``).
        store: the artifact store (a folder or an fsspec URL) where site models and
            calibrations are cached; default the store every command shares
            (``$PLANETCAL_STORE``, else ``~/.cache/planetcal/store``).
        camera_id: the id written into the record (default: the frame's file stem).
        features: ``aliked``, ``xfeat`` or ``sift`` (default: the configured default).
        preset: a reconstruction preset (``default``, ``paper``, ``fast``, ``small``).
        radius_m: imagery search radius around the camera, metres.
        run_id: the run id written into the record; its run folder is in the store.

    Returns:
        The CalibrationRecord (planetcal.tasks.record); its ``status`` is ``accepted``,
        ``rejected`` (``reason`` says which gates) or ``failed``. Raises only when a
        provider is unavailable (SiteTransientError): try again later.
    """
    from planetcal.tasks.pipeline.one_camera import calibrate_single_camera

    path = Path(frame)
    return calibrate_single_camera(
        camera_id or path.stem, path, lat, lon, provider, run_id,
        imagery=Path(imagery) if imagery is not None else None,
        store=os.fspath(store) if store is not None else None,
        calibrate_cfg=_calibrate_config(features, radius_m, preset), radius_m=radius_m,
    )  # fmt: skip


def build_site(
    lat: float,
    lon: float,
    *,
    provider: str,
    imagery: str | os.PathLike[str] | None = None,
    store: str | os.PathLike[str] | None = None,
    features: str | None = None,
    preset: str | None = None,
    radius_m: float = 40.0,
) -> SiteModel:
    """Build (or reuse from the store) the geo-registered site model around (lat, lon).

    Imagery within ``radius_m`` metres is searched, selected and fetched from
    ``provider`` (``imagery``: the folder of a folder-based provider), cut into
    perspective views, reconstructed with the rig constraint and registered to ECEF, in a
    child process, under the same store key ``planetcal run`` uses (``store`` as in
    :func:`calibrate_camera`; ``features`` and ``preset`` as there). Raises ValueError when no usable imagery is found and
    RuntimeError when the reconstruction fails.
    """
    import tempfile

    from planetcal.tasks.imagery.providers.registry import open_provider
    from planetcal.tasks.imagery.providers.selection import select_imagery
    from planetcal.tasks.pipeline.children import build_site_model
    from planetcal.tasks.pipeline.site_task import SiteJobConfig, resolve_config
    from planetcal.tasks.pipeline.store import open_store
    from planetcal.tasks.sfm.site_model import SiteModel

    cfg = _calibrate_config(features, radius_m, preset)
    prov = open_provider(provider, root=Path(imagery) if imagery is not None else None)
    chosen = select_imagery(prov.search(lat, lon, radius_m), lat, lon, cfg.selection)
    if len(chosen) < 2:
        raise ValueError(
            f"{len(chosen)} usable image(s) from provider {provider!r} within {radius_m} m of "
            f"({lat:.6f}, {lon:.6f}); a site model needs 2 or more: widen radius_m or add imagery"
        )
    art = open_store(os.fspath(store) if store is not None else None)
    fetched = Path(art.cache_dir) / "fetched" / provider
    images = [(r, Path(prov.fetch(r, fetched))) for r in chosen]
    job = resolve_config(SiteJobConfig(calibrate=cfg))
    (Path(art.cache_dir) / "work").mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=Path(art.cache_dir) / "work") as work:
        _, site_dir, _, info = build_site_model(art, images, job, Path(work))
    if info.get("status") != "ok":
        raise RuntimeError(f"site model {info.get('status')}: {info.get('reason', '')}")
    return SiteModel.load(site_dir)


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
    :class:`ValueError` for a record without intrinsics or pose (``NoRoadPlaneError`` for
    one whose site has no road plane).
    """
    from planetcal.tasks.ground.measure import pixel_to_ground

    return pixel_to_ground(record, pixels, allow_misses=True)


def ground_distance(record: CalibrationRecord, a: Any, b: Any) -> float:
    """Distance on the road (metres) between pixels ``a`` and ``b`` (each ``(u, v)``).

    Raises :class:`ValueError` (``AboveHorizonError``) when either pixel does not look at
    the road.
    """
    from planetcal.tasks.ground.measure import ground_distance as road_distance

    return road_distance(record, a, b)
