"""Wall time, CPU time and peak memory per named stage (the speed benchmarks).

A :class:`Profiler` records, for every stage it sees, the wall-clock seconds, the process
CPU seconds (all threads), the number of calls and the peak resident set size (RSS, bytes)
reached while the stage ran. Peak RSS is sampled by one background thread (default every
20 ms) plus a sample at each stage's entry and exit, so a stage shorter than the interval
still gets a figure; the process-lifetime high-water mark (``getrusage``'s ``ru_maxrss``)
is reported beside it. tracemalloc stays off: it slows numpy-heavy code severalfold and
misses native allocations (COLMAP, onnxruntime), which RSS sees.

Stages nest: a stage entered inside another is recorded under the path ``outer/inner``,
so the extraction of a camera frame inside ``localize`` is told apart from the site's.
Repeated entries of one path accumulate (seconds and calls add, peak is the maximum).

Three ways to use it::

    with Profiler() as prof:                 # makes ``prof`` the current profiler
        with prof.stage("cutting"):          # explicit
            ...
        run_stage()                          # @profiled("mapping") records into prof
        with instrument(planetcal.tasks.sfm.reconstruct, "verify_and_map", "mapping"):
            reconstruct_site(...)            # another module's function, timed per call
    prof.to_dict()

:func:`profiled` and :func:`stage` do nothing measurable when no profiler is current, so
stage functions can carry them in production.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import inspect
import os
import resource
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any, ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")

GIB = float(1 << 30)
MIB = float(1 << 20)

_current: contextvars.ContextVar[Profiler | None] = contextvars.ContextVar(
    "planetcal_profiler", default=None
)


def current_rss_bytes() -> int:
    """Resident set size of this process now, in bytes (0 if it cannot be read)."""
    try:
        import psutil

        return int(psutil.Process().memory_info().rss)
    except Exception:  # psutil missing or the platform refuses: fall back to /proc
        try:
            with open("/proc/self/statm") as fp:
                return int(fp.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            return 0


def max_rss_bytes(children: bool = False) -> int:
    """Lifetime peak RSS in bytes of this process (or of its waited-for children)."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    peak = int(resource.getrusage(who).ru_maxrss)
    # Linux reports kilobytes, macOS bytes.
    return peak if sys.platform == "darwin" else peak * 1024


@dataclass
class StageRecord:
    """What one stage path cost: seconds (wall, CPU), calls, peak RSS bytes while it ran
    and the RSS at its first entry and last exit."""

    name: str
    wall_s: float = 0.0
    cpu_s: float = 0.0
    calls: int = 0
    peak_rss_bytes: int = 0
    rss_start_bytes: int = 0
    rss_end_bytes: int = 0

    @property
    def peak_rss_gib(self) -> float:
        return self.peak_rss_bytes / GIB

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["peak_rss_mib"] = round(self.peak_rss_bytes / MIB, 1)
        return d


class _Active:
    """A running stage: its path and the largest RSS seen since it began."""

    __slots__ = ("path", "peak")

    def __init__(self, path: str, rss: int) -> None:
        self.path = path
        self.peak = rss


