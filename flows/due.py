"""Which cameras of a catalog are due for (re)calibration, and the sites they make.

A camera is due when it was never calibrated; when its last accepted calibration is older
than ``max_age_days``; when its frame changed since that calibration (``frame_sha256``);
when a failure or rejection's retry time has come (the wait doubles per consecutive
failure, up to a cap); when its latest view check after that calibration says it moved
(``view changed``, :mod:`planetcal.tasks.watch`); or always, with ``all_cameras``. A view
check that found the current frame's view unchanged silences ``frame changed`` (a live
URL's bytes differ on every fetch). ``only`` keeps the reasons of the given kinds
(:data:`DUE_KINDS`). The due cameras are grouped into
sites (:func:`planetcal.tasks.pipeline.sites.group_sites`), largest first.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

from planetcal.catalog.cameras import CameraCatalog, CameraRow
from planetcal.tasks.config import file_sha256
from planetcal.tasks.pipeline.site_task import CameraTask, SiteTask
from planetcal.tasks.pipeline.sites import group_sites


@dataclass(frozen=True)
class DuePolicy:
    """When a camera is due. Ages in days, back-off in hours."""

    all_cameras: bool = False
    max_age_days: float = 90.0
    retry_after_hours: float = 24.0  # first retry of a failed/rejected camera
    max_retry_after_hours: float = 24.0 * 30  # back-off cap
    hash_local_frames: bool = True  # detect changed frames of local files by their sha256
    only: tuple[str, ...] = ()  # due kinds to keep (DUE_KINDS); empty: every reason


DUE_KINDS: dict[str, str] = {
    "never-calibrated": "never calibrated",
    "frame-changed": "frame changed",
    "view-changed": "view changed",
    "stale": "stale",
    "retry": "retry",
    "all": "all",
}
"""``run --due`` kinds and the reasons (their first words) each keeps."""


def due_kind(reason: str) -> str:
    """The :data:`DUE_KINDS` kind of a due reason."""
    return next((k for k, prefix in DUE_KINDS.items() if reason.startswith(prefix)), reason)


@dataclass(frozen=True)
class CameraHistory:
    """What the catalog database knows of one camera (times UTC)."""

    camera_id: str
    last_status: str | None = None
    last_at: datetime | None = None
    last_accepted_at: datetime | None = None
    accepted_frame_sha256: str | None = None
    failures_since_accepted: int = 0
    check_outcome: str | None = None  # the latest view check (planetcal watch)
    check_at: datetime | None = None
    check_reason: str = ""
    check_frame_sha256: str | None = None
    check_preset: bool = False  # the check found an earlier calibrated view (made current)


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


CHECKS_SQL = """
SELECT camera_id, outcome, checked_at, reason, frame_sha256, preset_run_id
FROM latest_view_checks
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
    for r in query(db, CHECKS_SQL).to_pylist():
        if r["camera_id"] in out:
            out[r["camera_id"]] = replace(
                out[r["camera_id"]], check_outcome=r["outcome"], check_at=r["checked_at"],
                check_reason=r["reason"] or "", check_frame_sha256=r["frame_sha256"],
                check_preset=r["preset_run_id"] is not None,
            )  # fmt: skip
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
        checked = hist.check_at is not None and hist.check_at > hist.last_accepted_at
        if checked and hist.check_outcome == "moved" and not hist.check_preset:
            return f"view changed ({hist.check_reason})" if hist.check_reason else "view changed"
        unchanged = checked and hist.check_outcome == "unchanged"
        if (
            frame_sha256
            and hist.accepted_frame_sha256
            and frame_sha256 != hist.accepted_frame_sha256
            and not (unchanged and hist.check_frame_sha256 == frame_sha256)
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
        return file_sha256(path) if path.is_file() else None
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
        if reason and (not policy.only or due_kind(reason) in policy.only):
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
    """Group the due cameras into site tasks, largest site first so that the long jobs
    start early."""
    rows = {r.camera_id: r for r, _ in due}
    sites = []
    for plan in group_sites([r for r, _ in due], max_gap_m=max_gap_m):
        cams = tuple(camera_task(catalog, rows[cid]) for cid in plan.camera_ids)
        sites.append(SiteTask(plan.site_id, plan.lat, plan.lon, plan.radius_m, cams))
    sites.sort(key=lambda s: (-len(s.cameras), s.site_id))
    return sites
