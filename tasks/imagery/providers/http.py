"""The HTTP layer every network provider goes through.

* A timeout on every read (:attr:`HttpConfig.timeout_s`) and a total deadline on every
  request, retries and waits included (:attr:`HttpConfig.deadline_s`, :class:`Deadline`):
  a server that trickles a byte every few seconds is cut off at the deadline.
* Redirects are followed up to :attr:`HttpConfig.max_redirects` hops (a loop ends with a
  clear error), each hop's host checked against :attr:`HttpConfig.allowed_hosts` exactly
  like the first URL.
* Retries with exponential backoff and jitter on 429, 5xx and connection errors, honouring
  ``Retry-After`` (seconds or an HTTP date, capped by :attr:`HttpConfig.max_retry_after_s`);
  after the last attempt, :class:`~tasks.imagery.providers.base.ProviderUnavailable` with the
  reason.
* 401/403 become :class:`~tasks.imagery.providers.base.ProviderAuthError` naming the environment
  variable to fix.
* A per-provider rate limit shared by all clients of one provider in the process.
* Credentials come only from environment variables (:func:`credential_from_env`); every
  credential read is registered with :func:`register_secret` and redacted from every log
  record of the process (a log-record factory) and from every exception message this
  module raises (exceptions are raised ``from None`` so that no library exception holding
  a URL with a key in it rides along as ``__cause__``). Secrets shorter than 4 characters
  are redacted where they stand alone (not inside a longer word), so that a 2-character
  token does not turn every message into asterisks.
* Image downloads are streamed with a byte limit and validated
  (:mod:`tasks.imagery.providers.images`).
"""

from __future__ import annotations

import email.utils
import functools
import json
import logging
import random
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import httpx
from tenacity import RetryCallState, Retrying, retry_if_exception, stop_after_attempt

from planetcal.tasks.imagery.providers.base import (
    ProviderAuthError,
    ProviderError,
    ProviderUnavailable,
)
from planetcal.tasks.imagery.providers.fetch_limits import Deadline, host_fence
from planetcal.tasks.imagery.providers.images import (
    ImageLimits,
    InvalidImageError,
    check_content_type,
    validate_image_bytes,
)
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

RETRY_STATUS = frozenset({429, 500, 502, 503, 504})
REDACTED = "***"

# --- secrets and redaction ----------------------------------------------------------

SHORT_SECRET_CHARS = 4
"""Secrets shorter than this are redacted only where they stand alone (see module doc)."""

_secrets: set[str] = set()
_secrets_lock = threading.Lock()
_factory_installed = False


def register_secret(value: str | None) -> None:
    """Redact ``value`` from every log record and from this layer's exceptions."""
    if not value:
        return
    with _secrets_lock:
        _secrets.add(value)
    _install_log_redaction()


@functools.lru_cache(maxsize=256)
def _forms(secret: str) -> frozenset[str]:
    """The ways a secret is echoed: as is, URL-encoded (path and query styles), and
    escaped inside a Python repr or a JSON string (a token holding a quote)."""
    from urllib.parse import quote, quote_plus

    forms = {secret, quote(secret, safe=""), quote(secret), quote_plus(secret)}
    forms.add(json.dumps(secret)[1:-1])
    forms.add(json.dumps(secret, ensure_ascii=False)[1:-1])
    forms.add(repr(secret)[1:-1])
    return frozenset(f for f in forms if f)


def redact(text: str) -> str:
    """``text`` with every registered secret (and its encoded forms) replaced."""
    if not _secrets:
        return text
    with _secrets_lock:
        secrets = sorted(_secrets, key=len, reverse=True)
    for s in secrets:
        for form in sorted(_forms(s), key=len, reverse=True):
            if form not in text:
                continue
            if len(s) >= SHORT_SECRET_CHARS:
                text = text.replace(form, REDACTED)
            else:
                pattern = rf"(?<![A-Za-z0-9]){re.escape(form)}(?![A-Za-z0-9])"
                text = re.sub(pattern, REDACTED, text)
    return text


