"""One site's whole chain, as a plain function the flow runs on a Dask worker.

:func:`run_site_job` takes a :class:`SiteTask` (the site's cameras, as small records),
an artifact store, a run id and a frozen :class:`SiteJobConfig`, and returns a small
:class:`SiteJobResult`. In order:

1. each camera's still frame is fetched and judged (:func:`planetcal.tasks.imagery.frames.fetch_frame`);
2. street imagery is searched around the site with the cameras' providers, selected
   (:func:`planetcal.tasks.imagery.providers.selection.select_imagery`) and fetched;
3. the site model is built by :func:`planetcal.tasks.sfm.reconstruct.reconstruct_site`, **cached in the
   store under the content hash of the imagery ids and the reconstruction config**, so a
   re-run with the same imagery does no reconstruction;
4. each camera is localized in the model and gated (:mod:`planetcal.tasks.pipeline.calibrate`), **unless
   the calibration cache of the store holds its record** for the same frame bytes, site
   model content, localization/gate configs, camera prior, models and code
   (:func:`planetcal.tasks.pipeline.calibrate.calibration_cache_key`): then that record is reused, re-stamped
   with this run, and the camera's ``camera.calibration_cached`` metric is 1;
5. the records go to Parquet parts under the run's folder
   (:func:`planetcal.catalog.parts.write_part`), and a small per-site marker says the site is done.

Failure isolation: one camera's problem (bad frame, a crash or a hang of the native
solver, a rejected pose) becomes that camera's ``failed``/``rejected`` record with its
reason; it never raises out of the site. A site-level problem that is the site's own
(no imagery, COLMAP reporting an error or running past its time) becomes a ``failed``
record for each of its cameras. Only what may pass raises :class:`SiteTransientError`
(a provider outage, the reconstruction process killed by a signal), so that the flow's
retries try the site again; after the last retry the flow records the site's cameras
as ``failed`` with the reason.

Native calls are bounded by our own time limits: reconstruction and each camera's
localization run in a child process (:mod:`planetcal.tasks.pipeline.children`) killed
when its time is up, and the whole site by ``SiteJobConfig.site_timeout_s``: a child
gets at most what is left of it, and past it the site's remaining cameras fail with the
reason (:class:`~planetcal.tasks.pipeline.site_task.SiteDeadline`).

Resumption: a site whose marker exists for this run is not redone (a Dask worker lost
after finishing a site, or a flow restarted after being killed, just reads the marker).
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from planetcal.catalog.parts import manifest_entry_of
from planetcal.tasks.imagery.frames import FrameError, fetch_frame
from planetcal.tasks.imagery.providers.base import ImageryRecord, ProviderError, ProviderUnavailable
from planetcal.tasks.log import file_handler, get_logger
from planetcal.tasks.pipeline.children import ChildCrashed, build_site_model, localize_camera
from planetcal.tasks.pipeline.site_task import (
    CameraOutcome,
    CameraTask,
    SiteDeadline,
    SiteJobConfig,
    SiteJobResult,
    SiteTask,
    SiteTransientError,
    failed_camera_record,
    inliers_key,
    record_config_hash,
    resolve_config,
    run_key,
    site_marker_key,
)
from planetcal.tasks.pipeline.store import ArtifactStore, StoreError
from planetcal.tasks.record import CalibrationRecord

log = get_logger(__name__)


# -- the stages ------------------------------------------------------------------------


def local_run_dir(store: ArtifactStore, run_id: str) -> Path:
    """Where this process writes the run's parts: the run folder of a local store, or a
    staging copy for a remote one (uploaded by :func:`publish_parts`)."""
    p = store.local_path(run_key(run_id))
    if p is None:
        p = store.cache_dir / "runs" / run_id
    p.mkdir(parents=True, exist_ok=True)
    return p


def publish_parts(store: ArtifactStore, run_id: str, run_dir: Path, paths: Sequence[Path]) -> None:
    """Upload part files written under a staging ``run_dir`` to a remote store (no-op
    for a local store, where they were written in place)."""
    if store.is_local:
        return
    for p in paths:
        # Each part with its manifest entry, so the ingest can tell an incomplete run.
        for f in (Path(p), manifest_entry_of(Path(p))):
            if f is not None and f.is_file():
                rel = f.resolve().relative_to(run_dir.resolve()).as_posix()
                store.put_file(f, f"{run_key(run_id)}/{rel}")


def _select(site: SiteTask, records: list[ImageryRecord], selection_cfg: Any) -> list[Any]:
    """The imagery selection around the site's centre, its radius widened by the site's
    own radius so that images near every member camera stay eligible."""
    from planetcal.tasks.imagery.providers.selection import SelectionConfig, select_imagery

    sel = selection_cfg if selection_cfg is not None else SelectionConfig()
    if site.radius_m > 0 and hasattr(sel, "radius_m"):
        sel = replace(sel, radius_m=sel.radius_m + site.radius_m)
    return list(select_imagery(records, site.lat, site.lon, sel))


def _providers_for(cam: CameraTask, cfg: SiteJobConfig) -> tuple[str, ...]:
    if cam.providers:
        return cam.providers
    # A camera with its own imagery folder and no provider named uses that folder.
    return ("local",) if cam.imagery_uri else cfg.default_providers


def search_imagery(
    site: SiteTask, cameras: Sequence[CameraTask], cfg: SiteJobConfig, cache_dir: Path
) -> tuple[list[tuple[Any, ImageryRecord]], dict[str, str]]:
    """Search every (provider, folder) the cameras name around the site.

    Returns ``[(provider, record)]`` (deduplicated by provider and image id) and, per
    camera id whose every source failed, the reason. Raises SiteTransientError when a
    provider is unavailable (outage, rate limit), so the flow retries the site.
    """
    from planetcal.tasks.imagery.providers.cache import CachedProvider
    from planetcal.tasks.imagery.providers.registry import open_provider

    radius = site.radius_m + max((c.radius_m for c in cameras), default=40.0)
    sources: dict[tuple[str, str | None], list[CameraTask]] = {}
    for cam in cameras:
        for name in _providers_for(cam, cfg):
            sources.setdefault((name, cam.imagery_uri), []).append(cam)
    found: dict[tuple[str, str], tuple[Any, ImageryRecord]] = {}
    problems: dict[str, list[str]] = {}
    good: set[str] = set()
    for (name, root), cams in sources.items():
        try:
            inner = open_provider(name, root=root, cache_dir=cache_dir / "http" / name)
            provider = CachedProvider(inner, cache_dir / "imagery", offline=cfg.offline)
            records = provider.search(site.lat, site.lon, radius)
        except ProviderUnavailable as e:
            raise SiteTransientError(f"imagery provider {name!r} unavailable: {e}") from e
        except (ProviderError, OSError, ValueError) as e:
            msg = str(e) if str(e).startswith(f"{name}:") else f"{name}: {e}"
            for c in cams:
                problems.setdefault(c.camera_id, []).append(msg)
            continue
        for c in cams:
            good.add(c.camera_id)
        for r in records:
            found.setdefault((r.provider, r.image_id), (provider, r))
    failed = {
        cid: "imagery: " + "; ".join(msgs) for cid, msgs in problems.items() if cid not in good
    }
    return list(found.values()), failed


def localize_cameras(
    store: ArtifactStore,
    cameras: Sequence[CameraTask],
    frames: dict[str, tuple[Path, str]],
    site_dir: Path,
    site_id: str,
    run_id: str,
    cfg: SiteJobConfig,
    work: Path,
    records: dict[str, CalibrationRecord],
    timings: dict[str, float],
    deadline: SiteDeadline | None = None,
) -> set[str]:
    """Step 4: each camera's record into ``records``, from the store's calibration cache
    when its key is there, else from :func:`localize_camera` (then cached when accepted or
    rejected). ``frames`` maps camera id -> (local frame path, its sha256); ``cfg`` is
    resolved. Adds ``calibration_cache`` (hashing and lookups) and, when a camera was
    localized, ``localize`` seconds to ``timings``. Returns the ids taken from the cache.
    Each solved camera's inliers go to :func:`inliers_key` in the store (and beside its
    cache entry, whence a reused record's are copied).
    """
    from planetcal.tasks.pipeline.calibrate import (
        cache_calibration,
        cached_calibration,
        calibration_cache_key,
        reuse_calibration,
        site_content_hash,
    )

    t0 = time.perf_counter()
    cfg_hash = record_config_hash(cfg)
    # Once per site: the key needs the model's content, not just its store key, so that a
    # model rebuilt from the same imagery (reconstruction is not bit-exact) misses.
    site_hash = site_content_hash(site_dir)
    keys: dict[str, str] = {}
    hits: set[str] = set()
    for cam in cameras:
        # The same inputs the child's calibrate_in_site gets: prior = catalog position,
        # no expected size.
        key = calibration_cache_key(frames[cam.camera_id][1], site_hash, cfg.calibrate,
                                    (cam.lat, cam.lon), None)  # fmt: skip
        keys[cam.camera_id] = key
        hit = cached_calibration(store, key)
        if hit is not None:
            records[cam.camera_id] = reuse_calibration(
                hit, cam.camera_id, run_id, site_id, cfg_hash
            )
            hits.add(cam.camera_id)
            _copy_artifact(store, _cached_inliers_key(key), inliers_key(run_id, cam.camera_id))
    timings["calibration_cache"] = time.perf_counter() - t0
    todo = [c for c in cameras if c.camera_id not in hits]
    if not todo:
        return hits
    t0 = time.perf_counter()
    run_dir = local_run_dir(store, run_id)
    for cam in todo:
        path, sha = frames[cam.camera_id]
        ikey = inliers_key(run_id, cam.camera_id)
        inliers = run_dir / Path(ikey).relative_to(run_key(run_id))
        inliers.unlink(missing_ok=True)  # an earlier attempt's, in a run calibrated again
        rec = localize_camera(cam, path, site_dir, site_id, run_id, cfg, work, deadline, inliers)
        rec.frame_sha256 = rec.frame_sha256 or sha
        records[cam.camera_id] = rec
        if inliers.is_file():
            publish_parts(store, run_id, run_dir, [inliers])
        if rec.frame_sha256 == sha:  # the record is of the frame the key was made of
            inputs = {"frame_sha256": sha, "site_hash": site_hash, "site_id": site_id}
            if cache_calibration(store, keys[cam.camera_id], rec, inputs) and inliers.is_file():
                _copy_artifact(store, ikey, _cached_inliers_key(keys[cam.camera_id]))
    timings["localize"] = time.perf_counter() - t0
    return hits


def _cached_inliers_key(cache_key: str) -> str:
    from planetcal.tasks.pipeline.calibrate import calibration_cache_path

    return calibration_cache_path(cache_key).removesuffix(".json") + ".inliers.npz"


def _copy_artifact(store: ArtifactStore, src: str, dest: str) -> None:
    """Copy ``src`` to ``dest`` in the store when ``src`` is there; a store error is
    logged, not raised (the inliers are for pictures, not the calibration)."""
    try:
        if store.exists(src):
            store.write_bytes(dest, store.read_bytes(src))
    except (OSError, StoreError) as e:
        log.warning("could not copy %s to %s in the store: %s", src, dest, e)


def _try_resolve(cfg: SiteJobConfig) -> SiteJobConfig:
    try:
        return resolve_config(cfg)
    except ImportError as e:  # a stage not installed: only its own step will fail
        log.warning("cannot resolve the calibration config yet: %s", e)
        return cfg


def _gather_images(
    site: SiteTask,
    found: list[tuple[Any, ImageryRecord]],
    cfg: SiteJobConfig,
    dest: Path,
) -> list[tuple[ImageryRecord, Path]]:
    """Select among the images found and fetch the chosen ones (an image that cannot be
    fetched is skipped with a warning)."""
    by_id = {(r.provider, r.image_id): p for p, r in found}
    selection_cfg = getattr(cfg.calibrate, "selection", None)
    chosen = _select(site, [r for _, r in found], selection_cfg)
    images: list[tuple[ImageryRecord, Path]] = []
    for r in chosen:
        try:
            path = by_id[(r.provider, r.image_id)].fetch(r, dest / r.provider)
            images.append((r, Path(path)))
        except ProviderUnavailable as e:
            raise SiteTransientError(f"fetching {r.provider}:{r.image_id}: {e}") from e
        except (ProviderError, OSError, ValueError) as e:
            log.warning("site %s: skipping image %s: %s", site.site_id, r.image_id, e)
    return images


def run_site_job(
    site: SiteTask, store: ArtifactStore | str, run_id: str, cfg: SiteJobConfig = SiteJobConfig()
) -> SiteJobResult:
    """Run one site's chain and write its parts; see the module docstring.

    Returns the site's outcome record; raises only :class:`SiteTransientError`.
    """
    t_start = time.perf_counter()
    store = store if isinstance(store, ArtifactStore) else ArtifactStore(store)
    marker = site_marker_key(run_id, site.site_id)
    if store.exists(marker):
        done = SiteJobResult.from_dict(store.read_json(marker))
        done.reused = True
        log.info("site %s already done in run %s; reusing its parts", site.site_id, run_id)
        return done

    run_dir = local_run_dir(store, run_id)
    work = run_dir / "work" / site.site_id
    work.mkdir(parents=True, exist_ok=True)
    # This site's log lines (this thread only: a worker may run several sites at once).
    (run_dir / "logs").mkdir(exist_ok=True)
    thread = threading.get_ident()
    handler = file_handler(run_dir / "logs" / f"{site.site_id}.log", lambda r: r.thread == thread)
    root = logging.getLogger("planetcal")
    root.addHandler(handler)
    if root.level in (logging.NOTSET, logging.WARNING):
        root.setLevel(logging.INFO)
    try:
        result = _run_site(site, store, run_id, cfg, run_dir, work, t_start)
    finally:
        root.removeHandler(handler)
        handler.close()
    # Frames and child requests of a finished site are not needed again (the site model
    # and the parts are what a re-run reuses).
    shutil.rmtree(work, ignore_errors=True)
    logs = sorted((run_dir / "logs").glob(f"{site.site_id}*.log"))
    publish_parts(store, run_id, run_dir, logs)
    return result


def _run_site(
    site: SiteTask,
    store: ArtifactStore,
    run_id: str,
    cfg: SiteJobConfig,
    run_dir: Path,
    work: Path,
    t_start: float,
) -> SiteJobResult:
    from planetcal.catalog.parts import imagery_row, write_part

    marker = site_marker_key(run_id, site.site_id)
    log.info("site %s: %d camera(s), run %s", site.site_id, len(site.cameras), run_id)
    deadline = SiteDeadline.start(cfg.site_timeout_s)
    cfg = _try_resolve(cfg)
    cfg_hash = record_config_hash(cfg)
    timings: dict[str, float] = {}
    records: dict[str, CalibrationRecord] = {}

    def fail(cam: CameraTask, reason: str) -> None:
        sha = frames[cam.camera_id][1] if cam.camera_id in frames else None
        records[cam.camera_id] = failed_camera_record(
            cam, run_id, site.site_id, reason, cfg_hash, frame_sha256=sha
        )

    # 1. frames: cheap, and a camera without a usable frame needs no imagery.
    t0 = time.perf_counter()
    frames: dict[str, tuple[Path, str]] = {}
    for cam in site.cameras:
        try:
            fr = fetch_frame(cam.image_uri, work / "frames" / f"{cam.camera_id}.jpg", cfg.frame)
            frames[cam.camera_id] = (fr.path, fr.sha256)
            # The reference frame of the view checks (tasks.watch), by content.
            store.put_blob(fr.path.read_bytes(), "frames")
        except FrameError as e:
            fail(cam, str(e))
        except OSError as e:
            fail(cam, f"frame: {e}")
    timings["frames"] = time.perf_counter() - t0
    live = [c for c in site.cameras if c.camera_id in frames]

    # 2. imagery: search, select, fetch.
    images: list[tuple[ImageryRecord, Path]] = []
    found: list[tuple[Any, ImageryRecord]] = []
    if live:
        t0 = time.perf_counter()
        found, bad = search_imagery(site, live, cfg, store.cache_dir)
        for cam in live:
            if cam.camera_id in bad:
                fail(cam, bad[cam.camera_id])
        live = [c for c in live if c.camera_id not in bad]
        timings["search"] = time.perf_counter() - t0
    reach = site.radius_m + max((c.radius_m for c in live), default=0.0)
    site_reason = ""
    if live and not found:
        site_reason = f"imagery: no images within {reach:.0f} m of the site"
    elif live:
        t0 = time.perf_counter()
        try:
            cfg = resolve_config(cfg)
        except ImportError as e:
            site_reason = f"calibration stages not installed: {e}"
        if not site_reason:
            cfg_hash = record_config_hash(cfg)
            images = _gather_images(site, found, cfg, store.cache_dir / "fetched")
            timings["fetch"] = time.perf_counter() - t0
            if len(images) < cfg.min_images:
                site_reason = (
                    f"imagery: {len(images)} usable image(s) within {reach:.0f} m "
                    f"(need {cfg.min_images})"
                )

    if live and not site_reason and deadline.passed():
        site_reason = deadline.reason()

    # 3. the site model (cached by content hash).
    model_key: str | None = None
    site_dir: Path | None = None
    site_status = ""
    cached = False
    if live and not site_reason:
        t0 = time.perf_counter()
        try:
            model_key, site_dir, cached, info = build_site_model(store, images, cfg, work, deadline)
            site_status = str(info.get("status", ""))
            if site_status != "ok":
                site_reason = f"site_model: {site_status} {info.get('reason', '')}".strip()
        except ChildCrashed as e:
            raise SiteTransientError(f"reconstruction crashed: {e}") from e
        except (TimeoutError, RuntimeError) as e:
            site_reason = f"reconstruction: {e}"
        timings["reconstruct"] = time.perf_counter() - t0
    if site_reason:
        for cam in live:
            fail(cam, site_reason)
        live = []

    # 4. cameras: from the calibration cache, else one child process each.
    cached_ids: set[str] = set()
    if live and site_dir is not None:
        cached_ids = localize_cameras(store, live, frames, site_dir, site.site_id, run_id, cfg,
                                      work, records, timings, deadline)  # fmt: skip

    # 5. parts, then the marker (last: a site with a marker has all its parts).
    ordered = [records[c.camera_id] for c in site.cameras]
    written = [write_part(run_dir, "calibrations", ordered, site.site_id)]
    if images:
        rows = [imagery_row(r, run_id, site.site_id, None) for r, _ in images]
        written.append(write_part(run_dir, "imagery", rows, site.site_id))
    metric_rows = [
        {"run_id": run_id, "camera_id": None, "name": f"site.{k}_s", "value": float(v)}
        for k, v in timings.items()
    ]
    metric_rows.append(
        {"run_id": run_id, "camera_id": None, "name": "site.n_images", "value": len(images)}
    )
    # Provenance of a reused record, without a new column in the catalog: 1 = taken from
    # the calibration cache, 0 = localized in this run (cameras that reached step 4 only).
    metric_rows += [
        {"run_id": run_id, "camera_id": c.camera_id, "name": "camera.calibration_cached",
         "value": float(c.camera_id in cached_ids)}
        for c in live
    ]  # fmt: skip
    written.append(write_part(run_dir, "metrics", metric_rows, site.site_id))
    publish_parts(store, run_id, run_dir, written)
    result = SiteJobResult(
        site_id=site.site_id,
        run_id=run_id,
        cameras=[
            CameraOutcome(r.camera_id, r.status, r.reason, r.camera_id in cached_ids)
            for r in ordered
        ],
        site_model_key=model_key,
        site_status=site_status,
        model_cached=cached,
        cameras_cached=len(cached_ids),
        n_images=len(images),
        seconds=time.perf_counter() - t_start,
        timings_s=timings,
        parts=[str(p) for p in written],
    )
    store.write_json(marker, result.to_dict())
    log.info(
        "site %s: %s in %.1f s (model %s, %d calibration(s) from the cache)",
        site.site_id, result.counts(), result.seconds,
        "cached" if cached else ("built" if model_key else "none"), len(cached_ids),
    )  # fmt: skip
    return result
