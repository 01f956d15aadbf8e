"""The ``recalibrate`` Prefect flow: catalog -> cameras due -> sites -> Dask -> DuckDB.

One run:

1. reads and validates the camera catalog (A's :func:`catalog.cameras.read_cameras`;
   bad rows are logged, listed in the run folder and skipped) and upserts it into the
   ``cameras`` table;
2. picks the cameras due (:func:`due_reason`): never calibrated; last accepted
   calibration older than ``max_age_days``; frame changed since that calibration
   (``frame_sha256``); a failure or rejection whose retry time has come (back-off doubles
   per consecutive failure); or every enabled camera with ``all_cameras``;
3. groups them into sites (G's :func:`tasks.sites.group_sites`) and submits one task per
   site (:func:`tasks.site_job.run_site_job`) to the task runner — a
   :class:`prefect_dask.DaskTaskRunner` on a ``LocalCluster`` by default, any scheduler
   address, or a cluster spec from :mod:`infra.clusters`;
4. after every site finished (a site that still fails after its retries, or whose worker
   was lost for good, is recorded ``failed`` with the reason), ingests the run's Parquet
   parts in ONE transaction (A's :func:`catalog.db.ingest_run`), which also writes the
   ``runs`` row with its counts.

The run folder ``STORE/runs/<run_id>/`` holds ``run.json`` (the ``runs`` row),
``state.json`` (this flow's bookkeeping), ``plan.json`` (the sites and why each camera was
due), ``parts/``, per-site markers ``sites/<site_id>.json``, ``run.log`` and
``summary.json``. A run whose flow process was killed is resumed by the next run against
the same store and database: it keeps its run id and plan, and sites already done are
not redone.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed
from prefect_dask import DaskTaskRunner

from planetcal.catalog.cameras import CameraCatalog, CameraRow, read_cameras
from planetcal.tasks import __version__
from planetcal.tasks.config import config_dict, config_hash
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.site_job import (
    CameraOutcome,
    CameraTask,
    SiteJobConfig,
    SiteJobResult,
    SiteTask,
    failed_camera_record,
    local_run_dir,
    publish_parts,
    run_key,
    run_site_job,
    site_marker_key,
)
from planetcal.tasks.pipeline.sites import DEFAULT_MAX_GAP_M, group_sites
from planetcal.tasks.pipeline.store import ArtifactStore, StoreError, sha256_file

log = get_logger(__name__)


# -- which cameras are due -------------------------------------------------------------


@dataclass(frozen=True)
class DuePolicy:
    """When a camera is due. Ages in days, back-off in hours."""

    all_cameras: bool = False
    max_age_days: float = 90.0
    retry_after_hours: float = 24.0  # first retry of a failed/rejected camera
    max_retry_after_hours: float = 24.0 * 30  # back-off cap
    hash_local_frames: bool = True  # detect changed frames of local files by their sha256


@dataclass(frozen=True)
class CameraHistory:
    """What the catalog database knows of one camera (times UTC)."""

    camera_id: str
    last_status: str | None = None
    last_at: datetime | None = None
    last_accepted_at: datetime | None = None
    accepted_frame_sha256: str | None = None
    failures_since_accepted: int = 0


HISTORY_SQL = """
WITH acc AS (
    SELECT camera_id, max(created_at) AS last_accepted_at,
           arg_max(frame_sha256, created_at) AS accepted_sha
    FROM calibrations WHERE status = 'accepted' GROUP BY camera_id
), last AS (
    SELECT camera_id, arg_max(status, created_at) AS last_status, max(created_at) AS last_at
    FROM calibrations GROUP BY camera_id
), fails AS (
    SELECT c.camera_id, count(*) AS n
    FROM calibrations c LEFT JOIN acc a USING (camera_id)
    WHERE c.status <> 'accepted' AND (a.last_accepted_at IS NULL OR c.created_at > a.last_accepted_at)
    GROUP BY c.camera_id
)
SELECT l.camera_id, l.last_status, l.last_at, a.last_accepted_at, a.accepted_sha,
       coalesce(f.n, 0) AS failures
