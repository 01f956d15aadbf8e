"""The camera catalog: one Parquet row per traffic camera (DESIGN.md, "Camera catalog").

:data:`CAMERA_SCHEMA` is the schema we write; :func:`read_cameras` reads any Parquet file
that has at least the required columns (from a local path or any fsspec URL), checks every
row and returns the good rows together with one :class:`RowError` per bad row, so that one
bad camera never stops the others. Units: degrees (WGS84) for ``lat``/``lon``, compass
degrees clockwise from north for ``heading_deg``, metres for ``radius_m``.

Relative ``image_uri`` and ``imagery_uri`` values are relative to the catalog file's
folder; :meth:`CameraCatalog.resolve` turns them into a path or URL.

Every field is bounded (lengths, ranges, no control characters); a bad row is reported
with its row, id, the columns at fault and how to fix each (:data:`FIXES`), and
:func:`write_error_report` writes them all to a CSV file. The module is longer than most
because the schema, every row check and its fix belong together: they are one contract.
"""

from __future__ import annotations

import functools
import json
import math
import os
import posixpath
import re
import uuid
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import fsspec
import pyarrow as pa
import pyarrow.parquet as pq
from fsspec.implementations.local import LocalFileSystem

from planetcal.catalog._atomic import atomic_write
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

DEFAULT_RADIUS_M = 40.0
"""Imagery search radius when a row leaves ``radius_m`` empty (the paper's 40 m)."""

CAMERA_ID_PATTERN = re.compile(r"[A-Za-z0-9_.-]{1,128}")
"""The characters and length a ``camera_id`` may have (whole string): safe in file names
and URLs. It may not start with ``.`` or ``-`` either (``.``, ``..``, hidden files, and
ids read as command-line options)."""

MAX_URI_CHARS = 2048
"""Longest ``image_uri``/``imagery_uri`` accepted (what browsers and servers handle)."""
MAX_NAME_CHARS = 512
"""Longest ``name``, tag key or provider name accepted."""
MAX_TAG_VALUE_CHARS = 2048
MAX_TAGS = 64
MAX_RADIUS_M = 1000.0
"""Largest imagery search radius: beyond it the street-level images are too far from the
camera to share its view (the paper uses 40 m)."""

REQUIRED_COLUMNS: tuple[str, ...] = ("camera_id", "lat", "lon", "image_uri")

CAMERA_SCHEMA = pa.schema(
    [
        pa.field("camera_id", pa.string(), nullable=False),
        pa.field("lat", pa.float64(), nullable=False),
        pa.field("lon", pa.float64(), nullable=False),
        pa.field("image_uri", pa.string(), nullable=False),
        pa.field("name", pa.string()),
        pa.field("heading_deg", pa.float64()),
        pa.field("radius_m", pa.float64()),
        pa.field("providers", pa.list_(pa.string())),
        pa.field("enabled", pa.bool_()),
        pa.field("tags", pa.map_(pa.string(), pa.string())),
        pa.field("imagery_uri", pa.string()),
        pa.field("frame_sha256", pa.string()),
    ]
)
"""The camera catalog's Parquet schema. Only :data:`REQUIRED_COLUMNS` must be present in a
file; missing optional columns read as their defaults."""

COLUMN_DOCS: dict[str, str] = {
    "camera_id": "unique id, `[A-Za-z0-9_.-]{1,128}`, not starting with `.` or `-`",
    "lat": "WGS84 latitude, degrees, [-90, 90]",
    "lon": "WGS84 longitude, degrees, [-180, 180]",
    "image_uri": "still frame: path (relative to the catalog's folder or absolute) or http(s) URL",
    "name": "human-readable name",
    "heading_deg": "hint: compass azimuth of the optical axis, degrees clockwise from north, "
    "[-360, 360] (normalised to [0, 360))",
    "radius_m": f"imagery search radius, metres, (0, {MAX_RADIUS_M:g}] (default {DEFAULT_RADIUS_M:g})",
    "providers": "imagery provider names (entry points `planetcal.providers`); "
    "empty = the run's default",
    "enabled": "false skips the camera (default true)",
    "tags": "free key/value strings",
    "imagery_uri": "folder for folder-based providers (local, synthetic), "
    "relative to the catalog's folder",
    "frame_sha256": "sha256 (hex) of the still frame, when known",
}

