"""Shared base of the network providers (Mapillary, Google, Bing, Panoramax).

A subclass sets its class attributes and writes ``_search_remote`` and ``_fetch_remote``;
this base adds credentials from the environment, the HTTP client, the on-disk cache
(``cache_dir``; ``offline=True`` answers from it alone), the radius filter and the
nearest-first order.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, ClassVar

import httpx
import numpy as np

from planetcal.tasks.geo import haversine_m
from planetcal.tasks.imagery.providers.base import ImageryRecord, ProviderAuthError, ProviderError
from planetcal.tasks.imagery.providers.cache import ImageryCache, _atomic_write_bytes, copy_into
from planetcal.tasks.imagery.providers.http import HttpClient, HttpConfig, credential_from_env
from planetcal.tasks.imagery.providers.local import safe_file_name
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

EARTH_M_PER_DEG = 111_195.0  # metres per degree of latitude on the mean sphere

BBox = tuple[float, float, float, float]  # (min_lon, min_lat, max_lon, max_lat), degrees


def records_from(
    items: Iterable[dict[str, Any]], to_record: Callable[[dict[str, Any]], ImageryRecord | None]
) -> list[ImageryRecord]:
    """A service's items as records; ``to_record`` returns None for an item it cannot read."""
    return [r for r in map(to_record, items) if r is not None]


def bbox_around(lat: float, lon: float, radius_m: float) -> BBox:
    """The lon/lat box holding the circle of ``radius_m`` metres around (lat, lon)."""
    dlat = radius_m / EARTH_M_PER_DEG
    dlon = radius_m / (EARTH_M_PER_DEG * max(math.cos(math.radians(lat)), 1e-6))
    return (lon - dlon, lat - dlat, lon + dlon, lat + dlat)


def split_bbox(b: BBox) -> list[BBox]:
    """The four quarters of a box (SW, SE, NW, NE)."""
    x0, y0, x1, y1 = b
    xm, ym = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return [(x0, y0, xm, ym), (xm, y0, x1, ym), (x0, ym, xm, y1), (xm, ym, x1, y1)]


def bbox_param(b: BBox) -> str:
    return ",".join(f"{v:.7f}" for v in b)


