"""The ``local`` provider: a folder of images with an optional ``images.csv``.

Folder format (DESIGN.md, "Local provider folder")::

    ROOT/images/<name>          the pixels (JPEG/PNG), ``name`` may contain sub-folders
    ROOT/images.csv             optional; columns name, lat, lon, alt, camera_type,
                                heading_deg, pitch_deg, roll_deg, fx, fy, cx, cy,
                                captured_at (all but name optional; also licence,
                                attribution, sequence_id)

Where a column is empty (or there is no ``images.csv`` at all) the image's EXIF fills
in GPS latitude/longitude/altitude, ``GPSImgDirection`` as heading, ``DateTimeOriginal``
as capture time and the focal length (from ``FocalLengthIn35mmFilm`` as
``f35 / 36 * max(width, height)``, else from ``FocalLength`` and the focal-plane
resolution). Without a CSV every image with EXIF GPS is a record; with a CSV, its rows
are. ``camera_type`` defaults to ``spherical`` for 2:1 images and ``perspective``
otherwise. A bad row is logged and listed in :attr:`LocalProvider.errors`; the other rows
are kept.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar

import exifread
import numpy as np

from planetcal.tasks.geo import haversine_m
from planetcal.tasks.imagery.providers.base import CameraType, ImageryRecord, ProviderError
from planetcal.tasks.imagery.providers.images import ImageLimits, image_size, validate_image_file
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

CSV_NAME = "images.csv"
IMAGES_DIR = "images"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp")
CSV_COLUMNS = (
    "name",
    "lat",
    "lon",
    "alt",
    "camera_type",
    "heading_deg",
    "pitch_deg",
    "roll_deg",
    "fx",
    "fy",
    "cx",
    "cy",
    "captured_at",
    "capture_height_m",
    "capture_height_sigma_m",
)
CAMERA_TYPES: tuple[CameraType, ...] = ("spherical", "perspective", "cubemap")


@dataclass(frozen=True)
class FolderRowError:
    """One image the folder could not describe: its name and why."""

    name: str
    reason: str


@dataclass(frozen=True)
class ExifInfo:
    """What EXIF says about one image (None where it says nothing)."""

    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    heading_deg: float | None = None
    captured_at: datetime | None = None
    focal_px: float | None = None


def _ratio(v: Any) -> float:
    if hasattr(v, "num") and hasattr(v, "den"):
        return float(v.num) / float(v.den) if v.den else float("nan")
    return float(v)


def _dms(tag: Any) -> float:
    vals = [_ratio(x) for x in tag.values]
    deg = (
        vals[0]
        + (vals[1] / 60.0 if len(vals) > 1 else 0.0)
        + (vals[2] / 3600.0 if len(vals) > 2 else 0.0)
    )
    return deg


def _exif_datetime(s: str) -> datetime | None:
    try:
        dt = datetime.strptime(s.strip(), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    # EXIF times are local without a zone; treated as UTC (documented) so that all
    # capture times compare.
    return dt.replace(tzinfo=UTC)


def read_exif(path: Path, width: int, height: int) -> ExifInfo:
    """GPS, heading, capture time and focal (pixels) from an image's EXIF."""
    try:
        with path.open("rb") as fp:
            tags = exifread.process_file(fp, details=False)
    except Exception as exc:  # exifread raises assorted errors on odd files
        log.debug("no EXIF in %s: %s", path, exc)
        return ExifInfo()
    lat = lon = alt = heading = focal = None
    try:
        if "GPS GPSLatitude" in tags and "GPS GPSLongitude" in tags:
            lat = _dms(tags["GPS GPSLatitude"])
            lon = _dms(tags["GPS GPSLongitude"])
            if str(tags.get("GPS GPSLatitudeRef", "N")).strip().upper().startswith("S"):
                lat = -lat
            if str(tags.get("GPS GPSLongitudeRef", "E")).strip().upper().startswith("W"):
                lon = -lon
        if "GPS GPSAltitude" in tags:
            alt = _ratio(tags["GPS GPSAltitude"].values[0])
            ref = tags.get("GPS GPSAltitudeRef")
            if ref is not None and ref.values and int(ref.values[0]) == 1:
                alt = -alt
        if "GPS GPSImgDirection" in tags:
            heading = _ratio(tags["GPS GPSImgDirection"].values[0]) % 360.0
        f35 = tags.get("EXIF FocalLengthIn35mmFilm")
        if f35 is not None and f35.values and _ratio(f35.values[0]) > 0:
            focal = _ratio(f35.values[0]) / 36.0 * max(width, height)
        elif "EXIF FocalLength" in tags and "EXIF FocalPlaneXResolution" in tags:
            f_mm = _ratio(tags["EXIF FocalLength"].values[0])
            res = _ratio(tags["EXIF FocalPlaneXResolution"].values[0])
            unit_tag = tags.get("EXIF FocalPlaneResolutionUnit")
            unit = int(unit_tag.values[0]) if unit_tag is not None and unit_tag.values else 2
            mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0}.get(unit, 25.4)
            if f_mm > 0 and res > 0:
                focal = f_mm * res / mm_per_unit
    except (ValueError, IndexError, ZeroDivisionError, TypeError) as exc:
        log.warning("unreadable EXIF GPS/focal in %s: %s", path, exc)
    captured = None
    for key in ("EXIF DateTimeOriginal", "Image DateTime"):
        if key in tags:
            captured = _exif_datetime(str(tags[key]))
            if captured:
                break
    if (captured is None or heading is None) and "Image ImageDescription" in tags:
        # Mapillary's capture apps wrote their metadata as JSON into ImageDescription.
        m_time, m_heading = _mapillary_description(str(tags["Image ImageDescription"]))
        captured = captured or m_time
        heading = heading if heading is not None else m_heading
    return ExifInfo(lat, lon, alt, heading, captured, focal)


