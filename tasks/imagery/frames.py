"""Grab a traffic camera's current still frame from its ``image_uri``, and refuse garbage.

A camera's ``image_uri`` is one of

* a local file (a path, relative to ``base_dir`` when not absolute, or a ``file://`` URI);
* an http(s) URL that returns the latest still image (JPEG/PNG; the ``IMAGE_STREAM`` kind of
  public camera lists);
* an HLS stream (a URL or file whose path ends in ``.m3u8``, or a URL whose response turns out
  to be a playlist): one frame is decoded with the ``ffmpeg`` binary (or, without it,
  OpenCV's FFmpeg backend), under a hard time limit.

Downloads get connect/read time-outs and a total deadline (``FrameConfig.deadline_s``, so a
server that trickles bytes cannot hold a site), redirects checked hop by hop against
``FrameConfig.allowed_hosts`` (at most :data:`MAX_REDIRECTS`), retries with exponential
back-off on time-outs,
connection failures, 429 and 5xx (never on other 4xx), a byte limit enforced while
streaming, and the image checks of the provider layer
(:mod:`tasks.imagery.providers.images`: decodable, pixel limit); an HTML/text error page
served with status 200 is refused as ``html_page``. Then the frame itself is judged by
:func:`tasks.imagery.frame_checks.judge_frame` (blank, placeholder, frozen), which also
holds the config, the reason codes and :class:`FrameError` that every failure raises.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal
from urllib.parse import unquote, urlsplit

import cv2
import httpx
import numpy as np
from numpy.typing import NDArray
from tenacity import (
    RetryCallState,
    Retrying,
    retry_if_exception,
    stop_after_attempt,
    wait_exponential,
)

from planetcal.tasks.imagery.frame_checks import (
    FrameConfig,
    FrameError,
    FrameReason,
    judge_frame,
    redact_uri,
)
from planetcal.tasks.imagery.providers.fetch_limits import Deadline, host_fence
from planetcal.tasks.imagery.providers.images import (
    ImageLimits,
    InvalidImageError,
    validate_image_bytes,
)
from planetcal.tasks.imagery.streams import (
    check_playlist_hosts,
    fetch_stream_locally,
    grab_stream_frame,
)
from planetcal.tasks.log import get_logger

__all__ = [
    "FrameConfig",
    "FrameError",
    "FrameReason",
    "FrameResult",
    "fetch_frame",
    "grab_stream_frame",
    "http_get",
    "is_hls_uri",
    "redact_uri",
]

log = get_logger(__name__)

HLS_CONTENT_TYPES = (
    "application/vnd.apple.mpegurl",
    "application/x-mpegurl",
    "audio/mpegurl",
    "audio/x-mpegurl",
)
_STILL_CONTENT_TYPES = ("image/", "application/octet-stream", "binary/octet-stream")
_TRANSIENT_STATUS = frozenset({408, 425, 429, 500, 502, 503, 504})
MAX_REDIRECTS = 10
"""Redirect hops one frame download follows; more is a loop or a misconfigured server."""


@dataclass(frozen=True)
class FrameResult:
    """A fetched frame that passed every check.

    ``path`` is the file written (the original bytes of a still image; a PNG for a stream
    frame), ``sha256`` the hex digest of those bytes (pass it back as ``previous_sha256`` on
    the next fetch), ``width``/``height`` in pixels, ``std`` and ``flat_fraction`` the
    garbage-detection figures.
    """

    path: Path
    sha256: str
    width: int
    height: int
    kind: Literal["file", "http", "hls"]
    content_type: str | None
    n_bytes: int
    fetched_at: datetime
    std: float
    flat_fraction: float
    attempts: int = 1


def is_hls_uri(uri: str) -> bool:
    """True when the URI's path names an HLS playlist (``*.m3u8``)."""
    return urlsplit(uri.strip()).path.lower().endswith(".m3u8")


