"""Checks on image bytes before anything downstream trusts them.

Every provider runs its pixels through :func:`validate_image_bytes` (downloads) or
:func:`validate_image_file` (files on disk): the content type must be an image type, the
size must be within limits, the header must declare at most ``max_pixels`` pixels (the
guard against decompression bombs: a 50 kB PNG can declare 100 000 x 100 000 pixels) and
the whole image must decode (a truncated JPEG fails here, not in feature extraction).
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from PIL import Image

from planetcal.tasks.imagery.providers.base import ProviderError

# Largest panoramas in the wild are ~16384 x 8192 (Google zoom 5 is 16384 x 8192).
DEFAULT_MAX_PIXELS = 16384 * 8192
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
IMAGE_CONTENT_TYPES = ("image/jpeg", "image/jpg", "image/png", "image/webp", "image/tiff")


class InvalidImageError(ProviderError):
    """Bytes that are not an acceptable image (type, size, truncation, bomb)."""


@dataclass(frozen=True)
class ImageLimits:
    """Limits applied to every image: total pixels (width x height) and bytes."""

    max_pixels: int = DEFAULT_MAX_PIXELS
    max_bytes: int = DEFAULT_MAX_BYTES


def check_content_type(content_type: str | None, what: str) -> None:
    """Raise :class:`InvalidImageError` unless ``content_type`` is an image type."""
    base = (content_type or "").split(";")[0].strip().lower()
    if base not in IMAGE_CONTENT_TYPES:
        raise InvalidImageError(
            f"{what}: expected an image content type ({', '.join(IMAGE_CONTENT_TYPES)}), "
            f"got {content_type!r}; the service returned something else (an error page?)"
        )


def _decode(fp: IO[bytes], what: str, limits: ImageLimits) -> tuple[int, int]:
    try:
        with warnings.catch_warnings():
            # Our own pixel limit replaces PIL's DecompressionBombWarning.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(fp) as im:
                width, height = im.size
                if width * height > limits.max_pixels:
                    raise InvalidImageError(
                        f"{what}: {width}x{height} = {width * height} pixels exceeds the limit "
                        f"of {limits.max_pixels} (decompression-bomb guard); raise "
                        "ImageLimits.max_pixels if this image is genuine"
                    )
                # load() decodes every pixel, so truncated files fail here.
                im.load()
    except InvalidImageError:
        raise
    except Image.DecompressionBombError as exc:
        raise InvalidImageError(
            f"{what}: image declares too many pixels (decompression-bomb guard: {exc})"
        ) from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise InvalidImageError(f"{what}: not a decodable image ({exc})") from exc
    return int(width), int(height)


def validate_image_bytes(
    data: bytes,
    what: str,
    content_type: str | None = None,
    limits: ImageLimits | None = None,
    check_type: bool = True,
) -> tuple[int, int]:
    """Validate downloaded image bytes; return (width, height) in pixels.

    ``what`` names the image in error messages (provider and image id, never a URL with
    credentials in it).
    """
    limits = limits or ImageLimits()
    if check_type:
        check_content_type(content_type, what)
    if len(data) == 0:
        raise InvalidImageError(f"{what}: empty body")
    if len(data) > limits.max_bytes:
        raise InvalidImageError(
            f"{what}: {len(data)} bytes exceeds the limit of {limits.max_bytes} bytes"
        )
    return _decode(io.BytesIO(data), what, limits)


def validate_image_file(
    path: Path, what: str | None = None, limits: ImageLimits | None = None
) -> tuple[int, int]:
    """Validate an image file on disk; return (width, height) in pixels."""
    limits = limits or ImageLimits()
    what = what or str(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InvalidImageError(f"{what}: cannot read {path} ({exc})") from exc
    if size > limits.max_bytes:
        raise InvalidImageError(
            f"{what}: {size} bytes exceeds the limit of {limits.max_bytes} bytes"
        )
    with path.open("rb") as fp:
        return _decode(fp, what, limits)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the header only, without decoding the pixels."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
