"""On-disk cache of provider metadata and pixels, by provider and image id.

Layout under the cache root (any local folder; one per deployment is fine, entries are
written atomically so parallel workers may share it)::

    ROOT/<provider>/records/<image id>.json     one ImageryRecord (to_dict)
    ROOT/<provider>/searches/<key>.json         {lat, lon, radius_m, image_ids, searched_at}
    ROOT/<provider>/pixels/<image id>.<ext>     the image as fetched

What is cached follows the provider's terms, declared on its class:
``cache_metadata`` and ``cache_pixels`` (both False when a class does not say: a
third-party provider must opt in). Google Street View declares neither: its terms forbid
caching imagery.

In offline mode (:class:`CachedProvider` with ``offline=True``) only the cache answers: a
search is answered from an earlier search whose circle covers the new one, a fetch from
cached pixels; anything else is a :class:`~planetcal.tasks.imagery.providers.base.ProviderError` that says
so.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks.config import content_hash
from planetcal.tasks.geo import haversine_m
from planetcal.tasks.imagery.providers.base import ImageryProvider, ImageryRecord, ProviderError
from planetcal.tasks.imagery.providers.local import safe_file_name
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def copy_into(src: Path, target: Path) -> Path:
    """Copy ``src`` to ``target`` atomically (skipped when an equal-sized file is there).

    A copy, not a hard link: a later stage that rewrites its input in place (``cv2.imwrite``
    truncates the file it opens) would otherwise change the cache or the source folder too.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists() and target.stat().st_size == src.stat().st_size:
        return target
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, target)
    return target


def cache_policy(provider: object) -> tuple[bool, bool]:
    """(metadata may be cached, pixels may be cached) as the provider's class declares."""
    return bool(getattr(provider, "cache_metadata", False)), bool(
        getattr(provider, "cache_pixels", False)
    )