def fetch_frame(
    image_uri: str,
    dest: Path,
    cfg: FrameConfig | None = None,
    previous_sha256: str | None = None,
    *,
    base_dir: Path | None = None,
) -> FrameResult:
    """Fetch the current frame of ``image_uri`` into ``dest`` and check it.

    ``dest`` is the output file; its suffix is replaced by the frame's format (``.jpg``,
    ``.png``, ...) and it is written atomically. ``previous_sha256`` is the digest of this
    camera's last frame (frozen-camera check). Relative paths resolve against ``base_dir``
    (the catalog's folder). Raises :class:`FrameError`.
    """
    cfg = cfg or FrameConfig()
    uri = image_uri.strip()
    if not uri:
        raise FrameError("unsupported_uri", "empty image_uri; give a file path or http(s) URL")
    try:
        parts = urlsplit(uri)
        _ = parts.port  # raises on a malformed port
    except ValueError as exc:
        raise FrameError("unsupported_uri", f"malformed URL ({exc})", uri) from None
    scheme = parts.scheme.lower()
    # A Windows drive letter parses as a one-letter scheme.
    if scheme in ("", "file") or (len(scheme) == 1 and os.name == "nt"):
        path = Path(unquote(parts.path)) if scheme == "file" else Path(uri)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        if is_hls_uri(uri):
            if not path.is_file():
                raise FrameError("missing_file", f"no such playlist {path}", uri)
            return _finish_stream(str(path), uri, dest, cfg, previous_sha256, local=True)
        return _from_file(path, uri, dest, cfg, previous_sha256)
    if scheme in ("http", "https"):
        if not parts.hostname:
            raise FrameError("unsupported_uri", "URL without a host name", uri)
        if cfg.allowed_hosts is not None and parts.hostname not in cfg.allowed_hosts:
            raise FrameError(
                "network",
                f"host {parts.hostname} is not in FrameConfig.allowed_hosts "
                f"({', '.join(cfg.allowed_hosts) or 'none'}): network access is restricted",
                uri,
            )
        if is_hls_uri(uri):
            return _finish_stream(uri, uri, dest, cfg, previous_sha256, local=False)
        return _from_http(uri, dest, cfg, previous_sha256)
    raise FrameError(
        "unsupported_uri",
        f"scheme {scheme!r} is not supported; use a file path, an http(s) still-image URL "
        "or an http(s) HLS (.m3u8) URL",
        uri,
    )


# --- sources -------------------------------------------------------------------------------


def _from_file(
    path: Path, uri: str, dest: Path, cfg: FrameConfig, previous: str | None
) -> FrameResult:
    if not path.is_file():
        raise FrameError("missing_file", f"no such file {path}; fix the catalog's image_uri", uri)
    size = path.stat().st_size
    if size > cfg.max_bytes:
        raise FrameError("too_large", f"{size} bytes exceeds max_bytes={cfg.max_bytes}", uri)
    data = path.read_bytes()
    # A file is a snapshot someone saved; it is the same on every run by nature, so the
    # frozen-camera check (meant for live URLs) does not apply.
    del previous
    return _finish_still(data, None, "file", uri, dest, cfg, None, attempts=1)


class _TransientHTTPError(Exception):
    def __init__(self, status: int) -> None:
        super().__init__(f"HTTP {status}")
        self.status = status


# A host name that does not exist will not exist a second later: no retry.
_PERMANENT_CONNECT_ERRORS = ("name or service not known", "nodename nor servname")


def _is_transient(exc: BaseException) -> bool:
    if isinstance(exc, httpx.ConnectError) and any(
        s in str(exc).lower() for s in _PERMANENT_CONNECT_ERRORS
    ):
        return False
    return isinstance(exc, (_TransientHTTPError, httpx.TimeoutException, httpx.TransportError))


def _from_http(uri: str, dest: Path, cfg: FrameConfig, previous: str | None) -> FrameResult:
    data, ctype, attempts = http_get(uri, cfg)
    base_type = (ctype or "").split(";")[0].strip().lower()
    if base_type in HLS_CONTENT_TYPES or data.lstrip().startswith(b"#EXTM3U"):
        # A playlist behind a URL without the .m3u8 suffix.
        return _finish_stream(uri, uri, dest, cfg, previous, local=False, playlist=data)
    return _finish_still(data, ctype, "http", uri, dest, cfg, previous, attempts=attempts)


