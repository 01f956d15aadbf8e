"""A run killed or stopped at a named point: nothing it started outlives it, a stopped run
is marked `interrupted` and resumes with what the current catalog asks for, and a site
that hangs is failed at its wall-clock limit (issue 29, items 2, 3 and 4).

The runs here are real `planetcal run` processes (Prefect's ephemeral server, a
LocalCluster, COLMAP children) on loopback and the synthetic `tiny` world."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest
from flows_fixtures import FrameServer, empty_imagery_folder, spread_cameras, textured_jpeg
from synth_cache import synth_world

from planetcal.catalog.cameras import write_cameras
from planetcal.catalog.db import query
from planetcal.tasks.config import file_sha256

REPO = Path(__file__).resolve().parents[2]
CLI = "import sys; from planetcal.flows.cli import main; sys.argv[0] = 'planetcal'; main()"
CHILD = "planetcal.tasks.pipeline.children"


def start_run(tmp: Path, *args: str, log: str = "run.log") -> subprocess.Popen[bytes]:
    """`planetcal run ARGS` in its own process, on Prefect's ephemeral server (a subprocess
    of the run) with a Prefect home of its own."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "400",
           "PREFECT_HOME": str(tmp / "prefect-home")}  # fmt: skip
    env.pop("PREFECT_API_URL", None)
    out = open(tmp / log, "wb")  # noqa: SIM115 - lives with the process
    return subprocess.Popen([sys.executable, "-c", CLI, "run", *args], cwd=str(tmp), env=env,
                            stdout=out, stderr=subprocess.STDOUT)  # fmt: skip


