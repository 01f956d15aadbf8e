"""``panoramax``: the open, federated French street-level service (a STAC API).

Search: ``GET {base}/api/search?bbox=minLon,minLat,maxLon,maxLat&limit=N`` returns a GeoJSON
FeatureCollection of STAC items (one per picture). Pages are followed through the
``links`` entry with ``rel: next`` (up to ``max_pages``); a last page that is full and has
no ``next`` link is searched again as four quarters.

Per item: ``geometry`` (Point lon/lat), ``properties.datetime``, ``properties["view:azimuth"]``
(compass azimuth of the picture's centre), ``properties["pers:interior_orientation"]``
(``field_of_view`` 360 for a sphere, else a horizontal field of view in degrees that
gives the focal; ``sensor_array_dimensions`` [width, height]), ``pers:pitch`` /
``pers:roll`` where published, ``license``, ``providers`` (attribution), ``collection``
(the sequence). Pixels: the ``hd`` asset (full resolution), falling back to ``sd``.

The default base is the meta-catalog https://api.panoramax.xyz (``PANORAMAX_URL`` or
``base_url`` for one instance). No credentials are needed for public pictures; an
instance that requires them takes a bearer token from ``PANORAMAX_TOKEN``. Pictures are
under open licences (mostly CC-BY-SA-4.0 or etalab-2.0): metadata and pixels are cached.
"""

from __future__ import annotations

import math
from datetime import datetime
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


class PanoramaxProvider(RemoteProvider):
    """Panoramax STAC API. Optional token: ``PANORAMAX_TOKEN``."""

    name: ClassVar[str] = "panoramax"
    credential_env: ClassVar[tuple[str, ...]] = ("PANORAMAX_TOKEN",)
    credentials_required: ClassVar[bool] = False
    default_base_url: ClassVar[str] = "https://api.panoramax.xyz"
    base_url_env: ClassVar[str | None] = "PANORAMAX_URL"
    terms: ClassVar[str] = (
        "open licences per picture (CC-BY-SA-4.0, etalab-2.0); attribute the producer"
    )

    def __init__(
        self,
        *,
        page_limit: int = 100,
        max_pages: int = 50,
        max_split_depth: int = 6,
        asset: str = "hd",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.page_limit = page_limit
        self.max_pages = max_pages
        self.max_split_depth = max_split_depth
        self.asset = asset

    @property
    def _api_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    # -- search ----------------------------------------------------------------------------------

    def _query_box(self, box: BBox, depth: int) -> list[dict[str, Any]]:
        url: str | None = f"{self.base_url}/api/search"
        params: dict[str, Any] | None = {"bbox": bbox_param(box), "limit": self.page_limit}
        items: list[dict[str, Any]] = []
        last_page: list[dict[str, Any]] = []
        has_next = False
        for page in range(self.max_pages):
            assert url is not None
            data = self.http.get_json(
                url,
                what=f"search page {page + 1} in bbox {bbox_param(box)}",
                params=params,
                headers=self._api_headers,
            )
            if not isinstance(data, dict) or not isinstance(data.get("features"), list):
                raise ProviderError(
                    f"panoramax: search returned no 'features' list ({str(data)[:200]}); is "
                    f"{self.base_url} a Panoramax (STAC) API?"
                )
            last_page = data["features"]
            items.extend(last_page)
            nxt = next(
                (
                    link.get("href")
                    for link in data.get("links") or []
                    if isinstance(link, dict) and link.get("rel") == "next" and link.get("href")
                ),
                None,
            )
            has_next = bool(nxt)
            if not nxt or not last_page:
                break
            url, params = str(nxt), None  # the next link carries its own query
        else:
            log.warning("panoramax: stopped after %d pages in %s", self.max_pages, bbox_param(box))
        if not has_next and len(last_page) >= self.page_limit and depth < self.max_split_depth:
            # A full page and no way on: the server caps results; search the quarters.
            out: list[dict[str, Any]] = []
            for q in split_bbox(box):
                out.extend(self._query_box(q, depth + 1))
            return out
        return items

    def _search_remote(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        return records_from(self._query_box(bbox_around(lat, lon, radius_m), 0), self._record)

    def _record(self, f: dict[str, Any]) -> ImageryRecord | None:
        image_id = str(f.get("id") or "").strip()
        coords = (f.get("geometry") or {}).get("coordinates")
        props = f.get("properties") or {}
        assets = f.get("assets") or {}
        href = None
        for key in (self.asset, "hd", "sd"):
            a = assets.get(key)
            if isinstance(a, dict) and a.get("href"):
                href = str(a["href"])
                break
        if not image_id or not isinstance(coords, list) or len(coords) < 2 or not href:
            log.debug("panoramax: skipping an item without id, position or picture: %s", image_id)
            return None
        lon, lat = as_float(coords[0]), as_float(coords[1])
        if lat is None or lon is None:
            return None
        io = props.get("pers:interior_orientation") or {}
        fov = as_float(io.get("field_of_view"))
        dims = io.get("sensor_array_dimensions")
        w = h = None
        if isinstance(dims, list) and len(dims) >= 2:
            w, h = int(dims[0]), int(dims[1])
        fx = fy = cx = cy = None
        if fov is not None and fov >= 359.0:
            camera_type = "spherical"
        else:
            camera_type = "perspective"
            if fov is not None and 0 < fov < 180 and w:
                fx = fy = (w / 2.0) / math.tan(math.radians(fov) / 2.0)
                cx, cy = (w / 2.0, h / 2.0) if h else (None, None)
        captured = None
        if props.get("datetime"):
            try:
                captured = datetime.fromisoformat(str(props["datetime"]).replace("Z", "+00:00"))
            except ValueError:
                captured = None
        producers = [
            p.get("name")
            for p in props.get("providers") or f.get("providers") or []
            if isinstance(p, dict)
        ]
        heading = as_float(props.get("view:azimuth"))
        pitch, roll = as_float(props.get("pers:pitch")), as_float(props.get("pers:roll"))
        if camera_type == "spherical":
            # Panoramax publishes spheres as captured; absent angles mean level.
            pitch = 0.0 if pitch is None else pitch
            roll = 0.0 if roll is None else roll
        return ImageryRecord(
            provider=self.name,
            image_id=image_id,
            lat=lat,
            lon=lon,
            alt=as_float(coords[2]) if len(coords) > 2 else None,
            captured_at=captured,
            camera_type=camera_type,  # type: ignore[arg-type]
            heading_deg=heading % 360.0 if heading is not None else None,
            pitch_deg=pitch,
            roll_deg=roll,
            width=w,
            height=h,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            sequence_id=str(f["collection"]) if f.get("collection") else None,
            licence=str(props.get("license")) if props.get("license") else None,
            attribution=", ".join(str(p) for p in producers if p) or "Panoramax contributors",
            uri=href,
            extra={"field_of_view": fov},
        )

    # -- fetch -----------------------------------------------------------------------------------

    def _fetch_remote(self, record: ImageryRecord, dest: Path) -> Path:
        if not record.uri:
            raise ProviderError(f"panoramax: record {record.image_id} has no picture URL")
        data, (w, h) = self.http.get_image(record.uri, what=f"picture {record.image_id}")
        if record.camera_type == "spherical" and w != 2 * h:
            raise ProviderError(
                f"panoramax: picture {record.image_id} has field_of_view 360 but is {w}x{h}, not "
                "2:1 (a cropped sphere); it cannot be used as an equirectangular panorama"
            )
        return self.write_image(dest, record.image_id, data)
