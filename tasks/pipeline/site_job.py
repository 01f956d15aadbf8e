"""One site's whole chain, as a plain function the flow runs on a Dask worker.

:func:`run_site_job` takes a :class:`SiteTask` (the site's cameras, as small records),
an artifact store, a run id and a frozen :class:`SiteJobConfig`, and returns a small
:class:`SiteJobResult`. In order:

1. each camera's still frame is fetched and judged (:func:`tasks.frames.fetch_frame`);
2. street imagery is searched around the site with the cameras' providers, selected
   (:func:`tasks.providers.selection.select_imagery`) and fetched;
3. the site model is built by :func:`tasks.reconstruct.reconstruct_site`, **cached in the
   store under the content hash of the imagery ids and the reconstruction config**, so a
   re-run with the same imagery does no reconstruction;
4. each camera is localized in the model and gated (E's :mod:`tasks.calibrate`), **unless
   the calibration cache of the store holds its record** for the same frame bytes, site
   model content, localization/gate configs, camera prior, models and code
   (:func:`tasks.calibrate.calibration_cache_key`): then that record is reused, re-stamped
   with this run, and the camera's ``camera.calibration_cached`` metric is 1;
5. the records go to Parquet parts under the run's folder
   (:func:`catalog.db.write_part`), and a small per-site marker says the site is done.

Failure isolation: one camera's problem (bad frame, a crash or a hang of the native
solver, a rejected pose) becomes that camera's ``failed``/``rejected`` record with its
reason; it never raises out of the site. A site-level problem that is the site's own
(no imagery, COLMAP reporting an error or running past its time) becomes a ``failed``
record for each of its cameras. Only what may pass raises :class:`SiteTransientError`
(a provider outage, the reconstruction process killed by a signal), so that the flow's
retries try the site again; after the last retry the flow records the site's cameras
as ``failed`` with the reason.

Native calls are bounded by our own time limits (Prefect does not enforce
``timeout_seconds`` for sync tasks on Dask): reconstruction and each camera's
localization run in a child Python process (``python -m tasks.site_job``) killed when
its time is up; a segfault in COLMAP kills the child, not the Dask worker.

Resumption: a site whose marker exists for this run is not redone (a Dask worker lost
after finishing a site, or a flow restarted after being killed, just reads the marker).
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import planetcal
from planetcal.tasks import __version__
from planetcal.tasks.config import config_hash, content_hash
from planetcal.tasks.imagery.frames import FrameConfig, FrameError, fetch_frame
from planetcal.tasks.imagery.providers.base import ImageryRecord, ProviderError, ProviderUnavailable
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.store import ArtifactStore
from planetcal.tasks.record import CalibrationRecord

log = get_logger(__name__)

# The folder holding the planetcal package, for the children's import path.
PACKAGE_PARENT = Path(planetcal.__file__).resolve().parent.parent
SITE_MODEL_DIR = "site"  # D's SITE_DIR inside a cached site-model folder of the store


class SiteTransientError(RuntimeError):
    """The site could not run for a reason that may pass (a provider outage, a native
    crash such as running out of memory): the flow's retries try it again."""


class ChildCrashed(RuntimeError):
    """A child stage process died from a signal (segfault, out-of-memory kill)."""


@dataclass(frozen=True)
class CameraTask:
    """One camera as the site job needs it: resolved absolute ``image_uri`` (path or URL)
    and ``imagery_uri`` (folder for folder providers, or None). Degrees, metres."""

    camera_id: str
    lat: float
    lon: float
    image_uri: str
    radius_m: float = 40.0
    heading_deg: float | None = None
    providers: tuple[str, ...] = ()
    imagery_uri: str | None = None
    frame_sha256: str | None = None


@dataclass(frozen=True)
class SiteTask:
    """One site: its stable id, centre (degrees), radius (metres) and cameras."""

    site_id: str
    lat: float
    lon: float
    radius_m: float
    cameras: tuple[CameraTask, ...]


@dataclass(frozen=True)
class SiteJobConfig:
    """How one site runs. ``calibrate`` is E's :class:`tasks.calibrate.CalibrateConfig`
    (localization, gates, reconstruction, selection); None means its defaults, resolved
    lazily so that a stage never reached is never imported. Times in seconds."""

    default_providers: tuple[str, ...] = ("mapillary", "panoramax")
    frame: FrameConfig = field(default_factory=FrameConfig)
    calibrate: Any = None
    min_images: int = 2
    offline: bool = False  # answer imagery searches and fetches from the cache only
    reconstruct_timeout_s: float = 3600.0
    localize_timeout_s: float = 600.0
    camera_attempts: int = 2  # tries of one camera's localization after a crash/time-out

    def config_hash(self) -> str:
        return config_hash(self)