def _mapillary_description(text: str) -> tuple[datetime | None, float | None]:
    try:
        d = json.loads(text)
    except ValueError:
        return None, None
    if not isinstance(d, dict):
        return None, None
    captured = None
    t = d.get("MAPCaptureTime")
    if isinstance(t, str):
        try:
            captured = datetime.strptime(t[:19], "%Y_%m_%d_%H_%M_%S").replace(tzinfo=UTC)
        except ValueError:
            captured = None
    heading = None
    ch = d.get("MAPCompassHeading")
    if isinstance(ch, dict) and isinstance(ch.get("TrueHeading"), int | float):
        heading = float(ch["TrueHeading"]) % 360.0
    return captured, heading


def _float(row: dict[str, str | None], key: str) -> float | None:
    v = (row.get(key) or "").strip()
    if not v:
        return None
    try:
        f = float(v)
    except ValueError as exc:
        raise ValueError(f"column {key!r} is not a number: {v!r}") from exc
    if not np.isfinite(f):
        raise ValueError(f"column {key!r} is not finite: {v!r}")
    return f


def _datetime(v: str | None) -> datetime | None:
    v = (v or "").strip()
    if not v:
        return None
    try:
        dt = datetime.fromisoformat(v)
    except ValueError as exc:
        raise ValueError(f"column 'captured_at' is not an ISO 8601 time: {v!r}") from exc
    return dt if dt.tzinfo else dt.replace(tzinfo=UTC)