class Profiler:
    """Records :class:`StageRecord` per stage path; see the module docstring.

    ``sample_interval_s``: period of the RSS sampling thread (seconds, > 0). Thread-safe:
    stages may run in several threads, each keeps its own nesting stack.
    """

    def __init__(self, sample_interval_s: float = 0.02) -> None:
        if not sample_interval_s > 0:
            raise ValueError(f"sample_interval_s must be > 0, got {sample_interval_s}")
        self.sample_interval_s = float(sample_interval_s)
        self.records: dict[str, StageRecord] = {}
        self._lock = threading.Lock()
        self._active: list[_Active] = []
        self._local = threading.local()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._token: contextvars.Token[Profiler | None] | None = None
        self.peak_rss_bytes = current_rss_bytes()  # over everything this profiler saw

    # --- lifecycle ------------------------------------------------------------------

    def __enter__(self) -> Profiler:
        self._token = _current.set(self)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        if self._token is not None:
            _current.reset(self._token)
            self._token = None

    def close(self) -> None:
        """Stop the sampling thread (records stay readable)."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._thread = None

    def _ensure_sampler(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._sample_loop, name="rss-sampler", daemon=True)
        self._thread.start()

    def _sample_loop(self) -> None:
        while not self._stop.wait(self.sample_interval_s):
            self._sample()

    def _sample(self) -> int:
        rss = current_rss_bytes()
        with self._lock:
            if rss > self.peak_rss_bytes:
                self.peak_rss_bytes = rss
            for a in self._active:
                if rss > a.peak:
                    a.peak = rss
        return rss

    # --- stages ---------------------------------------------------------------------

    def _stack(self) -> list[str]:
        st: list[str] | None = getattr(self._local, "stack", None)
        if st is None:
            st = []
            self._local.stack = st
        return st

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[StageRecord]:
        """Time the ``with`` body as stage ``name`` (nested under the running stage)."""
        if not name or "/" in name:
            raise ValueError(f"stage name must be non-empty and contain no '/', got {name!r}")
        stack = self._stack()
        path = "/".join([*stack, name])
        with self._lock:
            rec = self.records.setdefault(path, StageRecord(path))
        self._ensure_sampler()
        rss0 = self._sample()
        active = _Active(path, rss0)
        with self._lock:
            self._active.append(active)
            if rec.calls == 0:
                rec.rss_start_bytes = rss0
        stack.append(name)
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            yield rec
        finally:
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            stack.pop()
            rss1 = self._sample()
            with self._lock:
                self._active.remove(active)
                rec.wall_s += wall
                rec.cpu_s += cpu
                rec.calls += 1
                rec.peak_rss_bytes = max(rec.peak_rss_bytes, active.peak, rss1)
                rec.rss_end_bytes = rss1

    def seconds(self, path: str) -> float:
        """Wall seconds of stage ``path`` (0.0 if it never ran)."""
        r = self.records.get(path)
        return r.wall_s if r is not None else 0.0

    def to_dict(self) -> dict[str, Any]:
        """{"stages": {path: record dict}, "peak_rss_bytes", "max_rss_bytes"} (JSON-able)."""
        with self._lock:
            stages = {p: r.to_dict() for p, r in self.records.items()}
            peak = self.peak_rss_bytes
        return {"stages": stages, "peak_rss_bytes": peak, "max_rss_bytes": max_rss_bytes()}


def current_profiler() -> Profiler | None:
    """The profiler made current by ``with Profiler():`` in this context, if any."""
    return _current.get()


@contextlib.contextmanager
def stage(name: str) -> Iterator[StageRecord | None]:
    """Record the body as ``name`` in the current profiler; a no-op without one."""
    prof = _current.get()
    if prof is None:
        yield None
        return
    with prof.stage(name) as rec:
        yield rec


def profiled(name: str | None = None) -> Callable[[Callable[P, R]], Callable[P, R]]:
    """Decorator: each call of the function is stage ``name`` (default: its ``__name__``)
    of the current profiler; without a current profiler the call goes straight through."""

    def deco(fn: Callable[P, R]) -> Callable[P, R]:
        label = name or fn.__name__

        @functools.wraps(fn)
        def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
            prof = _current.get()
            if prof is None:
                return fn(*args, **kwargs)
            with prof.stage(label):
                return fn(*args, **kwargs)

        return wrapper

    return deco


@contextlib.contextmanager
def instrument(
    owner: Any, attr: str, name: str, profiler: Profiler | None = None
) -> Iterator[None]:
    """Temporarily replace ``owner.attr`` (a module function, a class's method,
    classmethod or staticmethod, or one object's bound method) with a version timed as
    stage ``name``; restored on exit.

    Times another area's function without editing it. ``profiler`` defaults to the current
    one at call time. Raises AttributeError naming the attribute if ``owner`` lacks it.
    """
    if not hasattr(owner, attr):
        raise AttributeError(f"{owner!r} has no attribute {attr!r} to instrument")
    static = inspect.getattr_static(owner, attr)
    is_class = inspect.isclass(owner)

    def timed(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            prof = profiler or _current.get()
            if prof is None:
                return fn(*args, **kwargs)
            with prof.stage(name):
                return fn(*args, **kwargs)

        return wrapper

    replacement: Any
    own = getattr(owner, "__dict__", None)
    if not is_class and not inspect.ismodule(owner):
        # An instance: time its bound method through an instance attribute.
        had_own = own is not None and attr in own
        setattr(owner, attr, timed(getattr(owner, attr)))
        try:
            yield
        finally:
            if had_own:
                setattr(owner, attr, static)
            else:
                delattr(owner, attr)
        return
    if is_class and isinstance(static, classmethod):
        replacement = classmethod(timed(static.__func__))
    elif is_class and isinstance(static, staticmethod):
        replacement = staticmethod(timed(static.__func__))
    elif callable(static):
        replacement = timed(static)
    else:
        raise TypeError(f"{owner!r}.{attr} is not callable; cannot instrument it")
    had_own = own is not None and attr in own
    setattr(owner, attr, replacement)
    try:
        yield
    finally:
        if had_own:
            setattr(owner, attr, static)
        else:  # inherited from a base class: drop the override, don't shadow the base
            delattr(owner, attr)