@dataclass
class CameraOutcome:
    """A camera's outcome in a site job; ``cached``: its record came from the calibration
    cache (no localization ran for it in this run)."""

    camera_id: str
    status: str
    reason: str = ""
    cached: bool = False


@dataclass
class SiteJobResult:
    """What crosses back to the flow: small and JSON-able. ``cameras`` lists every camera
    of the site with its outcome; ``model_cached`` says the site model came from the
    store (no reconstruction in this run); ``cameras_cached`` counts the cameras whose
    record came from the calibration cache (``timings_s["localize"]`` covers the others
    only, and is absent when no camera was localized)."""

    site_id: str
    run_id: str
    cameras: list[CameraOutcome]
    site_model_key: str | None = None
    site_status: str = ""
    model_cached: bool = False
    cameras_cached: int = 0
    reused: bool = False  # this run's marker already existed: nothing was redone
    n_images: int = 0
    seconds: float = 0.0
    timings_s: dict[str, float] = field(default_factory=dict)
    parts: list[str] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        out = {"accepted": 0, "rejected": 0, "failed": 0}
        for c in self.cameras:
            out[c.status] = out.get(c.status, 0) + 1
        return out

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SiteJobResult:
        d = dict(d)
        d["cameras"] = [CameraOutcome(**c) for c in d.get("cameras", [])]
        return cls(**d)


def now_iso() -> str:
    return datetime.now(UTC).isoformat()


def run_key(run_id: str) -> str:
    return f"runs/{run_id}"


def site_marker_key(run_id: str, site_id: str) -> str:
    return f"runs/{run_id}/sites/{site_id}.json"


def site_model_key(imagery_ids: Sequence[str], recon_cfg: Any) -> str:
    """The store key of the site model built from exactly these images with ``recon_cfg``:
    ``sites/<hash of the sorted ids and the config hash>``."""
    return "sites/" + content_hash(*sorted(imagery_ids), config_hash(recon_cfg), length=24)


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
        rel = Path(p).resolve().relative_to(run_dir.resolve()).as_posix()
        store.put_file(Path(p), f"{run_key(run_id)}/{rel}")


# -- the stages ------------------------------------------------------------------------


def resolve_config(cfg: SiteJobConfig) -> SiteJobConfig:
    """``cfg`` with E's calibration config (and in it the reconstruction config) filled in
    with their defaults where they are None."""
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig

    cal = cfg.calibrate if cfg.calibrate is not None else CalibrateConfig()
    if cal.reconstruction is None:
        from planetcal.tasks.sfm.reconstruct import ReconstructionConfig

        cal = replace(cal, reconstruction=ReconstructionConfig())
    return replace(cfg, calibrate=cal)


def _select(site: SiteTask, records: list[ImageryRecord], selection_cfg: Any) -> list[Any]:
    """C's imagery selection around the site's centre, its radius widened by the site's
    own radius so that images near every member camera stay eligible."""
    from planetcal.tasks.imagery.providers.selection import SelectionConfig, select_imagery

    sel = selection_cfg if selection_cfg is not None else SelectionConfig()
    if site.radius_m > 0 and hasattr(sel, "radius_m"):
        sel = replace(sel, radius_m=sel.radius_m + site.radius_m)
    return list(select_imagery(records, site.lat, site.lon, sel))


def failed_camera_record(
    cam: CameraTask, run_id: str, site_id: str, reason: str, cfg_hash: str, **kw: Any
) -> CalibrationRecord:
    return CalibrationRecord(
        camera_id=cam.camera_id,
        run_id=run_id,
        status="failed",
        reason=reason,
        site_id=site_id,
        software_version=__version__,
        config_hash=cfg_hash,
        created_at=now_iso(),
        **kw,
    )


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


