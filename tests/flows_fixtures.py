"""Shared pieces of the flow tests: a Prefect test harness, real Dask clusters on loopback
(``dask scheduler`` and ``dask worker`` processes from .venv/bin), a slow HTTP frame server
on 127.0.0.1 and small camera catalogs that fail for real reasons.

Import the fixtures into a test module (``from flows_fixtures import ...``); the Prefect
harness is session-scoped, so use it from ONE module only.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LoopbackCluster:
    """A real multi-process Dask cluster on 127.0.0.1: one scheduler, N workers."""

    address: str
    log_dir: Path
    scheduler: subprocess.Popen[bytes]
    workers: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def add_worker(self, name: str) -> subprocess.Popen[bytes]:
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - lives with the process
        proc = subprocess.Popen(
            [str(BIN / "dask"), "worker", self.address, "--name", name, "--nthreads", "1",
             "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--death-timeout", "60"],
            cwd=str(REPO), env=env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        self.workers.append(proc)
        return proc

    def wait_for_workers(self, n: int, timeout_s: float = 90.0) -> None:
        from distributed import Client

        with Client(self.address, timeout=timeout_s) as c:
            c.wait_for_workers(n, timeout=timeout_s)

    def close(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)


def start_cluster(log_dir: Path, n_workers: int = 2, wait: bool = True) -> LoopbackCluster:
    log_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    log = open(log_dir / "scheduler.log", "wb")  # noqa: SIM115
    sched = subprocess.Popen(
        [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
         "--no-dashboard"],
        cwd=str(REPO), stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    cluster = LoopbackCluster(f"tcp://127.0.0.1:{port}", log_dir, sched)
    try:
        for i in range(n_workers):
            cluster.add_worker(f"w{i}")
        if wait:
            cluster.wait_for_workers(n_workers)
    except BaseException:
        cluster.close()
        raise
    return cluster


@pytest.fixture(scope="session")
def booting_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LoopbackCluster]:
    """Scheduler + two workers, started without waiting for them."""
    cluster = start_cluster(tmp_path_factory.mktemp("dask-session"), 2, wait=False)
    yield cluster
    cluster.close()


@pytest.fixture(scope="session")
def session_cluster(booting_cluster: LoopbackCluster) -> LoopbackCluster:
    """The session's scheduler with its two workers up."""
    booting_cluster.wait_for_workers(2)
    return booting_cluster


@pytest.fixture(scope="session")
def prefect_harness(booting_cluster: LoopbackCluster) -> Iterator[str]:
    """One ephemeral Prefect server for the whole session; yields its API URL. (The Dask
    processes boot meanwhile: both take tens of seconds on a busy machine.)"""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield str(PREFECT_API_URL.value())


def textured_jpeg(path: Path, seed: int, size: tuple[int, int] = (320, 240)) -> Path:
    """A decodable, textured JPEG (passes the blank/placeholder frame checks)."""
    rng = np.random.default_rng(seed)
    w, h = size
    noise = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(noise, (3, 3), 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


class FrameServer:
    """HTTP on 127.0.0.1 serving ``/slow/<name>.jpg`` (a JPEG after ``delay_s``) and
    ``/html/<name>.jpg`` (an HTML error page with status 200). Counts requests, and the
    slow ones in flight."""

    def __init__(self, jpeg: bytes, delay_s: float = 1.0) -> None:
        self.jpeg = jpeg
        self.delay_s = delay_s
        self.requests: list[str] = []
        self.inflight = 0  # slow requests being answered right now
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                with server.lock:
                    server.requests.append(self.path)
                if self.path.startswith("/slow/"):
                    with server.lock:
                        server.inflight += 1
                    try:
                        time.sleep(server.delay_s)
                    finally:
                        with server.lock:
                            server.inflight -= 1
                    body, ctype = server.jpeg, "image/jpeg"
                elif self.path.startswith("/html/"):
                    body, ctype = b"<html><body>camera offline</body></html>", "text/html"
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def count(self, prefix: str = "/slow/") -> int:
        with self.lock:
            return sum(1 for p in self.requests if p.startswith(prefix))

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def frame_server(tmp_path: Path) -> Iterator[FrameServer]:
    jpeg = textured_jpeg(tmp_path / "served.jpg", seed=1).read_bytes()
    srv = FrameServer(jpeg, delay_s=1.0)
    yield srv
    srv.close()


def empty_imagery_folder(root: Path) -> Path:
    """A valid local-provider folder (images/ + images.csv) with no images in it."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "images.csv").write_text("name,lat,lon\n")
    return root


def spread_cameras(n: int, lat0: float = 40.0, lon0: float = -80.0) -> list[tuple[float, float]]:
    """``n`` positions about 1 km apart (each its own site)."""
    return [(lat0 + 0.01 * i, lon0) for i in range(n)]
