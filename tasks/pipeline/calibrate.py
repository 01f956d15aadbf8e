"""Calibrate one camera end to end: imagery -> site model (cached) -> localization -> gates
-> :class:`~planetcal.tasks.record.CalibrationRecord`.

:func:`calibrate_camera` never raises for the camera's own failure (unreadable frame,
wrong frame size, no imagery, no site model, too few points, a stage error): it returns a
record with status ``failed`` and the reason, and no intrinsics or pose, so nothing
written for it could pass for a calibration. Programming errors in arguments (a bad
config type) still raise.

The calibration cache: localizing a camera whose inputs did not change gives the same
record (RANSAC is seeded), so an ``accepted`` or ``rejected`` record is kept in an
:class:`~planetcal.tasks.pipeline.store.ArtifactStore` under :func:`calibration_cache_key` (the frame's
bytes, the site model's content, the localization and gate configs, the camera prior,
the ONNX models' manifest, library versions, and this code) and reused on a re-run
(:func:`cached_calibration`), re-stamped with the new run. ``failed`` records are never
kept: a crash or a time-out may pass. Both ``planetcal calibrate``
(:func:`calibrate_camera`) and the site job (:mod:`planetcal.tasks.pipeline.site_job`) use it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks import __version__
from planetcal.tasks.config import config_hash, content_hash
from planetcal.tasks.geo import EnuFrame, heading_tilt_roll_from_world_from_cam
from planetcal.tasks.ground.homography import ground_homography
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.frame import read_frame
from planetcal.tasks.localization.gates import (
    GateConfig,
    apply_gates,
    camera_height_above_plane,
    plausibility_check,
    site_plane,
)
from planetcal.tasks.localization.localize import localize_frame
from planetcal.tasks.localization.result import LocalizationResult
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.store import ArtifactStore, StoreError, dir_content_hash
from planetcal.tasks.record import CalibrationRecord, quat_wxyz_from_matrix
from planetcal.tasks.sfm.features.models import feature_models_digest

log = get_logger(__name__)

# Bump when what a cached record holds changes without a change to the sources hashed by
# localization_code_digest() (a library behaving differently, a record field's meaning).
CALIBRATION_CACHE_VERSION = 1
CALIBRATION_CACHE_PREFIX = "calibrations"
# The statuses worth keeping: results of a deterministic computation. A ``failed`` record
# (a crash, a time-out, a stage error) may not recur and is always recomputed.
_CACHEABLE_STATUSES = ("accepted", "rejected")
# The code that turns (frame, site model, config) into a record, relative to tasks/: any
# edit to it invalidates the cache, so that a cached record is never one the present
# code would not write.
_LOCALIZATION_SOURCES: tuple[str, ...] = (
    "pipeline/calibrate.py", "localization", "ground", "geo.py", "camera.py", "record.py",
    "sfm/site_model.py", "sfm/retrieval.py", "sfm/features",
)  # fmt: skip
# Libraries whose numerics decide the record (feature extraction, matching, RANSAC, the
# refinement); a version change invalidates the cache.
_LOCALIZATION_LIBRARIES: tuple[str, ...] = (
    "numpy", "scipy", "opencv-python", "opencv-python-headless", "opencv-contrib-python",
    "opencv-contrib-python-headless", "pycolmap", "onnxruntime",
)  # fmt: skip


@dataclass(frozen=True)
class CalibrateConfig:
    """Everything that decides a calibration; its hash goes into every record."""

    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    gates: GateConfig = field(default_factory=GateConfig)
    search_radius_m: float = 40.0
    # A planetcal.tasks.sfm.config.ReconstructionConfig; None = its defaults.
    reconstruction: Any = None
    # A planetcal.tasks.imagery.providers.selection config; None = its defaults.
    selection: Any = None


def frame_sha256(frame: Path) -> str | None:
    try:
        return hashlib.sha256(Path(frame).read_bytes()).hexdigest()
    except OSError:
        return None


def failed_record(camera_id: str, run_id: str, reason: str, **extra: Any) -> CalibrationRecord:
    """A ``failed`` record: reason only, no intrinsics, no pose."""
    log.warning("camera %s failed: %s", camera_id, reason)
    return CalibrationRecord(
        camera_id=camera_id,
        run_id=run_id,
        status="failed",
        reason=reason,
        software_version=__version__,
        created_at=datetime.now(UTC).isoformat(),
        **extra,
    )


def _site_provenance(site: Any) -> tuple[list[str], list[str], float | None]:
    """(imagery ids, capture dates, GPS alignment residual m) from the site's site.json."""
    site_dir = getattr(site, "site_dir", None)
    meta: dict[str, Any] = {}
    if site_dir is not None and (Path(site_dir) / "site.json").is_file():
        try:
            meta = json.loads((Path(site_dir) / "site.json").read_text())
        except (OSError, json.JSONDecodeError):
            meta = {}
    ids: list[str] = []
    dates: list[str] = []
    imagery = meta.get("imagery") or meta.get("imagery_ids") or []
    for item in imagery:
        if isinstance(item, dict):
            ids.append(str(item.get("image_id") or item.get("id") or ""))
            dates.append(str(item.get("captured_at") or ""))
        else:
            ids.append(str(item))
    dates = dates or [str(d) for d in meta.get("imagery_dates", [])]
    reg = (meta.get("stats") or {}).get("registration") or {}
    resid = reg.get("rmse_horizontal_m")
    return ids, dates, float(resid) if isinstance(resid, int | float) else None


