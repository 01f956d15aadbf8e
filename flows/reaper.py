"""Nothing a run started outlives it: a watchdog process, and SIGTERM / SIGINT handling.

A run process starts a Prefect API server (a uvicorn subprocess when PREFECT_API_URL is
unset), a LocalCluster's worker processes and, through them, the COLMAP children. When the
run is killed with SIGKILL none of its own clean-up runs, so :func:`ensure_reaper` starts
a small watchdog (``python -m planetcal.flows.reaper PID``) that notes the run's
descendants twice a second and, when the pipe from the run closes (the run process ended,
however it ended), terminates those still alive: SIGTERM, then SIGKILL after
:data:`GRACE_S`. The children also die with their own parent (see
:mod:`planetcal.tasks.pipeline.children`), which covers those started between two looks.

:func:`stop_on_signals` turns SIGTERM and SIGINT into :class:`RunInterrupted` in the
run's main thread, so that the flow can mark the run ``interrupted`` and leave it
resumable before it exits.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from types import FrameType

from planetcal.tasks.log import get_logger

log = get_logger(__name__)

POLL_S = 0.5  # how often the watchdog notes the run's descendants
GRACE_S = 3.0  # between SIGTERM and SIGKILL of what outlived the run

_reaper: subprocess.Popen[bytes] | None = None
_reaper_lock = threading.Lock()


class RunInterrupted(BaseException):
    """SIGTERM or SIGINT reached the run. A BaseException, like KeyboardInterrupt, so that
    the handlers of a site's own errors do not take it for one."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(f"stopped by {signal.Signals(signum).name}")


def ensure_reaper() -> None:
    """Start this process's watchdog once (later calls do nothing). It lives until this
    process exits; then it ends the descendants this process left behind."""
    global _reaper
    with _reaper_lock:
        if _reaper is not None and _reaper.poll() is None:
            return
        _reaper = subprocess.Popen(
            [sys.executable, "-m", "planetcal.flows.reaper", str(os.getpid())],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, "PYTHONPATH": _package_path()},
        )


def _package_path() -> str:
    from planetcal.tasks.pipeline.children import PACKAGE_PARENT

    rest = os.environ.get("PYTHONPATH")
    return os.pathsep.join([str(PACKAGE_PARENT), *([rest] if rest else [])])


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within the block, SIGTERM and SIGINT raise :class:`RunInterrupted` in the main thread
    (outside the main thread, where handlers cannot be set, nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        raise RunInterrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def end_processes(pids: dict[int, float], grace_s: float = GRACE_S) -> int:
    """Terminate the processes ``pid -> create_time`` still alive (a pid reused by another
    process is left alone), and their own descendants; returns how many were ended."""
    import psutil

    procs: dict[int, psutil.Process] = {}
    for pid, created in pids.items():
        try:
            p = psutil.Process(pid)
            if abs(p.create_time() - created) > 0.01:
                continue
            procs[pid] = p
            for c in p.children(recursive=True):
                procs.setdefault(c.pid, c)
        except psutil.Error:
            continue
    procs.pop(os.getpid(), None)
    for p in procs.values():
        with contextlib.suppress(psutil.Error):
            p.terminate()
    _, alive = psutil.wait_procs(list(procs.values()), timeout=grace_s)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    psutil.wait_procs(alive, timeout=grace_s)
    return len(procs)


def _watch(parent_pid: int) -> int:
    """The watchdog's loop: note ``parent_pid``'s descendants until stdin closes, then end
    them."""
    import psutil

    # Ctrl-C reaches the whole foreground process group: the watchdog must stay to clean up.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    seen: dict[int, float] = {}
    try:
        parent = psutil.Process(parent_pid)
    except psutil.Error:
        return 0
    me = os.getpid()
    while True:
        try:
            for c in parent.children(recursive=True):
                if c.pid != me:
                    seen.setdefault(c.pid, c.create_time())
        except psutil.Error:
            pass  # the parent is gone: stdin reports it at once
        # Forget what has exited (a run starts a child per camera).
        seen = {pid: t for pid, t in seen.items() if psutil.pid_exists(pid)}
        ready, _, _ = select.select([sys.stdin.buffer], [], [], POLL_S)
        if ready and not os.read(sys.stdin.fileno(), 4096):
            break
    end_processes(seen)
    return 0


if __name__ == "__main__":
    sys.exit(_watch(int(sys.argv[1])))
