"""``mapillary``: the Mapillary Graph API v4 (https://graph.mapillary.com).

Search: ``GET /images?bbox=minLon,minLat,maxLon,maxLat&fields=...&limit=2000`` with the
token in an ``Authorization: OAuth <token>`` header (never in the URL). The endpoint
returns at most 2000 images and no paging, so a response that hits the limit is
discarded and its box searched again as four quarters (to ``max_split_depth``).

Fields used: ``computed_geometry`` (else ``geometry``), ``computed_compass_angle`` (else
``compass_angle``), ``computed_altitude`` (else ``altitude``), ``camera_type``
(``spherical``/``equirectangular`` become panoramas, ``perspective`` photos, ``fisheye``
is skipped: the OpenCV model does not hold), ``camera_parameters`` (perspective:
``[focal, k1, k2]`` with focal relative to the larger image side), ``captured_at``
(milliseconds since the epoch), ``width``/``height``, ``thumb_2048_url`` /
``thumb_original_url``, ``sequence``, ``creator``.

Pixels: the thumbnail URL of the record (``thumb_2048_url`` by default, the original with
``original=True``); those URLs are signed and expire, so a refused one (403/404/410) is
refreshed once through ``GET /<image id>?fields=...``. Imagery is CC BY-SA 4.0: metadata
and pixels may be cached (attribution kept in the records).
"""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

from planetcal.tasks.imagery.providers.base import ImageryRecord, ProviderError
from planetcal.tasks.imagery.providers.remote import (
    BBox,
    RemoteProvider,
    as_float,
    bbox_around,
    bbox_param,
    records_from,
    split_bbox,
)
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

FIELDS = (
    "id,computed_geometry,geometry,computed_compass_angle,compass_angle,computed_altitude,"
    "altitude,camera_type,camera_parameters,captured_at,width,height,thumb_2048_url,"
    "thumb_original_url,sequence,creator"
)
RESULT_LIMIT = 2000


