"""One frame from an HLS stream (a playlist URL or file), decoded by ffmpeg under a time
limit (OpenCV's FFmpeg backend where no ffmpeg binary is installed), and the check that a
remote playlist names media only on allowed hosts.

Behind a host fence (``FrameConfig.allowed_hosts``) ffmpeg fetches nothing itself: it
would follow a segment's redirect to any host. :func:`fetch_stream_locally` downloads
the first segments through this process's fenced HTTP (each redirect checked) and writes
a local playlist naming them, which ffmpeg then reads with the file protocol only."""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urljoin, urlsplit

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.imagery.frame_checks import FrameConfig, FrameError, FrameReason, redact_uri
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


def check_playlist_hosts(playlist: bytes, uri: str, allowed: tuple[str, ...]) -> None:
    """Refuse a playlist that names segments or variant playlists on hosts not allowed
    (ffmpeg, not this process, would fetch them)."""
    for line in playlist.decode("utf-8", "replace").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            host = urlsplit(urljoin(uri, line)).hostname
        except ValueError:
            host = None
        if host not in allowed:
            raise FrameError(
                "network",
                f"the playlist names media on host {host}, not in FrameConfig.allowed_hosts",
                uri,
            )


# Media segments fetched for one frame: the first holds a keyframe in a conforming stream,
# the second covers a first segment too short to decode.
SEGMENTS_FETCHED = 2
_URI_ATTR = re.compile(r'URI="([^"]*)"')