_HTTP_SCHEMES = frozenset({"http", "https"})
# fsspec protocols accepted besides http(s): the artifact store can live on any of them.
_FSSPEC_SCHEMES = frozenset({"file", "s3", "gs", "gcs", "az", "abfs", "abfss", "memory"})
_URL_RE = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*)://")
# "x:" with two or more letters before the colon is a URL missing its "//" (a single
# letter is a Windows drive).
_SCHEME_ONLY_RE = re.compile(r"[A-Za-z][A-Za-z0-9+.-]+:")
_CONTROL_RE = re.compile(r"[\x00-\x1f\x7f]")
# Text fields refuse C0/C1 controls and the bidirectional controls that make a name
# display as something else (right-to-left overrides and isolates, marks).
_TEXT_CONTROL_RE = re.compile("[\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]")
_SHOWN_CHARS = 60

FIXES: dict[str, str] = {
    "camera_id": "use 1-128 characters of A-Z a-z 0-9 _ . -, not starting with '.' or '-', "
    "unique in the catalog",
    "lat": "give the WGS84 latitude in degrees, -90 to 90",
    "lon": "give the WGS84 longitude in degrees, -180 to 180",
    "image_uri": f"give a file path (relative to the catalog's folder) or an http(s) URL of "
    f"at most {MAX_URI_CHARS} characters",
    "name": f"use at most {MAX_NAME_CHARS} printable characters, or leave it empty",
    "heading_deg": "give the compass azimuth in degrees clockwise from north (0-360), or "
    "leave it empty",
    "radius_m": f"give the imagery search radius in metres, above 0 and at most "
    f"{MAX_RADIUS_M:g}, or leave it empty ({DEFAULT_RADIUS_M:g})",
    "providers": "list installed imagery provider names (`planetcal providers list`), or "
    "leave it empty",
    "enabled": "use true or false",
    "tags": f"use a map of at most {MAX_TAGS} string keys (up to {MAX_NAME_CHARS} characters) "
    f"to strings (up to {MAX_TAG_VALUE_CHARS}), without control characters",
    "imagery_uri": f"give a folder path or URL of at most {MAX_URI_CHARS} characters, or "
    "leave it empty",
    "frame_sha256": "give the 64 hex digits of the frame's sha256, or leave it empty",
}
"""How to fix a bad value of each column (shown with every bad row)."""
_SHA256_RE = re.compile(r"[0-9a-fA-F]{64}")


def _show(value: Any) -> str:
    """``repr(value)``, cut to a few dozen characters: a bad value is echoed in messages,
    and a value of a million characters must not become a million-character message."""
    text = repr(value)
    if len(text) <= _SHOWN_CHARS:
        return text
    size = f", {len(value)} characters" if isinstance(value, str) else ""
    return f"{text[:_SHOWN_CHARS]}... ({type(value).__name__}{size})"


def text_problem(value: str, column: str, max_chars: int) -> str | None:
    """Why a text value is not acceptable: too long, or holding control characters."""
    if len(value) > max_chars:
        return f"{column} is {len(value)} characters long (at most {max_chars})"
    bad = _TEXT_CONTROL_RE.search(value)
    if bad:
        return (
            f"{column} contains control character U+{ord(bad.group()):04X} at position "
            f"{bad.start()} ({_show(value)})"
        )
    return None


class CatalogFileError(ValueError):
    """The catalog as a whole cannot be used (unreadable, not Parquet, missing columns)."""


class CatalogValidationError(ValueError):
    """Rows handed to :func:`write_cameras` are not valid; ``errors`` lists them all."""

    def __init__(self, errors: list[RowError]) -> None:
        self.errors = errors
        shown = "; ".join(str(e) for e in errors[:10])
        more = f" (and {len(errors) - 10} more)" if len(errors) > 10 else ""
        super().__init__(f"{len(errors)} invalid camera row(s): {shown}{more}")


