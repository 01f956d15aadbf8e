"""The ``recalibrate`` Prefect flow: catalog -> cameras due -> sites -> Dask -> DuckDB.

One run:

1. reads and validates the camera catalog (:func:`planetcal.catalog.cameras.read_cameras`;
   bad rows are logged, listed in the run folder and skipped) and upserts it into the
   ``cameras`` table;
2. picks the cameras due (:mod:`planetcal.flows.due`);
3. groups them into sites and submits one task per site
   (:func:`planetcal.tasks.pipeline.site_job.run_site_job`) to the task runner
   (:mod:`planetcal.flows.task_runner`: a ``LocalCluster`` by default, any scheduler
   address, or a cluster spec);
4. after every site finished (a site that still fails after its retries, or whose worker
   was lost for good, is recorded ``failed`` with the reason), ingests the run's Parquet
   parts in ONE transaction (:func:`planetcal.catalog.db.ingest_run`), which also writes
   the ``runs`` row with its counts.

The configuration: the flow's parameters are the run's own options, ``reconstruction_preset``
the base of the reconstruction config, and ``config`` the overrides of the calibration
sections (``localization``, ``gates``, ``reconstruction``, ``ground_plane``,
``selection``: :mod:`planetcal.tasks.config_file`) as JSON-able ``[key, value]`` pairs, so
that a deployment can hold them. The resolved configuration is written to the run
folder's ``config.toml`` (:mod:`planetcal.flows.runs` describes the folder).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed

from planetcal.catalog.cameras import read_cameras
from planetcal.catalog.run_state import run_lock
from planetcal.flows.due import DuePolicy, load_history, plan_sites, select_due
from planetcal.flows.reaper import RunInterrupted, ensure_reaper, stop_on_signals
from planetcal.flows.runs import (
    count_values,
    find_resumable,
    ingest_dir,
    new_run_id,
    reconcile_plan,
    site_failed,
    site_plan_key,
    sites_from_plan,
    top_reasons,
)
from planetcal.flows.task_runner import default_task_runner, share_ephemeral_api
from planetcal.flows.task_runner import make_task_runner as make_task_runner
from planetcal.tasks import __version__
from planetcal.tasks.config import config_dict, config_hash, content_hash
from planetcal.tasks.config_file import (
    CALIBRATION_SECTIONS,
    Overrides,
    RunOptions,
    calibrate_config,
    dumps_toml,
    resolve,
    resolved_header,
    section_doc,
)
from planetcal.tasks.log import file_handler, get_logger
from planetcal.tasks.pipeline.site_job import local_run_dir, run_site_job
from planetcal.tasks.pipeline.site_task import (
    SiteJobConfig,
    SiteJobResult,
    SiteTask,
    record_config_hash,
    resolve_config,
    run_key,
    site_marker_key,
)
from planetcal.tasks.pipeline.sites import DEFAULT_MAX_GAP_M
from planetcal.tasks.pipeline.store import ArtifactStore, default_store_url

log = get_logger(__name__)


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


# -- configuration ---------------------------------------------------------------------


def job_config(
    options: RunOptions,
    reconstruction_preset: str | None,
    overrides: Overrides,
) -> tuple[SiteJobConfig, dict[str, Any]]:
    """The site job's config and every resolved section (``run`` first) of a run.

    Raises :class:`~planetcal.tasks.config_file.ConfigError` (a ValueError) for an
    unknown preset, section or key, or a bad value."""
    sections = resolve(options, overrides.for_sections(CALIBRATION_SECTIONS),
                       reconstruction_preset)  # fmt: skip
    cfg = SiteJobConfig(
        default_providers=tuple(options.providers or SiteJobConfig.default_providers),
        calibrate=calibrate_config(sections, reconstruction_preset),
        offline=options.offline,
        reconstruct_timeout_s=options.reconstruct_timeout_s,
        localize_timeout_s=options.localize_timeout_s,
        site_timeout_s=options.site_timeout_s,
    )
    return cfg, sections


def _write_config(
    store: ArtifactStore, run_id: str, cfg: SiteJobConfig, sections: dict[str, Any]
) -> None:
    """``runs/<run_id>/config.toml``: every section as the run uses it, and the hashes
    that label its rows (the ``runs`` row's, and the calibration records')."""
    resolved = resolve_config(cfg)
    header = [
        *resolved_header(sections, resolved.calibrate),
        f"runs.config_hash: {config_hash(cfg)}; calibrations.config_hash: "
        f"{record_config_hash(resolved)}",
    ]
    text = dumps_toml(section_doc(sections), header)
    store.write_bytes(f"{run_key(run_id)}/config.toml", text.encode())


@task(name="calibrate-site", cache_policy=NO_CACHE, task_run_name="site-{site.site_id}")
def calibrate_site(
    site: SiteTask, store_url: str, run_id: str, cfg: SiteJobConfig
) -> dict[str, Any]:
    """One site's chain on a worker (see :func:`planetcal.tasks.pipeline.site_job.run_site_job`)."""
    return run_site_job(site, store_url, run_id, cfg).to_dict()


