"""Frame grabbing from camera URLs against real loopback servers (pytest-httpserver)."""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from pytest_httpserver import HTTPServer
from werkzeug import Request, Response

from planetcal.tasks.imagery.frame_checks import (
    FrameConfig,
    FrameError,
    frame_statistics,
    judge_frame,
    redact_uri,
)
from planetcal.tasks.imagery.frames import fetch_frame

FAST = FrameConfig(
    connect_timeout_s=1.0, read_timeout_s=0.4, attempts=2, backoff_s=0.01, stream_timeout_s=20.0
)


def _scene(seed: int, w: int = 480, h: int = 270) -> np.ndarray:
    """A textured synthetic 'traffic scene' (H, W, 3) uint8: road, sky gradient, boxes."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = np.linspace(200, 120, h // 2, dtype=np.uint8)[:, None, None]
    img[h // 2 :] = 70
    img = (img.astype(np.int16) + rng.integers(-12, 12, img.shape)).clip(0, 255).astype(np.uint8)
    for _ in range(25):
        x, y = int(rng.integers(0, w - 40)), int(rng.integers(h // 3, h - 30))
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.rectangle(img, (x, y), (x + int(rng.integers(15, 60)), y + 20), color, -1)
    cv2.line(img, (w // 2, h), (w // 2 + seed * 7 % 40, h // 2), (240, 240, 240), 3)
    return img


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def _offline_card() -> np.ndarray:
    card = np.full((360, 640, 3), (120, 60, 20), np.uint8)
    cv2.putText(card, "CAMERA OFFLINE", (80, 190), cv2.FONT_HERSHEY_SIMPLEX, 1.6, (255,) * 3, 3)
    return card


@pytest.fixture
def threaded_server() -> Iterator[HTTPServer]:
    # A threaded server: a handler that sleeps (the time-out case) must not block the retry.
    server = HTTPServer(host="127.0.0.1", port=0, threaded=True)
    server.start()
    yield server
    server.clear()
    if server.is_running():
        server.stop()


def test_jpeg_snapshot(httpserver: HTTPServer, tmp_path: Path) -> None:
    data = _jpeg(_scene(1))
    httpserver.expect_request("/cam/1.jpg").respond_with_data(data, content_type="image/jpeg")
    res = fetch_frame(httpserver.url_for("/cam/1.jpg"), tmp_path / "frame", FAST)
    assert res.kind == "http" and res.path == tmp_path / "frame.jpg"
    assert res.path.read_bytes() == data
    assert (res.width, res.height) == (480, 270)
    assert res.content_type == "image/jpeg"
    assert res.std > 20 and res.flat_fraction < 0.2
    # The next fetch serving a new frame passes the frozen check.
    httpserver.clear()
    httpserver.expect_request("/cam/1.jpg").respond_with_data(
        _jpeg(_scene(2)), content_type="image/jpeg"
    )
    res2 = fetch_frame(httpserver.url_for("/cam/1.jpg"), tmp_path / "frame", FAST, res.sha256)
    assert res2.sha256 != res.sha256


def test_png_without_content_type_and_query(httpserver: HTTPServer, tmp_path: Path) -> None:
    ok, buf = cv2.imencode(".png", _scene(3))
    httpserver.expect_request("/snap").respond_with_data(
        buf.tobytes(), content_type="application/octet-stream"
    )
    res = fetch_frame(httpserver.url_for("/snap") + "?camera=7&key=secret", tmp_path / "f", FAST)
    assert res.path.suffix == ".png"


def test_frozen_frame(httpserver: HTTPServer, tmp_path: Path) -> None:
    data = _jpeg(_scene(4))
    httpserver.expect_request("/frozen.jpg").respond_with_data(data, content_type="image/jpeg")
    url = httpserver.url_for("/frozen.jpg")
    first = fetch_frame(url, tmp_path / "a", FAST)
    with pytest.raises(FrameError) as err:
        fetch_frame(url, tmp_path / "b", FAST, previous_sha256=first.sha256)
    assert err.value.reason == "frozen"
    assert not (tmp_path / "b.jpg").exists()  # garbage is never written


def test_html_error_page_with_200(httpserver: HTTPServer, tmp_path: Path) -> None:
    page = "<!DOCTYPE html><html><body><h1>Camera temporarily unavailable</h1></body></html>"
    httpserver.expect_request("/cam.jpg").respond_with_data(page, content_type="text/html")
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/cam.jpg"), tmp_path / "x", FAST)
    assert err.value.reason == "html_page"
    assert "error page" in str(err.value)
    # The same page mislabelled as an image is caught by its content.
    httpserver.clear()
    httpserver.expect_request("/cam.jpg").respond_with_data(page, content_type="image/jpeg")
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/cam.jpg"), tmp_path / "x", FAST)
    assert err.value.reason == "html_page"


def test_server_that_times_out(threaded_server: HTTPServer, tmp_path: Path) -> None:
    calls: list[float] = []

    def slow(_request: Request) -> Response:
        calls.append(time.monotonic())
        time.sleep(1.0)
        return Response(_jpeg(_scene(5)), content_type="image/jpeg")

    threaded_server.expect_request("/slow.jpg").respond_with_handler(slow)
    t0 = time.monotonic()
    with pytest.raises(FrameError) as err:
        fetch_frame(threaded_server.url_for("/slow.jpg"), tmp_path / "x", FAST)
    assert err.value.reason == "timeout"
    assert "after 2 attempts" in str(err.value)
    assert len(calls) == 2  # it retried once, as configured
    assert time.monotonic() - t0 < 3.0


def test_retry_on_5xx_then_success(httpserver: HTTPServer, tmp_path: Path) -> None:
    httpserver.expect_ordered_request("/flaky.jpg").respond_with_data("busy", status=503)
    httpserver.expect_ordered_request("/flaky.jpg").respond_with_data(
        _jpeg(_scene(6)), content_type="image/jpeg"
    )
    res = fetch_frame(httpserver.url_for("/flaky.jpg"), tmp_path / "x", FAST)
    assert res.attempts == 2


def test_404_is_not_retried(httpserver: HTTPServer, tmp_path: Path) -> None:
    httpserver.expect_request("/gone.jpg").respond_with_data("nope", status=404)
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/gone.jpg"), tmp_path / "x", FAST)
    assert err.value.reason == "http_status" and "404" in str(err.value)
    assert len(httpserver.log) == 1


def test_size_limit_and_corrupt_image(httpserver: HTTPServer, tmp_path: Path) -> None:
    data = _jpeg(_scene(7))
    httpserver.expect_request("/big.jpg").respond_with_data(data, content_type="image/jpeg")
    small = FrameConfig(max_bytes=len(data) // 2, attempts=1)
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/big.jpg"), tmp_path / "x", small)
    assert err.value.reason == "too_large"
    # The pixel limit is checked from the header, before decoding (decompression bombs).
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/big.jpg"), tmp_path / "x", FrameConfig(max_pixels=10_000))
    assert err.value.reason == "too_large" and "pixels" in str(err.value)
    httpserver.expect_request("/cut.jpg").respond_with_data(
        data[: len(data) // 3], content_type="image/jpeg"
    )
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/cut.jpg"), tmp_path / "x", FAST)
    assert err.value.reason == "not_image"


def test_unreachable_host_is_a_network_failure(tmp_path: Path) -> None:
    # Port 9 on loopback: nothing listens, the connection is refused.
    with pytest.raises(FrameError) as err:
        fetch_frame("http://127.0.0.1:9/cam.jpg", tmp_path / "x", FAST)
    assert err.value.reason == "network"
    # A real camera host: the tests' network guard refuses it (as a sandbox without DNS would).
    with pytest.raises(FrameError) as err:
        fetch_frame("https://cwwp2.dot.ca.gov/data/d9/cctv/image/x/x.jpg", tmp_path / "x", FAST)
    assert err.value.reason == "network"
    assert "cwwp2.dot.ca.gov" in str(err.value)


def test_blank_and_placeholder_frames(tmp_path: Path) -> None:
    cfg = FrameConfig()
    for tone, value in (("black", 0), ("grey", 128), ("white", 255)):
        p = tmp_path / f"{tone}.jpg"
        p.write_bytes(_jpeg(np.full((240, 320, 3), value, np.uint8)))
        with pytest.raises(FrameError) as err:
            fetch_frame(str(p), tmp_path / "out", cfg)
        assert err.value.reason == "blank" and tone in str(err.value)
    card = tmp_path / "offline.jpg"
    card.write_bytes(_jpeg(_offline_card()))
    with pytest.raises(FrameError) as err:
        fetch_frame(str(card), tmp_path / "out", cfg)
    assert err.value.reason == "placeholder"
    # A listed placeholder hash is refused even when it has texture.
    scene = tmp_path / "scene.jpg"
    scene.write_bytes(_jpeg(_scene(8)))
    ok = fetch_frame(str(scene), tmp_path / "out", cfg)
    with pytest.raises(FrameError) as err:
        fetch_frame(str(scene), tmp_path / "out", FrameConfig(placeholder_sha256=(ok.sha256,)))
    assert err.value.reason == "placeholder"


def test_real_photos_are_not_garbage(shared_data: Path) -> None:
    cfg = FrameConfig()
    for p in sorted((shared_data / "opensfm-lund" / "images").glob("*.jpg"))[::4]:
        img = cv2.imread(str(p))
        assert img is not None
        std, flat = judge_frame(img, "0" * 64, cfg)
        assert std > 30 and flat < 0.1, p.name


def test_local_file_relative_and_file_uri(tmp_path: Path) -> None:
    (tmp_path / "cams").mkdir()
    (tmp_path / "cams" / "c1.jpg").write_bytes(_jpeg(_scene(9)))
    res = fetch_frame("cams/c1.jpg", tmp_path / "out" / "c1", base_dir=tmp_path)
    assert res.kind == "file" and res.path == tmp_path / "out" / "c1.jpg"
    # A local file is static: passing its own digest back is not a "frozen" camera.
    res2 = fetch_frame(
        (tmp_path / "cams" / "c1.jpg").as_uri(), tmp_path / "out" / "c2", None, res.sha256
    )
    assert res2.sha256 == res.sha256
    with pytest.raises(FrameError) as err:
        fetch_frame("cams/missing.jpg", tmp_path / "out" / "c3", base_dir=tmp_path)
    assert err.value.reason == "missing_file"
    with pytest.raises(FrameError) as err:
        fetch_frame("rtsp://admin:pw@10.1.2.3:554/", tmp_path / "out" / "c4")
    assert err.value.reason == "unsupported_uri"
    assert "pw" not in str(err.value) and "admin" not in str(err.value)


def test_redact_uri() -> None:
    assert redact_uri("https://u:p@host:8080/a/b.jpg?key=s") == "https://host:8080/a/b.jpg?…"
    assert redact_uri("/local/file.jpg") == "/local/file.jpg"


def test_statistics_are_resolution_independent() -> None:
    cfg = FrameConfig()
    small = _scene(10, 480, 270)
    big = cv2.resize(small, (1920, 1080), interpolation=cv2.INTER_LINEAR)
    s1, s2 = frame_statistics(small, cfg), frame_statistics(big, cfg)
    assert s1[1] == pytest.approx(s2[1], rel=0.15)


# --- HLS -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hls_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An HLS VOD stream (playlist + .ts segments) encoded by ffmpeg from rendered frames."""
    if shutil.which("ffmpeg") is None:
        pytest.fail("ffmpeg is required (Debian package ffmpeg, infra/scripts/system_deps.sh)")
    root = tmp_path_factory.mktemp("hls")
    frames = root / "frames"
    frames.mkdir()
    for i in range(10):
        cv2.imwrite(str(frames / f"f{i:03d}.png"), _scene(20 + i, 320, 180))
    subprocess.run(
        ["ffmpeg", "-nostdin", "-loglevel", "error", "-framerate", "5", "-i",
         str(frames / "f%03d.png"), "-c:v", "libx264", "-preset", "ultrafast", "-pix_fmt",
         "yuv420p", "-g", "5", "-f", "hls", "-hls_time", "1", "-hls_playlist_type", "vod",
         "-hls_segment_filename", str(root / "seg%02d.ts"), str(root / "live.m3u8")],
        check=True,
        timeout=60,
    )  # fmt: skip
    return root