def http_get(uri: str, cfg: FrameConfig) -> tuple[bytes, str | None, int]:
    """GET ``uri`` with the config's time-outs, retries and byte limit.

    Returns (body, content type, attempts made). Raises :class:`FrameError` with reason
    ``timeout``, ``network``, ``http_status`` or ``too_large``.
    """
    timeout = httpx.Timeout(
        connect=cfg.connect_timeout_s,
        read=cfg.read_timeout_s,
        write=cfg.read_timeout_s,
        pool=cfg.connect_timeout_s,
    )
    headers = {"User-Agent": cfg.user_agent, "Accept": "image/*, */*;q=0.5"}
    tries = {"n": 0}
    deadline = Deadline(cfg.deadline_s)

    def late() -> FrameError:
        return FrameError(
            "timeout",
            f"no complete answer within the deadline of {cfg.deadline_s:g} s "
            f"({tries['n']} attempt(s)); the camera's server is too slow",
            uri,
        )

    def off_fence(host: str, url: str) -> FrameError:
        return FrameError(
            "network",
            f"redirected to host {host}, which is not in FrameConfig.allowed_hosts "
            f"({', '.join(cfg.allowed_hosts or ()) or 'none'}): network access is restricted",
            uri,
        )

    def _log_retry(state: RetryCallState) -> None:
        exc = state.outcome.exception() if state.outcome else None
        log.debug("retrying %s after attempt %d: %r", redact_uri(uri), state.attempt_number, exc)

    def _get() -> tuple[bytes, str | None]:
        if deadline.passed:
            raise late()
        tries["n"] += 1
        try:
            return _get_once()
        except httpx.TooManyRedirects:
            raise FrameError(
                "network", f"more than {MAX_REDIRECTS} redirects (a redirect loop?)", uri
            ) from None
        except httpx.HTTPError:
            if deadline.passed:
                raise late() from None
            raise

    def _get_once() -> tuple[bytes, str | None]:
        with (
            httpx.Client(
                timeout=deadline.cap(timeout),
                headers=headers,
                follow_redirects=True,
                max_redirects=MAX_REDIRECTS,
                event_hooks={"request": [host_fence(cfg.allowed_hosts, off_fence)]},
            ) as client,
            client.stream("GET", uri, extensions={"trace": deadline.trace}) as resp,
        ):
            deadline.watch(resp.extensions.get("network_stream"))
            if resp.status_code in _TRANSIENT_STATUS:
                raise _TransientHTTPError(resp.status_code)
            if resp.status_code >= 400:
                raise FrameError(
                    "http_status",
                    f"HTTP {resp.status_code} {resp.reason_phrase}; the camera URL is wrong "
                    "or no longer served",
                    uri,
                )
            ctype = resp.headers.get("content-type")
            declared = resp.headers.get("content-length")
            if declared and declared.isdigit() and int(declared) > cfg.max_bytes:
                raise FrameError(
                    "too_large", f"Content-Length {declared} exceeds max_bytes={cfg.max_bytes}", uri
                )
            chunks: list[bytes] = []
            total = 0
            for chunk in resp.iter_bytes():
                total += len(chunk)
                if total > cfg.max_bytes:
                    raise FrameError(
                        "too_large", f"body exceeds max_bytes={cfg.max_bytes} bytes", uri
                    )
                if deadline.passed:
                    raise late()
                chunks.append(chunk)
            return b"".join(chunks), ctype

    backoff = wait_exponential(multiplier=cfg.backoff_s, max=cfg.max_backoff_s)
    retrying = Retrying(
        stop=stop_after_attempt(max(1, cfg.attempts)),
        # No wait outlasts the deadline (the next attempt then reports it).
        wait=lambda state: min(backoff(state), max(deadline.remaining(), 0.0)),
        retry=retry_if_exception(_is_transient),
        before_sleep=_log_retry,
        reraise=True,
    )
    # Raised ``from None``: httpx's exceptions carry the request URL, which may hold keys.
    try:
        with deadline:
            data, ctype = retrying(_get)
    except FrameError:
        raise
    except httpx.InvalidURL as exc:
        raise FrameError("unsupported_uri", f"malformed URL: {exc}", uri) from None
    except _TransientHTTPError as exc:
        raise FrameError(
            "http_status", f"HTTP {exc.status} after {tries['n']} attempts (server error)", uri
        ) from None
    except httpx.TimeoutException as exc:
        raise FrameError(
            "timeout",
            f"no answer within {cfg.connect_timeout_s:g} s connect / {cfg.read_timeout_s:g} s "
            f"read after {tries['n']} attempts ({type(exc).__name__})",
            uri,
        ) from None
    except httpx.HTTPError as exc:
        raise FrameError(
            "network",
            f"cannot reach {urlsplit(uri).hostname} after {tries['n']} attempts: {exc}",
            uri,
        ) from None
    return data, ctype, tries["n"]


def _looks_like_html(data: bytes) -> bool:
    head = data[:512].lstrip().lower()
    return head.startswith((b"<!doctype", b"<html", b"<?xml", b"<head", b"<body", b"{"))