# -- the flow --------------------------------------------------------------------------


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
    site_timeout_s: float = 7200.0,
    resume: bool = True,
    run_id: str | None = None,
    config: list[list[Any]] | dict[str, Any] | None = None,
    due_only: list[str] | None = None,
) -> dict[str, Any]:
    """Recalibrate the cameras of ``catalog`` that are due and ingest into ``db``.

    ``store``: artifact store folder or fsspec URL (default: the store every command
    shares, ``$PLANETCAL_STORE`` or the user cache's ``planetcal/store``). ``config``:
    overrides of the calibration sections, ``[["localization.top_k", 20], ...]`` or a
    nested document ``{"localization": {"top_k": 20}}``. Returns the run summary (also
    written to the run folder's summary.json).
    """
    t_start = time.perf_counter()
    say = _RunLog()
    db = str(Path(db).expanduser().resolve())
    cat_uri = catalog if "://" in catalog else str(Path(catalog).expanduser().resolve())
    art = ArtifactStore(store if store else default_store_url())
    options = RunOptions(
        all_cameras=all_cameras, max_age_days=max_age_days, retry_after_hours=retry_after_hours,
        max_gap_m=max_gap_m, site_retries=site_retries, retry_delay_s=retry_delay_s,
        reconstruct_timeout_s=reconstruct_timeout_s, localize_timeout_s=localize_timeout_s,
        site_timeout_s=site_timeout_s, offline=offline, resume=resume,
        providers=tuple(default_providers or ()),
    )  # fmt: skip
    cfg, sections = job_config(options, reconstruction_preset, Overrides.from_doc(config))
    policy = DuePolicy(
        all_cameras=all_cameras,
        max_age_days=max_age_days,
        retry_after_hours=retry_after_hours,
        only=tuple(due_only or ()),
    )

    cat = read_cameras(cat_uri)
    for err in cat.errors:
        say(logging.WARNING, "catalog: skipping %s", err)

    ensure_reaper()
    found = run_id or (find_resumable(art, db, cat_uri) if resume else None)
    rid = found or new_run_id()
    with run_lock(db, rid), stop_on_signals():
        old_plan = None
        if found and art.exists(f"{run_key(rid)}/plan.json"):
            old_plan = art.read_json(f"{run_key(rid)}/plan.json")
        return _locked_run(art, rid, old_plan, cat, cat_uri, db, cfg, sections, options,
                           policy, t_start, say)  # fmt: skip