def _install_log_redaction() -> None:
    # A record factory sees every record of every logger (httpx logs full request URLs
    # at INFO), whichever handlers are attached later.
    global _factory_installed
    with _secrets_lock:
        if _factory_installed:
            return
        old = logging.getLogRecordFactory()

        def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
            record = old(*args, **kwargs)
            if _secrets:
                try:
                    msg = record.getMessage()
                except Exception:
                    return record
                clean = redact(msg)
                if clean != msg:
                    record.msg, record.args = clean, ()
            return record

        logging.setLogRecordFactory(factory)
        _factory_installed = True


def credential_from_env(names: Iterable[str]) -> tuple[str | None, str | None]:
    """(value, variable name) of the first set variable in ``names``; (None, None) if none."""
    from planetcal.tasks.settings import env_value

    for name in names:
        value = (env_value(name) or "").strip()
        if value:
            register_secret(value)
            return value, name
    return None, None


# --- configuration --------------------------------------------------------------------


@dataclass(frozen=True)
class HttpConfig:
    """Timeouts, retries and limits for one provider's requests (seconds, bytes)."""

    timeout_s: float = 30.0
    connect_timeout_s: float = 10.0
    max_attempts: int = 5
    backoff_initial_s: float = 1.0
    backoff_max_s: float = 60.0
    jitter_s: float = 1.0
    max_retry_after_s: float = 120.0
    rate_per_s: float = 5.0  # requests per second per provider; <= 0 disables
    user_agent: str = "planetcal (+https://github.com/planetcal)"
    image_limits: ImageLimits = field(default_factory=ImageLimits)
    max_json_bytes: int = 32 * 1024 * 1024
    # The whole of one request, every attempt, redirect and wait included: above the
    # longest legitimate path (4 Retry-After waits of max_retry_after_s plus transfers).
    deadline_s: float = 600.0
    max_redirects: int = 10
    # None: any host. A tuple: the only hosts a request or any of its redirects may reach.
    allowed_hosts: tuple[str, ...] | None = None


# --- rate limiting ----------------------------------------------------------------------


class RateLimiter:
    """At most ``rate_per_s`` request starts per second (evenly spaced), thread-safe."""

    def __init__(self, rate_per_s: float) -> None:
        self.interval = 1.0 / rate_per_s if rate_per_s > 0 else 0.0
        self._next = 0.0
        self._lock = threading.Lock()

    def wait(self) -> None:
        if self.interval <= 0:
            return
        with self._lock:
            now = time.monotonic()
            start = max(now, self._next)
            self._next = start + self.interval
        if start > now:
            time.sleep(start - now)


_limiters: dict[tuple[str, float], RateLimiter] = {}
_limiters_lock = threading.Lock()


def rate_limiter(provider: str, rate_per_s: float) -> RateLimiter:
    """The process-wide limiter of one provider (shared by all its clients)."""
    with _limiters_lock:
        key = (provider, rate_per_s)
        if key not in _limiters:
            _limiters[key] = RateLimiter(rate_per_s)
        return _limiters[key]


# --- retry machinery -------------------------------------------------------------------


class _Retryable(Exception):
    """Internal: a failure worth another attempt, with its (redacted) reason."""

    def __init__(self, reason: str, retry_after_s: float | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.retry_after_s = retry_after_s


def parse_retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delta-seconds or HTTP date)."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    now = now or datetime.now(UTC)
    return max(0.0, (when - now).total_seconds())


def _describe_status(resp: httpx.Response) -> str:
    text = ""
    try:
        text = resp.text[:300].replace("\n", " ").strip()
    except Exception:
        text = ""
    return f"HTTP {resp.status_code}" + (f": {text}" if text else "")