class LocalProvider:
    """Images in a local folder (smartphone captures, exported imagery).

    ``root`` is the folder holding ``images/`` (and optionally ``images.csv``).
    """

    name: ClassVar[str] = "local"
    opt_in: ClassVar[bool] = False
    credential_env: ClassVar[tuple[str, ...]] = ()
    licence_default: ClassVar[str | None] = None
    # The files are local already: nothing to cache.
    cache_metadata: ClassVar[bool] = False
    cache_pixels: ClassVar[bool] = False

    def __init__(self, root: str | os.PathLike[str], limits: ImageLimits | None = None) -> None:
        self.root = Path(root).expanduser().resolve()
        self.limits = limits or ImageLimits()
        if not self.root.is_dir():
            raise ProviderError(
                f"{self.name}: imagery folder {self.root} does not exist; point the camera's "
                "imagery_uri (or --imagery) at a folder holding images/ and images.csv"
            )
        if not (self.root / IMAGES_DIR).is_dir():
            raise ProviderError(
                f"{self.name}: {self.root} has no {IMAGES_DIR}/ folder; put the pictures in "
                f"{self.root / IMAGES_DIR} (and their positions in {self.root / CSV_NAME})"
            )
        self.errors: list[FolderRowError] = []

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r})"

    # --- index -----------------------------------------------------------------------

    @cached_property
    def records(self) -> list[ImageryRecord]:
        """All images of the folder that have a position (read once)."""
        csv_path = self.root / CSV_NAME
        rows: list[dict[str, str | None]]
        if csv_path.is_file():
            with csv_path.open(newline="", encoding="utf-8-sig") as fp:
                reader = csv.DictReader(fp)
                if reader.fieldnames is None or "name" not in reader.fieldnames:
                    raise ProviderError(
                        f"{self.name}: {csv_path} needs a header row with at least the column "
                        f"'name' (known columns: {', '.join(CSV_COLUMNS)})"
                    )
                rows = list(reader)
        else:
            images = self.root / IMAGES_DIR
            rows = [
                {"name": p.relative_to(images).as_posix()}
                for p in sorted(images.rglob("*"))
                if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
            ]
        out: list[ImageryRecord] = []
        seen: set[str] = set()
        for i, row in enumerate(rows):
            name = (row.get("name") or "").strip()
            try:
                if not name:
                    raise ValueError(f"row {i + 1} has an empty 'name'")
                if name in seen:
                    raise ValueError("listed twice")
                seen.add(name)
                out.append(self._record(name, row))
            except (ValueError, OSError) as exc:
                err = FolderRowError(name or f"<row {i + 1}>", str(exc))
                self.errors.append(err)
                log.warning(
                    "%s: skipping image %s in %s: %s", self.name, err.name, self.root, err.reason
                )
        log.info(
            "%s: %d images in %s (%d skipped)", self.name, len(out), self.root, len(self.errors)
        )
        return out

    def _record(self, name: str, row: dict[str, str | None]) -> ImageryRecord:
        path = (self.root / IMAGES_DIR / name).resolve()
        if not path.is_relative_to(self.root / IMAGES_DIR):
            raise ValueError(f"name {name!r} points outside {IMAGES_DIR}/")
        if not path.is_file():
            raise ValueError(f"file {path} not found")
        try:
            width, height = image_size(path)
        except Exception as exc:
            raise ValueError(f"not a readable image ({exc})") from exc
        lat, lon, alt = _float(row, "lat"), _float(row, "lon"), _float(row, "alt")
        heading = _float(row, "heading_deg")
        fx, fy, cx, cy = (_float(row, k) for k in ("fx", "fy", "cx", "cy"))
        captured = _datetime(row.get("captured_at"))
        extra: dict[str, Any] = {}
        # The capture camera's height above the road, the reconstruction's scale cue.
        for key in ("capture_height_m", "capture_height_sigma_m"):
            value = _float(row, key)
            if value is not None:
                if not value > 0:
                    raise ValueError(f"{key} must be > 0 metres, got {value}")
                extra[key] = value
        needs_exif = (
            lat is None or lon is None or alt is None or heading is None or captured is None
        )
        cam_type_s = (row.get("camera_type") or "").strip().lower()
        if cam_type_s and cam_type_s not in CAMERA_TYPES:
            raise ValueError(f"camera_type {cam_type_s!r} is not one of {', '.join(CAMERA_TYPES)}")
        camera_type: CameraType = (
            cam_type_s  # type: ignore[assignment]
            if cam_type_s
            else ("spherical" if width == 2 * height else "perspective")
        )
        if camera_type == "perspective" and fx is None:
            needs_exif = True
        if needs_exif:
            ex = read_exif(path, width, height)
            if lat is None and lon is None and ex.lat is not None:
                lat, lon = ex.lat, ex.lon
                extra["position_source"] = "exif"
            alt = alt if alt is not None else ex.alt
            heading = heading if heading is not None else ex.heading_deg
            captured = captured or ex.captured_at
            if camera_type == "perspective" and fx is None and ex.focal_px is not None:
                fx = fy = ex.focal_px
                # EXIF knows no principal point: assume the image centre (+0.5 convention
                # puts it at width / 2).
                cx = cx if cx is not None else width / 2.0
                cy = cy if cy is not None else height / 2.0
                extra["intrinsics_source"] = "exif"
        if lat is None or lon is None:
            raise ValueError("no position: lat/lon columns empty and no EXIF GPS")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise ValueError(f"position out of range: lat={lat}, lon={lon}")
        if fx is not None and fy is None:
            fy = fx
        if camera_type == "spherical" and width != 2 * height:
            raise ValueError(f"camera_type spherical needs a 2:1 image, got {width}x{height}")
        return ImageryRecord(
            provider=self.name,
            image_id=name,
            lat=lat,
            lon=lon,
            alt=alt,
            captured_at=captured,
            camera_type=camera_type,
            heading_deg=heading,
            pitch_deg=_float(row, "pitch_deg"),
            roll_deg=_float(row, "roll_deg"),
            width=width,
            height=height,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            sequence_id=(row.get("sequence_id") or "").strip() or None,
            licence=(row.get("licence") or "").strip() or self.licence_default,
            attribution=(row.get("attribution") or "").strip() or None,
            uri=str(path),
            extra=extra,
        )

    # --- ImageryProvider -------------------------------------------------------------

    def search(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        """Images within ``radius_m`` metres of (lat, lon), nearest first."""
        recs = self.records
        if not recs:
            return []
        d = haversine_m(lat, lon, np.array([r.lat for r in recs]), np.array([r.lon for r in recs]))
        order = np.argsort(d, kind="stable")
        return [recs[i] for i in order if d[i] <= radius_m]

    def fetch(self, record: ImageryRecord, dest: Path) -> Path:
        """Copy the image into folder ``dest`` after checking it decodes."""
        if not record.uri:
            raise ProviderError(f"{self.name}: record {record.image_id} has no uri")
        src = Path(record.uri)
        what = f"{self.name} image {record.image_id}"
        validate_image_file(src, what, self.limits)
        dest = Path(dest)
        dest.mkdir(parents=True, exist_ok=True)
        target = dest / safe_file_name(record.image_id, src.suffix)
        if target.exists() and target.resolve() == src.resolve():
            return target
        if target.exists() and target.stat().st_size == src.stat().st_size:
            return target
        # A copy, not a link: stages that rewrite files in place must not touch the source.
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
        shutil.copyfile(src, tmp)
        os.replace(tmp, target)
        return target


def safe_file_name(image_id: str, suffix: str = ".jpg") -> str:
    """A file name for an image id: path separators and odd characters replaced."""
    keep = "".join(c if (c.isalnum() or c in "._-") else "_" for c in image_id.replace("/", "__"))
    keep = keep.lstrip(".") or "image"
    if suffix and not keep.lower().endswith(suffix.lower()):
        keep += suffix
    return keep
