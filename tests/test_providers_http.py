"""The shared HTTP layer: retries, Retry-After, rate limit, redaction, image validation."""

from __future__ import annotations

import logging
import time
from datetime import UTC, datetime, timedelta
from email.utils import format_datetime

import pytest
from pytest_httpserver import HTTPServer
from test_providers_support import (
    FAST,
    assert_secret_absent,
    capture_all_logs,
    jpeg_bytes,
    png_bomb_bytes,
)
from werkzeug import Response

from planetcal.tasks.imagery.providers.base import (
    ProviderAuthError,
    ProviderError,
    ProviderUnavailable,
)
from planetcal.tasks.imagery.providers.http import (
    HttpClient,
    HttpConfig,
    RateLimiter,
    credential_from_env,
    parse_retry_after,
    redact,
    register_secret,
)
from planetcal.tasks.imagery.providers.images import ImageLimits, InvalidImageError


def test_parse_retry_after_seconds_and_date() -> None:
    assert parse_retry_after("7") == 7.0
    assert parse_retry_after(None) is None and parse_retry_after("soon") is None
    now = datetime(2026, 1, 1, 12, 0, 0, tzinfo=UTC)
    later = format_datetime(now + timedelta(seconds=30), usegmt=True)
    assert parse_retry_after(later, now=now) == pytest.approx(30.0)
    assert (
        parse_retry_after(format_datetime(now - timedelta(seconds=5), usegmt=True), now=now) == 0.0
    )


def test_retry_after_is_honoured_then_success(httpserver: HTTPServer) -> None:
    httpserver.expect_oneshot_request("/x").respond_with_response(
        Response("slow down", status=429, headers={"Retry-After": "7"})
    )
    httpserver.expect_oneshot_request("/x").respond_with_response(Response("oops", status=503))
    httpserver.expect_request("/x").respond_with_json({"ok": True})
    sleeps: list[float] = []
    cfg = HttpConfig(
        max_attempts=4, backoff_initial_s=0.5, jitter_s=0.0, max_retry_after_s=60, rate_per_s=0
    )
    client = HttpClient("t-retry", cfg, sleep=sleeps.append)
    assert client.get_json(httpserver.url_for("/x"), what="x") == {"ok": True}
    # First wait: the server's Retry-After; second: exponential backoff (0.5 * 2**1).
    assert sleeps == [7.0, 1.0]
    assert client.requests_sent == 3


def test_persistent_500_gives_unavailable_with_reason(httpserver: HTTPServer) -> None:
    httpserver.expect_request("/down").respond_with_response(
        Response("backend exploded", status=500)
    )
    client = HttpClient("t-500", FAST)
    with pytest.raises(
        ProviderUnavailable, match=r"t-500: thing: HTTP 500: backend exploded.*3 attempts"
    ):
        client.get_json(httpserver.url_for("/down"), what="thing")
    assert client.requests_sent == 3


def test_connection_refused_is_retried_then_unavailable() -> None:
    client = HttpClient("t-conn", FAST)
    # Port 9 on loopback: nothing listens there.
    with pytest.raises(ProviderUnavailable, match="ConnectError"):
        client.get_json("http://127.0.0.1:9/none", what="nothing")
    assert client.requests_sent == 3


def test_timeout_is_applied(httpserver: HTTPServer) -> None:
    def slow(_request: object) -> Response:
        time.sleep(0.6)
        return Response("{}", content_type="application/json")

    httpserver.expect_request("/slow").respond_with_handler(slow)
    cfg = HttpConfig(timeout_s=0.2, connect_timeout_s=0.2, max_attempts=1, rate_per_s=0)
    t0 = time.monotonic()
    with pytest.raises(ProviderUnavailable, match="ReadTimeout"):
        HttpClient("t-timeout", cfg).get_json(httpserver.url_for("/slow"), what="slow")
    assert time.monotonic() - t0 < 0.55


