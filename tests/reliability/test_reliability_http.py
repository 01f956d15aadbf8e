"""Hostile HTTP servers against the frame grabber and the provider HTTP layer (issue 29,
items 2 and 5): trickling servers end at the deadline, redirects are fenced hop by hop,
redirect loops end, short tokens are redacted. Every case must end with one clear error
line, in bounded time."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hostile_http import Behaviour, hostile_server, ok, redirect, trickle_body, trickle_headers

from planetcal.tasks.imagery.frames import FrameConfig, FrameError, fetch_frame
from planetcal.tasks.imagery.providers import http as http_layer
from planetcal.tasks.imagery.providers.base import ProviderError, ProviderUnavailable
from planetcal.tasks.imagery.providers.http import HttpClient, HttpConfig, redact, register_secret

# Per-read timeouts well above the drip interval: only the total deadline can end a drip.
DEADLINE_S = 2.0
FRAMES = FrameConfig(
    connect_timeout_s=2.0, read_timeout_s=5.0, attempts=2, backoff_s=0.01, deadline_s=DEADLINE_S
)
CLIENT = HttpConfig(
    timeout_s=5.0, connect_timeout_s=2.0, max_attempts=2, backoff_initial_s=0.01,
    jitter_s=0.0, rate_per_s=0.0, deadline_s=DEADLINE_S,
)  # fmt: skip


def jpeg() -> bytes:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    ok_, buf = cv2.imencode(".jpg", img)
    assert ok_
    return buf.tobytes()


def one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text, text
    return text


# --- total deadlines ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "behaviour", [trickle_body(0.5), trickle_headers(0.5)], ids=["body", "headers"]
)
def test_trickling_frame_server_is_cut_at_the_deadline(
    behaviour: Behaviour, tmp_path: Path
) -> None:
    with hostile_server({"/cam.jpg": behaviour}) as srv:
        t0 = time.monotonic()
        with pytest.raises(FrameError) as err:
            fetch_frame(srv.url("/cam.jpg"), tmp_path / "f", FRAMES)
        elapsed = time.monotonic() - t0
    assert err.value.reason == "timeout"
    assert "deadline of 2 s" in one_line(err.value)
    assert elapsed < DEADLINE_S + 1.5, elapsed
    assert not list(tmp_path.iterdir())  # nothing half-written


@pytest.mark.parametrize(
    "behaviour", [trickle_body(0.5), trickle_headers(0.5)], ids=["body", "headers"]
)
def test_trickling_provider_server_is_cut_at_the_deadline(behaviour: Behaviour) -> None:
    with hostile_server({"/meta": behaviour}) as srv:
        client = HttpClient("t-drip", CLIENT)
        t0 = time.monotonic()
        with pytest.raises(ProviderUnavailable, match="deadline of 2 s") as err:
            client.get_json(srv.url("/meta"), what="metadata")
        elapsed = time.monotonic() - t0
        client.close()
    one_line(err.value)
    assert elapsed < DEADLINE_S + 1.5, elapsed


# --- redirects ---------------------------------------------------------------------------------


def test_frame_redirect_off_the_fence_is_refused(tmp_path: Path) -> None:
    # 127.0.0.1 is allowed; "localhost" (the same machine, another name) is not, so the
    # test needs no network to show a hop leaving the fence.
    routes = {
        "/cam.jpg": redirect(lambda s: s.url("/real.jpg", host="localhost")),
        "/real.jpg": ok(jpeg(), "image/jpeg"),
    }
    fenced = FrameConfig(**{**FRAMES.__dict__, "allowed_hosts": ("127.0.0.1",)})
    with hostile_server(routes) as srv:
        with pytest.raises(FrameError) as err:
            fetch_frame(srv.url("/cam.jpg"), tmp_path / "f", fenced)
        assert srv.requests == ["/cam.jpg"]  # the off-fence target was never asked
    assert err.value.reason == "network"
    assert "redirected to host localhost" in one_line(err.value)


def test_frame_redirect_inside_the_fence_is_followed(tmp_path: Path) -> None:
    routes = {
        "/cam.jpg": redirect(lambda s: s.url("/real.jpg")),
        "/real.jpg": ok(jpeg(), "image/jpeg"),
    }
    fenced = FrameConfig(**{**FRAMES.__dict__, "allowed_hosts": ("127.0.0.1",)})
    with hostile_server(routes) as srv:
        res = fetch_frame(srv.url("/cam.jpg"), tmp_path / "f", fenced)
    assert res.path.read_bytes() == jpeg()


def test_frame_redirect_loop_ends_with_a_clear_error(tmp_path: Path) -> None:
    routes = {"/a": redirect(lambda s: s.url("/b")), "/b": redirect(lambda s: s.url("/a"))}
    with hostile_server(routes) as srv:
        with pytest.raises(FrameError) as err:
            fetch_frame(srv.url("/a"), tmp_path / "f", FRAMES)
        assert len(srv.requests) <= 12
    assert "redirect loop" in one_line(err.value)


def test_provider_redirect_off_the_fence_is_refused() -> None:
    routes = {"/meta": redirect(lambda s: s.url("/x", host="localhost")), "/x": ok(b"{}")}
    fenced = HttpConfig(**{**CLIENT.__dict__, "allowed_hosts": ("127.0.0.1",)})
    with hostile_server(routes) as srv:
        client = HttpClient("t-fence", fenced)
        with pytest.raises(ProviderError, match="host localhost") as err:
            client.get_json(srv.url("/meta"), what="metadata")
        client.close()
        assert srv.requests == ["/meta"]
    one_line(err.value)


def test_provider_redirect_loop_ends_with_a_clear_error() -> None:
    routes = {"/a": redirect(lambda s: s.url("/a"))}
    with hostile_server(routes) as srv:
        client = HttpClient("t-loop", CLIENT)
        with pytest.raises(ProviderError, match="redirect loop") as err:
            client.get_json(srv.url("/a"), what="metadata")
        client.close()
    one_line(err.value)


# --- redaction ---------------------------------------------------------------------------------


@pytest.mark.parametrize("token", ["x1", "a7c", 'to"ken-12345', "q\"'"])
def test_short_and_quoted_tokens_are_redacted(token: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(http_layer, "_secrets", set())
    register_secret(token)
    import json
    from urllib.parse import quote, quote_plus

    for echoed in (
        f"GET /search?access_token={quote_plus(token)}&bbox=1",
        f"GET /search?access_token={quote(token, safe='')}",
        f"bad token {token!r}",
        json.dumps({"error": f"bad token {token}"}),
        f"token={token}",
    ):
        clean = redact(echoed)
        assert "***" in clean, (echoed, clean)
        for form in (token, quote_plus(token), json.dumps(token)[1:-1], repr(token)[1:-1]):
            assert f"={form}" not in clean and f" {form} " not in clean, (echoed, clean)
    # A short token does not eat the words it happens to occur in.
    if token == "a7c":
        assert redact("ba7cd a7c") == "ba7cd ***"