@dataclass(frozen=True)
class CameraRow:
    """One valid camera. ``providers`` empty means "the run's default providers"."""

    camera_id: str
    lat: float
    lon: float
    image_uri: str
    name: str | None = None
    heading_deg: float | None = None
    radius_m: float = DEFAULT_RADIUS_M
    providers: tuple[str, ...] = ()
    enabled: bool = True
    tags: dict[str, str] = field(default_factory=dict, hash=False)
    imagery_uri: str | None = None
    frame_sha256: str | None = None

    def to_row(self) -> dict[str, Any]:
        """A dict in :data:`CAMERA_SCHEMA`'s column order (``providers`` as a list)."""
        return {
            "camera_id": self.camera_id,
            "lat": self.lat,
            "lon": self.lon,
            "image_uri": self.image_uri,
            "name": self.name,
            "heading_deg": self.heading_deg,
            "radius_m": self.radius_m,
            "providers": list(self.providers),
            "enabled": self.enabled,
            "tags": dict(self.tags),
            "imagery_uri": self.imagery_uri,
            "frame_sha256": self.frame_sha256,
        }


@dataclass(frozen=True)
class RowError:
    """A bad row: ``row`` is its 0-based position in the file, ``camera_id`` its id as
    written (None when missing or not a string), ``reason`` every problem found, joined
    by "; "."""

    row: int
    camera_id: str | None
    reason: str
    fields: tuple[str, ...] = ()
    """The columns at fault, one per problem in ``reason`` (in the same order)."""

    @property
    def fixes(self) -> tuple[str, ...]:
        """How to fix each column in :attr:`fields` (:data:`FIXES`)."""
        return tuple(FIXES.get(f, "") for f in dict.fromkeys(self.fields))

    def __str__(self) -> str:
        who = f"camera {_show(self.camera_id)}" if self.camera_id is not None else "camera <no id>"
        return f"row {self.row} ({who}): {self.reason}"


@dataclass
class CameraCatalog:
    """What :func:`read_cameras` found: the good rows, in file order, and the bad ones."""

    source: str
    rows: list[CameraRow]
    errors: list[RowError]
    n_rows: int

    @property
    def ok(self) -> bool:
        return not self.errors

    def resolve(self, uri: str) -> str:
        """:func:`resolve_uri` against this catalog's file."""
        return resolve_uri(self.source, uri)


def resolve_uri(catalog_source: str, uri: str) -> str:
    """An ``image_uri``/``imagery_uri`` as an absolute path or URL. URLs and absolute paths
    are returned as they are; relative paths are joined to the folder of the catalog file
    ``catalog_source`` (a path or URL, e.g. ``cameras.catalog_uri`` in the database)."""
    if _URL_RE.match(uri) or os.path.isabs(uri):
        return uri
    if _URL_RE.match(catalog_source):
        return posixpath.join(catalog_source.rsplit("/", 1)[0], uri)
    return str(Path(catalog_source).resolve().parent / uri)


@functools.cache
def known_providers() -> frozenset[str]:
    """Provider names registered under the entry-point group ``planetcal.providers``.

    Read from package metadata only: no provider module is imported."""
    return frozenset(ep.name for ep in entry_points(group="planetcal.providers"))


# --- per-field checks: each returns (value, problem) -------------------------------------


def _number(value: Any, column: str, required: bool) -> tuple[float | None, str | None]:
    if value is None:
        return None, (f"{column} is missing" if required else None)
    if isinstance(value, bool):
        return None, f"{column} is not a number ({_show(value)})"
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return None, f"{column} is not a number ({_show(value)})"
    if not isinstance(value, int | float):
        return None, f"{column} is not a number ({_show(value)})"
    x = float(value)
    if not math.isfinite(x):
        return None, f"{column} is not finite ({x!r})"
    return x, None