def _run_child(
    mode: str,
    request: dict[str, Any],
    timeout_s: float,
    work: Path,
    child_log: Path | None = None,
) -> Any:
    """Run ``python -m tasks.site_job MODE`` on a pickled request, bounded by ``timeout_s``.

    Returns the child's pickled answer; raises TimeoutError or RuntimeError (crash, with
    the tail of its output) otherwise.
    """
    work.mkdir(parents=True, exist_ok=True)
    if child_log is None and (work.parents[1] / "logs").is_dir():
        child_log = work.parents[1] / "logs" / f"{work.name}-children.log"
    fd, req_path = tempfile.mkstemp(prefix=f"{mode}-", suffix=".req.pkl", dir=work)
    with os.fdopen(fd, "wb") as f:
        pickle.dump(request, f)
    out_path = req_path.replace(".req.pkl", ".out.pkl")
    env = dict(os.environ)
    # The child imports planetcal from where this process did (an installation or a checkout).
    env["PYTHONPATH"] = os.pathsep.join(
        [str(PACKAGE_PARENT), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
    )
    cmd = [sys.executable, "-m", "planetcal.tasks.pipeline.site_job", mode, req_path, out_path]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=str(work)
        )
    except subprocess.TimeoutExpired as e:
        raise TimeoutError(f"{mode} did not finish within {timeout_s:g} s (killed)") from e
    finally:
        Path(req_path).unlink(missing_ok=True)
    if child_log is not None:
        # COLMAP's and the stages' own output, kept beside the site's log.
        with open(child_log, "a") as f:
            f.write(f"==== {mode} (exit {proc.returncode}) ====\n{proc.stdout}{proc.stderr}\n")
    if proc.returncode != 0 or not Path(out_path).exists():
        tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-3:]
        how = (
            f"killed by signal {-proc.returncode}"
            if proc.returncode < 0
            else f"exit code {proc.returncode}"
        )
        cls = ChildCrashed if proc.returncode < 0 else RuntimeError
        raise cls(f"{mode} process failed ({how}): {' | '.join(tail)}")
    try:
        with open(out_path, "rb") as f:
            answer = pickle.load(f)
    finally:
        Path(out_path).unlink(missing_ok=True)
    if isinstance(answer, dict) and answer.get("error"):
        raise RuntimeError(str(answer["error"]))
    return answer


def build_site_model(
    store: ArtifactStore,
    images: list[tuple[ImageryRecord, Path]],
    cfg: SiteJobConfig,
    work: Path,
) -> tuple[str, Path, bool, dict[str, Any]]:
    """The site model for ``images``: from the store when this content key exists, else
    reconstructed in a child process under ``cfg.reconstruct_timeout_s``.

    Returns (store key, local SITE_DIR, cached?, info with status/reason/stats).
    """
    ids = [f"{r.provider}:{r.image_id}" for r, _ in images]
    recon_cfg = cfg.calibrate.reconstruction
    key = site_model_key(ids, recon_cfg)
    cached = store.dir_complete(key)
    if not cached:
        with store.staging_dir(key) as tmp:
            answer = _run_child(
                "reconstruct",
                {
                    "images": [(r.to_dict(), str(p)) for r, p in images],
                    "out_dir": str(tmp / SITE_MODEL_DIR),
                    "cfg": recon_cfg,
                },
                cfg.reconstruct_timeout_s,
                work,
            )
            store_json = {"imagery_ids": sorted(ids), **answer}
            (tmp / "result.json").write_text(json.dumps(store_json, indent=2, default=str))
    local = store.local_dir(key)
    info = json.loads((local / "result.json").read_text())
    return key, local / SITE_MODEL_DIR, cached, info


def localize_camera(
    cam: CameraTask,
    frame: Path,
    site_dir: Path,
    site_id: str,
    run_id: str,
    cfg: SiteJobConfig,
    work: Path,
) -> CalibrationRecord:
    """Localize and gate one camera in a child process; never raises for the camera's
    own problems (crash, time-out, bad frame): returns a ``failed`` record instead."""
    cfg_hash = _record_hash(cfg)
    last = ""
    for attempt in range(1, max(cfg.camera_attempts, 1) + 1):
        try:
            rec = _run_child(
                "localize",
                {
                    "camera": cam,
                    "frame": str(frame),
                    "site_dir": str(site_dir),
                    "site_id": site_id,
                    "run_id": run_id,
                    "cfg": cfg,
                },
                cfg.localize_timeout_s,
                work,
            )
            assert isinstance(rec, CalibrationRecord)
            rec.site_id = rec.site_id or site_id
            rec.config_hash = rec.config_hash or cfg_hash
            return rec
        except (TimeoutError, RuntimeError) as e:
            last = str(e)
            log.warning("camera %s: localization attempt %d failed: %s", cam.camera_id, attempt, e)
    return failed_camera_record(cam, run_id, site_id, f"localization: {last}", _record_hash(cfg))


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
) -> set[str]:
    """Step 4: each camera's record into ``records``, from the store's calibration cache
    when its key is there, else from :func:`localize_camera` (then cached when accepted or
    rejected). ``frames`` maps camera id -> (local frame path, its sha256); ``cfg`` is
    resolved. Adds ``calibration_cache`` (hashing and lookups) and, when a camera was
    localized, ``localize`` seconds to ``timings``. Returns the ids taken from the cache.
    """
    from planetcal.tasks.pipeline.calibrate import (
        cache_calibration,
        cached_calibration,
        calibration_cache_key,
        reuse_calibration,
        site_content_hash,
    )

    t0 = time.perf_counter()
    cfg_hash = _record_hash(cfg)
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
    timings["calibration_cache"] = time.perf_counter() - t0
    todo = [c for c in cameras if c.camera_id not in hits]
    if not todo:
        return hits
    t0 = time.perf_counter()
    for cam in todo:
        path, sha = frames[cam.camera_id]
        rec = localize_camera(cam, path, site_dir, site_id, run_id, cfg, work)
        rec.frame_sha256 = rec.frame_sha256 or sha
        records[cam.camera_id] = rec
        if rec.frame_sha256 == sha:  # the record is of the frame the key was made of
            inputs = {"frame_sha256": sha, "site_hash": site_hash, "site_id": site_id}
            cache_calibration(store, keys[cam.camera_id], rec, inputs)
    timings["localize"] = time.perf_counter() - t0
    return hits


