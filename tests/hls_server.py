"""A live HLS stream of a video file for tests: ``with hls_stream(video, tmp) as url:``.

ffmpeg segments the video into an HLS playlist (``-f hls``, one-second segments, the
frames copied, not re-encoded) and a stdlib HTTP server in a thread serves the folder on
loopback, so code under test reads the same kind of URL as from a traffic camera.
"""

from __future__ import annotations

import functools
import shutil
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


def segment_hls(video: Path, folder: Path, segment_s: float = 1.0) -> Path:
    """Cut ``video`` (an H.264 MP4) into ``folder/stream.m3u8`` and its ``.ts`` segments
    (every segment listed: a finished, video-on-demand playlist)."""
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise RuntimeError("ffmpeg not found: install it (apt-get install ffmpeg)")
    folder.mkdir(parents=True, exist_ok=True)
    playlist = folder / "stream.m3u8"
    cmd = [exe, "-nostdin", "-hide_banner", "-loglevel", "error", "-y", "-i", str(video)]
    cmd += ["-c", "copy", "-f", "hls", "-hls_time", f"{segment_s:g}", "-hls_list_size", "0"]
    cmd += ["-hls_playlist_type", "vod", "-hls_segment_filename", str(folder / "seg%04d.ts")]
    cmd += [str(playlist)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return playlist


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - stdlib name
        pass  # requests are not test output


@contextmanager
def serve_folder(folder: Path) -> Iterator[str]:
    """Serve ``folder`` over HTTP on 127.0.0.1 (a free port) while the context lasts;
    yields the base URL (ending in '/')."""
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


@contextmanager
def hls_stream(video: Path, folder: Path, segment_s: float = 1.0) -> Iterator[str]:
    """The URL of an HLS playlist of ``video`` served on loopback while the context lasts
    (segments written into ``folder``)."""
    playlist = segment_hls(video, folder, segment_s)
    with serve_folder(folder) as base:
        yield base + playlist.name
