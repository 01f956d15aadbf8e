"""What a site job takes, how it is configured and what it gives back.

A :class:`SiteTask` (the site's cameras as small records) and a frozen
:class:`SiteJobConfig` go to a worker; a JSON-able :class:`SiteJobResult` comes back. The
store keys of a run's folder, its per-site markers and the cached site models are defined
here, so that the flow, the site job and its child processes agree on them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

from planetcal.tasks import __version__
from planetcal.tasks.config import config_hash, content_hash
from planetcal.tasks.imagery.frames import FrameConfig
from planetcal.tasks.record import CalibrationRecord

SITE_MODEL_DIR = "site"  # the site model's folder inside a cached site-model entry of the store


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
    """How one site runs. ``calibrate`` is the :class:`~planetcal.tasks.pipeline.calibrate.CalibrateConfig`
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
    # The whole site's wall-clock limit, its child processes included: a reconstruction
    # plus a few cameras at their own limits, so that only a site that hangs reaches it.
    site_timeout_s: float = 7200.0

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


@dataclass(frozen=True)
class SiteDeadline:
    """When a site's wall-clock limit ends: ``ends_at`` on ``time.monotonic()``'s clock,
    ``limit_s`` the limit it was made of (seconds)."""

    limit_s: float
    ends_at: float

    @classmethod
    def start(cls, limit_s: float) -> SiteDeadline:
        return cls(limit_s, time.monotonic() + limit_s)

    def remaining_s(self) -> float:
        return self.ends_at - time.monotonic()

    def passed(self) -> bool:
        return self.remaining_s() <= 0

    def reason(self) -> str:
        """The failed cameras' reason: what ran out and which setting raises it."""
        return (
            f"site deadline: the site ran past its wall-clock limit of {self.limit_s:g} s "
            "(raise run.site_timeout_s for larger sites)"
        )


def now_iso() -> str:
    return datetime.now(UTC).isoformat()


def run_key(run_id: str) -> str:
    return f"runs/{run_id}"


# A run folder's sub-folder of localization inliers, one ``<camera_id>.npz`` each
# (:class:`~planetcal.tasks.localization.result.InlierSet`).
INLIERS_DIR = "inliers"


def inliers_key(run_id: str, camera_id: str) -> str:
    """Store key of a camera's localization inliers in a run."""
    return f"{run_key(run_id)}/{INLIERS_DIR}/{camera_id}.npz"


def site_marker_key(run_id: str, site_id: str) -> str:
    return f"runs/{run_id}/sites/{site_id}.json"


def site_model_key(imagery_ids: Sequence[str], recon_cfg: Any) -> str:
    """The store key of the site model built from exactly these images with ``recon_cfg``:
    ``sites/<hash of the sorted ids and the config hash>``."""
    return "sites/" + content_hash(*sorted(imagery_ids), config_hash(recon_cfg), length=24)


def resolve_config(cfg: SiteJobConfig) -> SiteJobConfig:
    """``cfg`` with the calibration config (and in it the reconstruction config) filled in
    with their defaults where they are None."""
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig

    cal = cfg.calibrate if cfg.calibrate is not None else CalibrateConfig()
    if cal.reconstruction is None:
        from planetcal.tasks.sfm.config import ReconstructionConfig

        cal = replace(cal, reconstruction=ReconstructionConfig())
    return replace(cfg, calibrate=cal)


def record_config_hash(cfg: SiteJobConfig) -> str:
    """The config hash written into records: the calibration config's, when resolved."""
    return config_hash(cfg.calibrate) if cfg.calibrate is not None else cfg.config_hash()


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
