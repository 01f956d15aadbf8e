"""Unit tests of planetcal.tasks.pipeline.profiling: stage timing, nesting, peak RSS, decorators, instrument."""

from __future__ import annotations

import json
import threading
import time
import types

import numpy as np
import pytest

from planetcal.tasks.pipeline.profiling import (
    Profiler,
    current_profiler,
    current_rss_bytes,
    instrument,
    max_rss_bytes,
    profiled,
    stage,
)

MIB = 1 << 20


def test_rss_readers_are_plausible() -> None:
    rss = current_rss_bytes()
    assert 10 * MIB < rss < 64 * 1024 * MIB
    assert max_rss_bytes() >= rss * 0.5  # the high-water mark is at least of that order


def test_stage_times_and_accumulates() -> None:
    with Profiler() as prof:
        for _ in range(3):
            with prof.stage("sleep"):
                time.sleep(0.03)
    rec = prof.records["sleep"]
    assert rec.calls == 3
    assert 0.09 <= rec.wall_s < 1.0
    assert rec.cpu_s < rec.wall_s  # sleeping costs no CPU
    assert prof.seconds("sleep") == rec.wall_s
    assert prof.seconds("never") == 0.0


def test_cpu_time_of_busy_stage() -> None:
    with Profiler() as prof, prof.stage("busy"):
        t0 = time.process_time()
        while time.process_time() - t0 < 0.1:
            pass
    assert prof.records["busy"].cpu_s >= 0.09


def test_nested_stages_get_paths() -> None:
    with Profiler() as prof:
        with prof.stage("outer"):
            with prof.stage("inner"):
                time.sleep(0.01)
            with stage("inner"):  # module-level helper uses the current profiler
                pass
        with prof.stage("inner"):
            pass
    assert set(prof.records) == {"outer", "outer/inner", "inner"}
    assert prof.records["outer/inner"].calls == 2
    assert prof.records["outer"].wall_s >= prof.records["outer/inner"].wall_s


def test_peak_rss_sees_a_transient_allocation() -> None:
    with Profiler(sample_interval_s=0.005) as prof, prof.stage("alloc"):
        start = prof.records["alloc"].rss_start_bytes
        a = np.ones(160 * MIB // 8)  # touched pages: RSS really grows
        # Wait for the sampling thread to see them before they go: a fixed 50 ms sleep
        # was not enough on a loaded box (it saw 96 of the 160 MiB).
        deadline = time.monotonic() + 5.0
        while prof.peak_rss_bytes < start + 120 * MIB and time.monotonic() < deadline:
            time.sleep(0.01)
        del a
    rec = prof.records["alloc"]
    assert rec.peak_rss_bytes - rec.rss_start_bytes >= 120 * MIB
    assert rec.peak_rss_bytes >= rec.rss_end_bytes
    assert prof.peak_rss_bytes >= rec.peak_rss_bytes
    d = prof.to_dict()
    json.dumps(d)  # JSON-able
    assert d["stages"]["alloc"]["peak_rss_mib"] >= 120


def test_current_profiler_and_noop_without_one() -> None:
    assert current_profiler() is None

    @profiled()
    def work(x: int) -> int:
        return x + 1

    @profiled("named")
    def other() -> str:
        return "ok"

    assert work(1) == 2  # no profiler: plain call
    with stage("x") as rec:
        assert rec is None
    with Profiler() as prof:
        assert current_profiler() is prof
        assert work(2) == 3
        assert other() == "ok"
    assert current_profiler() is None
    assert prof.records["work"].calls == 1
    assert prof.records["named"].calls == 1
    assert work.__name__ == "work"


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="sample_interval_s"):
        Profiler(sample_interval_s=0)
    prof = Profiler()
    with pytest.raises(ValueError, match="stage name"), prof.stage("a/b"):
        pass
    with pytest.raises(ValueError, match="stage name"), prof.stage(""):
        pass
    prof.close()
    with (
        pytest.raises(AttributeError, match="no_such"),
        instrument(types.SimpleNamespace(), "no_such", "x"),
    ):
        pass


class _Thing:
    factor = 3

    def method(self, x: int) -> int:
        return x * self.factor

    @classmethod
    def cmethod(cls, x: int) -> int:
        return x * cls.factor

    @staticmethod
    def smethod(x: int) -> int:
        return -x


def test_instrument_module_function_and_restore() -> None:
    mod = types.ModuleType("fake_stage_module")

    def run(x: int) -> int:
        return x * 2

    mod.run = run  # type: ignore[attr-defined]
    with Profiler() as prof:
        with instrument(mod, "run", "running"):
            assert mod.run(4) == 8
            assert mod.run(5) == 10
            assert mod.run is not run
        assert mod.run is run
        mod.run(1)  # no longer timed
    assert prof.records["running"].calls == 2


def test_instrument_methods_classmethods_staticmethods_and_instances() -> None:
    thing = _Thing()
    with Profiler() as prof:
        with (
            instrument(_Thing, "method", "m"),
            instrument(_Thing, "cmethod", "c"),
            instrument(_Thing, "smethod", "s"),
        ):
            assert thing.method(2) == 6
            assert _Thing.cmethod(2) == 6
            assert thing.smethod(2) == -2
        with instrument(thing, "method", "inst"):
            assert thing.method(1) == 3
            assert _Thing().method(1) == 3  # other instances are not timed
        assert "method" not in vars(thing)  # the instance attribute is gone again
    assert {k: r.calls for k, r in prof.records.items()} == {"m": 1, "c": 1, "s": 1, "inst": 1}
    assert isinstance(_Thing.__dict__["cmethod"], classmethod)
    assert isinstance(_Thing.__dict__["smethod"], staticmethod)


def test_explicit_profiler_and_threads_keep_their_own_stack() -> None:
    prof = Profiler()

    def worker() -> None:
        with prof.stage("thread"):
            time.sleep(0.01)

    with prof.stage("main"):
        t = threading.Thread(target=worker)
        t.start()
        t.join()
    prof.close()
    assert set(prof.records) == {"main", "thread"}  # not "main/thread"