def uri_problem(value: Any, column: str, folder: bool = False) -> str | None:
    """Why ``value`` is not a usable path or URL (None when it is).

    Accepted: a relative or absolute path, an http(s) URL with a host, or an fsspec URL
    (``file s3 gs gcs az abfs abfss memory``). ``folder`` allows a trailing "/"."""
    if value is None:
        return f"{column} is missing"
    if not isinstance(value, str):
        return f"{column} is not a string ({_show(value)})"
    if not value.strip():
        return f"{column} is empty"
    if len(value) > MAX_URI_CHARS:
        return f"{column} is {len(value)} characters long (at most {MAX_URI_CHARS})"
    if value != value.strip():
        return f"{column} has leading or trailing whitespace ({_show(value)})"
    if _CONTROL_RE.search(value) or _TEXT_CONTROL_RE.search(value):
        return f"{column} contains control characters ({_show(value)})"
    m = _URL_RE.match(value)
    if m:
        scheme = m.group(1).lower()
        rest = value[m.end() :]
        if scheme in _HTTP_SCHEMES:
            if " " in value:
                return f"{column} is a URL with spaces (percent-encode them): {_show(value)}"
            try:
                parts = urlsplit(value)
                _ = parts.port  # raises on a malformed port
            except ValueError as exc:
                return f"{column} is a malformed URL ({exc}): {_show(value)}"
            if not parts.hostname:
                return f"{column} is a URL without a host: {_show(value)}"
            if not folder and not parts.path.strip("/"):
                return f"{column} is a URL without a file path: {_show(value)}"
        elif scheme in _FSSPEC_SCHEMES:
            if not rest.strip("/"):
                return f"{column} is a {scheme}:// URL without a path: {_show(value)}"
        else:
            return (
                f"{column} has unsupported scheme {scheme!r} "
                f"(use a path or an http(s) URL): {_show(value)}"
            )
    elif _SCHEME_ONLY_RE.match(value):
        return f"{column} looks like a URL without '//' or a path with ':': {_show(value)}"
    if not folder and value.endswith("/"):
        return f"{column} ends with '/' (a folder, not an image file): {_show(value)}"
    return None


def _providers(value: Any, known: frozenset[str] | None) -> tuple[tuple[str, ...], str | None]:
    if value is None or (isinstance(value, str) and not value.strip()):
        return (), None
    # A comma-separated string is accepted for catalogs converted from CSV.
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, list | tuple):
        return (), f"providers is not a list of names ({_show(value)})"
    names: list[str] = []
    for item in items:
        if not isinstance(item, str) or not item.strip():
            return (), f"providers has an empty or non-string name ({_show(item)})"
        p = text_problem(item.strip(), "providers name", MAX_NAME_CHARS)
        if p:
            return (), p
        names.append(item.strip())
    if len(names) > MAX_TAGS:
        return (), f"providers lists {len(names)} names (at most {MAX_TAGS})"
    if known is not None:
        unknown = [n for n in names if n not in known]
        if unknown:
            return (), (
                f"unknown provider name(s) {', '.join(_show(u) for u in unknown)} "
                f"(known: {', '.join(sorted(known))})"
            )
    return tuple(dict.fromkeys(names)), None


_TRUE = {"true", "yes", "1"}
_FALSE = {"false", "no", "0"}


def _enabled(value: Any) -> tuple[bool, str | None]:
    if value is None:
        return True, None
    if isinstance(value, bool):
        return value, None
    if isinstance(value, int) and value in (0, 1):
        return bool(value), None
    if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
        return value.strip().lower() in _TRUE, None
    return True, f"enabled is not a boolean ({_show(value)})"


def _tags(value: Any) -> tuple[dict[str, str], str | None]:
    if value is None:
        return {}, None
    if isinstance(value, str):  # a JSON object written as text
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            return {}, f"tags is neither a map nor a JSON object ({_show(value)})"
    if isinstance(value, list):  # pyarrow returns a map as a list of (key, value) pairs
        try:
            value = dict(value)
        except (TypeError, ValueError):
            return {}, f"tags is not a map ({_show(value)})"
    if not isinstance(value, dict):
        return {}, f"tags is not a map ({_show(value)})"
    if len(value) > MAX_TAGS:
        return {}, f"tags has {len(value)} keys (at most {MAX_TAGS})"
    out: dict[str, str] = {}
    for k, v in value.items():
        if not isinstance(k, str):
            return {}, f"tags has a non-string key ({_show(k)})"
        text = "" if v is None else str(v)
        p = text_problem(k, "tags key", MAX_NAME_CHARS) or text_problem(
            text, f"tags value of {_show(k)}", MAX_TAG_VALUE_CHARS
        )
        if p:
            return {}, p
        out[k] = text
    return out, None


