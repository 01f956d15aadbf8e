"""A traffic camera's frame: how it is fetched and judged (:class:`FrameConfig`), why one is
refused (:data:`FrameReason`, :class:`FrameError`), and the checks that refuse garbage.

A camera that is offline often still answers with *something*, and calibrating on it
would produce confident nonsense, so a fetched frame is judged (:func:`judge_frame`):

* ``too_small`` / ``too_large``: fewer than ``min_side_px`` on a side, more than
  ``max_pixels`` in all;
* ``blank``: black, grey or white (grey-level standard deviation below ``min_std``);
* ``placeholder``: a "camera offline" card: most of the image uniform, with a little text
  (fraction of flat blocks above ``max_flat_fraction``), or a known placeholder's sha256;
* ``frozen``: byte-identical (sha256) to the previous fetch of this camera (live URLs and
  streams only: a local still file is the same on every run by nature).

Every failure, of fetching (:mod:`planetcal.tasks.imagery.frames`) or of these checks, raises
:class:`FrameError` with a short ``reason`` code (for the calibration record's reason) and
a detail naming the camera's URL with credentials and query removed (:func:`redact_uri`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal
from urllib.parse import urlsplit

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks import __version__

FrameReason = Literal[
    "unsupported_uri",
    "missing_file",
    "network",
    "timeout",
    "http_status",
    "too_large",
    "html_page",
    "not_image",
    "too_small",
    "stream",
    "blank",
    "placeholder",
    "frozen",
]


def allowed_hosts_from_env() -> tuple[str, ...] | None:
    """Hosts from ``PLANETCAL_ALLOWED_HOSTS`` (comma-separated), or None (any host) if unset."""
    from planetcal.tasks.settings import env_value

    raw = env_value("PLANETCAL_ALLOWED_HOSTS")
    if raw is None:
        return None
    return tuple(h.strip() for h in raw.split(",") if h.strip())


@dataclass(frozen=True)
class FrameConfig:
    """How frames are fetched and judged.

    Times in seconds, sizes in bytes or pixels; grey levels are 0-255 on the frame shrunk so
    its long side is ``analysis_px`` (so thresholds do not depend on resolution).
    """

    connect_timeout_s: float = 5.0
    read_timeout_s: float = 15.0
    attempts: int = 3  # total tries of one URL (1 = no retry)
    backoff_s: float = 0.5  # first retry wait; doubles each time
    max_backoff_s: float = 8.0
    max_bytes: int = 25 * 1024 * 1024
    max_pixels: int = 8192 * 8192
    min_side_px: int = 64
    stream_timeout_s: float = 30.0  # hard limit on decoding one frame from a stream
    deadline_s: float = 120.0  # hard limit on one download, every attempt and redirect included
    hls_backend: Literal["auto", "ffmpeg", "opencv"] = "auto"
    ffmpeg_binary: str = "ffmpeg"
    analysis_px: int = 320
    min_std: float = 3.0
    flat_block_px: int = 8
    flat_block_std: float = 1.0
    max_flat_fraction: float = 0.85
    placeholder_sha256: tuple[str, ...] = ()
    # None: any host. A tuple: only these host names/addresses may be contacted (tests and
    # sandboxed runs pass ("127.0.0.1", "localhost") so that no worker process can reach
    # the internet, whatever its socket policy).
    # Default from PLANETCAL_ALLOWED_HOSTS (comma-separated), so a sandboxed run can fence
    # every worker without passing a config through the flow.
    allowed_hosts: tuple[str, ...] | None = field(default_factory=lambda: allowed_hosts_from_env())
    user_agent: str = f"planetcal/{__version__} (traffic camera calibration)"


class FrameError(RuntimeError):
    """A frame could not be fetched or is garbage. ``reason`` is a :data:`FrameReason` code."""

    def __init__(self, reason: FrameReason, detail: str, uri: str = "") -> None:
        self.reason: FrameReason = reason
        self.detail = detail
        self.uri = redact_uri(uri) if uri else ""
        where = f" [{self.uri}]" if self.uri else ""
        super().__init__(f"frame {reason}: {detail}{where}")


def redact_uri(uri: str) -> str:
    """``uri`` without user:password and query string (which may hold API keys)."""
    try:
        parts = urlsplit(uri)
        if parts.scheme in ("http", "https", "rtsp", "rtmp", "ftp"):
            host = parts.hostname or ""
            port = f":{parts.port}" if parts.port else ""
            return f"{parts.scheme}://{host}{port}{parts.path}" + ("?…" if parts.query else "")
    except ValueError:
        return "<malformed URL>"
    return uri


def frame_statistics(img: NDArray[Any], cfg: FrameConfig) -> tuple[float, float, float]:
    """(mean, std, flat_fraction) of a frame (H, W) grey or (H, W, 3) BGR, uint8.

    The frame is shrunk so its long side is ``cfg.analysis_px``; ``flat_fraction`` is the
    share of ``flat_block_px`` square blocks whose grey-level std is below ``flat_block_std``.
    """
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    h, w = grey.shape[:2]
    scale = cfg.analysis_px / max(h, w)
    if scale < 1.0:
        grey = cv2.resize(
            grey, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA
        )
    g = grey.astype(np.float32)
    b = cfg.flat_block_px
    hh, ww = (g.shape[0] // b) * b, (g.shape[1] // b) * b
    if hh == 0 or ww == 0:
        return float(g.mean()), float(g.std()), 1.0
    blocks = g[:hh, :ww].reshape(hh // b, b, ww // b, b).std(axis=(1, 3))
    return float(g.mean()), float(g.std()), float((blocks < cfg.flat_block_std).mean())


def judge_frame(
    img: NDArray[Any],
    sha256: str,
    cfg: FrameConfig,
    previous_sha256: str | None = None,
    uri: str = "",
) -> tuple[float, float]:
    """Raise :class:`FrameError` for a garbage frame; return (std, flat_fraction)."""
    h, w = img.shape[:2]
    if min(h, w) < cfg.min_side_px:
        raise FrameError("too_small", f"{w}x{h} pixels is below min_side_px={cfg.min_side_px}", uri)
    if w * h > cfg.max_pixels:
        raise FrameError("too_large", f"{w}x{h} pixels exceeds max_pixels={cfg.max_pixels}", uri)
    if sha256 in cfg.placeholder_sha256:
        raise FrameError("placeholder", "the frame is a known placeholder image", uri)
    if previous_sha256 is not None and sha256 == previous_sha256:
        raise FrameError(
            "frozen",
            f"identical to the previous fetch (sha256 {sha256[:12]}...): camera frozen",
            uri,
        )
    mean, std, flat = frame_statistics(img, cfg)
    if std < cfg.min_std:
        tone = "black" if mean < 40 else "white" if mean > 215 else "grey"
        raise FrameError(
            "blank", f"{tone} frame (grey mean {mean:.0f}, std {std:.2f} < {cfg.min_std:g})", uri
        )
    if flat > cfg.max_flat_fraction:
        raise FrameError(
            "placeholder",
            f"{flat:.0%} of the frame is uniform (limit {cfg.max_flat_fraction:.0%}): a 'camera "
            "offline' card or a lens covered by snow or fog",
            uri,
        )
    return std, flat
