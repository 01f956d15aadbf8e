"""OpenTrafficCamMap (github.com/AidanWelch/OpenTrafficCamMap) camera lists.

A file such as ``cameras/USA.json`` nests ``state -> county -> [camera, ...]``; a camera has
``description``, ``latitude``/``longitude`` (numbers or strings), an optional free-text
``direction``, ``url``, ``encoding``, ``format`` (``IMAGE_STREAM``: a URL that returns the
latest JPEG/PNG; ``M3U8``: an HLS stream), an optional ``updateRate`` (milliseconds) and
``markedForReview`` (set by the list's maintainers on doubtful entries).

Each imported camera gets the id ``otcm-<state>-<12 hex>``, the hex being a hash of its URL
and its position to 1e-6 degrees, so the same camera gets the same id on every import, in
any order. The list repeats some cameras (for example under two states, or one stream URL
at two positions); one entry is kept, chosen by content (state, county, description,
position), never by its place in the file, and the others are rejected as duplicates.
"""

from __future__ import annotations

import ipaddress
import json
import math
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar
from urllib.parse import quote, urlsplit

from planetcal.catalog.cameras import CameraRow, validate_row
from planetcal.catalog.importers.base import ImportFileError, ImportReport, Rejection
from planetcal.catalog.importers.directions import heading_from_direction
from planetcal.tasks.config import content_hash
from planetcal.tasks.geo import haversine_m
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

SOURCE = "opentrafficcammap"
ID_PREFIX = "otcm"
STREAM_FORMATS = {"IMAGE_STREAM": "still", "M3U8": "hls"}


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40] or "x"


def camera_id_for(state: str, url: str, lat: float, lon: float) -> str:
    """The stable id of a camera: ``otcm-<state slug>-<hash of url, lat, lon>``."""
    digest = content_hash(url.strip(), f"{lat:.6f}", f"{lon:.6f}", length=12)
    return f"{ID_PREFIX}-{_slug(state)}-{digest}"


def _coordinate(value: Any) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, int | float):
        x = float(value)
    elif isinstance(value, str):
        try:
            x = float(value.strip())
        except ValueError:
            return None
    else:
        return None
    return x if math.isfinite(x) else None


def _normalize_url(raw: str) -> tuple[str, bool]:
    """Strip whitespace around the URL and percent-encode characters a URL may not hold
    (spaces in file names), as a browser would. Returns (url, whether it changed)."""
    url = raw.strip()
    fixed = quote(url, safe=":/?#[]@!$&'()*+,;=%~")
    return fixed, fixed != raw


def _url_problem(url: str) -> str | None:
    """Why a camera URL cannot be fetched by planetcal (None when it can)."""
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    host = parts.hostname or ""
    if scheme not in ("http", "https"):
        # Never echo the URL: such entries carry credentials (rtsp://user:password@...).
        where = ""
        try:
            if ipaddress.ip_address(host).is_private:
                where = " on a private network address"
        except ValueError:
            pass
        creds = " with embedded credentials" if parts.username or parts.password else ""
        return (
            f"unsupported_url: {scheme or 'no'}:// URL{where}{creds}; only http(s) still-image "
            "or HLS URLs can be fetched"
        )
    if not host:
        return "unsupported_url: URL without a host"
    try:
        if ipaddress.ip_address(host).is_private:
            return f"unsupported_url: private network address {host} is not reachable publicly"
    except ValueError:
        pass
    return None


@dataclass(frozen=True)
class _Candidate:
    """An entry that parsed into a valid row, before duplicates are resolved."""

    ordinal: int  # position in the file, to report in file order
    ref: str
    row: CameraRow
    direction_status: str
    direction: str | None

    @property
    def key(self) -> str:
        return self.row.camera_id.rsplit("-", 1)[1]

    @property
    def rank(self) -> tuple[str, str, str, float, float, str]:
        # Which of several duplicates is kept: the smallest by content, never by position,
        # so that the kept id does not depend on the order of the list.
        t = self.row.tags
        return (t["state"], t["county"], t["description"], self.row.lat, self.row.lon, self.ref)


