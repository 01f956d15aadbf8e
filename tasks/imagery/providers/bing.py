"""``bing``: Microsoft Bing Maps Streetside (cube-map "bubbles").

RETIREMENT: Microsoft has retired Bing Maps for Enterprise for free (Basic) accounts
(30 June 2025); Enterprise accounts may use it until 30 June 2028, after which Azure Maps
replaces it (Azure Maps has no Streetside imagery). Expect this adapter to work only with
an Enterprise key, and only until then.

Protocol:

1. Key check and tile URL template, documented
   (https://learn.microsoft.com/bingmaps/rest-services/imagery/get-imagery-metadata):
   ``GET {rest}/REST/v1/Imagery/Metadata/Streetside/{lat},{lon}?key=K`` ->
   ``resourceSets[0].resources[0]`` with ``imageUrl`` (placeholders ``{subdomain}``,
   ``{faceId}``, ``{tileId}``, the bubble's 16-digit base-4 key after ``/hs``),
   ``imageUrlSubdomains``, ``zoomMax``, ``he``/``pi``/``ro``, ``vintageEnd``;
   ``authenticationResultCode`` ``InvalidCredentials`` (HTTP 401) -> ProviderAuthError.
2. Bubbles in a box (the endpoint Bing's own map and the OpenStreetMap editors use; not in
   Microsoft's REST reference): ``GET {tiles}/tiles/cmd/StreetSideBubbleMetaData?north=&
   south=&east=&west=&count=N&key=K`` -> a JSON array (served as text/plain) of
   ``{"id", "la", "lo", "al", "he", "pi", "ro", "cd" ("M/D/YYYY h:mm:ss AM")}``; entries
   without ``id`` (a leading status object) are skipped. A response of ``count`` bubbles
   may be truncated: the box is searched again as four quarters.
3. Pixels: six cube faces, ``faceId`` front ``01``, right ``02``, back ``03``, left ``10``,
   up ``11``, down ``12``; each face at ``face_level`` L is 2^L x 2^L tiles of 256 px whose
   ``tileId`` is the L-digit quadkey (digit = x bit + 2 y bit, most significant first).
   The bubble key is ``base4(id)`` zero-padded to 16 digits. The faces are stitched and
   converted to an equirectangular panorama
   (:func:`planetcal.tasks.imagery.providers.pano_math.cube_to_equirect`, front face = heading =
   centre column), levelled with ``pi``/``ro`` when ``level=True``;
   with ``as_cube=True`` the six faces are written side by side (front, right, back, left,
   up, down) as a ``cubemap`` record instead.

Terms: Bing Maps content may not be cached or stored beyond what Microsoft's terms allow;
pixels are not cached (metadata is, for offline re-runs of the same search).
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from planetcal.tasks.imagery.providers.base import ImageryRecord, ProviderAuthError, ProviderError
from planetcal.tasks.imagery.providers.pano_math import (
    FACES,
    cube_to_equirect,
    decode_jpeg,
    encode_jpeg,
    level_equirect,
)
from planetcal.tasks.imagery.providers.remote import (
    BBox,
    RemoteProvider,
    as_float,
    bbox_around,
    records_from,
    split_bbox,
)
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

FACE_IDS: dict[str, str] = {
    "front": "01",
    "right": "02",
    "back": "03",
    "left": "10",
    "up": "11",
    "down": "12",
}
TILE_PX = 256
RETIREMENT = (
    "Bing Maps for Enterprise is retired for free (Basic) accounts since 30 June 2025 and "
    "for Enterprise accounts on 30 June 2028"
)


def bubble_key(bubble_id: int) -> str:
    """The 16-digit base-4 key of a bubble id, as used in tile URLs."""
    if bubble_id < 0:
        raise ValueError("bubble ids are non-negative")
    digits = ""
    n = bubble_id
    while n:
        digits = str(n % 4) + digits
        n //= 4
    return digits.rjust(16, "0")


def quadkey(x: int, y: int, level: int) -> str:
    """Quadkey of tile (x, y) in a 2^level x 2^level grid ('' at level 0)."""
    out = ""
    for i in range(level, 0, -1):
        mask = 1 << (i - 1)
        out += str((1 if x & mask else 0) + (2 if y & mask else 0))
    return out


def parse_bubble_date(s: str) -> datetime | None:
    for fmt in ("%m/%d/%Y %I:%M:%S %p", "%m/%d/%Y %H:%M:%S", "%d %b %Y %Z", "%d %b %Y"):
        try:
            return datetime.strptime(s.strip(), fmt).replace(tzinfo=UTC)
        except ValueError:
            continue
    return None


class BingStreetsideProvider(RemoteProvider):
    """Bing Maps Streetside. Key: ``BING_MAPS_KEY``. See the module docstring (retirement)."""

    name: ClassVar[str] = "bing"
    credential_env: ClassVar[tuple[str, ...]] = ("BING_MAPS_KEY",)
    cache_metadata: ClassVar[bool] = True
    cache_pixels: ClassVar[bool] = False
    default_base_url: ClassVar[str] = "https://dev.virtualearth.net"
    base_url_env: ClassVar[str | None] = "BING_MAPS_REST_URL"
    terms: ClassVar[str] = "Microsoft Bing Maps terms (no storing of imagery); " + RETIREMENT

    def __init__(
        self,
        *,
        tiles_base_url: str | None = None,
        face_level: int = 2,
        bubble_count: int = 500,
        max_split_depth: int = 6,
        level: bool = True,
        as_cube: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.tiles_base_url = (tiles_base_url or "https://t.ssl.ak.tiles.virtualearth.net").rstrip(
            "/"
        )
        if not 0 <= face_level <= 4:
            raise ProviderError(f"bing: face_level must be 0..4, got {face_level}")
        self.face_level = face_level
        self.bubble_count = bubble_count
        self.max_split_depth = max_split_depth
        self.level = level
        self.as_cube = as_cube
        self._template: tuple[str, list[str]] | None = None

    # -- protocol steps --------------------------------------------------------------------------

    def imagery_metadata(self, lat: float, lon: float) -> dict[str, Any]:
        """The documented Streetside metadata at a point (checks the key)."""
        data = self.http.get_json(
            f"{self.base_url}/REST/v1/Imagery/Metadata/Streetside/{lat:.7f},{lon:.7f}",
            what="Streetside imagery metadata",
            params={"key": self.token},
        )
        if not isinstance(data, dict):
            raise ProviderError("bing: imagery metadata is not a JSON object")
        if data.get("authenticationResultCode") in (
            "InvalidCredentials",
            "CredentialsExpired",
            "NoCredentials",
        ):
            raise ProviderAuthError(
                f"bing: key rejected ({data.get('authenticationResultCode')}); check BING_MAPS_KEY. "
                + RETIREMENT
            )
        try:
            return dict(data["resourceSets"][0]["resources"][0])
        except (KeyError, IndexError, TypeError):
            return {}

    def _tile_template(self, lat: float, lon: float) -> tuple[str, list[str]]:
        if self._template is None:
            res = self.imagery_metadata(lat, lon)
            url = str(res.get("imageUrl") or "")
            subs = [str(s) for s in res.get("imageUrlSubdomains") or []] or ["t0"]
            if "{faceId}" not in url or "{tileId}" not in url:
                url = "https://ecn.{subdomain}.tiles.virtualearth.net/tiles/hs{bubble}{faceId}{tileId}?g=6617"
            else:
                # Replace the bubble key of the metadata's own bubble by a placeholder.
                url = re.sub(r"/hs[0-3]*\{faceId\}", "/hs{bubble}{faceId}", url)
            self._template = (url, subs)
        return self._template

    def _bubbles(self, box: BBox, depth: int) -> list[dict[str, Any]]:
        min_lon, min_lat, max_lon, max_lat = box
        data = self.http.get_json(
            f"{self.tiles_base_url}/tiles/cmd/StreetSideBubbleMetaData",
            what="Streetside bubbles in a box",
            params={
                "north": f"{max_lat:.7f}",
                "south": f"{min_lat:.7f}",
                "east": f"{max_lon:.7f}",
                "west": f"{min_lon:.7f}",
                "count": self.bubble_count,
                "key": self.token,
            },
        )
        if not isinstance(data, list):
            raise ProviderError(f"bing: bubble metadata is not a list ({str(data)[:200]})")
        bubbles = [b for b in data if isinstance(b, dict) and "id" in b]
        if len(bubbles) >= self.bubble_count and depth < self.max_split_depth:
            out: list[dict[str, Any]] = []
            for q in split_bbox(box):
                out.extend(self._bubbles(q, depth + 1))
            return out
        return bubbles

    def _search_remote(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        self._tile_template(lat, lon)  # checks the key before anything else
        return records_from(self._bubbles(bbox_around(lat, lon, radius_m), 0), self._record)

    def _record(self, b: dict[str, Any]) -> ImageryRecord | None:
        try:
            bid = int(b["id"])
        except (TypeError, ValueError):
            return None
        lat, lon = as_float(b.get("la")), as_float(b.get("lo"))
        if lat is None or lon is None:
            return None
        face = TILE_PX * 2**self.face_level
        pitch, roll = as_float(b.get("pi")) or 0.0, as_float(b.get("ro")) or 0.0
        heading = as_float(b.get("he"))
        cube = self.as_cube
        return ImageryRecord(
            provider=self.name,
            image_id=str(bid),
            lat=lat,
            lon=lon,
            alt=as_float(b.get("al")),
            captured_at=parse_bubble_date(str(b.get("cd") or "")),
            camera_type="cubemap" if cube else "spherical",
            heading_deg=heading % 360.0 if heading is not None else None,
            pitch_deg=0.0 if (self.level and not cube) else pitch,
            roll_deg=0.0 if (self.level and not cube) else roll,
            width=6 * face if cube else 4 * face,
            height=face if cube else 2 * face,
            sequence_id=None,
            licence="Microsoft Bing Maps Terms of Use",
            attribution="© Microsoft",
            uri=None,
            extra={
                "bubble_key": bubble_key(bid),
                "published_pitch_deg": pitch,
                "published_roll_deg": roll,
                "face_order": list(FACES) if cube else None,
            },
        )

    def _face(self, url_t: str, subs: list[str], key: str, face: str, record_id: str) -> np.ndarray:
        n = 2**self.face_level
        tiles = np.zeros((n * TILE_PX, n * TILE_PX, 3), np.uint8)
        for y in range(n):
            for x in range(n):
                q = quadkey(x, y, self.face_level)
                sub = subs[(x + y) % len(subs)]
                url = (
                    url_t.replace("{subdomain}", sub)
                    .replace("{bubble}", key)
                    .replace("{faceId}", FACE_IDS[face])
                    .replace("{tileId}", q)
                    .replace("{BingMapsKey}", self.token or "")
                    .replace("{BingMapsAPIKey}", self.token or "")
                )
                data, (w, h) = self.http.get_image(
                    url, what=f"{face} tile {q or '-'} of bubble {record_id}"
                )
                if (w, h) != (TILE_PX, TILE_PX):
                    raise ProviderError(
                        f"bing: {face} tile {q} of bubble {record_id} is {w}x{h}, expected "
                        f"{TILE_PX}x{TILE_PX}"
                    )
                tiles[y * TILE_PX : (y + 1) * TILE_PX, x * TILE_PX : (x + 1) * TILE_PX] = (
                    decode_jpeg(data)
                )
        return tiles

    def _fetch_remote(self, record: ImageryRecord, dest: Path) -> Path:
        url_t, subs = self._tile_template(record.lat, record.lon)
        key = str(record.extra.get("bubble_key") or bubble_key(int(record.image_id)))
        faces = {f: self._face(url_t, subs, key, f, record.image_id) for f in FACES}
        if self.as_cube:
            img = np.concatenate([faces[f] for f in FACES], axis=1)
        else:
            img = cube_to_equirect(faces)
            if self.level:
                img = level_equirect(
                    img,
                    float(record.extra.get("published_pitch_deg", 0.0)),
                    float(record.extra.get("published_roll_deg", 0.0)),
                )
        expected = (record.width, record.height)
        if (img.shape[1], img.shape[0]) != expected:
            log.debug("bing: image size %s differs from the record's %s", img.shape[:2], expected)
        return self.write_image(dest, record.image_id, encode_jpeg(img))