def _camera_id_problem(cid: Any) -> str | None:
    if cid is None:
        return "camera_id is missing"
    if not isinstance(cid, str):
        return f"camera_id is not a string ({_show(cid)})"
    if not cid:
        return "camera_id is empty"
    if len(cid) > 128:
        return f"camera_id is {len(cid)} characters long (at most 128)"
    if not CAMERA_ID_PATTERN.fullmatch(cid):
        bad = sorted({c for c in cid if not CAMERA_ID_PATTERN.fullmatch(c)})
        return f"camera_id has characters outside [A-Za-z0-9_.-]: {_show(''.join(bad))}"
    if cid[0] in ".-":
        # ".", ".." and ".x" name folders or hidden files; "-rf" reads as an option.
        return f"camera_id {cid!r} starts with {cid[0]!r}"
    return None


def check_row(
    raw: Mapping[str, Any], known: frozenset[str] | None = None
) -> tuple[CameraRow | None, list[tuple[str, str]]]:
    """Check one raw row (column name -> value). Returns the row, or None and every
    problem found as (column, message). Uniqueness of ``camera_id`` is the caller's
    business."""
    problems: list[tuple[str, str]] = []

    def add(column: str, problem: str | None) -> None:
        if problem:
            problems.append((column, problem))

    cid = raw.get("camera_id")
    add("camera_id", _camera_id_problem(cid))

    lat, p = _number(raw.get("lat"), "lat", True)
    add("lat", p)
    if not p and lat is not None and not -90.0 <= lat <= 90.0:
        add("lat", f"lat {lat!r} is outside [-90, 90]")
    lon, p = _number(raw.get("lon"), "lon", True)
    add("lon", p)
    if not p and lon is not None and not -180.0 <= lon <= 180.0:
        add("lon", f"lon {lon!r} is outside [-180, 180]")

    image_uri = raw.get("image_uri")
    add("image_uri", uri_problem(image_uri, "image_uri"))

    heading, p = _number(raw.get("heading_deg"), "heading_deg", False)
    add("heading_deg", p)
    if not p and heading is not None:
        if not -360.0 <= heading <= 360.0:
            add("heading_deg", f"heading_deg {heading!r} is outside [-360, 360]")
        else:
            # A compass azimuth: -90 and 270 are one direction; values in [0, 360) stay
            # exactly as written.
            heading %= 360.0
    radius, p = _number(raw.get("radius_m"), "radius_m", False)
    add("radius_m", p)
    if not p and radius is not None and radius <= 0:
        add("radius_m", f"radius_m {radius!r} is not positive")
    elif not p and radius is not None and radius > MAX_RADIUS_M:
        add("radius_m", f"radius_m {radius!r} is above {MAX_RADIUS_M:g} m")

    providers, p = _providers(raw.get("providers"), known)
    add("providers", p)
    enabled, p = _enabled(raw.get("enabled"))
    add("enabled", p)
    tags, p = _tags(raw.get("tags"))
    add("tags", p)

    imagery_uri = raw.get("imagery_uri")
    if imagery_uri is not None:
        add("imagery_uri", uri_problem(imagery_uri, "imagery_uri", folder=True))

    sha = raw.get("frame_sha256")
    if sha is not None and not (isinstance(sha, str) and _SHA256_RE.fullmatch(sha)):
        add("frame_sha256", f"frame_sha256 is not 64 hex digits ({_show(sha)})")

    name = raw.get("name")
    if name is not None:
        add("name", text_problem(str(name), "name", MAX_NAME_CHARS))
    if problems:
        return None, problems
    assert isinstance(cid, str) and isinstance(image_uri, str)
    assert lat is not None and lon is not None
    return (
        CameraRow(
            camera_id=cid,
            lat=lat,
            lon=lon,
            image_uri=image_uri,
            name=None if name is None else str(name),
            heading_deg=heading,
            radius_m=DEFAULT_RADIUS_M if radius is None else radius,
            providers=providers,
            enabled=enabled,
            tags=tags,
            imagery_uri=imagery_uri,
            frame_sha256=sha.lower() if isinstance(sha, str) else None,
        ),
        [],
    )