class ImageryCache:
    """The files under one cache root. Methods take the provider's name."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).expanduser()

    def _dir(self, provider: str, kind: str) -> Path:
        if not provider or "/" in provider or provider.startswith("."):
            raise ValueError(f"bad provider name for the cache: {provider!r}")
        return self.root / provider / kind

    @staticmethod
    def search_key(lat: float, lon: float, radius_m: float) -> str:
        # Rounded to ~1 cm and 1 mm so float noise does not miss the cache.
        return content_hash(f"{lat:.7f}", f"{lon:.7f}", f"{radius_m:.3f}")[:24]

    # -- records and searches ------------------------------------------------------------

    def put_record(self, record: ImageryRecord) -> None:
        path = self._dir(record.provider, "records") / (
            safe_file_name(record.image_id, "") + ".json"
        )
        _atomic_write_bytes(path, json.dumps(record.to_dict(), sort_keys=True).encode())

    def get_record(self, provider: str, image_id: str) -> ImageryRecord | None:
        path = self._dir(provider, "records") / (safe_file_name(image_id, "") + ".json")
        if not path.is_file():
            return None
        try:
            return ImageryRecord.from_dict(json.loads(path.read_text()))
        except (ValueError, TypeError) as exc:
            log.warning("cache: ignoring unreadable record %s: %s", path, exc)
            return None

    def put_search(
        self, provider: str, lat: float, lon: float, radius_m: float, records: list[ImageryRecord]
    ) -> None:
        for r in records:
            self.put_record(r)
        entry = {
            "lat": lat,
            "lon": lon,
            "radius_m": radius_m,
            "image_ids": [r.image_id for r in records],
            "searched_at": datetime.now(UTC).isoformat(),
        }
        path = self._dir(provider, "searches") / (self.search_key(lat, lon, radius_m) + ".json")
        _atomic_write_bytes(path, json.dumps(entry, sort_keys=True).encode())

    def _records(self, provider: str, ids: list[str]) -> list[ImageryRecord] | None:
        out = []
        for i in ids:
            r = self.get_record(provider, i)
            if r is None:
                return None  # a partial entry is no answer
            out.append(r)
        return out

    def get_search(
        self, provider: str, lat: float, lon: float, radius_m: float
    ) -> list[ImageryRecord] | None:
        """Records within the circle, nearest first, if an earlier search covered it."""
        sdir = self._dir(provider, "searches")
        exact = sdir / (self.search_key(lat, lon, radius_m) + ".json")
        entries: list[dict[str, Any]] = []
        if exact.is_file():
            entries = [json.loads(exact.read_text())]
        elif sdir.is_dir():
            for p in sorted(sdir.glob("*.json")):
                try:
                    e = json.loads(p.read_text())
                except ValueError:
                    continue
                gap = float(haversine_m(lat, lon, e["lat"], e["lon"]))
                if gap + radius_m <= float(e["radius_m"]) + 1e-6:
                    entries = [e]
                    break
        if not entries:
            return None
        recs = self._records(provider, list(entries[0]["image_ids"]))
        if recs is None:
            return None
        if not recs:
            return []
        d = haversine_m(lat, lon, np.array([r.lat for r in recs]), np.array([r.lon for r in recs]))
        order = np.argsort(d, kind="stable")
        return [recs[i] for i in order if d[i] <= radius_m]

    # -- pixels ----------------------------------------------------------------------------

    def pixel_path(self, provider: str, image_id: str) -> Path | None:
        pdir = self._dir(provider, "pixels")
        stem = safe_file_name(image_id, "")
        if not pdir.is_dir():
            return None
        for p in pdir.glob(stem + ".*"):
            if p.name.startswith(stem + ".") and not p.name.endswith(".tmp"):
                return p
        return None

    def put_pixels(self, provider: str, image_id: str, src: Path) -> Path:
        target = self._dir(provider, "pixels") / (safe_file_name(image_id, "") + src.suffix)
        return copy_into(src, target)


def fetch_with_cache(
    provider: ImageryProvider,
    record: ImageryRecord,
    dest: Path,
    cache: ImageryCache | None,
    offline: bool = False,
) -> Path:
    """``provider.fetch`` through the cache: cached pixels are copied into ``dest``; new
    pixels are cached where the provider's terms allow it."""
    _, pixels_ok = cache_policy(provider)
    if cache is not None and pixels_ok:
        hit = cache.pixel_path(record.provider, record.image_id)
        if hit is not None:
            return copy_into(hit, Path(dest) / safe_file_name(record.image_id, hit.suffix))
    if offline:
        why = "has no cached pixels" if pixels_ok else "may not cache pixels (its terms)"
        raise ProviderError(
            f"{record.provider}: offline, and image {record.image_id} is not available: the "
            f"provider {why}; run once online (without --offline) to fill the cache"
        )
    path = provider.fetch(record, dest)
    if cache is not None and pixels_ok:
        cache.put_pixels(record.provider, record.image_id, path)
    return path


class CachedProvider:
    """Any provider behind the cache. ``offline=True`` answers from the cache only."""

    def __init__(
        self, inner: ImageryProvider, cache_dir: str | os.PathLike[str], offline: bool = False
    ) -> None:
        self.inner = inner
        self.name = inner.name  # type: ignore[misc]
        self.cache = ImageryCache(cache_dir)
        self.offline = offline
        self.cache_metadata, self.cache_pixels = cache_policy(inner)

    def __repr__(self) -> str:
        return f"CachedProvider({self.inner!r}, {str(self.cache.root)!r}, offline={self.offline})"

    def search(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        if self.cache_metadata:
            hit = self.cache.get_search(self.name, lat, lon, radius_m)
            if hit is not None:
                log.debug(
                    "%s: search at %.6f,%.6f r=%.0f m from the cache", self.name, lat, lon, radius_m
                )
                return hit
        if self.offline:
            why = (
                "no cached search covers it"
                if self.cache_metadata
                else "its terms forbid caching metadata"
            )
            raise ProviderError(
                f"{self.name}: offline, and the search at {lat:.6f},{lon:.6f} (radius {radius_m} m) "
                f"cannot be answered: {why}; run once online to fill the cache"
            )
        records = self.inner.search(lat, lon, radius_m)
        if self.cache_metadata:
            self.cache.put_search(self.name, lat, lon, radius_m, records)
        return records

    def fetch(self, record: ImageryRecord, dest: Path) -> Path:
        return fetch_with_cache(self.inner, record, dest, self.cache, self.offline)