def _serve_hls(server: HTTPServer, root: Path, prefix: str = "/hls") -> str:
    for f in root.iterdir():
        if f.suffix in (".m3u8", ".ts"):
            ctype = "application/vnd.apple.mpegurl" if f.suffix == ".m3u8" else "video/mp2t"
            server.expect_request(f"{prefix}/{f.name}").respond_with_data(
                f.read_bytes(), content_type=ctype
            )
    return server.url_for(f"{prefix}/live.m3u8")


def test_hls_stream_over_http(httpserver: HTTPServer, hls_dir: Path, tmp_path: Path) -> None:
    url = _serve_hls(httpserver, hls_dir)
    res = fetch_frame(url, tmp_path / "frame", FAST)
    assert res.kind == "hls" and res.path.suffix == ".png"
    assert (res.width, res.height) == (320, 180)
    img = cv2.imread(str(res.path))
    assert img is not None
    # The grabbed frame is the stream's first rendered frame (lossy codec: close, not exact).
    first = _scene(20, 320, 180)
    assert float(np.abs(img.astype(np.float32) - first).mean()) < 12.0
    # A frozen stream (same frame again) is caught.
    with pytest.raises(FrameError) as err:
        fetch_frame(url, tmp_path / "again", FAST, previous_sha256=res.sha256)
    assert err.value.reason == "frozen"


