"""Hostile HTTP servers on loopback for the fault-injection tests.

:class:`HostileServer` is a plain socket server in a thread: each path is answered by a
*behaviour*, a function that writes whatever bytes it likes to the raw connection, as
slowly as it likes. The behaviours below cover what servers in the wild do to a client
(trickle a body or the headers, redirect off the fence or in a loop); a new one is a
function ``(conn, server) -> None``.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

Behaviour = Callable[[socket.socket, "HostileServer"], None]


class HostileServer:
    """A loopback HTTP/1.1 server whose answers are :data:`Behaviour` functions by path."""

    def __init__(self, routes: dict[str, Behaviour]) -> None:
        self.routes = routes
        self.requests: list[str] = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(16)
        self.port = int(self._sock.getsockname()[1])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def url(self, path: str, host: str = "127.0.0.1") -> str:
        return f"http://{host}:{self.port}{path}"

    def start(self) -> HostileServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._sock.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(30)
            head = b""
            while b"\r\n\r\n" not in head:
                chunk = conn.recv(4096)
                if not chunk:
                    return
                head += chunk
            path = head.split(b" ", 2)[1].decode()
            self.requests.append(path)
            behaviour = self.routes.get(path.split("?")[0], not_found)
            behaviour(conn, self)
        except OSError:
            pass  # the client hung up: that is what some tests want
        finally:
            conn.close()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()


@contextmanager
def hostile_server(routes: dict[str, Behaviour]) -> Iterator[HostileServer]:
    server = HostileServer(routes).start()
    try:
        yield server
    finally:
        server.stop()


# --- behaviours ----------------------------------------------------------------------------


def not_found(conn: socket.socket, server: HostileServer) -> None:
    conn.sendall(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")


def ok(body: bytes, content_type: str = "application/json") -> Behaviour:
    def send(conn: socket.socket, server: HostileServer) -> None:
        head = (
            f"HTTP/1.1 200 OK\r\nContent-Type: {content_type}\r\n"
            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
        )
        conn.sendall(head.encode() + body)

    return send


def trickle_body(every_s: float, size: int = 10_000) -> Behaviour:
    """Headers at once, then one byte of the body every ``every_s`` seconds (each read
    returns before any per-read timeout, so only a total deadline ends it)."""

    def send(conn: socket.socket, server: HostileServer) -> None:
        conn.sendall(
            b"HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\n"
            + f"Content-Length: {size}\r\nConnection: close\r\n\r\n".encode()
        )
        for _ in range(size):
            if server.stopped:
                return
            conn.sendall(b"\xff")
            time.sleep(every_s)

    return send


def trickle_headers(every_s: float) -> Behaviour:
    """The status line and headers one byte every ``every_s`` seconds, never finished."""

    def send(conn: socket.socket, server: HostileServer) -> None:
        head = b"HTTP/1.1 200 OK\r\n" + b"X-Padding: " + b"a" * 100_000
        for b in head:
            if server.stopped:
                return
            conn.sendall(bytes([b]))
            time.sleep(every_s)

    return send


def redirect(location: str | Callable[[HostileServer], str], status: int = 302) -> Behaviour:
    """A redirect to ``location`` (a URL, or a function of the server giving one)."""

    def send(conn: socket.socket, server: HostileServer) -> None:
        where = location(server) if callable(location) else location
        conn.sendall(
            f"HTTP/1.1 {status} Found\r\nLocation: {where}\r\nContent-Length: 0\r\n"
            "Connection: close\r\n\r\n".encode()
        )

    return send