def _try_resolve(cfg: SiteJobConfig) -> SiteJobConfig:
    try:
        return resolve_config(cfg)
    except ImportError as e:  # a stage not installed: only its own step will fail
        log.warning("cannot resolve the calibration config yet: %s", e)
        return cfg


def _record_hash(cfg: SiteJobConfig) -> str:
    """The config hash written into records: E's calibration config when resolved."""
    return config_hash(cfg.calibrate) if cfg.calibrate is not None else cfg.config_hash()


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
    handler = logging.FileHandler(run_dir / "logs" / f"{site.site_id}.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    thread = threading.get_ident()
    handler.addFilter(lambda record: record.thread == thread)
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
    from planetcal.catalog.db import imagery_row, write_part

    marker = site_marker_key(run_id, site.site_id)
    log.info("site %s: %d camera(s), run %s", site.site_id, len(site.cameras), run_id)
    cfg = _try_resolve(cfg)
    cfg_hash = _record_hash(cfg)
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
            cfg_hash = _record_hash(cfg)
            images = _gather_images(site, found, cfg, store.cache_dir / "fetched")
            timings["fetch"] = time.perf_counter() - t0
            if len(images) < cfg.min_images:
                site_reason = (
                    f"imagery: {len(images)} usable image(s) within {reach:.0f} m "
                    f"(need {cfg.min_images})"
                )

    # 3. the site model (cached by content hash).
    model_key: str | None = None
    site_dir: Path | None = None
    site_status = ""
    cached = False
    if live and not site_reason:
        t0 = time.perf_counter()
        try:
            model_key, site_dir, cached, info = build_site_model(store, images, cfg, work)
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
                                      work, records, timings)  # fmt: skip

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


# -- the child processes -----------------------------------------------------------------


def _child_reconstruct(req: dict[str, Any]) -> dict[str, Any]:
    from planetcal.tasks.sfm.reconstruct import reconstruct_site

    images = [(ImageryRecord.from_dict(d), Path(p)) for d, p in req["images"]]
    res = reconstruct_site(images, Path(req["out_dir"]), req["cfg"])
    return {
        "status": getattr(res, "status", ""),
        "reason": getattr(res, "reason", ""),
        "stats": getattr(res, "stats", {}),
    }


def _child_localize(req: dict[str, Any]) -> CalibrationRecord:
    from planetcal.tasks.pipeline.calibrate import calibrate_in_site
    from planetcal.tasks.sfm.site_model import SiteModel

    cam: CameraTask = req["camera"]
    cfg: SiteJobConfig = req["cfg"]
    site = SiteModel.load(Path(req["site_dir"]))
    return calibrate_in_site(
        cam.camera_id,
        Path(req["frame"]),
        site,
        req["run_id"],
        cfg.calibrate,
        lat=cam.lat,
        lon=cam.lon,
        site_id=req["site_id"],
    )


def _child_main(argv: list[str]) -> int:
    import traceback

    mode, req_path, out_path = argv
    with open(req_path, "rb") as f:
        req = pickle.load(f)
    try:
        answer: Any = {"reconstruct": _child_reconstruct, "localize": _child_localize}[mode](req)
    except Exception as e:  # the parent turns it into the camera's/site's reason
        traceback.print_exc()
        answer = {"error": f"{type(e).__name__}: {e}"}
    tmp = out_path + ".tmp"
    with open(tmp, "wb") as f:
        pickle.dump(answer, f)
    os.replace(tmp, out_path)
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