class OpenTrafficCamMapImporter:
    """Importer for OpenTrafficCamMap's per-country JSON lists (state -> county -> list)."""

    name: ClassVar[str] = SOURCE
    description: ClassVar[str] = (
        "OpenTrafficCamMap country list (cameras/<Country>.json: state -> county -> cameras)"
    )

    def import_list(self, path: Path) -> ImportReport:
        """Read one OpenTrafficCamMap JSON file. See the module docstring for ids and tags."""
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ImportFileError(f"camera list {path} does not exist") from exc
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ImportFileError(f"camera list {path} is not readable JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise ImportFileError(
                f"camera list {path}: expected an object of states (state -> county -> list), "
                f"got {type(data).__name__}; is this an OpenTrafficCamMap cameras/*.json file?"
            )

        rejected: list[tuple[int, Rejection]] = []
        candidates: list[_Candidate] = []
        total = 0

        def reject(ref: str, reason: str) -> None:
            rejected.append((total - 1, Rejection(ref, reason)))

        for state, counties in data.items():
            if not isinstance(counties, dict):
                total += 1
                reject(str(state), "malformed: state is not an object")
                continue
            for county, cams in counties.items():
                if not isinstance(cams, list):
                    total += 1
                    reject(f"{state}/{county}", "malformed: county is not a list")
                    continue
                for i, cam in enumerate(cams):
                    total += 1
                    ref = f"{state}/{county}[{i}]"
                    cand = self._parse(total - 1, ref, str(state), str(county), cam)
                    if isinstance(cand, str):
                        reject(ref, cand)
                    else:
                        candidates.append(cand)

        kept = self._resolve_duplicates(candidates, rejected)
        details: Counter[str] = Counter()
        unrecognized: Counter[str] = Counter()
        for c in kept:
            details[f"direction.{c.direction_status}"] += 1
            if c.direction_status == "unrecognized":
                unrecognized[str(c.direction)] += 1
            details[f"stream.{c.row.tags['stream']}"] += 1
            details["marked_for_review"] += "marked_for_review" in c.row.tags
            details["url_normalized"] += "url_normalized" in c.row.tags
        if unrecognized:
            log.info(
                "directions without a heading hint (unrecognised text): %s",
                ", ".join(f"{k!r} x{v}" for k, v in unrecognized.most_common(20)),
            )
        rejected.sort(key=lambda item: item[0])
        report = ImportReport(
            importer=self.name,
            source=str(path),
            rows=[c.row for c in kept],
            rejected=[r for _, r in rejected],
            total=total,
            details=dict(sorted(details.items())),
        )
        log.info("imported %s: %s", path, report.counts)
        return report

    @staticmethod
    def _resolve_duplicates(
        candidates: list[_Candidate], rejected: list[tuple[int, Rejection]]
    ) -> list[_Candidate]:
        """Keep one entry per (URL, position) and per URL; reject the others. Returns the
        kept candidates in file order."""
        by_key: dict[str, list[_Candidate]] = {}
        for c in candidates:
            by_key.setdefault(c.key, []).append(c)
        unique: list[_Candidate] = []
        for group in by_key.values():
            winner = min(group, key=lambda c: c.rank)
            unique.append(winner)
            for c in group:
                if c is not winner:
                    rejected.append(
                        (
                            c.ordinal,
                            Rejection(
                                c.ref,
                                f"duplicate: same URL and position as {winner.row.camera_id} "
                                f"({winner.ref})",
                            ),
                        )
                    )
        by_url: dict[str, list[_Candidate]] = {}
        for c in unique:
            by_url.setdefault(c.row.image_uri, []).append(c)
        kept: list[_Candidate] = []
        for group in by_url.values():
            winner = min(group, key=lambda c: c.rank)
            kept.append(winner)
            for c in group:
                if c is not winner:
                    gap = float(haversine_m(winner.row.lat, winner.row.lon, c.row.lat, c.row.lon))
                    rejected.append(
                        (
                            c.ordinal,
                            Rejection(
                                c.ref,
                                f"duplicate_url: same URL as {winner.row.camera_id} "
                                f"({winner.ref}), listed {gap:.0f} m away (one stream "
                                "cannot be two cameras)",
                            ),
                        )
                    )
        kept.sort(key=lambda c: c.ordinal)
        return kept

    def _parse(self, ordinal: int, ref: str, state: str, county: str, cam: Any) -> _Candidate | str:
        """One entry as a candidate row, or the reason it cannot be one."""
        if not isinstance(cam, dict):
            return f"malformed: entry is a {type(cam).__name__}, not an object"
        lat = _coordinate(cam.get("latitude"))
        lon = _coordinate(cam.get("longitude"))
        if lat is None or lon is None:
            return (
                f"bad_coordinates: latitude {cam.get('latitude')!r} / longitude "
                f"{cam.get('longitude')!r} are not numbers"
            )
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return f"bad_coordinates: ({lat}, {lon}) is outside the WGS84 range"
        if lat == 0.0 and lon == 0.0:
            return "bad_coordinates: (0, 0) is a placeholder position"
        url_raw = cam.get("url")
        if not isinstance(url_raw, str) or not url_raw.strip():
            return "missing_url: no camera URL"
        url, normalized = _normalize_url(url_raw)
        problem = _url_problem(url)
        if problem:
            return problem

        direction = cam.get("direction")
        heading, status = heading_from_direction(direction)
        fmt = str(cam.get("format") or "").strip().upper()
        stream = STREAM_FORMATS.get(fmt)
        if stream is None:
            # Unknown format: judge by the URL, as the frame grabber will.
            stream = "hls" if urlsplit(url).path.lower().endswith(".m3u8") else "still"

        description = str(cam.get("description") or "").strip()
        tags: dict[str, str] = {
            "source": SOURCE,
            "state": state,
            "county": county,
            "description": description,
            "format": fmt or "unknown",
            "stream": stream,
        }
        if cam.get("encoding"):
            tags["encoding"] = str(cam["encoding"]).strip()
        if direction is not None and str(direction).strip():
            tags["direction"] = str(direction).strip()
        if cam.get("updateRate") is not None:
            tags["update_rate_ms"] = str(cam["updateRate"])
        if cam.get("markedForReview") in (True, "true", "True", 1):
            tags["marked_for_review"] = "true"
        if normalized:
            tags["url_normalized"] = "true"

        row, problems = validate_row(
            {
                "camera_id": camera_id_for(state, url, lat, lon),
                "lat": lat,
                "lon": lon,
                "image_uri": url,
                "name": description or None,
                "heading_deg": heading,
                "tags": tags,
            },
            known=None,
        )
        if row is None:
            code = "bad_url" if all(p.startswith("image_uri") for p in problems) else "invalid"
            return f"{code}: " + "; ".join(problems)
        return _Candidate(ordinal, ref, row, status, None if direction is None else str(direction))
