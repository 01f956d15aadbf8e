"""``gsv``: Google Street View through the Map Tiles API. OPT-IN ONLY.

Google's terms for the Map Tiles API forbid caching Street View imagery (beyond what the
terms allow for panorama ids) and using it for image analysis without Google's written
permission. This adapter therefore

* refuses to start unless ``PLANETCAL_GSV_ACCEPT_TERMS=1`` is set by the user who has
  checked that their use is permitted (it is never a default provider);
* never caches pixels or metadata on disk (``cache_metadata = cache_pixels = False``);
  pixels are written only to the caller's work folder.

Protocol (https://developers.google.com/maps/documentation/tile/streetview and
https://developers.google.com/maps/documentation/streetview/metadata):

1. ``GET {static}/maps/api/streetview/metadata?location=lat,lng&radius=R&source=outdoor&key=K``
   (free, no quota): ``status`` ``OK`` goes on; ``ZERO_RESULTS``/``NOT_FOUND`` mean no
   imagery (an empty search); ``OVER_QUERY_LIMIT`` -> ProviderUnavailable;
   ``REQUEST_DENIED`` -> ProviderAuthError; ``INVALID_REQUEST`` -> ProviderError.
2. ``POST {tiles}/v1/createSession?key=K`` with ``{"mapType": "streetview", "language",
   "region"}`` -> ``{"session", "expiry", ...}`` (reused until it expires).
3. ``POST {tiles}/v1/streetview/panoIds?session=S&key=K`` with ``{"locations": [{"lat",
   "lng"}...], "radius": r}`` (at most 100 locations) -> ``{"panoIds": [id or ""]}``: a grid
   of points over the search circle finds the panoramas around it.
4. ``GET {tiles}/v1/streetview/metadata?session=S&key=K&panoId=P`` -> ``lat``, ``lng``,
   ``originalElevationAboveEgm96``, ``heading`` (of the centre column), ``tilt`` (90 =
   level), ``roll``, ``imageWidth``, ``imageHeight``, ``tileWidth``, ``tileHeight``,
   ``date`` (YYYY-MM), ``copyright``.
5. ``GET {tiles}/v1/streetview/tiles/{z}/{x}/{y}?session=S&key=K&panoId=P`` -> JPEG tiles
   stitched into an equirectangular image at zoom ``z``; the full image at the top zoom
   ``zmax = ceil(log2(imageWidth / tileWidth))`` shrinks by 2 per level below.

With ``level=True`` (default) the stitched panorama is resampled to remove tilt and roll
(record pitch/roll 0); otherwise pitch = tilt - 90 and roll are reported as published.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

from planetcal.tasks.imagery.providers.base import (
    ImageryRecord,
    ProviderAuthError,
    ProviderError,
    ProviderUnavailable,
)
from planetcal.tasks.imagery.providers.pano_math import (
    decode_jpeg,
    encode_jpeg,
    level_equirect,
    stitch_tiles,
)
from planetcal.tasks.imagery.providers.remote import EARTH_M_PER_DEG, RemoteProvider, as_float
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

OPT_IN_ENV = "PLANETCAL_GSV_ACCEPT_TERMS"
TERMS = (
    "Google Maps Platform terms: no caching of Street View imagery, no image analysis "
    "without Google's written permission; opt in with PLANETCAL_GSV_ACCEPT_TERMS=1 only if "
    "your use is permitted"
)


class GoogleStreetViewProvider(RemoteProvider):
    """Google Street View (Map Tiles API). Key: ``GOOGLE_MAPS_API_KEY``; opt-in:
    ``PLANETCAL_GSV_ACCEPT_TERMS=1``."""

    name: ClassVar[str] = "gsv"
    credential_env: ClassVar[tuple[str, ...]] = ("GOOGLE_MAPS_API_KEY",)
    opt_in: ClassVar[bool] = True
    opt_in_env: ClassVar[str | None] = OPT_IN_ENV
    cache_metadata: ClassVar[bool] = False
    cache_pixels: ClassVar[bool] = False
    default_base_url: ClassVar[str] = "https://tile.googleapis.com"
    base_url_env: ClassVar[str | None] = "GOOGLE_MAP_TILES_URL"
    terms: ClassVar[str] = TERMS

    def __init__(
        self,
        *,
        zoom: int = 4,
        level: bool = True,
        static_base_url: str | None = None,
        language: str = "en-US",
        region: str = "US",
        grid_step_m: float | None = None,
        **kwargs: Any,
    ) -> None:
        from planetcal.tasks.settings import env_value

        if env_value(OPT_IN_ENV) != "1":
            raise ProviderError(
                f"gsv is opt-in: {TERMS}. Set {OPT_IN_ENV}=1 to enable it, or use an open "
                "provider (mapillary, panoramax)"
            )
        if kwargs.get("offline"):
            raise ProviderError("gsv cannot run offline: its terms forbid caching imagery")
        kwargs.pop("cache_dir", None)  # nothing of Google's is written to the cache
        super().__init__(**kwargs)
        self.zoom = zoom
        self.level = level
        self.static_base_url = (
            static_base_url
            or env_value("GOOGLE_STREETVIEW_STATIC_URL")
            or "https://maps.googleapis.com"
        ).rstrip("/")
        self.language = language
        self.region = region
        self.grid_step_m = grid_step_m
        self._session: str | None = None
        self._session_expiry: datetime | None = None

    # -- protocol steps ------------------------------------------------------------------------

    def static_metadata(self, lat: float, lon: float, radius_m: float) -> dict[str, Any]:
        """Street View Static metadata at a point; raises the mapped error for bad statuses."""
        data = self.http.get_json(
            f"{self.static_base_url}/maps/api/streetview/metadata",
            what="Street View Static metadata",
            params={
                "location": f"{lat:.7f},{lon:.7f}",
                "radius": int(math.ceil(radius_m)),
                "source": "outdoor",
                "key": self.token,
            },
        )
        status = str(data.get("status", "")) if isinstance(data, dict) else ""
        if status in ("OK", "ZERO_RESULTS", "NOT_FOUND"):
            return data
        detail = data.get("error_message", "") if isinstance(data, dict) else ""
        if status == "OVER_QUERY_LIMIT":
            raise ProviderUnavailable(
                f"gsv: OVER_QUERY_LIMIT: the key's quota is used up {detail}".strip()
            )
        if status == "REQUEST_DENIED":
            raise ProviderAuthError(
                f"gsv: REQUEST_DENIED: check GOOGLE_MAPS_API_KEY and that the Street View Static "
                f"and Map Tiles APIs are enabled for it {detail}".strip()
            )
        if status == "INVALID_REQUEST":
            raise ProviderError(
                f"gsv: INVALID_REQUEST for {lat},{lon} r={radius_m} {detail}".strip()
            )
        raise ProviderUnavailable(
            f"gsv: Street View metadata status {status or 'missing'} {detail}".strip()
        )

    def session(self) -> str:
        now = datetime.now(UTC)
        if self._session and (self._session_expiry is None or self._session_expiry > now):
            return self._session
        data = self.http.get_json(
            f"{self.base_url}/v1/createSession",
            what="createSession",
            method="POST",
            params={"key": self.token},
            json={"mapType": "streetview", "language": self.language, "region": self.region},
        )
        if not isinstance(data, dict) or not data.get("session"):
            raise ProviderError(f"gsv: createSession returned no session ({str(data)[:200]})")
        self._session = str(data["session"])
        self._session_expiry = None
        exp = data.get("expiry")
        if exp is not None:
            try:
                self._session_expiry = datetime.fromtimestamp(int(exp), tz=UTC)
            except (TypeError, ValueError):
                self._session_expiry = None
        return self._session

    def _grid(
        self, lat: float, lon: float, radius_m: float
    ) -> tuple[list[dict[str, float]], float]:
        step = self.grid_step_m or max(10.0, radius_m / 2.0)
        n = int(math.ceil(radius_m / step))
        pts = []
        for i in range(-n, n + 1):
            for j in range(-n, n + 1):
                e, nn = i * step, j * step
                if math.hypot(e, nn) <= radius_m + step * 0.5:
                    pts.append(
                        {
                            "lat": lat + nn / EARTH_M_PER_DEG,
                            "lng": lon
                            + e / (EARTH_M_PER_DEG * max(math.cos(math.radians(lat)), 1e-6)),
                        }
                    )
        return pts[:100], step

    def pano_ids(self, lat: float, lon: float, radius_m: float) -> list[str]:
        locations, step = self._grid(lat, lon, radius_m)
        data = self.http.get_json(
            f"{self.base_url}/v1/streetview/panoIds",
            what="panoIds",
            method="POST",
            params={"session": self.session(), "key": self.token},
            json={"locations": locations, "radius": int(math.ceil(step))},
        )
        ids = data.get("panoIds") if isinstance(data, dict) else None
        if not isinstance(ids, list):
            raise ProviderError(f"gsv: panoIds returned no list ({str(data)[:200]})")
        return list(dict.fromkeys(str(i) for i in ids if i))

    def pano_metadata(self, pano_id: str) -> dict[str, Any]:
        data = self.http.get_json(
            f"{self.base_url}/v1/streetview/metadata",
            what=f"metadata of panorama {pano_id}",
            params={"session": self.session(), "key": self.token, "panoId": pano_id},
        )
        if not isinstance(data, dict):
            raise ProviderError(f"gsv: metadata of {pano_id} is not an object")
        return data

    def zoom_size(self, meta: dict[str, Any], zoom: int) -> tuple[int, int, int, int, int]:
        """(width, height, tile_w, tile_h, zoom used) of the panorama at ``zoom``."""
        w, h = int(meta["imageWidth"]), int(meta["imageHeight"])
        tw, th = int(meta.get("tileWidth", 512)), int(meta.get("tileHeight", 512))
        zmax = max(0, math.ceil(math.log2(max(w / tw, 1.0))))
        z = min(max(zoom, 0), zmax)
        scale = 2 ** (zmax - z)
        return math.ceil(w / scale), math.ceil(h / scale), tw, th, z

    # -- search and fetch --------------------------------------------------------------------------

    def _search_remote(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        status = self.static_metadata(lat, lon, radius_m).get("status")
        if status in ("ZERO_RESULTS", "NOT_FOUND"):
            return []
        out = []
        for pid in self.pano_ids(lat, lon, radius_m):
            meta = self.pano_metadata(pid)
            rec = self._record(pid, meta)
            if rec is not None:
                out.append(rec)
        return out

    def _record(self, pano_id: str, meta: dict[str, Any]) -> ImageryRecord | None:
        lat, lon = as_float(meta.get("lat")), as_float(meta.get("lng"))
        if lat is None or lon is None or not meta.get("imageWidth") or not meta.get("imageHeight"):
            log.debug("gsv: skipping panorama %s without position or size", pano_id)
            return None
        w, h, _, _, z = self.zoom_size(meta, self.zoom)
        tilt = as_float(meta.get("tilt"))
        roll = as_float(meta.get("roll"))
        pitch = (tilt - 90.0) if tilt is not None else 0.0
        captured = None
        date = str(meta.get("date") or "")
        for fmt in ("%Y-%m-%d", "%Y-%m"):
            try:
                captured = datetime.strptime(date, fmt).replace(tzinfo=UTC)
                break
            except ValueError:
                continue
        heading = as_float(meta.get("heading"))
        return ImageryRecord(
            provider=self.name,
            image_id=pano_id,
            lat=lat,
            lon=lon,
            alt=as_float(meta.get("originalElevationAboveEgm96")),
            captured_at=captured,
            camera_type="spherical",
            heading_deg=heading % 360.0 if heading is not None else None,
            pitch_deg=0.0 if self.level else pitch,
            roll_deg=0.0 if self.level else (roll or 0.0),
            width=w,
            height=h,
            licence="Google Maps Platform Terms of Service",
            attribution=str(meta.get("copyright") or "© Google"),
            uri=None,  # no URL: tiles need a session and the key
            extra={"zoom": z, "published_pitch_deg": pitch, "published_roll_deg": roll or 0.0},
        )

    def _fetch_remote(self, record: ImageryRecord, dest: Path) -> Path:
        meta = self.pano_metadata(record.image_id)
        w, h, tw, th, z = self.zoom_size(meta, int(record.extra.get("zoom", self.zoom)))
        cols, rows = math.ceil(w / tw), math.ceil(h / th)
        tiles = {}
        for y in range(rows):
            for x in range(cols):
                data, _ = self.http.get_image(
                    f"{self.base_url}/v1/streetview/tiles/{z}/{x}/{y}",
                    what=f"tile {z}/{x}/{y} of panorama {record.image_id}",
                    params={
                        "session": self.session(),
                        "key": self.token,
                        "panoId": record.image_id,
                    },
                )
                tiles[(x, y)] = decode_jpeg(data)
        pano = stitch_tiles(tiles, tw, th, w, h)
        if self.level:
            pitch = float(record.extra.get("published_pitch_deg", 0.0))
            roll = float(record.extra.get("published_roll_deg", 0.0))
            pano = level_equirect(pano, pitch, roll)
        return self.write_image(dest, record.image_id, encode_jpeg(pano))