def validate_row(
    raw: Mapping[str, Any], known: frozenset[str] | None = None
) -> tuple[CameraRow | None, list[str]]:
    """:func:`check_row` with the problems as messages only (each starts with its column)."""
    row, problems = check_row(raw, known)
    return row, [msg for _, msg in problems]


def validate_rows(
    raws: Iterable[Mapping[str, Any]], known: frozenset[str] | None = None
) -> tuple[list[CameraRow], list[RowError]]:
    """Check rows in order; a repeated ``camera_id`` is an error on every row after the
    first that carries it (the first keeps the id)."""
    good: list[CameraRow] = []
    errors: list[RowError] = []
    first_row: dict[str, int] = {}
    for i, raw in enumerate(raws):
        row, problems = check_row(raw, known)
        cid = raw.get("camera_id")
        if isinstance(cid, str):
            if cid in first_row:
                problems.append(
                    ("camera_id", f"duplicate camera_id (first at row {first_row[cid]})")
                )
                row = None
            else:
                first_row[cid] = i
        if row is None:
            errors.append(
                RowError(
                    i,
                    cid if isinstance(cid, str) else None,
                    "; ".join(msg for _, msg in problems),
                    tuple(col for col, _ in problems),
                )
            )
        else:
            good.append(row)
    return good, errors


SHOWN_ERRORS = 50
"""How many bad rows a person is shown before the summary (the rest go to the report)."""

REPORT_COLUMNS: tuple[str, ...] = ("row", "camera_id", "fields", "reason", "fix")