def build_record(
    camera_id: str,
    run_id: str,
    result: LocalizationResult,
    site: Any,
    status: str,
    reasons: list[str],
    cfg_hash: str = "",
    site_id: str | None = None,
    frame_hash: str | None = None,
) -> CalibrationRecord:
    """The calibration record of a localized (or rejected) camera.

    Intrinsics and pose are written for ``accepted`` and ``rejected`` records that have a
    localization (a rejected record says why it should not be trusted); a result that is
    not ``ok`` gets none.
    """
    frame: EnuFrame = site.frame
    ids, dates, resid = _site_provenance(site)
    rec = CalibrationRecord(
        camera_id=camera_id,
        run_id=run_id,
        status=status,  # type: ignore[arg-type]
        reason="; ".join(reasons),
        site_id=site_id,
        width=result.width or None,
        height=result.height or None,
        enu_origin_lat=frame.lat_deg,
        enu_origin_lon=frame.lon_deg,
        enu_origin_alt=frame.alt_m,
        num_inliers=result.num_inliers,
        inlier_ratio=result.inlier_ratio,
        reprojection_error_px=_finite(result.reprojection_error_px),
        matched_views=result.matched_views,
        gps_residual_m=resid,
        imagery_ids=ids,
        imagery_dates=dates,
        software_version=__version__,
        config_hash=cfg_hash,
        frame_sha256=frame_hash,
        created_at=datetime.now(UTC).isoformat(),
    )
    plane = site_plane(site)
    if plane is not None:
        n, d = plane
        n = np.asarray(n, dtype=np.float64)
        norm = float(np.linalg.norm(n))
        n, d = n / norm, float(d) / norm
        rec.plane_nx, rec.plane_ny, rec.plane_nz, rec.plane_d = (float(v) for v in (*n, d))
    cam = result.intrinsics
    if not result.ok or cam is None or result.R_cam_from_enu is None:
        return rec
    assert result.t_cam_from_enu is not None
    rec.fx, rec.fy, rec.cx, rec.cy = cam.fx, cam.fy, cam.cx, cam.cy
    rec.k1, rec.k2, rec.p1, rec.p2 = cam.k1, cam.k2, cam.p1, cam.p2
    R_ecef, t_ecef = frame.cam_from_ecef(result.R_cam_from_enu, result.t_cam_from_enu)
    rec.qw, rec.qx, rec.qy, rec.qz = quat_wxyz_from_matrix(R_ecef)
    rec.tx, rec.ty, rec.tz = (float(v) for v in t_ecef)
    c = result.center_in_enu
    assert c is not None
    lat, lon, alt = frame.wgs84_from_enu(c)[0]
    rec.lat, rec.lon, rec.alt = float(lat), float(lon), float(alt)
    h, tilt, roll = heading_tilt_roll_from_world_from_cam(result.R_cam_from_enu.T)
    rec.heading_deg, rec.tilt_deg, rec.roll_deg = h, tilt, roll
    rec.camera_height_m = camera_height_above_plane(result, site)
    if plane is None:
        # No plane, no ground: plane, height and homography stay empty, and say why.
        rec.ground_model = "none"
        rec.ground_reason = "the site model has no road plane: " + (
            str(getattr(site, "plane_reason", "")) or "none was found"
        )
    else:
        rec.ground_model = "plane"
    if plane is not None and rec.plane_nz is not None:
        try:
            H = ground_homography(
                cam, result.R_cam_from_enu, result.t_cam_from_enu,
                np.array([rec.plane_nx, rec.plane_ny, rec.plane_nz]), float(rec.plane_d or 0),
            )  # fmt: skip
            rec.ground_homography = [float(v) for v in H.ravel()]
        except (ValueError, np.linalg.LinAlgError) as e:
            log.warning("camera %s: no ground homography (%s)", camera_id, e)
            rec.ground_reason = f"no ground homography: {e}"
    rec.focal_sigma_px = _finite(result.focal_sigma_px)
    rec.position_sigma_m = _finite(result.position_sigma_m)
    rec.position_sigma_local_m = _finite(result.position_sigma_local_m)
    rec.rotation_sigma_deg = _finite(result.rotation_sigma_deg)
    rec.principal_point_sigma_px = _finite(result.principal_point_sigma_px)
    return rec


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def write_record(rec: CalibrationRecord, out_dir: Path) -> Path:
    """``OUT/<camera_id>.json``, written atomically."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{rec.camera_id}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(rec.to_json())
    tmp.replace(path)
    return path


def calibrate_in_site(
    camera_id: str,
    frame: Path,
    site: Any,
    run_id: str,
    cfg: CalibrateConfig = CalibrateConfig(),
    lat: float | None = None,
    lon: float | None = None,
    expected_size: tuple[int, int] | None = None,
    site_id: str | None = None,
    cache: ArtifactStore | None = None,
    inliers_out: Path | None = None,
) -> CalibrationRecord:
    """Localize ``frame`` in a loaded site model and gate it (never raises for the camera).

    ``expected_size`` (width, height) is the catalog's frame size when it knows one.
    ``cache``: a store holding the calibration cache; a record cached there for the same
    inputs (:func:`calibration_cache_key`) is reused instead of localizing, and a new
    ``accepted``/``rejected`` record is kept there. Needs ``site.site_dir``.
    ``inliers_out``: where to write the localization's inliers
    (:class:`~planetcal.tasks.localization.result.InlierSet`) when it solved a camera;
    nothing is written for a record taken from the cache.
    """
    chash = config_hash(cfg)
    fhash = frame_sha256(Path(frame))
    key: str | None = None
    site_hash = ""
    site_dir = getattr(site, "site_dir", None)
    if cache is not None and fhash is not None and site_dir is not None:
        prior_ll = (lat, lon) if lat is not None and lon is not None else None
        site_hash = site_content_hash(Path(site_dir))
        key = calibration_cache_key(fhash, site_hash, cfg, prior_ll, expected_size)
        hit = cached_calibration(cache, key)
        if hit is not None:
            return reuse_calibration(hit, camera_id, run_id, site_id, chash)
    rec = _calibrate_in_site(
        camera_id,
        Path(frame),
        site,
        run_id,
        cfg,
        lat,
        lon,
        expected_size,
        site_id,
        chash,
        fhash,
        inliers_out,
    )
    if cache is not None and key is not None:
        cache_calibration(cache, key, rec, {"frame_sha256": fhash, "site_hash": site_hash})
    return rec


def _calibrate_in_site(
    camera_id: str,
    frame: Path,
    site: Any,
    run_id: str,
    cfg: CalibrateConfig,
    lat: float | None,
    lon: float | None,
    expected_size: tuple[int, int] | None,
    site_id: str | None,
    chash: str,
    fhash: str | None,
    inliers_out: Path | None = None,
) -> CalibrationRecord:
    """:func:`calibrate_in_site` without the cache; ``chash``/``fhash`` are the config's and
    the frame's hashes."""
    try:
        image = read_frame(Path(frame))
    except ValueError as e:
        return failed_record(camera_id, run_id, str(e), site_id=site_id, config_hash=chash)
    h, w = image.shape[:2]
    if expected_size is not None and (w, h) != tuple(expected_size):
        return failed_record(
            camera_id, run_id,
            f"frame {frame} is {w}x{h} but the catalog says {expected_size[0]}x{expected_size[1]}:"
            " re-grab the frame or fix the catalog",
            site_id=site_id, config_hash=chash, frame_sha256=fhash,
        )  # fmt: skip
    if getattr(site, "status", "ok") != "ok":
        return failed_record(
            camera_id, run_id,
            f"site model not usable: {getattr(site, 'status', '?')} {getattr(site, 'reason', '')}".strip(),
            site_id=site_id, config_hash=chash, frame_sha256=fhash,
        )  # fmt: skip
    rec_model = site.reconstruction
    n_points = int(rec_model.num_points3D())
    if n_points < cfg.localization.min_correspondences:
        return failed_record(
            camera_id, run_id,
            f"site model has only {n_points} 3D points (need {cfg.localization.min_correspondences})",
            site_id=site_id, config_hash=chash, frame_sha256=fhash,
        )  # fmt: skip
    prior = (lat, lon) if lat is not None and lon is not None else None
    try:
        result = localize_frame(
            image, site, cfg.localization, prior_latlon=prior,
            plausible=plausibility_check(site, cfg.gates, prior),
        )  # fmt: skip
        status, reasons = apply_gates(result, site, cfg.gates)
        rec = build_record(camera_id, run_id, result, site, status, reasons, chash, site_id, fhash)
        if inliers_out is not None and result.inliers is not None and rec.fx is not None:
            try:
                result.inliers.write(inliers_out)
            except OSError as e:  # a picture's input: the calibration stands without it
                log.warning("camera %s: could not write its inliers: %s", camera_id, e)
        return rec
    except Exception as e:  # one camera's stage error must not lose the others
        log.exception("camera %s: localization failed", camera_id)
        return failed_record(
            camera_id, run_id, f"localization error: {type(e).__name__}: {e}",
            site_id=site_id, config_hash=chash, frame_sha256=fhash,
        )  # fmt: skip