class HttpClient:
    """One provider's HTTP client. ``provider`` names it in messages and the rate limit;
    ``credential_env`` names the variables to mention when credentials are rejected."""

    def __init__(
        self,
        provider: str,
        cfg: HttpConfig | None = None,
        *,
        headers: Mapping[str, str] | None = None,
        credential_env: Iterable[str] = (),
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.provider = provider
        self.cfg = cfg or HttpConfig()
        self.credential_env = tuple(credential_env)
        self._sleep = sleep
        self._limiter = rate_limiter(provider, self.cfg.rate_per_s)
        self._timeout = httpx.Timeout(self.cfg.timeout_s, connect=self.cfg.connect_timeout_s)

        def refuse(host: str, url: str) -> ProviderError:
            return ProviderError(
                redact(
                    f"{self.provider}: a request went to host {host} (URL {url}), which is "
                    f"not in the allowed hosts ({', '.join(self.cfg.allowed_hosts or ()) or 'none'})"
                    ": network access is restricted"
                )
            )

        self._client = httpx.Client(
            timeout=self._timeout,
            headers={"User-Agent": self.cfg.user_agent, **dict(headers or {})},
            follow_redirects=True,
            max_redirects=self.cfg.max_redirects,
            event_hooks={"request": [host_fence(self.cfg.allowed_hosts, refuse)]},
            transport=transport,
        )
        self.requests_sent = 0

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- waits ------------------------------------------------------------------------

    def _wait_s(self, state: RetryCallState) -> float:
        exc = state.outcome.exception() if state.outcome else None
        attempt = state.attempt_number
        backoff = min(self.cfg.backoff_max_s, self.cfg.backoff_initial_s * (2.0 ** (attempt - 1)))
        wait = backoff + random.uniform(0.0, self.cfg.jitter_s)
        if isinstance(exc, _Retryable) and exc.retry_after_s is not None:
            # The server said when to come back: do so (plus a little jitter so that
            # many workers do not return in the same instant).
            wait = min(exc.retry_after_s, self.cfg.max_retry_after_s) + random.uniform(
                0.0, self.cfg.jitter_s
            )
        return wait

    def _before_sleep(self, state: RetryCallState) -> None:
        exc = state.outcome.exception() if state.outcome else None
        reason = exc.reason if isinstance(exc, _Retryable) else str(exc)
        wait = state.next_action.sleep if state.next_action else 0.0
        log.warning(
            "%s: attempt %d/%d failed (%s); retrying in %.1f s",
            self.provider,
            state.attempt_number,
            self.cfg.max_attempts,
            reason,
            wait,
        )

    # -- requests -----------------------------------------------------------------------

    def _auth_error(self, what: str, resp: httpx.Response) -> ProviderAuthError:
        env = " or ".join(self.credential_env) if self.credential_env else "the credentials"
        return ProviderAuthError(
            redact(
                f"{self.provider}: {what} was refused ({_describe_status(resp)}); check {env} "
                "(set it in the environment, never in files or the catalog)"
            )
        )

    def _once(
        self,
        method: str,
        url: str,
        what: str,
        params: Mapping[str, Any] | None,
        json_body: Any,
        headers: Mapping[str, str] | None,
        accept: Callable[[httpx.Response], None] | None,
        max_bytes: int,
        deadline: Deadline,
    ) -> tuple[httpx.Response, bytes]:
        self._limiter.wait()
        if deadline.passed:
            raise self._deadline_error(what, deadline)
        self.requests_sent += 1
        try:
            with self._client.stream(
                method,
                url,
                params=params,
                json=json_body,
                headers=headers,
                timeout=deadline.cap(self._timeout),
                extensions={"trace": deadline.trace},
            ) as resp:
                deadline.watch(resp.extensions.get("network_stream"))
                if resp.status_code in RETRY_STATUS:
                    resp.read()
                    raise _Retryable(
                        redact(f"{what}: {_describe_status(resp)}"),
                        parse_retry_after(resp.headers.get("Retry-After")),
                    )
                if resp.status_code in (401, 403):
                    resp.read()
                    raise self._auth_error(what, resp)
                if accept is not None:
                    accept(resp)
                declared = resp.headers.get("Content-Length")
                if declared and declared.isdigit() and int(declared) > max_bytes:
                    raise InvalidImageError(
                        f"{self.provider}: {what}: response of {declared} bytes exceeds the "
                        f"limit of {max_bytes} bytes"
                    )
                chunks: list[bytes] = []
                total = 0
                for chunk in resp.iter_bytes():
                    total += len(chunk)
                    if total > max_bytes:
                        raise InvalidImageError(
                            f"{self.provider}: {what}: response exceeds the limit of "
                            f"{max_bytes} bytes"
                        )
                    if deadline.passed:
                        raise self._deadline_error(what, deadline, total)
                    chunks.append(chunk)
                return resp, b"".join(chunks)
        except httpx.TooManyRedirects:
            raise ProviderError(
                redact(
                    f"{self.provider}: {what}: more than {self.cfg.max_redirects} redirects "
                    "(a redirect loop?); the service's URL is wrong"
                )
            ) from None
        except (httpx.TransportError, httpx.StreamError) as exc:
            if deadline.passed:
                raise self._deadline_error(what, deadline) from None
            # Connection refused/reset, time-outs, a body cut short of its Content-Length.
            raise _Retryable(redact(f"{what}: {type(exc).__name__}: {exc}")) from None

    def _deadline_error(
        self, what: str, deadline: Deadline, received: int | None = None
    ) -> ProviderUnavailable:
        got = f" ({received} bytes received)" if received is not None else ""
        return ProviderUnavailable(
            redact(
                f"{self.provider}: {what}: no complete answer within the deadline of "
                f"{deadline.seconds:g} s{got}; the service is too slow, try again later"
            )
        )

    def request(
        self,
        method: str,
        url: str,
        *,
        what: str,
        params: Mapping[str, Any] | None = None,
        json: Any = None,
        headers: Mapping[str, str] | None = None,
        accept: Callable[[httpx.Response], None] | None = None,
        max_bytes: int | None = None,
    ) -> tuple[httpx.Response, bytes]:
        """Send with retries; return the final response (status < 400) and its body.

        ``what`` names the request in logs and errors (never put credentials in it).
        ``accept`` may raise to refuse a response before its body is read (content type).
        """
        limit = max_bytes if max_bytes is not None else self.cfg.max_json_bytes
        deadline = Deadline(self.cfg.deadline_s)
        retrying = Retrying(
            stop=stop_after_attempt(max(1, self.cfg.max_attempts)),
            # No wait outlasts the deadline (the next attempt then reports it).
            wait=lambda state: min(self._wait_s(state), max(deadline.remaining(), 0.0)),
            retry=retry_if_exception(lambda e: isinstance(e, _Retryable)),
            before_sleep=self._before_sleep,
            sleep=self._sleep,
            reraise=True,
        )
        try:
            with deadline:
                resp, body = retrying(
                    self._once, method, url, what, params, json, headers, accept, limit,
                    deadline,
                )  # fmt: skip
        except _Retryable as exc:
            raise ProviderUnavailable(
                f"{self.provider}: {exc.reason} (gave up after {self.cfg.max_attempts} "
                "attempts; the service is down or rate-limiting us, try again later)"
            ) from None
        if resp.status_code >= 400:
            raise ProviderError(redact(f"{self.provider}: {what} failed: {_describe_status(resp)}"))
        return resp, body

    def get_json(self, url: str, *, what: str, **kwargs: Any) -> Any:
        """GET (or ``method=``) and parse a JSON body; a non-JSON body is a ProviderError."""
        import json as _json

        method = kwargs.pop("method", "GET")
        resp, body = self.request(method, url, what=what, **kwargs)
        try:
            return _json.loads(body)
        except ValueError:
            ctype = resp.headers.get("Content-Type")
            raise ProviderError(
                redact(f"{self.provider}: {what}: expected JSON, got {ctype!r} ({body[:120]!r})")
            ) from None

    def get_image(self, url: str, *, what: str, **kwargs: Any) -> tuple[bytes, tuple[int, int]]:
        """Download an image: content type checked before the body is read, bytes limited,
        pixels counted and decoded. Returns (bytes, (width, height))."""
        limits = self.cfg.image_limits

        def accept(resp: httpx.Response) -> None:
            check_content_type(resp.headers.get("Content-Type"), f"{self.provider}: {what}")

        _, body = self.request(
            "GET", url, what=what, accept=accept, max_bytes=limits.max_bytes, **kwargs
        )
        size = validate_image_bytes(
            body, f"{self.provider}: {what}", limits=limits, check_type=False
        )
        return body, size
