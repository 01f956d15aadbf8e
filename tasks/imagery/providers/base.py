"""The provider interface every imagery adapter implements (DESIGN.md, "Imagery provider")."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

CameraType = Literal["spherical", "perspective", "cubemap"]


class ProviderError(RuntimeError):
    """A provider could not answer; the message names the provider and what to do."""


class ProviderAuthError(ProviderError):
    """Missing or rejected credentials."""


class ProviderUnavailable(ProviderError):
    """The service failed (5xx, time-outs, rate limits) after all retries."""


@dataclass(frozen=True)
class ImageryRecord:
    """One street-level image as a provider describes it.

    Angles in degrees (heading: compass azimuth of a panorama's centre column or a
    photo's optical axis; pitch up +; roll as in :mod:`planetcal.tasks.geo`), positions WGS84,
    intrinsics in pixels of the full-size image when known.
    """

    provider: str
    image_id: str
    lat: float
    lon: float
    alt: float | None = None
    captured_at: datetime | None = None
    camera_type: CameraType = "spherical"
    heading_deg: float | None = None
    pitch_deg: float | None = None
    roll_deg: float | None = None
    width: int | None = None
    height: int | None = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    sequence_id: str | None = None
    licence: str | None = None
    attribution: str | None = None
    uri: str | None = None
    extra: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["captured_at"] = self.captured_at.isoformat() if self.captured_at else None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ImageryRecord:
        d = dict(d)
        if d.get("captured_at"):
            d["captured_at"] = datetime.fromisoformat(d["captured_at"])
        return cls(**d)


@runtime_checkable
class ImageryProvider(Protocol):
    """What ``planetcal`` calls. ``name`` is the entry-point name.

    Optional class attributes planetcal reads when present (see ``docs/providers.md``):
    ``credential_env`` (environment variables holding credentials), ``credentials_required``,
    ``opt_in`` and ``opt_in_env`` (providers that must be enabled explicitly),
    ``cache_metadata`` and ``cache_pixels`` (what the service's terms allow to be cached;
    False when absent) and ``terms`` (a one-line summary for people).
    """

    name: ClassVar[str]

    def search(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        """Images within ``radius_m`` metres of (lat, lon), nearest first."""
        ...

    def fetch(self, record: ImageryRecord, dest: Path) -> Path:
        """Write the image's pixels under folder ``dest``; return the file's path."""
        ...