class RemoteProvider:
    """Base class; see the module docstring. Options:

    ``base_url``: the service root (tests point it at a local server; default the
    service's public URL, or the environment variable ``base_url_env``).
    ``cache_dir``: cache folder (metadata and, where the terms allow, pixels).
    ``offline``: answer only from ``cache_dir``.
    ``http``: :class:`~tasks.imagery.providers.http.HttpConfig` (timeouts, retries, rate).
    """

    name: ClassVar[str] = "remote"
    credential_env: ClassVar[tuple[str, ...]] = ()
    credentials_required: ClassVar[bool] = True
    opt_in: ClassVar[bool] = False
    opt_in_env: ClassVar[str | None] = None
    cache_metadata: ClassVar[bool] = True
    cache_pixels: ClassVar[bool] = True
    default_base_url: ClassVar[str] = ""
    base_url_env: ClassVar[str | None] = None
    licence: ClassVar[str | None] = None
    terms: ClassVar[str] = ""

    def __init__(
        self,
        *,
        base_url: str | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        offline: bool = False,
        http: HttpConfig | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.token, self.token_env = credential_from_env(self.credential_env)
        self.offline = bool(offline)
        self.cache = ImageryCache(cache_dir) if cache_dir else None
        if self.offline and self.cache is None:
            raise ProviderError(f"{self.name}: offline mode needs a cache folder (cache_dir)")
        if self.credentials_required and not self.token and not self.offline:
            raise ProviderAuthError(
                f"{self.name}: no credentials; set the environment variable "
                f"{' or '.join(self.credential_env)} (credentials are read from the "
                "environment only)"
            )
        from planetcal.tasks.settings import env_value

        env_url = (env_value(self.base_url_env) or "") if self.base_url_env else ""
        self.base_url = (base_url or env_url or self.default_base_url).rstrip("/")
        self.http_config = http or HttpConfig()
        self._transport = transport
        self._http: HttpClient | None = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(base_url={self.base_url!r}, offline={self.offline})"

    @property
    def http(self) -> HttpClient:
        if self._http is None:
            self._http = HttpClient(
                self.name,
                self.http_config,
                headers=self._auth_headers(),
                credential_env=self.credential_env,
                transport=self._transport,
            )
        return self._http

    def __getstate__(self) -> dict[str, Any]:
        # Providers travel to Dask workers by pickle; the HTTP client (sockets) does not.
        state = dict(self.__dict__)
        state["_http"] = None
        state["_transport"] = None
        return state

    def close(self) -> None:
        if self._http is not None:
            self._http.close()
            self._http = None

    def _auth_headers(self) -> dict[str, str]:
        return {}

    # -- to write in subclasses ------------------------------------------------------------

    def _search_remote(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        raise NotImplementedError

    def _fetch_remote(self, record: ImageryRecord, dest: Path) -> Path:
        raise NotImplementedError

    # -- ImageryProvider --------------------------------------------------------------------

    def search(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        """Images within ``radius_m`` metres of (lat, lon), nearest first."""
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or not radius_m > 0:
            raise ProviderError(
                f"{self.name}: bad search: lat={lat}, lon={lon}, radius_m={radius_m} (need a "
                "WGS84 position and a positive radius in metres)"
            )
        if self.cache is not None and self.cache_metadata:
            hit = self.cache.get_search(self.name, lat, lon, radius_m)
            if hit is not None:
                return hit
        if self.offline:
            why = (
                "no cached search covers it"
                if self.cache_metadata
                else "its terms do not allow caching metadata"
            )
            raise ProviderError(
                f"{self.name}: offline, and the search at {lat:.6f},{lon:.6f} (radius "
                f"{radius_m} m) cannot be answered: {why}; run once without --offline"
            )
        found = self._search_remote(lat, lon, radius_m)
        unique: dict[str, ImageryRecord] = {}
        for r in found:
            unique.setdefault(r.image_id, r)
        recs = list(unique.values())
        if recs:
            d = haversine_m(
                lat, lon, np.array([r.lat for r in recs]), np.array([r.lon for r in recs])
            )
            order = np.argsort(d, kind="stable")
            recs = [recs[i] for i in order if d[i] <= radius_m]
        log.info(
            "%s: %d images within %.0f m of %.6f,%.6f", self.name, len(recs), radius_m, lat, lon
        )
        if self.cache is not None and self.cache_metadata:
            self.cache.put_search(self.name, lat, lon, radius_m, recs)
        return recs

    def fetch(self, record: ImageryRecord, dest: Path) -> Path:
        """Write the image's pixels under folder ``dest``; return the file's path."""
        if record.provider != self.name:
            raise ProviderError(
                f"{self.name}: cannot fetch a record of provider {record.provider!r}"
            )
        dest = Path(dest)
        if self.cache is not None and self.cache_pixels:
            hit = self.cache.pixel_path(self.name, record.image_id)
            if hit is not None:
                return copy_into(hit, dest / safe_file_name(record.image_id, hit.suffix))
        if self.offline:
            why = "no cached pixels" if self.cache_pixels else "its terms forbid caching pixels"
            raise ProviderError(
                f"{self.name}: offline, and image {record.image_id} cannot be fetched: {why}"
            )
        path = self._fetch_remote(record, dest)
        if self.cache is not None and self.cache_pixels:
            self.cache.put_pixels(self.name, record.image_id, path)
        return path

    # -- helpers for subclasses ----------------------------------------------------------------

    @staticmethod
    def write_image(dest: Path, image_id: str, data: bytes, suffix: str = ".jpg") -> Path:
        path = Path(dest) / safe_file_name(image_id, suffix)
        _atomic_write_bytes(path, data)
        return path

    def what(self, record_or_id: ImageryRecord | str, part: str = "image") -> str:
        image_id = (
            record_or_id.image_id if isinstance(record_or_id, ImageryRecord) else record_or_id
        )
        return f"{part} {image_id}"


def as_float(v: Any) -> float | None:
    """A finite float or None."""
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None