FROM last l LEFT JOIN acc a USING (camera_id) LEFT JOIN fails f USING (camera_id)
"""


def load_history(db: str | Path) -> dict[str, CameraHistory]:
    """Per camera, its last outcome and last accepted calibration (empty for a new db)."""
    from planetcal.catalog.db import query

    if not Path(db).exists():
        return {}
    out: dict[str, CameraHistory] = {}
    for r in query(db, HISTORY_SQL).to_pylist():
        out[r["camera_id"]] = CameraHistory(
            camera_id=r["camera_id"],
            last_status=r["last_status"],
            last_at=r["last_at"],
            last_accepted_at=r["last_accepted_at"],
            accepted_frame_sha256=r["accepted_sha"],
            failures_since_accepted=int(r["failures"] or 0),
        )
    return out


def due_reason(
    hist: CameraHistory | None,
    policy: DuePolicy,
    now: datetime,
    frame_sha256: str | None = None,
) -> str | None:
    """Why a camera is due now, or None when it is not."""
    if policy.all_cameras:
        return "all"
    if hist is None or hist.last_at is None:
        return "never calibrated"
    if hist.last_accepted_at is not None:
        if (
            frame_sha256
            and hist.accepted_frame_sha256
            and frame_sha256 != hist.accepted_frame_sha256
        ):
            return "frame changed"
        age = now - hist.last_accepted_at
        if age > timedelta(days=policy.max_age_days):
            return f"stale (accepted {age.days} days ago)"
    if hist.last_status in ("failed", "rejected"):
        n = max(hist.failures_since_accepted, 1)
        wait_h = min(policy.retry_after_hours * 2 ** (n - 1), policy.max_retry_after_hours)
        if now - hist.last_at >= timedelta(hours=wait_h):
            return f"retry ({hist.last_status} {n}x, waited {wait_h:g} h)"
    return None


def current_frame_sha256(catalog: CameraCatalog, row: CameraRow, policy: DuePolicy) -> str | None:
    """The frame's sha256: the catalog's ``frame_sha256``, else the local file's digest
    (URLs are not fetched here: the site job hashes what it downloads)."""
    if row.frame_sha256:
        return row.frame_sha256
    if not policy.hash_local_frames:
        return None
    uri = catalog.resolve(row.image_uri)
    if "://" in uri and not uri.startswith("file://"):
        return None
    path = Path(uri.removeprefix("file://"))
    try:
        return sha256_file(path) if path.is_file() else None
    except OSError:
        return None


def select_due(
    catalog: CameraCatalog,
    history: dict[str, CameraHistory],
    policy: DuePolicy,
    now: datetime | None = None,
) -> list[tuple[CameraRow, str]]:
    """The enabled cameras due now, each with the reason, in catalog order."""
    now = now or datetime.now(UTC)
    out: list[tuple[CameraRow, str]] = []
    for row in catalog.rows:
        if not row.enabled:
            continue
        sha = None
        hist = history.get(row.camera_id)
        if hist is not None and hist.accepted_frame_sha256 and not policy.all_cameras:
            sha = current_frame_sha256(catalog, row, policy)
        reason = due_reason(hist, policy, now, sha)
        if reason:
            out.append((row, reason))
    return out


def camera_task(catalog: CameraCatalog, row: CameraRow) -> CameraTask:
    """A catalog row as the site job needs it (relative URIs resolved)."""
    return CameraTask(
        camera_id=row.camera_id,
        lat=row.lat,
        lon=row.lon,
        image_uri=catalog.resolve(row.image_uri),
        radius_m=row.radius_m,
        heading_deg=row.heading_deg,
        providers=tuple(row.providers),
        imagery_uri=catalog.resolve(row.imagery_uri) if row.imagery_uri else None,
        frame_sha256=row.frame_sha256,
    )


def plan_sites(
    catalog: CameraCatalog, due: Sequence[tuple[CameraRow, str]], max_gap_m: float
) -> list[SiteTask]:
    """Group the due cameras into site tasks (G's grouping), largest site first so the
    long jobs start early."""
    rows = {r.camera_id: r for r, _ in due}
    sites = []
    for plan in group_sites([r for r, _ in due], max_gap_m=max_gap_m):
        cams = tuple(camera_task(catalog, rows[cid]) for cid in plan.camera_ids)
        sites.append(SiteTask(plan.site_id, plan.lat, plan.lon, plan.radius_m, cams))
    sites.sort(key=lambda s: (-len(s.cameras), s.site_id))
    return sites


# -- progress --------------------------------------------------------------------------


@dataclass
class RunProgress:
    """Where a run stands, for progress bars. Seconds since the flow started."""

    run_id: str
    sites_total: int
    cameras_total: int
    sites_done: int = 0
    counts: dict[str, int] = field(
        default_factory=lambda: {"accepted": 0, "rejected": 0, "failed": 0}
    )
    elapsed_s: float = 0.0
    last_site: str | None = None

    @property
    def cameras_done(self) -> int:
        return sum(self.counts.values())

    @property
    def eta_s(self) -> float | None:
        """Remaining seconds at the pace so far (None before the first site)."""
        if not self.cameras_done or self.elapsed_s <= 0:
            return None
        rate = self.cameras_done / self.elapsed_s
        return (self.cameras_total - self.cameras_done) / rate


PROGRESS_LISTENERS: list[Callable[[RunProgress], None]] = []
"""Callables told about every finished site (the CLI's progress bar registers here)."""


def _notify(p: RunProgress) -> None:
    for fn in list(PROGRESS_LISTENERS):
        try:
            fn(p)
        except Exception:  # a broken progress display must not stop the run
            log.exception("progress listener failed")


# -- task runner -----------------------------------------------------------------------


def make_task_runner(
    workers: int | None = None,
    threads: int = 1,
    address: str | None = None,
    cluster: str | None = None,
) -> DaskTaskRunner:
    """The Dask task runner: an existing scheduler at ``address`` (``tcp://host:8786``), a
    cluster spec from :mod:`infra.clusters` (a YAML file or a spec name), or a
    ``LocalCluster`` with ``workers`` processes of ``threads`` threads."""
    if address:
        return DaskTaskRunner(address=address)
    if cluster:
        from planetcal.infra.clusters import load_spec

        return load_spec(cluster).task_runner()
    n = workers if workers else max(1, (os.cpu_count() or 2) // max(threads, 1))
    return DaskTaskRunner(
        cluster_kwargs={
            "n_workers": n,
            "threads_per_worker": threads,
            "processes": True,
            "dashboard_address": ":0",
        }
    )


def default_task_runner() -> DaskTaskRunner:
    """The flow's task runner when none is given: from ``PLANETCAL_DASK_ADDRESS`` /
    ``PLANETCAL_DASK_CLUSTER`` / ``PLANETCAL_DASK_WORKERS`` / ``PLANETCAL_DASK_THREADS``
    (what ``planetcal serve`` and the Prefect deployment set), else a LocalCluster."""
    env = os.environ
    workers = env.get("PLANETCAL_DASK_WORKERS")
    return make_task_runner(
        workers=int(workers) if workers else None,
        threads=int(env.get("PLANETCAL_DASK_THREADS") or 1),
        address=env.get("PLANETCAL_DASK_ADDRESS") or None,
        cluster=env.get("PLANETCAL_DASK_CLUSTER") or None,
    )


# -- the flow --------------------------------------------------------------------------


@task(name="calibrate-site", cache_policy=NO_CACHE, task_run_name="site-{site.site_id}")
def calibrate_site(
    site: SiteTask, store_url: str, run_id: str, cfg: SiteJobConfig
) -> dict[str, Any]:
    """One site's chain on a worker (see :func:`tasks.site_job.run_site_job`)."""
    return run_site_job(site, store_url, run_id, cfg).to_dict()


def default_store(db: str | Path) -> Path:
    """The artifact store used when none is given: ``<db without suffix>.store/``."""
    p = Path(db).expanduser().resolve()
    return p.with_name(p.stem + ".store")


def new_run_id(now: datetime | None = None) -> str:
    now = now or datetime.now(UTC)
    return f"run-{now:%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex[:6]}"


def _pid_alive(state: dict[str, Any]) -> bool:
    if state.get("host") != socket.gethostname():
        return False  # cannot tell for another host; a stale run there is resumable
    try:
        os.kill(int(state.get("pid", -1)), 0)
    except (OSError, ValueError):
        return False
    return True


def find_resumable(store: ArtifactStore, db: str, catalog: str) -> str | None:
    """The newest unfinished run of this database and catalog whose flow is gone."""
    for rid in reversed(store.list("runs")):
        key = f"{run_key(rid)}/state.json"
        if not store.exists(key):
            continue
        try:
            st = store.read_json(key)
        except (StoreError, json.JSONDecodeError):
            continue
        if st.get("db") != db or st.get("catalog") != catalog:
            continue
        if st.get("status") == "ingested":
            return None  # the newest run of this pair finished
        if st.get("status") == "running" and not _pid_alive(st):
            return rid
    return None


def _job_config(
    reconstruction_preset: str | None,
    default_providers: Sequence[str] | None,
    offline: bool,
    reconstruct_timeout_s: float,
    localize_timeout_s: float,
) -> SiteJobConfig:
    cal = None
    if reconstruction_preset:
        try:
            from planetcal.tasks.pipeline.calibrate import CalibrateConfig
            from planetcal.tasks.sfm.reconstruct import PRESETS
        except ImportError as e:
            raise ValueError(f"reconstruction presets are not available: {e}") from e
        if reconstruction_preset not in PRESETS:
            raise ValueError(
                f"unknown reconstruction preset {reconstruction_preset!r} "
                f"(known: {', '.join(sorted(PRESETS))})"
            )
        cal = CalibrateConfig(reconstruction=PRESETS[reconstruction_preset])
    return SiteJobConfig(
        default_providers=tuple(default_providers or SiteJobConfig.default_providers),
        calibrate=cal,
        offline=offline,
        reconstruct_timeout_s=reconstruct_timeout_s,
        localize_timeout_s=localize_timeout_s,
    )


@contextlib.contextmanager
def _share_ephemeral_api() -> Iterator[None]:
    """Point task runs on Dask workers at this process's Prefect API.

    Without PREFECT_API_URL, Prefect runs an ephemeral API server in the flow's process;
    worker processes would each start their own (tens of seconds each, all writing one
    SQLite file). Task runs take their settings from the flow's settings context, so the
    ephemeral server's URL is put there for the time of the fan-out.
    """
    from prefect.settings import PREFECT_API_URL, temporary_settings

    if PREFECT_API_URL.value():
        yield
        return
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    if not server.running:
        yield
        return
    with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
        yield


class _RunLog:
    """Messages to the Prefect run logger and to the package logger (-> run.log)."""

    def __init__(self) -> None:
        try:
            self.prefect: Any = get_run_logger()
        except Exception:
            self.prefect = None

    def __call__(self, level: int, msg: str, *args: Any) -> None:
        log.log(level, msg, *args)
        if self.prefect is not None:
            self.prefect.log(level, msg, *args)


def _site_failed(
    store: ArtifactStore, run_id: str, site: SiteTask, reason: str, cfg: SiteJobConfig
) -> SiteJobResult:
    """Record every camera of a site that could not run as ``failed`` (from the flow)."""
    from planetcal.catalog.db import write_part

    run_dir = local_run_dir(store, run_id)
    recs = [
        failed_camera_record(c, run_id, site.site_id, reason, cfg.config_hash())
        for c in site.cameras
    ]
    part = write_part(run_dir, "calibrations", recs, site.site_id)
    publish_parts(store, run_id, run_dir, [part])
    res = SiteJobResult(
        site_id=site.site_id,
        run_id=run_id,
        cameras=[CameraOutcome(c.camera_id, "failed", reason) for c in site.cameras],
        site_status="failed",
        parts=[str(part)],
    )
    store.write_json(site_marker_key(run_id, site.site_id), res.to_dict())
    return res


def _ingest_dir(store: ArtifactStore, run_id: str) -> Path:
    """A local folder with the run's parts (a download for a remote store)."""
    p = store.local_path(run_key(run_id))
    if p is not None:
        return p
    dest = store.cache_dir / "ingest" / run_id
    base = store.path(f"{run_key(run_id)}/parts")
    for remote in store.fs.find(base):
        rel = str(remote)[len(base) :].lstrip("/")
        target = dest / "parts" / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        store.fs.get_file(remote, str(target))
    (dest / "parts").mkdir(parents=True, exist_ok=True)
    return dest


@flow(name="recalibrate", task_runner=default_task_runner(), log_prints=False)
def recalibrate(
    catalog: str,
    db: str,
    store: str | None = None,
    all_cameras: bool = False,
    max_age_days: float = 90.0,
    retry_after_hours: float = 24.0,
    max_gap_m: float = DEFAULT_MAX_GAP_M,
    site_retries: int = 1,
    retry_delay_s: float = 5.0,
    reconstruction_preset: str | None = None,
    default_providers: list[str] | None = None,
    offline: bool = False,
    reconstruct_timeout_s: float = 3600.0,
    localize_timeout_s: float = 600.0,
    resume: bool = True,
    run_id: str | None = None,
) -> dict[str, Any]:
    """Recalibrate the cameras of ``catalog`` that are due and ingest into ``db``.

    ``store``: artifact store folder or fsspec URL (default ``<db>.store/`` beside the
    database). Returns the run summary (also written to the run folder's summary.json).
    """
    t_start = time.perf_counter()
    say = _RunLog()
    db = str(Path(db).expanduser().resolve())
    cat_uri = catalog if "://" in catalog else str(Path(catalog).expanduser().resolve())
    art = ArtifactStore(store if store else default_store(db))
    cfg = _job_config(
        reconstruction_preset, default_providers, offline, reconstruct_timeout_s,
        localize_timeout_s,
    )  # fmt: skip
    policy = DuePolicy(
        all_cameras=all_cameras, max_age_days=max_age_days, retry_after_hours=retry_after_hours
    )

    cat = read_cameras(cat_uri)
    for err in cat.errors:
        say(logging.WARNING, "catalog: skipping %s", err)

    resumed = False
    rid = run_id or (find_resumable(art, db, cat_uri) if resume else None)
    if rid and art.exists(f"{run_key(rid)}/plan.json"):
        resumed = True
        plan = art.read_json(f"{run_key(rid)}/plan.json")
        state = art.read_json(f"{run_key(rid)}/state.json")
        started_at = state["started_at"]
        sites = [
            SiteTask(
                s["site_id"],
                s["lat"],
                s["lon"],
                s["radius_m"],
                tuple(
                    CameraTask(**{**c, "providers": tuple(c["providers"])}) for c in s["cameras"]
                ),
            )  # fmt: skip
            for s in plan["sites"]
        ]
        due_reasons = plan["due"]
        say(logging.INFO, "resuming run %s (%d sites)", rid, len(sites))
    else:
        from planetcal.catalog.db import import_cameras

        rid = rid or new_run_id()
        started_at = datetime.now(UTC).isoformat()
        import_cameras(db, cat)
        due = select_due(cat, load_history(db), policy)
        sites = plan_sites(cat, due, max_gap_m)
        due_reasons = {r.camera_id: why for r, why in due}
        art.write_json(
            f"{run_key(rid)}/plan.json",
            {"run_id": rid, "due": due_reasons, "sites": [asdict(s) for s in sites]},
        )
        if cat.errors:
            art.write_json(f"{run_key(rid)}/catalog_errors.json", [asdict(e) for e in cat.errors])
    run_dir = local_run_dir(art, rid)
    handler = logging.FileHandler(run_dir / "run.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    watched = [logging.getLogger("planetcal"), logging.getLogger("prefect.flow_runs")]
    for lg in watched:
        lg.addHandler(handler)
    if logging.getLogger("planetcal").level in (logging.NOTSET, logging.WARNING):
        logging.getLogger("planetcal").setLevel(logging.INFO)
    state = {
        "run_id": rid,
        "status": "running",
        "started_at": started_at,
        "db": db,
        "catalog": cat_uri,
        "store": art.url,
        "pid": os.getpid(),
        "host": socket.gethostname(),
    }
    art.write_json(f"{run_key(rid)}/state.json", state)
    cfg_json = {
        "policy": config_dict(policy),
        "job": config_dict(cfg),
        "max_gap_m": max_gap_m,
        "site_retries": site_retries,
    }
    run_row: dict[str, Any] = {
        "run_id": rid,
        "status": "running",
        "started_at": started_at,
        "catalog_uri": cat_uri,
        "run_dir": str(run_dir),
        "config_hash": config_hash(cfg),
        "software_version": __version__,
        "config_json": json.dumps(cfg_json, sort_keys=True, default=str),
    }
    art.write_json(f"{run_key(rid)}/run.json", run_row)
    n_cams = sum(len(s.cameras) for s in sites)
    say(
        logging.INFO,
        "run %s: %d cameras in catalog (%d bad rows), %d due, %d sites; store %s",
        rid, len(cat.rows), len(cat.errors), n_cams, len(sites), art.url,
    )  # fmt: skip

    progress = RunProgress(rid, len(sites), n_cams)
    results: list[SiteJobResult] = []

    def record(res: SiteJobResult) -> None:
        results.append(res)
        progress.sites_done += 1
        for k, v in res.counts().items():
            progress.counts[k] = progress.counts.get(k, 0) + v
        progress.elapsed_s = time.perf_counter() - t_start
        progress.last_site = res.site_id
        _notify(progress)

    _notify(progress)
    try:
        pending: list[SiteTask] = []
        for s in sites:
            if art.exists(site_marker_key(rid, s.site_id)):
                done = SiteJobResult.from_dict(art.read_json(site_marker_key(rid, s.site_id)))
                done.reused = True
                record(done)
            else:
                pending.append(s)
        submit = calibrate_site.with_options(
            retries=site_retries, retry_delay_seconds=retry_delay_s
        )
        futures = {}
        with _share_ephemeral_api():
            for s in pending:
                fut = submit.submit(s, art.url, rid, cfg)
                futures[fut] = s
            for fut in as_completed(list(futures)):
                s = futures[fut]
                try:
                    res = SiteJobResult.from_dict(fut.result())
                except Exception as e:  # retries exhausted, or the worker was lost for good
                    reason = f"site job failed: {type(e).__name__}: {e}"
                    say(logging.ERROR, "site %s: %s", s.site_id, reason)
                    res = _site_failed(art, rid, s, reason, cfg)
                record(res)

        counts = dict(progress.counts)
        run_row.update(
            status="finished" if not counts.get("failed") else "finished_with_failures",
            finished_at=datetime.now(UTC).isoformat(),
        )
        art.write_json(f"{run_key(rid)}/run.json", run_row)
        from planetcal.catalog.db import ingest_run

        ingest = ingest_run(db, _ingest_dir(art, rid), run_row)
        seconds = time.perf_counter() - t_start
        summary = {
            "run_id": rid,
            "resumed": resumed,
            "status": run_row["status"],
            "catalog": cat_uri,
            "db": db,
            "store": art.url,
            "run_dir": str(run_dir),
            "cameras_in_catalog": len(cat.rows),
            "bad_rows": len(cat.errors),
            "cameras_due": n_cams,
            "sites": len(sites),
            "sites_reused": sum(1 for r in results if r.reused),
            "site_models_built": sum(
                1 for r in results if r.site_model_key and not r.model_cached and not r.reused
            ),
            "site_models_cached": sum(1 for r in results if r.model_cached),
            # Cameras whose record came from the calibration cache (no localization ran).
            "calibrations_cached": sum(r.cameras_cached for r in results),
            "counts": counts,
            "due_reasons": _count_values(due_reasons),
            "failure_reasons": _top_reasons(results),
            "ingested_rows": dict(ingest.rows),
            "seconds": seconds,
            "cameras_per_hour": (n_cams / seconds * 3600.0) if n_cams and seconds > 0 else 0.0,
        }
        art.write_json(f"{run_key(rid)}/summary.json", summary)
        state["status"] = "ingested"
        art.write_json(f"{run_key(rid)}/state.json", state)
        say(
            logging.INFO,
            "run %s done in %.1f s: %s (%d sites, %d models built, %d cached)",
            rid, seconds, counts, len(sites), summary["site_models_built"],
            summary["site_models_cached"],
        )  # fmt: skip
        return summary
    finally:
        for lg in watched:
            lg.removeHandler(handler)
        handler.close()


def _count_values(d: dict[str, str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in d.values():
        key = v.split(" (")[0]
        out[key] = out.get(key, 0) + 1
    return out


def _top_reasons(results: Sequence[SiteJobResult], n: int = 10) -> dict[str, int]:
    """The commonest failure/rejection reasons (first clause), most frequent first."""
    out: dict[str, int] = {}
    for r in results:
        for c in r.cameras:
            if c.status != "accepted" and c.reason:
                key = c.reason.split(";")[0][:120]
                out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1])[:n])