class MapillaryProvider(RemoteProvider):
    """Mapillary street-level imagery (open, CC BY-SA 4.0). Token: ``MAPILLARY_TOKEN``."""

    name: ClassVar[str] = "mapillary"
    credential_env: ClassVar[tuple[str, ...]] = ("MAPILLARY_TOKEN", "MAPILLARY_ACCESS_TOKEN")
    default_base_url: ClassVar[str] = "https://graph.mapillary.com"
    base_url_env: ClassVar[str | None] = "MAPILLARY_API_URL"
    licence: ClassVar[str | None] = "CC-BY-SA-4.0"
    terms: ClassVar[str] = "CC BY-SA 4.0; attribute Mapillary and the contributor"

    def __init__(
        self,
        *,
        original: bool = False,
        max_split_depth: int = 6,
        result_limit: int = RESULT_LIMIT,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.original = original
        self.max_split_depth = max_split_depth
        self.result_limit = result_limit

    @property
    def _api_headers(self) -> dict[str, str]:
        # Sent to the Graph API only, not to the CDN that serves the thumbnails.
        return {"Authorization": f"OAuth {self.token}"} if self.token else {}

    # -- search ------------------------------------------------------------------------------

    def _query_box(self, box: BBox, depth: int) -> list[dict[str, Any]]:
        data = self.http.get_json(
            f"{self.base_url}/images",
            what=f"image search in bbox {bbox_param(box)}",
            params={"bbox": bbox_param(box), "fields": FIELDS, "limit": self.result_limit},
            headers=self._api_headers,
        )
        if not isinstance(data, dict) or not isinstance(data.get("data"), list):
            raise ProviderError(
                f"mapillary: image search returned no 'data' list ({str(data)[:200]}); has the "
                "Graph API changed?"
            )
        items: list[dict[str, Any]] = data["data"]
        if len(items) >= self.result_limit:
            if depth >= self.max_split_depth:
                log.warning(
                    "mapillary: bbox %s still has >= %d images after %d splits; keeping those",
                    bbox_param(box),
                    self.result_limit,
                    depth,
                )
                return items
            log.info(
                "mapillary: %d images (the limit) in %s; splitting", len(items), bbox_param(box)
            )
            out: list[dict[str, Any]] = []
            for q in split_bbox(box):
                out.extend(self._query_box(q, depth + 1))
            return out
        return items

    def _search_remote(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        return records_from(self._query_box(bbox_around(lat, lon, radius_m), 0), self._record)

    def _record(self, item: dict[str, Any]) -> ImageryRecord | None:
        image_id = str(item.get("id", "")).strip()
        geom = item.get("computed_geometry") or item.get("geometry") or {}
        coords = geom.get("coordinates") if isinstance(geom, dict) else None
        if not image_id or not isinstance(coords, list) or len(coords) < 2:
            log.debug("mapillary: skipping an image without id or position: %s", str(item)[:200])
            return None
        lon, lat = as_float(coords[0]), as_float(coords[1])
        if lat is None or lon is None:
            return None
        ctype = str(item.get("camera_type") or "").lower()
        width, height = item.get("width"), item.get("height")
        w = int(width) if isinstance(width, int | float) and width > 0 else None
        h = int(height) if isinstance(height, int | float) and height > 0 else None
        fx = fy = cx = cy = None
        extra: dict[str, Any] = {"camera_type_raw": ctype}
        if ctype in ("spherical", "equirectangular"):
            camera_type = "spherical"
        elif ctype in ("perspective", "") or ctype == "brown":
            camera_type = "perspective"
            params = item.get("camera_parameters")
            if isinstance(params, list) and params and w and h:
                f_rel = as_float(params[0])
                if f_rel and f_rel > 0:
                    fx = fy = f_rel * max(w, h)
                    cx, cy = w / 2.0, h / 2.0
                extra["k1"] = as_float(params[1]) if len(params) > 1 else None
                extra["k2"] = as_float(params[2]) if len(params) > 2 else None
        else:
            log.debug("mapillary: skipping image %s with camera_type %r", image_id, ctype)
            return None
        captured = None
        ts = item.get("captured_at")
        if isinstance(ts, int | float):
            captured = datetime.fromtimestamp(ts / 1000.0, tz=UTC)
        elif isinstance(ts, str) and ts:
            try:
                captured = datetime.fromisoformat(ts.replace("Z", "+00:00"))
            except ValueError:
                captured = None
        thumbs = {
            k: item[k]
            for k in ("thumb_2048_url", "thumb_original_url")
            if isinstance(item.get(k), str)
        }
        extra.update(thumbs)
        seq = item.get("sequence")
        seq_id = seq.get("id") if isinstance(seq, dict) else seq
        creator = item.get("creator")
        username = creator.get("username") if isinstance(creator, dict) else None
        heading = as_float(item.get("computed_compass_angle"))
        if heading is None:
            heading = as_float(item.get("compass_angle"))
        alt = as_float(item.get("computed_altitude"))
        if alt is None:
            alt = as_float(item.get("altitude"))
        return ImageryRecord(
            provider=self.name,
            image_id=image_id,
            lat=lat,
            lon=lon,
            alt=alt,
            captured_at=captured,
            camera_type=camera_type,  # type: ignore[arg-type]
            heading_deg=heading % 360.0 if heading is not None else None,
            pitch_deg=0.0 if camera_type == "spherical" else None,
            roll_deg=0.0 if camera_type == "spherical" else None,
            width=w,
            height=h,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            sequence_id=str(seq_id) if seq_id else None,
            licence=self.licence,
            attribution=f"© Mapillary, {username}" if username else "© Mapillary contributors",
            uri=f"https://www.mapillary.com/app/?pKey={image_id}",
            extra=extra,
        )

    # -- fetch -------------------------------------------------------------------------------------

    def _thumb_key(self) -> str:
        return "thumb_original_url" if self.original else "thumb_2048_url"

    def _refresh_url(self, image_id: str) -> str:
        data = self.http.get_json(
            f"{self.base_url}/{image_id}",
            what=f"metadata of image {image_id}",
            params={"fields": "id,thumb_2048_url,thumb_original_url"},
            headers=self._api_headers,
        )
        url = data.get(self._thumb_key()) if isinstance(data, dict) else None
        if not isinstance(url, str) or not url:
            raise ProviderError(f"mapillary: image {image_id} has no {self._thumb_key()}")
        return url

    def _fetch_remote(self, record: ImageryRecord, dest: Path) -> Path:
        url = record.extra.get(self._thumb_key())
        if not isinstance(url, str) or not url:
            url = self._refresh_url(record.image_id)
        what = f"pixels of image {record.image_id}"
        try:
            data, (w, h) = self.http.get_image(url, what=what)
        except ProviderError as exc:
            # Signed thumbnail URLs expire: get a fresh one once.
            if "HTTP 403" in str(exc) or "HTTP 404" in str(exc) or "HTTP 410" in str(exc):
                log.info("mapillary: thumbnail URL of %s refused; refreshing it", record.image_id)
                data, (w, h) = self.http.get_image(self._refresh_url(record.image_id), what=what)
            else:
                raise
        if record.camera_type == "spherical" and w != 2 * h:
            raise ProviderError(
                f"mapillary: image {record.image_id} is tagged spherical but is {w}x{h}, not 2:1"
            )
        return self.write_image(dest, record.image_id, data)