def _finish_still(
    data: bytes,
    ctype: str | None,
    kind: Literal["file", "http"],
    uri: str,
    dest: Path,
    cfg: FrameConfig,
    previous: str | None,
    attempts: int,
) -> FrameResult:
    base_type = (ctype or "").split(";")[0].strip().lower()
    if base_type.startswith(("text/", "application/json", "application/xhtml")) or (
        _looks_like_html(data)
    ):
        snippet = data[:80].decode("utf-8", "replace").replace("\n", " ").strip()
        raise FrameError(
            "html_page",
            f"got {base_type or 'no content type'} instead of an image ({snippet!r}...); the "
            "camera's server answered with an error page",
            uri,
        )
    if base_type and not base_type.startswith(_STILL_CONTENT_TYPES):
        raise FrameError("not_image", f"content type {base_type!r} is not an image", uri)
    limits = ImageLimits(max_pixels=cfg.max_pixels, max_bytes=cfg.max_bytes)
    try:
        validate_image_bytes(data, redact_uri(uri), limits=limits, check_type=False)
    except InvalidImageError as exc:
        reason: FrameReason = "too_large" if "exceeds" in str(exc) else "not_image"
        raise FrameError(reason, str(exc), uri) from exc
    decoded = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if decoded is None:
        raise FrameError("not_image", "OpenCV cannot decode the image", uri)
    img = np.asarray(decoded, dtype=np.uint8)
    ext = _extension(data)
    return _judge_and_write(
        img, data, ext, kind, base_type or None, uri, dest, cfg, previous, attempts
    )


def _extension(data: bytes) -> str:
    if data.startswith(b"\xff\xd8"):
        return ".jpg"
    if data.startswith(b"\x89PNG"):
        return ".png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return ".webp"
    if data[:2] in (b"II", b"MM"):
        return ".tif"
    if data[:2] == b"BM":
        return ".bmp"
    return ".img"


def _finish_stream(
    source: str,
    uri: str,
    dest: Path,
    cfg: FrameConfig,
    previous: str | None,
    local: bool,
    playlist: bytes | None = None,
) -> FrameResult:
    if not local:
        # Fetch the playlist ourselves first: an unreachable host, an error page or a
        # time-out is reported exactly as for still images (and goes through this process's
        # network policy) before an ffmpeg process is started.
        if playlist is None:
            playlist, ctype, _ = http_get(uri, cfg)
            base_type = (ctype or "").split(";")[0].strip().lower()
            if base_type.startswith("text/html") or _looks_like_html(playlist):
                raise FrameError(
                    "html_page",
                    "the stream URL answered with an HTML page, not an HLS playlist",
                    uri,
                )
        if not playlist.lstrip().startswith(b"#EXTM3U"):
            raise FrameError("stream", "not an HLS playlist (no #EXTM3U header)", uri)
        if cfg.allowed_hosts is not None:
            check_playlist_hosts(playlist, uri, cfg.allowed_hosts)
            with tempfile.TemporaryDirectory(prefix="planetcal-hls-") as tmp:
                copy = fetch_stream_locally(playlist, uri, lambda u: http_get(u, cfg)[0], Path(tmp))
                img = grab_stream_frame(str(copy), cfg, local=True, uri_for_errors=uri)
            return _encode_stream_frame(img, uri, dest, cfg, previous)
    img = grab_stream_frame(source, cfg, local=local, uri_for_errors=uri)
    return _encode_stream_frame(img, uri, dest, cfg, previous)


def _encode_stream_frame(
    img: NDArray[np.uint8], uri: str, dest: Path, cfg: FrameConfig, previous: str | None
) -> FrameResult:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise FrameError("stream", "could not encode the decoded frame as PNG", uri)
    data = buf.tobytes()
    return _judge_and_write(img, data, ".png", "hls", None, uri, dest, cfg, previous, 1)


def _judge_and_write(
    img: NDArray[np.uint8],
    data: bytes,
    ext: str,
    kind: Literal["file", "http", "hls"],
    ctype: str | None,
    uri: str,
    dest: Path,
    cfg: FrameConfig,
    previous: str | None,
    attempts: int,
) -> FrameResult:
    sha = hashlib.sha256(data).hexdigest()
    std, flat = judge_frame(img, sha, cfg, previous, uri)
    out = Path(dest).with_suffix(ext)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    h, w = img.shape[:2]
    return FrameResult(
        path=out,
        sha256=sha,
        width=int(w),
        height=int(h),
        kind=kind,
        content_type=ctype,
        n_bytes=len(data),
        fetched_at=datetime.now(UTC),
        std=std,
        flat_fraction=flat,
        attempts=attempts,
    )