def test_hls_playlist_without_suffix(httpserver: HTTPServer, hls_dir: Path, tmp_path: Path) -> None:
    _serve_hls(httpserver, hls_dir)
    body = (hls_dir / "live.m3u8").read_text().replace("seg", "/hls/seg")
    httpserver.expect_request("/camera/7").respond_with_data(
        body, content_type="application/vnd.apple.mpegurl"
    )
    res = fetch_frame(httpserver.url_for("/camera/7"), tmp_path / "frame", FAST)
    assert res.kind == "hls"


def test_hls_local_file_and_opencv_backend(hls_dir: Path, tmp_path: Path) -> None:
    res = fetch_frame(str(hls_dir / "live.m3u8"), tmp_path / "ff", FAST)
    res_cv = fetch_frame(
        str(hls_dir / "live.m3u8"), tmp_path / "cv", FrameConfig(hls_backend="opencv")
    )
    assert (res_cv.width, res_cv.height) == (res.width, res.height)


def test_hls_stream_that_hangs(threaded_server: HTTPServer, hls_dir: Path, tmp_path: Path) -> None:
    playlist = (hls_dir / "live.m3u8").read_bytes()
    threaded_server.expect_request("/hls/live.m3u8").respond_with_data(
        playlist, content_type="application/vnd.apple.mpegurl"
    )

    def hang(_request: Request) -> Response:
        time.sleep(3.0)
        return Response(b"", status=504)

    for seg in sorted(hls_dir.glob("seg*.ts")):
        threaded_server.expect_request(f"/hls/{seg.name}").respond_with_handler(hang)
    cfg = FrameConfig(read_timeout_s=0.5, stream_timeout_s=4.0)
    t0 = time.monotonic()
    with pytest.raises(FrameError) as err:
        fetch_frame(threaded_server.url_for("/hls/live.m3u8"), tmp_path / "x", cfg)
    assert err.value.reason == "timeout", err.value
    # Each segment read gave up after read_timeout_s: a time-out, before the hard limit.
    assert "segment" in str(err.value) and "no frame from the stream within" not in str(err.value)
    assert time.monotonic() - t0 < 4.0
    # The hard limit: ffmpeg is killed when the whole grab takes longer than stream_timeout_s.
    t0 = time.monotonic()
    with pytest.raises(FrameError) as err:
        fetch_frame(
            threaded_server.url_for("/hls/live.m3u8"),
            tmp_path / "x",
            FrameConfig(read_timeout_s=10.0, stream_timeout_s=0.8),
        )
    assert err.value.reason == "timeout" and "within 0.8 s" in str(err.value)
    assert time.monotonic() - t0 < 2.0


