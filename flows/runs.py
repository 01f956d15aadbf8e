"""A run's folder in the artifact store: its id, resumption, failed sites, the ingest.

The run folder ``STORE/runs/<run_id>/`` holds ``run.json`` (the ``runs`` row),
``state.json`` (the flow's bookkeeping: running or ingested, and which process runs it),
``plan.json`` (the sites and why each camera was due), ``config.toml`` (the resolved
configuration), ``parts/``, per-site markers ``sites/<site_id>.json``, ``logs/``,
``run.log`` and ``summary.json``. A run whose flow process was killed, or that was stopped by SIGTERM / SIGINT
(``interrupted``), is found again by :func:`find_resumable` and keeps its run id. The plan
is made again from the current catalog and configuration; a site's marker is reused only
when the site's key (:func:`site_plan_key`: its cameras' rows and the config hash) is the
one it was made with, so a camera row fixed in between is redone (:func:`reconcile_plan`).
"""

from __future__ import annotations

import json
import os
import socket
import uuid
from collections.abc import Sequence
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from planetcal.tasks.config import config_hash, content_hash
from planetcal.tasks.pipeline.site_job import local_run_dir, publish_parts
from planetcal.tasks.pipeline.site_task import (
    CameraOutcome,
    CameraTask,
    SiteJobConfig,
    SiteJobResult,
    SiteTask,
    failed_camera_record,
    run_key,
    site_marker_key,
)
from planetcal.tasks.pipeline.store import ArtifactStore, StoreError


def new_run_id(now: datetime | None = None) -> str:
    """``run-<UTC time>-<6 hex>``: sorts by start time, unique across hosts."""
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
        if st.get("status") == "interrupted":
            return rid
        if st.get("status") == "running" and not _pid_alive(st):
            return rid
    return None


def site_plan_key(site: SiteTask, cfg: SiteJobConfig) -> str:
    """The key of one site of a plan: its cameras' rows as the site job gets them (frame
    URI, position, providers, imagery folder ...) and the hash of the job's config."""
    doc = json.dumps(asdict(site), sort_keys=True, default=str)
    return content_hash(doc, config_hash(cfg), length=24)


def reconcile_plan(
    store: ArtifactStore,
    run_id: str,
    old_plan: dict[str, Any],
    sites: Sequence[SiteTask],
    cfg: SiteJobConfig,
) -> tuple[dict[str, str], list[str]]:
    """Make a resumed run's folder agree with its new plan ``sites``: the marker and parts
    of every site whose key changed (or that left the plan) are removed, so that only sites
    made of the same rows and config are reused. Returns (the new site keys, the ids of
    the sites dropped)."""
    from planetcal.catalog.parts import PART_TABLES, manifest_entry_path, remove_part

    old_keys: dict[str, str] = old_plan.get("site_keys") or {}
    new_keys = {s.site_id: site_plan_key(s, cfg) for s in sites}
    old_ids = {s["site_id"] for s in old_plan.get("sites", [])}
    run_dir = local_run_dir(store, run_id)
    dropped: list[str] = []
    for sid in sorted(old_ids | set(new_keys)):
        if sid in new_keys and old_keys.get(sid) == new_keys[sid]:
            continue
        marker = site_marker_key(run_id, sid)
        had = store.exists(marker)
        if had:
            store.delete(marker)
        for table in PART_TABLES:
            remove_part(run_dir, table, sid)
            if not store.is_local:
                rel = manifest_entry_path(run_dir, table, sid).relative_to(run_dir)
                for key in (f"{run_key(run_id)}/parts/{table}/{sid}.parquet",
                            f"{run_key(run_id)}/{rel.as_posix()}"):  # fmt: skip
                    if store.exists(key):
                        store.delete(key)
        if had:
            dropped.append(sid)
    return new_keys, dropped


def sites_from_plan(plan: dict[str, Any]) -> list[SiteTask]:
    """The site tasks of a run's ``plan.json``."""
    return [
        SiteTask(
            s["site_id"],
            s["lat"],
            s["lon"],
            s["radius_m"],
            tuple(CameraTask(**{**c, "providers": tuple(c["providers"])}) for c in s["cameras"]),
        )
        for s in plan["sites"]
    ]


def site_failed(
    store: ArtifactStore, run_id: str, site: SiteTask, reason: str, cfg: SiteJobConfig
) -> SiteJobResult:
    """Record every camera of a site that could not run as ``failed`` (from the flow)."""
    from planetcal.catalog.parts import write_part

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


def ingest_dir(store: ArtifactStore, run_id: str) -> Path:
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


def count_values(d: dict[str, str]) -> dict[str, int]:
    """How many cameras were due for each reason (its first clause)."""
    out: dict[str, int] = {}
    for v in d.values():
        key = v.split(" (")[0]
        out[key] = out.get(key, 0) + 1
    return out


def top_reasons(results: Sequence[SiteJobResult], n: int = 10) -> dict[str, int]:
    """The commonest failure/rejection reasons (first clause), most frequent first."""
    out: dict[str, int] = {}
    for r in results:
        for c in r.cameras:
            if c.status != "accepted" and c.reason:
                key = c.reason.split(";")[0][:120]
                out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1])[:n])