def test_auth_errors_name_the_variable(httpserver: HTTPServer) -> None:
    httpserver.expect_request("/a").respond_with_response(Response("denied", status=401))
    client = HttpClient("t-auth", FAST, credential_env=("SOME_TOKEN",))
    with pytest.raises(ProviderAuthError, match="SOME_TOKEN"):
        client.get_json(httpserver.url_for("/a"), what="a")
    assert client.requests_sent == 1  # never retried


def test_other_4xx_and_non_json(httpserver: HTTPServer) -> None:
    httpserver.expect_request("/404").respond_with_response(Response("no", status=404))
    httpserver.expect_request("/html").respond_with_data("<html>", content_type="text/html")
    client = HttpClient("t-4xx", FAST)
    with pytest.raises(ProviderError, match="HTTP 404"):
        client.get_json(httpserver.url_for("/404"), what="p")
    with pytest.raises(ProviderError, match="expected JSON"):
        client.get_json(httpserver.url_for("/html"), what="p")


def test_rate_limit_spaces_requests() -> None:
    lim = RateLimiter(20.0)
    t0 = time.monotonic()
    for _ in range(6):
        lim.wait()
    assert time.monotonic() - t0 >= 5 / 20.0 - 0.01


def test_image_validation(httpserver: HTTPServer) -> None:
    good = jpeg_bytes(64, 32)
    httpserver.expect_request("/good.jpg").respond_with_data(good, content_type="image/jpeg")
    httpserver.expect_request("/trunc.jpg").respond_with_data(
        good[: len(good) // 2], content_type="image/jpeg"
    )
    httpserver.expect_request("/html.jpg").respond_with_data(
        b"<html>error</html>", content_type="text/html"
    )
    httpserver.expect_request("/bomb.png").respond_with_data(
        png_bomb_bytes(), content_type="image/png"
    )
    httpserver.expect_request("/big.jpg").respond_with_data(good, content_type="image/jpeg")
    client = HttpClient("t-img", FAST)
    data, size = client.get_image(httpserver.url_for("/good.jpg"), what="good")
    assert data == good and size == (64, 32)
    with pytest.raises(InvalidImageError, match="not a decodable image"):
        client.get_image(httpserver.url_for("/trunc.jpg"), what="trunc")
    with pytest.raises(InvalidImageError, match="content type"):
        client.get_image(httpserver.url_for("/html.jpg"), what="html")
    with pytest.raises(InvalidImageError, match="decompression-bomb"):
        client.get_image(httpserver.url_for("/bomb.png"), what="bomb")
    small = HttpClient("t-img2", HttpConfig(rate_per_s=0, image_limits=ImageLimits(max_bytes=100)))
    with pytest.raises(InvalidImageError, match="exceeds the limit"):
        small.get_image(httpserver.url_for("/big.jpg"), what="big")


def test_secrets_are_redacted_from_logs_and_errors(
    httpserver: HTTPServer, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    secret = "sk-test-REDACTME-0123456789"
    monkeypatch.setenv("T_SECRET_KEY", secret)
    value, env = credential_from_env(["T_UNSET_KEY", "T_SECRET_KEY"])
    assert (value, env) == (secret, "T_SECRET_KEY")
    capture_all_logs(caplog)
    httpserver.expect_request("/s").respond_with_response(Response(f"bad key {secret}", status=500))
    client = HttpClient("t-secret", FAST)
    with pytest.raises(ProviderUnavailable) as info:
        client.get_json(httpserver.url_for("/s"), what="s", params={"key": secret})
    logging.getLogger("planetcal.test").info("a line with the %s inside", secret)
    assert "***" in str(info.value) and info.value.__cause__ is None
    assert "***" in caplog.text  # httpx's request lines were there, redacted
    assert_secret_absent(secret, caplog, extra=str(info.value) + repr(info.value.args))

    # A token shorter than 4 characters is redacted where it stands alone, not inside
    # longer words (the registry is swapped so that it stays out of other tests).
    from planetcal.tasks.imagery.providers import http as http_layer

    monkeypatch.setattr(http_layer, "_secrets", set())
    register_secret("abc")
    assert redact("key=abc&x=1 abcd dabc") == "key=***&x=1 abcd dabc"
