"""The site's input imagery: checked, named and ordered before anything is cut.

Each (record, file) pair becomes an :class:`_Image` (a panorama, equirectangular or a cube
map, or a perspective photo) with a safe group id unique in the site, or is skipped with its
reason; the site's ENU origin defaults to the images' mean position at road level.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.imagery.panorama import CUBE_FACES
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


@dataclass
class _Image:
    """One usable input image; a panorama is equirectangular or a cube map (one rig frame
    either way)."""

    record: ImageryRecord
    path: Path
    group: str  # a safe id, unique in the site
    kind: Literal["panorama", "photo"]
    date: str


def _iso(rec: ImageryRecord) -> str | None:
    return rec.captured_at.isoformat() if rec.captured_at else None


def _safe_id(image_id: str, taken: set[str]) -> str:
    base = "".join(c if (c.isalnum() or c in "._-") else "_" for c in image_id.replace("/", "__"))
    base = base.lstrip(".") or "image"
    out, k = base, 1
    while out in taken:
        k += 1
        out = f"{base}~{k}"
    taken.add(out)
    return out


def load_rgb(path: Path) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB; raises ValueError naming the file if it is corrupt or truncated."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                im.load()
                return np.asarray(im.convert("RGB"))
    except Exception as exc:
        raise ValueError(f"cannot decode image {path}: {exc}; re-fetch or remove it") from exc


def _check_inputs(
    images: list[tuple[ImageryRecord, Path]],
) -> tuple[list[_Image], list[dict[str, str]]]:
    """The usable images, in input order, and the skipped ones as ``{image_id, reason}``
    (no GPS position, a missing or unreadable file, an unknown camera type, a panorama that
    is not 2:1 or a cube map that is not six square faces)."""
    usable: list[_Image] = []
    skipped: list[dict[str, str]] = []
    taken: set[str] = set()
    for rec, path in images:
        why = ""
        if rec.lat is None or rec.lon is None or not np.isfinite([rec.lat, rec.lon]).all():
            why = "no GPS position"
        elif not Path(path).is_file():
            why = f"file {path} not found"
        elif rec.camera_type not in ("spherical", "perspective", "cubemap"):
            why = f"camera type {rec.camera_type!r} is not spherical, cubemap or perspective"
        else:
            try:
                with Image.open(path) as im:
                    w, h = im.size
                if rec.camera_type == "spherical" and w != 2 * h:
                    why = f"panorama is {w}x{h}, not 2:1 equirectangular"
                elif rec.camera_type == "cubemap":
                    why = _cube_layout_problem(rec, w, h)
            except Exception as exc:
                why = f"not a readable image ({exc})"
        if why:
            log.warning("skipping %s (%s): %s", rec.image_id, path, why)
            skipped.append({"image_id": rec.image_id, "reason": why})
            continue
        kind: Literal["panorama", "photo"] = (
            "photo" if rec.camera_type == "perspective" else "panorama"
        )
        date = (
            (rec.captured_at.date().isoformat() if rec.captured_at else "")
            + "|"
            + (rec.sequence_id or "")
        )
        usable.append(_Image(rec, Path(path), _safe_id(rec.image_id, taken), kind, date))
    return usable, skipped


def cube_face_order(rec: ImageryRecord) -> tuple[str, ...]:
    """The faces of a ``cubemap`` record's strip, left to right: the record's
    ``extra["face_order"]`` (Bing writes it) or :data:`planetcal.tasks.imagery.panorama.CUBE_FACES`."""
    order = rec.extra.get("face_order") or CUBE_FACES
    return tuple(str(f) for f in order)


def _cube_layout_problem(rec: ImageryRecord, w: int, h: int) -> str:
    """Why a ``cubemap`` file of w x h pixels cannot be read as six faces ('' if it can)."""
    order = cube_face_order(rec)
    if sorted(order) != sorted(CUBE_FACES):
        return f"cube map face order {list(order)} is not a permutation of {list(CUBE_FACES)}"
    if w != 6 * h:
        return (
            f"cube map is {w}x{h}, not six square faces side by side (6:1, faces "
            f"{', '.join(order)})"
        )
    return ""


def default_origin(images: list[_Image], camera_height_m: float) -> EnuFrame:
    """The mean GPS position, at road level below the panoramas' mean altitude."""
    lat = float(np.mean([i.record.lat for i in images]))
    lon = float(np.mean([i.record.lon for i in images]))
    alts = [i.record.alt for i in images if i.record.alt is not None]
    alt = (
        float(np.mean(alts))
        - (camera_height_m if any(i.kind == "panorama" for i in images) else 0.0)
        if alts
        else 0.0
    )
    return EnuFrame(lat, lon, alt)


def canonical_image_order(item: tuple[ImageryRecord, Path]) -> tuple[str, str, str, str]:
    """Sort key of one (record, file) pair: provider, image id, capture time, file path."""
    rec, path = item
    return (rec.provider, rec.image_id, _iso(rec) or "", str(path))
