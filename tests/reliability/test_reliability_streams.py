"""An HLS stream behind the host fence: ffmpeg fetches nothing itself, so a segment that
redirects off the fence is refused before anyone asks the other host, and a stream inside
the fence still gives its frame (issue 29, item 5 for streams)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from hostile_http import hostile_server, ok, redirect

from planetcal.tasks.imagery.frames import FrameConfig, FrameError, fetch_frame

pytestmark = pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs the ffmpeg binary")

FENCED = FrameConfig(
    connect_timeout_s=2.0, read_timeout_s=5.0, attempts=1, backoff_s=0.01, deadline_s=10.0,
    allowed_hosts=("127.0.0.1",), hls_backend="ffmpeg",
)  # fmt: skip
PLAYLIST = b"#EXTM3U\n#EXT-X-VERSION:3\n#EXT-X-TARGETDURATION:2\n#EXTINF:1.0,\nseg0.ts\n"


def test_a_segment_redirected_off_the_fence_is_refused(tmp_path: Path) -> None:
    # 127.0.0.1 is allowed; "localhost" (the same machine, another name) is not.
    routes = {
        "/live.m3u8": ok(PLAYLIST, "application/vnd.apple.mpegurl"),
        "/seg0.ts": redirect(lambda s: s.url("/moved.ts", host="localhost")),
        "/moved.ts": ok(b"\x47" * 188 * 10, "video/mp2t"),
    }
    with hostile_server(routes) as srv:
        with pytest.raises(FrameError) as err:
            fetch_frame(srv.url("/live.m3u8"), tmp_path / "f", FENCED)
        assert "/moved.ts" not in srv.requests  # the off-fence host was never asked
    assert err.value.reason == "network"
    assert "redirected to host localhost" in str(err.value)
    assert "\n" not in str(err.value)


def test_a_stream_inside_the_fence_gives_its_frame(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    subprocess.run(
        ["ffmpeg", "-nostdin", "-loglevel", "error", "-f", "lavfi", "-i",
         "testsrc=size=320x240:rate=10", "-t", "2", "-c:v", "mpeg2video", "-f", "hls",
         "-hls_time", "1", "-hls_list_size", "0", str(src / "live.m3u8")],
        check=True, timeout=120,
    )  # fmt: skip
    routes = {"/live.m3u8": ok((src / "live.m3u8").read_bytes(), "application/x-mpegurl")}
    for seg in sorted(src.glob("*.ts")):
        routes[f"/{seg.name}"] = ok(seg.read_bytes(), "video/mp2t")
    with hostile_server(routes) as srv:
        res = fetch_frame(srv.url("/live.m3u8"), tmp_path / "f", FENCED)
        assert srv.requests[0] == "/live.m3u8" and len(srv.requests) >= 2
    assert res.kind == "hls" and res.path.is_file()
