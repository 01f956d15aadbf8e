"""Limits on one fetch, shared by the providers' HTTP client and the camera frames: a total
deadline (:class:`Deadline`) and the host fence checked on every redirect hop
(:func:`host_fence`)."""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import httpx


class Deadline:
    """A wall-clock limit on one whole fetch (all attempts, redirects and waits).

    Per-read timeouts do not bound a fetch whose server sends a byte every few seconds;
    this does. Use as a context manager around the fetch; pass :meth:`trace` as the
    request's ``trace`` extension (httpcore calls it with every connection it opens) and
    :meth:`cap` the request's timeouts. When the deadline passes, a timer thread shuts the
    sockets of the fetch down, so a read blocked in the middle of headers or body returns
    at once; :attr:`passed` then tells the caller why its request failed."""

    def __init__(self, seconds: float) -> None:
        self.seconds = float(seconds)
        self._end = time.monotonic() + self.seconds
        self._lock = threading.Lock()
        self._streams: list[Any] = []
        self._expired = False
        self._done = False
        self._timer: threading.Timer | None = None

    def remaining(self) -> float:
        """Seconds left (negative once passed)."""
        return self._end - time.monotonic()

    @property
    def passed(self) -> bool:
        return self._expired or self.remaining() <= 0

    def cap(self, timeout: httpx.Timeout) -> httpx.Timeout:
        """``timeout`` with no part longer than the time left."""
        left = max(self.remaining(), 0.001)

        def c(v: float | None) -> float:
            return left if v is None else min(v, left)

        return httpx.Timeout(
            connect=c(timeout.connect), read=c(timeout.read), write=c(timeout.write),
            pool=c(timeout.pool),
        )  # fmt: skip

    def trace(self, event: str, info: Mapping[str, Any]) -> None:
        """httpcore's ``trace`` extension: watch every connection the fetch opens."""
        if event in ("connection.connect_tcp.complete", "connection.start_tls.complete"):
            self.watch(info.get("return_value"))

    def watch(self, stream: Any) -> None:
        """Cut ``stream`` (an httpcore network stream) when the deadline passes."""
        if stream is None:
            return
        with self._lock:
            self._streams.append(stream)
            expired = self._expired and not self._done
        if expired:
            self._cut(stream)

    def __enter__(self) -> Deadline:
        if math.isfinite(self.seconds):
            self._timer = threading.Timer(max(self.remaining(), 0.0), self._expire)
            self._timer.daemon = True
            self._timer.start()
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._done = True
            self._streams.clear()
        if self._timer is not None:
            self._timer.cancel()

    def _expire(self) -> None:
        with self._lock:
            if self._done:
                return
            self._expired = True
            streams = list(self._streams)
        for st in streams:
            self._cut(st)

    @staticmethod
    def _cut(stream: Any) -> None:
        try:
            sock = stream.get_extra_info("socket")
        except Exception:
            sock = None
        if sock is None:
            return
        with contextlib.suppress(OSError):  # already closed
            sock.shutdown(socket.SHUT_RDWR)


def host_fence(
    allowed: tuple[str, ...] | None, refuse: Callable[[str, str], BaseException]
) -> Callable[[httpx.Request], None]:
    """An httpx ``request`` event hook (called for the first request and for every redirect
    hop) that raises ``refuse(host, url)`` for a host not in ``allowed`` (None: any)."""

    def check(request: httpx.Request) -> None:
        if allowed is None:
            return
        host = request.url.host
        if host not in allowed:
            raise refuse(host, str(request.url))

    return check