def _locked_run(
    art: ArtifactStore,
    rid: str,
    old_plan: dict[str, Any] | None,
    cat: Any,
    cat_uri: str,
    db: str,
    cfg: SiteJobConfig,
    sections: dict[str, Any],
    options: RunOptions,
    policy: DuePolicy,
    t_start: float,
    say: _RunLog,
) -> dict[str, Any]:
    """The run under its database's run lock: plan (made again from the current catalog
    when resuming, see :func:`planetcal.flows.runs.reconcile_plan`), sites, ingest."""
    from planetcal.catalog.db import import_cameras

    resumed = old_plan is not None
    site_keys: dict[str, str] = {}
    started_at = datetime.now(UTC).isoformat()
    if resumed and art.exists(f"{run_key(rid)}/state.json"):
        started_at = art.read_json(f"{run_key(rid)}/state.json").get("started_at", started_at)
    import_cameras(db, cat)
    if old_plan is not None and _ingested(db, rid):
        # Killed after its ingest committed: its rows are history now, and planning again
        # would drop them; finish the run as it was planned.
        sites, due_reasons = sites_from_plan(old_plan), old_plan["due"]
        site_keys = old_plan.get("site_keys") or {}
    else:
        due = select_due(cat, load_history(db), policy)
        sites = plan_sites(cat, due, options.max_gap_m)
        due_reasons = {r.camera_id: why for r, why in due}
    if old_plan is not None and not site_keys:
        site_keys, dropped = reconcile_plan(art, rid, old_plan, sites, cfg)
        say(logging.INFO, "resuming run %s (%d sites; %d redone: their rows or config "
            "changed)", rid, len(sites), len(dropped))  # fmt: skip
    elif old_plan is None:
        site_keys = {s.site_id: site_plan_key(s, cfg) for s in sites}
    art.write_json(
        f"{run_key(rid)}/plan.json",
        {
            "run_id": rid,
            "plan_key": content_hash(*(f"{k}={v}" for k, v in sorted(site_keys.items()))),
            "site_keys": site_keys,
            "due": due_reasons,
            "sites": [asdict(s) for s in sites],
        },
    )
    if cat.errors:
        art.write_json(f"{run_key(rid)}/catalog_errors.json", [asdict(e) for e in cat.errors])
    run_dir = local_run_dir(art, rid)
    handler = file_handler(run_dir / "run.log")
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
    _write_config(art, rid, cfg, sections)
    cfg_json = {
        "policy": config_dict(policy),
        "job": config_dict(cfg),
        "max_gap_m": options.max_gap_m,
        "site_retries": options.site_retries,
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
    try:
        try:
            results, counts = _run_sites(art, rid, sites, cfg, options, n_cams, t_start, say)
        except BaseException as exc:
            _mark_stopped(art, db, rid, state, run_row, exc, say)
            raise
        run_row.update(
            status="finished" if not counts.get("failed") else "finished_with_failures",
            finished_at=datetime.now(UTC).isoformat(),
        )
        art.write_json(f"{run_key(rid)}/run.json", run_row)
        from planetcal.catalog.db import ingest_run

        try:
            ingest = ingest_run(db, ingest_dir(art, rid), run_row)
        except BaseException as exc:
            _mark_stopped(art, db, rid, state, run_row, exc, say)
            raise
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
            "due_reasons": count_values(due_reasons),
            "failure_reasons": top_reasons(results),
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


def _ingested(db: str, rid: str) -> bool:
    """Whether the catalog holds an ingest of run ``rid``."""
    from planetcal.catalog.db import query
    from planetcal.catalog.parts import NAME_RE

    if not NAME_RE.fullmatch(rid):  # the id goes into the SQL text (query binds nothing)
        return False
    sql = f"SELECT count(*) AS n FROM runs WHERE run_id = '{rid}' AND parts_sha256 IS NOT NULL"
    return bool(query(db, sql).to_pylist()[0]["n"])


def _mark_stopped(
    art: ArtifactStore,
    db: str,
    rid: str,
    state: dict[str, Any],
    run_row: dict[str, Any],
    exc: BaseException,
    say: _RunLog,
) -> None:
    """Leave a run that stops before its ingest finished ``interrupted`` (resumable) in its
    folder and in the catalog's ``runs`` table, with the reason."""
    from planetcal.catalog.run_state import record_run_status

    why = str(exc) if isinstance(exc, RunInterrupted) else f"{type(exc).__name__}: {exc}"
    state.update(status="interrupted", reason=why)
    run_row.update(status="interrupted", finished_at=datetime.now(UTC).isoformat())
    try:
        art.write_json(f"{run_key(rid)}/state.json", state)
        art.write_json(f"{run_key(rid)}/run.json", run_row)
        record_run_status(db, run_row)
    except Exception as e:  # a full disk, say: the folder's "running" state still resumes
        log.warning("run %s: could not record it as interrupted: %s", rid, e)
    say(logging.WARNING, "run %s interrupted (%s); run the same command again to resume it",
        rid, why)  # fmt: skip


def _run_sites(
    art: ArtifactStore,
    rid: str,
    sites: Sequence[SiteTask],
    cfg: SiteJobConfig,
    options: RunOptions,
    n_cams: int,
    t_start: float,
    say: _RunLog,
) -> tuple[list[SiteJobResult], dict[str, int]]:
    """Every site's result (from its marker when it has one, else from a task on the
    runner) and the cameras' counts by status."""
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
    pending: list[SiteTask] = []
    for s in sites:
        if art.exists(site_marker_key(rid, s.site_id)):
            done = SiteJobResult.from_dict(art.read_json(site_marker_key(rid, s.site_id)))
            done.reused = True
            record(done)
        else:
            pending.append(s)
    submit = calibrate_site.with_options(
        retries=options.site_retries, retry_delay_seconds=options.retry_delay_s
    )
    futures = {}
    with share_ephemeral_api():
        for s in pending:
            fut = submit.submit(s, art.url, rid, cfg)
            futures[fut] = s
        try:
            for fut in as_completed(list(futures)):
                s = futures[fut]
                try:
                    res = SiteJobResult.from_dict(fut.result())
                except Exception as e:  # retries exhausted, or the worker was lost for good
                    reason = f"site job failed: {type(e).__name__}: {e}"
                    say(logging.ERROR, "site %s: %s", s.site_id, reason)
                    res = site_failed(art, rid, s, reason, cfg)
                record(res)
        except RunInterrupted:
            # Sites not started are dropped; running ones end with their workers (a
            # LocalCluster's close) and their children with them.
            for fut in futures:
                inner: Any = getattr(fut, "wrapped_future", None)  # the Dask future, on Dask
                with contextlib.suppress(Exception):
                    inner.cancel()
            raise
    return results, dict(progress.counts)