@lru_cache(maxsize=1)
def localization_code_digest() -> str:
    """sha256 (16 hex) of the sources in :data:`_LOCALIZATION_SOURCES`, once per process."""
    base = Path(__file__).resolve().parents[1]  # the tasks package
    parts: list[str] = []
    for name in _LOCALIZATION_SOURCES:
        p = base / name
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p]
        for f in files:
            try:
                parts += [
                    f.relative_to(base).as_posix(),
                    hashlib.sha256(f.read_bytes()).hexdigest(),
                ]
            except OSError:  # an installation without sources: only the version counts
                parts += [name, "missing"]
    return content_hash(*parts)


@lru_cache(maxsize=1)
def localization_library_versions() -> str:
    """``name=version`` of the installed :data:`_LOCALIZATION_LIBRARIES`, once per process."""
    out: list[str] = []
    for name in _LOCALIZATION_LIBRARIES:
        try:
            out.append(f"{name}={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            continue
    return ",".join(out)


def calibration_cache_key(
    frame_sha256: str,
    site_hash: str,
    cfg: CalibrateConfig,
    prior_latlon: tuple[float, float] | None = None,
    expected_size: tuple[int, int] | None = None,
) -> str:
    """The cache key (32 hex) of a camera's calibration record: everything
    :func:`calibrate_in_site` reads. ``frame_sha256`` is the frame bytes' sha256,
    ``site_hash`` the site model folder's :func:`site_content_hash` (the site model's
    feature config is in its site.json), ``prior_latlon`` the catalog position
    (degrees), ``expected_size`` the catalog's frame size (width, height) in pixels.

    Not in the key: the camera id, run id and site id, which only label the record and
    are re-stamped on reuse (:func:`reuse_calibration`).
    """
    return content_hash(
        f"calibration-cache-v{CALIBRATION_CACHE_VERSION}",
        __version__,
        localization_code_digest(),
        localization_library_versions(),
        feature_models_digest(),
        frame_sha256,
        site_hash,
        config_hash(cfg.localization),
        config_hash(cfg.gates),
        # repr of floats round-trips exactly: a moved camera misses.
        json.dumps(list(prior_latlon) if prior_latlon is not None else None),
        json.dumps(list(expected_size) if expected_size is not None else None),
        length=32,
    )


# site folder -> (stat signature of its files, content hash): a site model is written once
# into a new folder renamed into place and never changed in place, so its files' inodes,
# sizes and times stand for its bytes between two cameras of one process, and each
# camera need not re-read ~100 MB.
_site_hash_memo: dict[str, tuple[tuple[tuple[str, int, int, int], ...], str]] = {}
_SITE_HASH_MEMO_MAX = 16


def site_content_hash(site_dir: Path) -> str:
    """:func:`planetcal.tasks.pipeline.store.dir_content_hash` of a site model folder, memoized per process
    while none of its files' paths, inodes, sizes or modification times change."""
    root = Path(site_dir).resolve()
    sig_items: list[tuple[str, int, int, int]] = []
    for f in root.rglob("*"):
        if f.is_file():
            st = f.stat()
            rel = f.relative_to(root).as_posix()
            sig_items.append((rel, st.st_ino, st.st_size, st.st_mtime_ns))
    sig = tuple(sorted(sig_items))
    memo = _site_hash_memo.get(str(root))
    if memo is not None and memo[0] == sig:
        return memo[1]
    digest = dir_content_hash(root)
    if len(_site_hash_memo) >= _SITE_HASH_MEMO_MAX:
        _site_hash_memo.pop(next(iter(_site_hash_memo)))
    _site_hash_memo[str(root)] = (sig, digest)
    return digest


def calibration_cache_path(key: str) -> str:
    """Store key of a cached record: ``calibrations/<2 hex>/<key>.json``."""
    return f"{CALIBRATION_CACHE_PREFIX}/{key[:2]}/{key}.json"


def cached_calibration(store: ArtifactStore, key: str) -> CalibrationRecord | None:
    """The record cached under ``key``, as it was written (see :func:`reuse_calibration`
    to re-stamp it), or None when there is none or it is unreadable (then it is redone)."""
    path = calibration_cache_path(key)
    try:
        entry = store.read_json(path)
        rec = CalibrationRecord.from_row(entry["record"])
    except StoreError:
        return None
    except (ValueError, KeyError, TypeError) as e:  # a damaged entry: recompute, rewrite
        log.warning("calibration cache entry %s is unreadable (%s): recomputing", path, e)
        return None
    if entry.get("key") != key or rec.status not in _CACHEABLE_STATUSES:
        log.warning("calibration cache entry %s does not match its key: recomputing", path)
        return None
    return rec


def cache_calibration(
    store: ArtifactStore, key: str, rec: CalibrationRecord, inputs: dict[str, Any] | None = None
) -> bool:
    """Keep ``rec`` under ``key`` when its status is cacheable (accepted, rejected); returns
    whether it was written. ``inputs`` (what the key was made of) is written beside it, for
    people reading the store. A store error is logged, not raised: the cache is an
    optimisation, the record is still good."""
    if rec.status not in _CACHEABLE_STATUSES:
        return False
    entry = {
        "key": key,
        "cache_version": CALIBRATION_CACHE_VERSION,
        "inputs": inputs or {},
        "record": rec.to_row(),
    }
    try:
        store.write_json(calibration_cache_path(key), entry)
    except (OSError, StoreError) as e:
        log.warning("camera %s: could not write the calibration cache: %s", rec.camera_id, e)
        return False
    return True


def reuse_calibration(
    cached: CalibrationRecord,
    camera_id: str,
    run_id: str,
    site_id: str | None,
    cfg_hash: str,
) -> CalibrationRecord:
    """A cached record re-stamped for this run: its labels (camera, run, site), the full
    config hash of this run, and ``created_at`` now (the catalog orders a camera's
    records by it; the computation's own run and time stay in the cache entry)."""
    log.info(
        "camera %s: calibration reused from the cache (computed in run %s at %s)",
        camera_id, cached.run_id, cached.created_at,
    )  # fmt: skip
    return dataclasses.replace(
        cached,
        camera_id=camera_id,
        run_id=run_id,
        site_id=site_id,
        config_hash=cfg_hash,
        created_at=datetime.now(UTC).isoformat(),
    )


def build_or_load_site(
    images: list[tuple[Any, Path]], work_dir: Path, recon_cfg: Any, origin: EnuFrame | None
) -> tuple[Any, Path]:
    """Reconstruct (or reuse) the site model for ``images``; returns (SiteModel, site_dir)."""
    from planetcal.tasks.sfm.cache import site_cache_key
    from planetcal.tasks.sfm.config import ReconstructionConfig
    from planetcal.tasks.sfm.reconstruct import reconstruct_site
    from planetcal.tasks.sfm.site_model import SiteModel

    cfg = recon_cfg if recon_cfg is not None else ReconstructionConfig()
    # The directory is named by the same key reconstruct_site checks (imagery bytes,
    # config, origin, features actually used, code version); it returns a model whose key
    # matches without rebuilding.
    site_dir = Path(work_dir) / "sites" / site_cache_key(images, cfg, origin)
    res = reconstruct_site(images, site_dir, cfg, origin=origin)
    sdir = Path(getattr(res, "site_dir", site_dir) or site_dir)
    return SiteModel.load(sdir), sdir


def calibrate_camera(
    camera_id: str,
    frame: Path,
    lat: float,
    lon: float,
    provider: Any,
    work_dir: Path,
    cfg: CalibrateConfig = CalibrateConfig(),
    run_id: str = "adhoc",
    expected_size: tuple[int, int] | None = None,
) -> CalibrationRecord:
    """Search, select and fetch imagery near (lat, lon), build the site model (cached by
    content hash under ``work_dir/sites/``), localize and gate. Never raises for the
    camera's own failure."""
    chash = config_hash(cfg)
    try:
        read_frame(Path(frame))
    except ValueError as e:
        return failed_record(camera_id, run_id, str(e), config_hash=chash)
    try:
        found = provider.search(lat, lon, cfg.search_radius_m)
    except Exception as e:
        return failed_record(
            camera_id, run_id, f"imagery search failed ({type(e).__name__}): {e}",
            config_hash=chash,
        )  # fmt: skip
    from planetcal.tasks.imagery.providers.selection import select_imagery

    chosen = select_imagery(found, lat, lon, cfg.selection)
    if not chosen:
        return failed_record(
            camera_id, run_id,
            f"no street-level imagery within {cfg.search_radius_m} m of ({lat:.6f}, {lon:.6f})",
            config_hash=chash,
        )  # fmt: skip
    try:
        dest = Path(work_dir) / "imagery"
        images = [(r, Path(provider.fetch(r, dest))) for r in chosen]
        site, site_dir = build_or_load_site(images, Path(work_dir), cfg.reconstruction, origin=None)
    except Exception as e:
        log.exception("camera %s: site model failed", camera_id)
        return failed_record(
            camera_id, run_id, f"no site model ({type(e).__name__}): {e}", config_hash=chash
        )
    # The calibration cache lives beside the site models, in work_dir.
    return calibrate_in_site(
        camera_id, Path(frame), site, run_id, cfg, lat, lon, expected_size,
        site_id=site_dir.name, cache=ArtifactStore(Path(work_dir)),
    )  # fmt: skip