def fetch_stream_locally(
    playlist: bytes, uri: str, fetch: Callable[[str], bytes], folder: Path, depth: int = 0
) -> Path:
    """A local copy of the stream's start in ``folder``: the first variant of a master
    playlist, its init section (``#EXT-X-MAP``) and first :data:`SEGMENTS_FETCHED`
    segments, fetched with ``fetch(url) -> bytes`` (the caller's fenced GET), and a
    playlist naming the local files. Returns that playlist's path."""
    lines = playlist.decode("utf-8", "replace").splitlines()
    if any(ln.startswith("#EXT-X-STREAM-INF") for ln in lines):
        variant = next((ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")), "")
        if not variant or depth > 0:
            raise FrameError("stream", "the master playlist names no usable variant", uri)
        target = urljoin(uri, variant)
        return fetch_stream_locally(fetch(target), target, fetch, folder, depth + 1)
    out: list[str] = []
    n_seg = 0
    for i, raw in enumerate(lines):
        line = raw.strip()
        if line.startswith("#EXT-X-KEY") and _URI_ATTR.search(line):
            raise FrameError("stream", "encrypted HLS streams are not supported", uri)
        if line.startswith("#EXT-X-MAP"):
            m = _URI_ATTR.search(line)
            if m:
                name = f"init{i}.bin"
                (folder / name).write_bytes(fetch(urljoin(uri, m.group(1))))
                line = line[: m.start(1)] + name + line[m.end(1) :]
        elif line and not line.startswith("#"):
            if n_seg == SEGMENTS_FETCHED:
                break
            name = f"seg{n_seg}{Path(urlsplit(line).path).suffix or '.ts'}"
            (folder / name).write_bytes(fetch(urljoin(uri, line)))
            line, n_seg = name, n_seg + 1
        out.append(line)
    if not n_seg:
        raise FrameError("stream", "the playlist names no media segment", uri)
    out.append("#EXT-X-ENDLIST")
    local = folder / "stream.m3u8"
    local.write_text("\n".join(out) + "\n", "utf-8")
    return local


def grab_stream_frame(
    source: str, cfg: FrameConfig, local: bool = False, uri_for_errors: str = ""
) -> NDArray[np.uint8]:
    """Decode one frame (H, W, 3) BGR uint8 from an HLS playlist URL or file."""
    uri = uri_for_errors or source
    backend = cfg.hls_backend
    if backend == "auto":
        backend = "ffmpeg" if shutil.which(cfg.ffmpeg_binary) else "opencv"
    if backend == "ffmpeg":
        return _grab_ffmpeg(source, cfg, local, uri)
    return _grab_opencv(source, cfg, uri)


def _grab_ffmpeg(source: str, cfg: FrameConfig, local: bool, uri: str) -> NDArray[np.uint8]:
    exe = shutil.which(cfg.ffmpeg_binary)
    if exe is None:
        raise FrameError(
            "stream",
            f"ffmpeg binary {cfg.ffmpeg_binary!r} not found; install ffmpeg (apt-get install "
            "ffmpeg) or set hls_backend='opencv'",
            uri,
        )
    # A playlist names further URLs; allow only what this kind of source needs, so a remote
    # playlist cannot make ffmpeg read local files.
    protocols = "file,crypto,data" if local else "http,https,tcp,tls,crypto,data"
    rw_timeout_us = str(int(max(cfg.read_timeout_s, 0.1) * 1e6))
    with tempfile.TemporaryDirectory(prefix="planetcal-hls-") as tmp:
        out = Path(tmp) / "frame.png"
        # Warnings name the failing segment ("Failed to open segment 0"), errors only the input.
        cmd = [exe, "-nostdin", "-hide_banner", "-loglevel", "warning"]
        cmd += ["-protocol_whitelist", protocols]
        if not local:
            cmd += ["-rw_timeout", rw_timeout_us, "-user_agent", cfg.user_agent]
        cmd += ["-i", source, "-an", "-frames:v", "1", "-f", "image2", "-c:v", "png", "-y"]
        cmd += [str(out)]
        t0 = time.monotonic()
        try:
            proc = subprocess.run(  # noqa: S603 - fixed argv, no shell
                cmd, capture_output=True, timeout=cfg.stream_timeout_s, check=False
            )
        except subprocess.TimeoutExpired as exc:
            raise FrameError(
                "timeout", f"no frame from the stream within {cfg.stream_timeout_s:g} s", uri
            ) from exc
        elapsed = time.monotonic() - t0
        err = proc.stderr.decode("utf-8", "replace").strip().splitlines()
        last = "; ".join(_strip_ffmpeg_prefix(line) for line in err[-3:])
        if proc.returncode != 0 or not out.is_file():
            lowered = " ".join(err).lower()
            reason: FrameReason = "stream"
            # ffmpeg's HLS demuxer reports a segment whose read hit -rw_timeout only as
            # "Failed to open segment"; a refused connection fails at once, a timeout late.
            segment_failed = "failed to open segment" in lowered or "error when loading" in lowered
            http_error = re.search(r"http error (\d{3})|server returned (\d{3})", lowered)
            if http_error:
                reason = "http_status"
            elif "timed out" in lowered or (segment_failed and elapsed >= 0.9 * cfg.read_timeout_s):
                reason = "timeout"
            elif any(
                s in lowered
                for s in ("connection refused", "failed to resolve", "network is unreachable")
            ):
                reason = "network"
            if http_error:
                # The first HTTP error names the cause; later lines only its consequences.
                first = next(
                    line for line in err if re.search(r"(?i)http error|server returned", line)
                )
                last = f"{_strip_ffmpeg_prefix(first)}; {last}"
            raise FrameError(
                reason,
                f"ffmpeg could not decode a frame (exit {proc.returncode}, {elapsed:.1f} s): "
                f"{last or 'no output'}",
                uri,
            )
        img = cv2.imread(str(out), cv2.IMREAD_COLOR)
        log.debug("grabbed a frame from %s in %.2f s", redact_uri(uri), time.monotonic() - t0)
    if img is None:
        raise FrameError("stream", "ffmpeg wrote a frame OpenCV cannot read", uri)
    return np.asarray(img, dtype=np.uint8)


def _strip_ffmpeg_prefix(line: str) -> str:
    # "[hls @ 0x55d...] Failed to open segment 0" -> "hls: Failed to open segment 0"; URLs
    # inside ffmpeg's messages lose credentials and query strings too.
    if line.startswith("[") and "]" in line:
        tag, rest = line[1:].split("]", 1)
        line = f"{tag.split(' @ ')[0]}: {rest.strip()}"
    return " ".join(redact_uri(w) if "://" in w else w for w in line.split())


def _grab_opencv(source: str, cfg: FrameConfig, uri: str) -> NDArray[np.uint8]:
    timeout_ms = int(cfg.stream_timeout_s * 1000)
    params = [
        cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
        timeout_ms,
        cv2.CAP_PROP_READ_TIMEOUT_MSEC,
        int(cfg.read_timeout_s * 1000),
    ]
    cap = cv2.VideoCapture(source, cv2.CAP_FFMPEG, params)
    try:
        if not cap.isOpened():
            raise FrameError("stream", "OpenCV's FFmpeg backend could not open the stream", uri)
        ok, img = cap.read()
    finally:
        cap.release()
    if not ok or img is None:
        raise FrameError("stream", "OpenCV opened the stream but decoded no frame", uri)
    return np.asarray(img, dtype=np.uint8)