def error_summary(errors: Iterable[RowError]) -> dict[str, int]:
    """How many bad rows each column spoiled, commonest first."""
    counts: dict[str, int] = {}
    for e in errors:
        for f in dict.fromkeys(e.fields or ("row",)):
            counts[f] = counts.get(f, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def write_error_report(errors: Iterable[RowError], path: str | os.PathLike[str]) -> Path:
    """Write every bad row to a CSV file (:data:`REPORT_COLUMNS`: 0-based row, camera_id,
    the columns at fault, the reason and how to fix it), atomically; returns the path."""
    import csv

    dest = Path(path)

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            w = csv.writer(f)
            w.writerow(REPORT_COLUMNS)
            for e in errors:
                cid = "" if e.camera_id is None else e.camera_id[: _SHOWN_CHARS * 4]
                w.writerow([e.row, cid, " ".join(dict.fromkeys(e.fields)), e.reason,
                            "; ".join(x for x in e.fixes if x)])  # fmt: skip

    atomic_write(dest, write)
    return dest


def _provider_names(providers: Collection[str] | None) -> frozenset[str] | None:
    if providers is not None:
        return frozenset(providers)
    known = known_providers()
    if not known:
        # Without installed metadata there is nothing to check against; rejecting every
        # row would hide the real problem.
        log.warning(
            "no providers registered under entry points 'planetcal.providers' "
            "(is planetcal installed? pip install -e .); provider names are not checked"
        )
        return None
    return known


def read_table(uri: str | os.PathLike[str]) -> pa.Table:
    """The raw Parquet table at a local path or fsspec URL; :class:`CatalogFileError`
    when it cannot be read or lacks a required column."""
    source = os.fspath(uri)
    try:
        fs, path = fsspec.core.url_to_fs(source)
        with fs.open(path, "rb") as f:
            table = pq.read_table(f)
    except FileNotFoundError as exc:
        raise CatalogFileError(f"camera catalog {source!r} does not exist") from exc
    except ImportError as exc:  # e.g. s3:// without s3fs installed
        raise CatalogFileError(
            f"camera catalog {source!r} needs an fsspec backend that is not installed: {exc}"
        ) from exc
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise CatalogFileError(
            f"camera catalog {source!r} cannot be read as Parquet: {exc}"
        ) from exc
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise CatalogFileError(
            f"camera catalog {source!r} lacks required column(s) {', '.join(missing)} "
            f"(required: {', '.join(REQUIRED_COLUMNS)}; found: "
            f"{', '.join(table.column_names) or 'none'})"
        )
    for name in REQUIRED_COLUMNS:
        dtype = table.schema.field(name).type
        if pa.types.is_dictionary(dtype):
            dtype = dtype.value_type
        text = pa.types.is_string(dtype) or pa.types.is_large_string(dtype)
        # A whole column of the wrong type is one file problem, not one per row. Numbers
        # written as text are accepted (and checked per row).
        fits = pa.types.is_null(dtype) or text
        if name in ("lat", "lon"):
            fits = fits or pa.types.is_integer(dtype) or pa.types.is_floating(dtype)
        if not fits:
            want = "a string" if name in ("camera_id", "image_uri") else "a number"
            raise CatalogFileError(
                f"camera catalog {source!r}: column {name} has type {dtype}, expected {want} "
                f"column (see catalog.cameras.CAMERA_SCHEMA)"
            )
    return table


def read_cameras(
    uri: str | os.PathLike[str], providers: Collection[str] | None = None
) -> CameraCatalog:
    """Read and check a camera catalog from a local path or any fsspec URL.

    ``providers`` overrides the known provider names (default: the installed entry points).
    Raises :class:`CatalogFileError` only for file-level problems; bad rows are returned in
    ``.errors`` and the good ones in ``.rows``."""
    source = os.fspath(uri)
    table = read_table(source)
    known_cols = set(CAMERA_SCHEMA.names)
    extra = [c for c in table.column_names if c not in known_cols]
    if extra:
        log.info("camera catalog %s: ignoring unknown column(s) %s", source, ", ".join(extra))
    raws = table.select([c for c in table.column_names if c in known_cols]).to_pylist()
    rows, errors = validate_rows(raws, _provider_names(providers))
    log.info(
        "camera catalog %s: %d rows, %d good, %d bad", source, len(raws), len(rows), len(errors)
    )
    return CameraCatalog(source=source, rows=rows, errors=errors, n_rows=len(raws))


def cameras_table(rows: Iterable[CameraRow]) -> pa.Table:
    """Rows as an Arrow table in :data:`CAMERA_SCHEMA`."""
    return pa.Table.from_pylist([r.to_row() for r in rows], schema=CAMERA_SCHEMA)


def write_cameras(
    rows: Iterable[CameraRow | Mapping[str, Any]],
    path: str | os.PathLike[str],
    providers: Collection[str] | None = None,
) -> str:
    """Write a valid camera catalog to a local path (atomically: temp file + rename) or an
    fsspec URL. Mappings are checked like :func:`read_cameras` does; any bad row raises
    :class:`CatalogValidationError` listing all of them and nothing is written."""
    dest = os.fspath(path)
    items = list(rows)
    raws = [r.to_row() if isinstance(r, CameraRow) else dict(r) for r in items]
    good, errors = validate_rows(raws, _provider_names(providers))
    if errors:
        raise CatalogValidationError(errors)
    table = cameras_table(good)
    fs, fpath = fsspec.core.url_to_fs(dest)
    if isinstance(fs, LocalFileSystem):
        atomic_write(Path(fpath), lambda tmp: pq.write_table(table, tmp))
    else:
        # Readers never see a half-written object: write a temporary key, then move it.
        tmp_key = f"{fpath}.{uuid.uuid4().hex}.tmp"
        with fs.open(tmp_key, "wb") as f:
            pq.write_table(table, f)
        fs.mv(tmp_key, fpath)
    log.info("wrote %d cameras to %s", len(good), dest)
    return dest