def test_hls_missing_segments_fail_clearly(
    httpserver: HTTPServer, hls_dir: Path, tmp_path: Path
) -> None:
    httpserver.expect_request("/hls/live.m3u8").respond_with_data(
        (hls_dir / "live.m3u8").read_bytes(), content_type="application/vnd.apple.mpegurl"
    )
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/hls/live.m3u8"), tmp_path / "x", FAST)
    # pytest-httpserver answers 500 for paths it has no handler for.
    assert err.value.reason == "http_status" and "500" in str(err.value), err.value


def test_hls_error_page_and_unreachable_host(httpserver: HTTPServer, tmp_path: Path) -> None:
    httpserver.expect_request("/down/playlist.m3u8").respond_with_data(
        "<html><body>Stream offline</body></html>", content_type="text/html"
    )
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/down/playlist.m3u8"), tmp_path / "x", FAST)
    assert err.value.reason == "html_page"
    httpserver.expect_request("/junk/playlist.m3u8").respond_with_data(
        "hello", content_type="application/vnd.apple.mpegurl"
    )
    with pytest.raises(FrameError) as err:
        fetch_frame(httpserver.url_for("/junk/playlist.m3u8"), tmp_path / "x", FAST)
    assert err.value.reason == "stream" and "#EXTM3U" in str(err.value)
    # A real camera's stream: the playlist is fetched in-process, so the tests' network
    # guard (or a machine without a route out) stops it before any ffmpeg process starts.
    url = (
        "https://cdn3.wowza.com/5/eEFlQ3ltMitMdTdk/mobile-fastly/mob-cam-c095.stream/playlist.m3u8"
    )
    with pytest.raises(FrameError) as err:
        fetch_frame(url, tmp_path / "x", FAST)
    assert err.value.reason == "network" and "cdn3.wowza.com" in str(err.value)