def wait_until(cond: Callable[[], bool], proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended (exit {proc.returncode}) before the point to stop it")
        time.sleep(0.2)
    pytest.fail(f"the point to stop the run was not reached within {timeout_s:g} s")


def descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.Error:
        return []


def child_stages(pid: int) -> list[psutil.Process]:
    """The stage children (COLMAP work) among ``pid``'s descendants."""
    out = []
    for p in descendants(pid):
        try:
            if CHILD in " ".join(p.cmdline()):
                out.append(p)
        except psutil.Error:
            continue
    return out


def has_child_stage(pid: int) -> bool:
    return bool(child_stages(pid))


def survivors(procs: list[psutil.Process], within_s: float) -> list[str]:
    """The command lines of ``procs`` still alive after ``within_s`` seconds (then killed,
    so that a failing test leaves nothing behind either)."""
    _, alive = psutil.wait_procs(procs, timeout=within_s)
    out = []
    for p in alive:
        try:
            out.append(" ".join(p.cmdline())[:160])
            p.kill()
        except psutil.Error:
            continue
    return out


def test_kill_9_during_site_work_leaves_no_process_behind(tmp_path: Path) -> None:
    """kill -9 of the Dask worker while a COLMAP child works ends that child with it (the
    run goes on and retries the site); kill -9 of the run then ends the Prefect server, the
    new worker and its child within seconds."""
    world = synth_world("tiny", 0)
    proc = start_run(tmp_path, "--catalog", str(world / "cameras.parquet"),
                     "--db", str(tmp_path / "c.duckdb"), "--store", str(tmp_path / "store"),
                     "--preset", "small", "--workers", "1", "--all", "--no-progress")  # fmt: skip
    try:
        wait_until(lambda: has_child_stage(proc.pid), proc, 300)
        (child,) = child_stages(proc.pid)
        worker = child.parent()
        assert worker is not None and worker.pid != proc.pid
        worker.kill()
        assert not survivors([child], within_s=5)  # it died with its worker
        assert proc.poll() is None
        wait_until(lambda: has_child_stage(proc.pid), proc, 300)  # the site's retry
        procs = descendants(proc.pid)
        kinds = " ".join(" ".join(p.cmdline()) for p in procs)
        assert "uvicorn" in kinds and CHILD in kinds  # the server and a stage child were up
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        left = survivors(procs, within_s=15)
        assert not left, left
    finally:
        if proc.poll() is None:
            proc.kill()


def test_sigterm_marks_the_run_interrupted_and_a_changed_catalog_resumes_fresh(
    tmp_path: Path,
) -> None:
    """Three one-camera sites: A and B finish, C hangs on a slow frame; SIGTERM. The run is
    `interrupted` (run folder and runs table), its processes end. Then B's frame is fixed
    and C's replaced: the second run resumes the same run id, reuses A only, redoes B and C
    from the new rows, and fetches nothing from the old URL."""
    server = FrameServer(textured_jpeg(tmp_path / "served.jpg", seed=1).read_bytes(), 600.0)
    try:
        imagery = empty_imagery_folder(tmp_path / "imagery")
        frames = {n: textured_jpeg(tmp_path / f"{n}.jpg", seed=i)
                  for i, n in enumerate(["a", "b", "b2", "c2"], start=2)}  # fmt: skip
        pos = spread_cameras(3)

        def catalog(uris: list[str]) -> Path:
            rows = [{"camera_id": f"cam{k}", "lat": pos[i][0], "lon": pos[i][1],
                     "image_uri": u, "providers": ["local"], "imagery_uri": str(imagery)}
                    for i, (k, u) in enumerate(zip("abc", uris, strict=True))]  # fmt: skip
            return Path(write_cameras(rows, tmp_path / "cams.parquet"))

        cat = catalog([str(frames["a"]), str(frames["b"]), f"{server.url}/slow/c.jpg"])
        db, store = tmp_path / "c.duckdb", tmp_path / "store"
        args = ["--catalog", str(cat), "--db", str(db), "--store", str(store),
                "--workers", "3", "--retries", "0", "--no-progress"]  # fmt: skip
        proc = start_run(tmp_path, *args)
        try:
            wait_until(lambda: len(list(store.glob("runs/*/sites/*.json"))) >= 2
                       and server.inflight >= 1, proc, 300)  # fmt: skip
            procs = descendants(proc.pid)
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
        out = (tmp_path / "run.log").read_text()
        assert rc == 128 + signal.SIGTERM, out[-3000:]
        assert "Traceback" not in out, out[-3000:]
        assert "interrupted" in [ln for ln in out.splitlines() if ln.startswith("error:")][0]
        assert not survivors(procs, within_s=15)
        (run_dir,) = list(store.glob("runs/*"))
        assert json.loads((run_dir / "state.json").read_text())["status"] == "interrupted"
        rows = query(db, "SELECT run_id, status, parts_sha256 FROM runs").to_pylist()
        assert rows == [{"run_id": run_dir.name, "status": "interrupted", "parts_sha256": None}]

        requests_before = server.count()
        catalog([str(frames["a"]), str(frames["b2"]), str(frames["c2"])])
        res = subprocess.run([sys.executable, "-c", CLI, "run", *args, "--format", "json"],
                             capture_output=True, text=True, timeout=400, cwd=str(tmp_path),
                             env={**os.environ, "PYTHONPATH": str(REPO),
                                  "PREFECT_HOME": str(tmp_path / "prefect-home")})  # fmt: skip
        assert res.returncode in (0, 1), res.stderr[-3000:]
        summary = json.loads(res.stdout)
        assert summary["resumed"] and summary["run_id"] == run_dir.name
        assert summary["sites_reused"] == 1
        assert server.count() == requests_before  # the old URL was not fetched again
        got = {r["camera_id"]: r["frame_sha256"] for r in query(
            db, "SELECT camera_id, frame_sha256 FROM calibrations").to_pylist()}  # fmt: skip
        assert got == {"cama": file_sha256(frames["a"]), "camb": file_sha256(frames["b2"]),
                       "camc": file_sha256(frames["c2"])}  # fmt: skip
        status = query(db, "SELECT status FROM runs").column("status").to_pylist()
        assert status == ["finished_with_failures"]
    finally:
        server.close()


def test_a_site_past_its_wall_clock_limit_fails_with_the_reason(tmp_path: Path) -> None:
    """`run.site_timeout_s` bounds the whole site, its reconstruction child included: the
    site's cameras fail with the reason, in about that time, and no child is left."""
    from planetcal.catalog.cameras import read_cameras
    from planetcal.flows.due import DuePolicy, plan_sites, select_due
    from planetcal.flows.recalibrate import job_config
    from planetcal.tasks.config_file import Overrides, RunOptions
    from planetcal.tasks.pipeline.site_job import run_site_job

    world = synth_world("tiny", 0)
    cat = read_cameras(str(world / "cameras.parquet"))
    (site,) = plan_sites(cat, select_due(cat, {}, DuePolicy(all_cameras=True)), 60.0)
    limit_s = 8.0
    cfg, _ = job_config(RunOptions(site_timeout_s=limit_s), "small", Overrides())
    t0 = time.monotonic()
    res = run_site_job(site, str(tmp_path / "store"), "run-deadline", cfg)
    took = time.monotonic() - t0
    assert [c.status for c in res.cameras] == ["failed"] * len(site.cameras)
    assert all("site deadline" in c.reason and "site_timeout_s" in c.reason
               for c in res.cameras), res.cameras  # fmt: skip
    assert took < limit_s + 20
    assert not [p for p in descendants(os.getpid()) if CHILD in " ".join(p.cmdline())]