@pytest.mark.slow
def test_synthetic_camera_frames_pass_and_stream(httpserver: HTTPServer, tmp_path: Path) -> None:
    """B's rendered traffic-camera frames: not judged garbage, as a snapshot or an HLS video."""
    from tests.synth_cache import synth_world

    world = synth_world("tiny", 0)
    stills = sorted((world / "cameras").glob("*.jpg"))
    assert stills
    for still in stills:
        data = still.read_bytes()
        httpserver.expect_request(f"/snap/{still.name}").respond_with_data(
            data, content_type="image/jpeg"
        )
        res = fetch_frame(httpserver.url_for(f"/snap/{still.name}"), tmp_path / still.stem, FAST)
        assert res.path.read_bytes() == data and res.flat_fraction < 0.5, res
    # A short "video" of the first camera: its frame with sensor noise and a little shake.
    img = cv2.imread(str(stills[0]))
    assert img is not None
    h, w = img.shape[:2]
    rng = np.random.default_rng(0)
    frames = tmp_path / "video"
    frames.mkdir()
    for i in range(8):
        shift = np.float32([[1, 0, rng.uniform(-1, 1)], [0, 1, rng.uniform(-1, 1)]])
        moved = cv2.warpAffine(img, shift, (w, h), borderMode=cv2.BORDER_REFLECT)
        noisy = np.clip(moved.astype(np.int16) + rng.integers(-3, 4, moved.shape), 0, 255)
        cv2.imwrite(str(frames / f"f{i:03d}.png"), noisy.astype(np.uint8))
    hls = tmp_path / "hls"
    hls.mkdir()
    subprocess.run(
        ["ffmpeg", "-nostdin", "-loglevel", "error", "-framerate", "4", "-i",
         str(frames / "f%03d.png"), "-c:v", "libx264", "-preset", "ultrafast", "-pix_fmt",
         "yuv420p", "-f", "hls", "-hls_time", "1", "-hls_playlist_type", "vod",
         "-hls_segment_filename", str(hls / "seg%02d.ts"), str(hls / "live.m3u8")],
        check=True,
        timeout=120,
    )  # fmt: skip
    url = _serve_hls(httpserver, hls, prefix="/cam0")
    res = fetch_frame(url, tmp_path / "cam0-live", FAST)
    assert (res.width, res.height) == (w, h)
    got = cv2.imread(str(res.path))
    assert got is not None
    assert float(np.abs(got.astype(np.float32) - img).mean()) < 10.0


@pytest.mark.parametrize(
    "uri",
    ["", "http://example.org:99999/x.jpg", "http:///x.jpg", "https://[::1/x.jpg", "ftp://h/x"],
)
def test_malformed_uris_are_refused(uri: str, tmp_path: Path) -> None:
    with pytest.raises(FrameError) as err:
        fetch_frame(uri, tmp_path / "x", FAST)
    assert err.value.reason == "unsupported_uri"


def test_allowed_hosts_restricts_the_network(httpserver: HTTPServer, tmp_path: Path) -> None:
    httpserver.expect_request("/c.jpg").respond_with_data(
        _jpeg(_scene(11)), content_type="image/jpeg"
    )
    local_only = FrameConfig(allowed_hosts=("127.0.0.1", "localhost"), attempts=1)
    assert fetch_frame(httpserver.url_for("/c.jpg"), tmp_path / "ok", local_only).kind == "http"
    for url in ("https://cwwp2.dot.ca.gov/x/y.jpg", "https://cdn3.wowza.com/a/playlist.m3u8"):
        with pytest.raises(FrameError) as err:
            fetch_frame(url, tmp_path / "x", local_only)
        assert err.value.reason == "network" and "allowed_hosts" in str(err.value)


def test_allowed_hosts_covers_the_playlists_media(httpserver: HTTPServer, tmp_path: Path) -> None:
    body = "#EXTM3U\n#EXT-X-TARGETDURATION:1\n#EXTINF:1.0,\nhttps://cdn.example.com/seg0.ts\n"
    httpserver.expect_request("/p.m3u8").respond_with_data(
        body, content_type="application/vnd.apple.mpegurl"
    )
    with pytest.raises(FrameError) as err:
        fetch_frame(
            httpserver.url_for("/p.m3u8"), tmp_path / "x", FrameConfig(allowed_hosts=("localhost",))
        )
    assert err.value.reason == "network" and "cdn.example.com" in str(err.value)
