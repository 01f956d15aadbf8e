"""Fast tests of the orchestration pieces without Prefect or Dask: the artifact store, the
"cameras due" rules, the cluster specs, the site job's resumption marker and the CLI."""

from __future__ import annotations

import json
import pickle
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from typer.testing import CliRunner

from planetcal.catalog.cameras import read_cameras, write_cameras
from planetcal.flows.due import CameraHistory, DuePolicy, due_reason, plan_sites, select_due
from planetcal.flows.runs import find_resumable
from planetcal.infra.clusters import ClusterSpec, ClusterSpecError, load_spec
from planetcal.tasks.pipeline.site_job import run_site_job
from planetcal.tasks.pipeline.site_task import (
    CameraTask,
    SiteJobConfig,
    SiteTask,
    site_marker_key,
    site_model_key,
)
from planetcal.tasks.pipeline.store import COMPLETE_MARKER, ArtifactStore, StoreError

NOW = datetime(2026, 12, 13, 12, 0, tzinfo=UTC)


# -- store -------------------------------------------------------------------------------


@pytest.mark.parametrize("remote", [False, True])
def test_store_files_dirs_and_content_keys(tmp_path: Path, remote: bool) -> None:
    url = f"memory://planetcal-test-{tmp_path.name}" if remote else str(tmp_path / "store")
    store = ArtifactStore(url, cache_dir=tmp_path / "cache")
    assert store.is_local is (not remote)
    store.write_json("runs/r1/state.json", {"a": 1})
    assert store.read_json("runs/r1/state.json") == {"a": 1}
    assert store.list("runs") == ["r1"]
    key = store.put_blob(b"pixels")
    assert key.startswith("blobs/sha256/") and store.read_bytes(key) == b"pixels"
    assert store.put_blob(b"pixels") == key  # same content, same key
    with pytest.raises(StoreError, match="not found"):
        store.read_bytes("runs/r1/missing.json")
    with pytest.raises(StoreError, match="bad artifact key"):
        store.path("../escape")

    # A folder is visible only once complete; a failed build leaves nothing behind.
    with pytest.raises(RuntimeError), store.staging_dir("sites/abc") as tmp:
        (tmp / "site.json").write_text("{}")
        raise RuntimeError("reconstruction died")
    assert not store.dir_complete("sites/abc")
    with pytest.raises(StoreError, match="missing or incomplete"):
        store.local_dir("sites/abc")
    with store.staging_dir("sites/abc") as tmp:
        (tmp / "sparse").mkdir()
        (tmp / "sparse" / "points.bin").write_bytes(b"xyz")
        (tmp / "site.json").write_text('{"status": "ok"}')
    assert store.dir_complete("sites/abc")
    local = store.local_dir("sites/abc")
    assert (local / "sparse" / "points.bin").read_bytes() == b"xyz"
    assert (local / COMPLETE_MARKER).exists()
    # Publishing the same content key again keeps the first copy.
    other = tmp_path / "other"
    other.mkdir()
    (other / "site.json").write_text('{"status": "other"}')
    store.put_dir(other, "sites/abc")
    assert json.loads((store.local_dir("sites/abc") / "site.json").read_text()) == {"status": "ok"}
    # Stores cross process boundaries by URL.
    again = pickle.loads(pickle.dumps(store))
    assert again.url == store.url and again.dir_complete("sites/abc")


def test_store_local_write_is_atomic(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    store.write_bytes("a/b.bin", b"1" * 1000)
    store.write_bytes("a/b.bin", b"2" * 10)
    assert store.read_bytes("a/b.bin") == b"2" * 10
    assert [p.name for p in (tmp_path / "s" / "a").iterdir()] == ["b.bin"]  # no temp files


def test_store_unknown_protocol_names_the_fix() -> None:
    with pytest.raises(StoreError, match="fsspec backend"):
        ArtifactStore("nosuchproto://bucket/x")


def test_site_model_key_is_content_addressed() -> None:
    a = site_model_key(["p:1", "p:2"], {"k": 1} and SiteJobConfig())
    assert a == site_model_key(["p:2", "p:1"], SiteJobConfig())  # order does not matter
    assert a != site_model_key(["p:1", "p:3"], SiteJobConfig())
    assert a != site_model_key(["p:1", "p:2"], SiteJobConfig(min_images=5))
    assert a.startswith("sites/")


# -- which cameras are due -----------------------------------------------------------------


def _hist(**kw: object) -> CameraHistory:
    return CameraHistory(camera_id="c", **kw)  # type: ignore[arg-type]


def test_due_rules() -> None:
    p = DuePolicy(max_age_days=30, retry_after_hours=24)
    assert due_reason(None, p, NOW) == "never calibrated"
    fresh = _hist(last_status="accepted", last_at=NOW - timedelta(days=2),
                  last_accepted_at=NOW - timedelta(days=2), accepted_frame_sha256="aa")  # fmt: skip
    assert due_reason(fresh, p, NOW, frame_sha256="aa") is None
    assert due_reason(fresh, p, NOW, frame_sha256="bb") == "frame changed"
    assert due_reason(fresh, p, NOW, frame_sha256=None) is None  # unknown frame: no change
    old = _hist(last_status="accepted", last_at=NOW - timedelta(days=40),
                last_accepted_at=NOW - timedelta(days=40))  # fmt: skip
    assert due_reason(old, p, NOW).startswith("stale")  # type: ignore[union-attr]
    # Failures: 24 h, then 48 h, then 96 h of back-off.
    f1 = _hist(last_status="failed", last_at=NOW - timedelta(hours=25), failures_since_accepted=1)
    assert due_reason(f1, p, NOW).startswith("retry")  # type: ignore[union-attr]
    f2 = _hist(last_status="failed", last_at=NOW - timedelta(hours=25), failures_since_accepted=2)
    assert due_reason(f2, p, NOW) is None
    f2_later = _hist(last_status="rejected", last_at=NOW - timedelta(hours=49),
                     failures_since_accepted=2)  # fmt: skip
    assert due_reason(f2_later, p, NOW).startswith("retry")  # type: ignore[union-attr]
    assert due_reason(fresh, DuePolicy(all_cameras=True), NOW) == "all"


def test_select_due_hashes_local_frames_and_skips_disabled(tmp_path: Path) -> None:
    (tmp_path / "a.jpg").write_bytes(b"frame a v1")
    (tmp_path / "b.jpg").write_bytes(b"frame b")
    rows = [
        {"camera_id": "a", "lat": 40.0, "lon": -80.0, "image_uri": "a.jpg"},
        {"camera_id": "b", "lat": 40.0001, "lon": -80.0, "image_uri": "b.jpg"},
        {"camera_id": "off", "lat": 41.0, "lon": -80.0, "image_uri": "b.jpg", "enabled": False},
        {"camera_id": "far", "lat": 42.0, "lon": -80.0, "image_uri": "b.jpg"},
    ]
    cat = read_cameras(write_cameras(rows, tmp_path / "c.parquet"))
    import hashlib

    sha_a = hashlib.sha256(b"frame a v1").hexdigest()
    sha_b = hashlib.sha256(b"frame b").hexdigest()
    recent = NOW - timedelta(days=1)
    history = {
        cid: _hist(last_status="accepted", last_at=recent, last_accepted_at=recent,
                   accepted_frame_sha256=sha)
        for cid, sha in (("a", sha_a), ("b", sha_b), ("far", sha_b))
    }  # fmt: skip
    policy = DuePolicy()
    assert select_due(cat, history, policy, NOW) == []
    (tmp_path / "a.jpg").write_bytes(b"frame a v2")  # the camera was moved
    due = select_due(cat, history, policy, NOW)
    assert [(r.camera_id, why) for r, why in due] == [("a", "frame changed")]
    every = select_due(cat, history, DuePolicy(all_cameras=True), NOW)
    assert [r.camera_id for r, _ in every] == ["a", "b", "far"]
    sites = plan_sites(cat, every, max_gap_m=60.0)
    assert sorted(len(s.cameras) for s in sites) == [1, 2]
    assert sites[0].cameras[0].image_uri == str(tmp_path / "a.jpg")  # resolved


# -- site job resumption, runs ---------------------------------------------------------------


def test_site_job_reuses_its_marker(tmp_path: Path) -> None:
    """A site already done in this run is not redone (a lost worker's site, a resumed run)."""
    store = ArtifactStore(tmp_path / "store")
    cam = CameraTask("c1", 40.0, -80.0, str(tmp_path / "nope.jpg"), providers=("local",))
    site = SiteTask("site-x", 40.0, -80.0, 0.0, (cam,))
    first = run_site_job(site, store, "run-1", SiteJobConfig())
    assert not first.reused and first.cameras[0].status == "failed"
    assert "missing_file" in first.cameras[0].reason
    assert store.exists(site_marker_key("run-1", "site-x"))
    parts = list(
        (tmp_path / "store" / "runs" / "run-1" / "parts" / "calibrations").glob("*.parquet")
    )
    assert [p.stem for p in parts] == ["site-x"]
    again = run_site_job(site, store, "run-1", SiteJobConfig())
    assert again.reused and again.cameras == first.cameras


def test_find_resumable_skips_live_and_finished_runs(tmp_path: Path) -> None:
    import os
    import socket

    store = ArtifactStore(tmp_path / "s")
    me = {"db": "/d.duckdb", "catalog": "/c.parquet", "host": socket.gethostname()}
    store.write_json("runs/run-1/state.json", {**me, "status": "running", "pid": 2**22 + 7})
    assert find_resumable(store, "/d.duckdb", "/c.parquet") == "run-1"  # its process is gone
    assert find_resumable(store, "/other.duckdb", "/c.parquet") is None
    store.write_json("runs/run-2/state.json", {**me, "status": "running", "pid": os.getpid()})
    assert find_resumable(store, "/d.duckdb", "/c.parquet") == "run-1"  # run-2 is alive
    store.write_json("runs/run-3/state.json", {**me, "status": "ingested", "pid": 1})
    assert find_resumable(store, "/d.duckdb", "/c.parquet") is None


def test_every_command_shares_one_store_by_default(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from planetcal.tasks.pipeline.store import default_store_url, open_store
    from planetcal.tasks.settings import cache_root

    monkeypatch.delenv("PLANETCAL_STORE")
    monkeypatch.setenv("PLANETCAL_CACHE", str(tmp_path / "cache"))
    assert default_store_url() == str(tmp_path / "cache" / "store")
    assert open_store(None).url == str((tmp_path / "cache" / "store").resolve())
    assert open_store(None, tmp_path / "demo").url == str((tmp_path / "demo").resolve())
    monkeypatch.setenv("PLANETCAL_STORE", "memory://shared")
    assert default_store_url() == "memory://shared"
    # The user cache folder when planetcal's own is not set (XDG on Linux).
    monkeypatch.delenv("PLANETCAL_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "planetcal"


# -- cluster specs -----------------------------------------------------------------------------


def test_cluster_specs_load_without_their_packages(monkeypatch: pytest.MonkeyPatch) -> None:
    from prefect_dask import DaskTaskRunner

    local = load_spec("local")
    assert local.cluster_class == "distributed.LocalCluster"
    runner = local.task_runner()
    assert isinstance(runner, DaskTaskRunner) and runner.cluster_kwargs["n_workers"] == 2
    monkeypatch.setenv("SLURM_QUEUE", "gpu-short")
    for name, cls in (("kubernetes", "dask_kubernetes.operator.KubeCluster"),
                      ("gateway", "dask_gateway.GatewayCluster"),
                      ("slurm", "dask_jobqueue.SLURMCluster")):  # fmt: skip
        spec = load_spec(name)
        assert spec.cluster_class == cls and spec.adapt == {"minimum": 1, "maximum": 100}
        import importlib.util

        if importlib.util.find_spec(cls.split(".")[0]) is None:
            with pytest.raises(ClusterSpecError, match=f"pip install {spec.package}"):
                spec.task_runner()
    slurm = load_spec("slurm")
    from planetcal.infra.clusters import _expand

    assert _expand(slurm.cluster)["queue"] == "gpu-short"
    with pytest.raises(ClusterSpecError, match="unknown kind"):
        ClusterSpec("mesos")
    with pytest.raises(ClusterSpecError, match="no cluster spec"):
        load_spec("nonexistent-spec")


def test_prefect_yaml_names_the_flow_and_a_work_pool() -> None:
    import yaml

    repo = Path(__file__).resolve().parents[1]
    doc = yaml.safe_load((repo / "infra" / "prefect" / "prefect.yaml").read_text())
    dep = doc["deployments"][0]
    assert dep["entrypoint"] == "flows/recalibrate.py:recalibrate"
    assert dep["work_pool"]["name"]
    assert dep["schedules"][0]["cron"]
    assert {"catalog", "db"} <= set(dep["parameters"])
    assert (repo / "infra" / "Dockerfile.worker").is_file()


# -- CLI -----------------------------------------------------------------------------------


def test_cli_help_and_bad_input(tmp_path: Path) -> None:
    from planetcal.flows.cli import app

    runner = CliRunner()
    for cmd in ("run", "serve", "demo"):
        res = runner.invoke(app, [cmd, "--help"])
        assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["run", "--catalog", str(tmp_path / "missing.parquet"),
                              "--db", str(tmp_path / "x.duckdb"), "--no-progress"])  # fmt: skip
    # The console wraps long lines (the temporary path's length decides where).
    assert res.exit_code == 2 and "does not exist" in " ".join(res.output.split())
    res = runner.invoke(app, ["serve", "--catalog", "c.parquet", "--db", "d.duckdb",
                              "--cron", "not a cron"])  # fmt: skip
    assert res.exit_code == 2 and "cron" in res.output


def test_cli_dry_run_plans_without_running(tmp_path: Path) -> None:
    from planetcal.flows.cli import app

    rows = [{"camera_id": f"c{i}", "lat": 40.0 + i * 0.01, "lon": -80.0, "image_uri": "x.jpg"}
            for i in range(3)]  # fmt: skip
    cat = write_cameras(rows, tmp_path / "c.parquet")
    res = CliRunner().invoke(app, ["run", "--catalog", str(cat), "--db", str(tmp_path / "d.duckdb"),
                                   "--dry-run"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "sites: 3" in res.output
    assert not (tmp_path / "d.duckdb").exists()


def test_native_calls_are_bounded_by_our_own_timeout(tmp_path: Path) -> None:
    """A child stage that runs past its time is killed (Prefect does not enforce timeouts
    for sync tasks on Dask); a child that raises reports its error instead of crashing."""
    import time

    from planetcal.tasks.pipeline.children import run_child

    work = tmp_path / "run" / "work" / "site-a"
    (tmp_path / "run" / "logs").mkdir(parents=True)
    t0 = time.perf_counter()
    with pytest.raises(TimeoutError, match="did not finish within 0.2 s"):
        run_child("reconstruct", {"images": [], "out_dir": "x", "cfg": None}, 0.2, work)
    assert time.perf_counter() - t0 < 10
    with pytest.raises(RuntimeError, match="KeyError"):
        run_child("localize", {}, 120.0, work)
    assert "==== localize" in (tmp_path / "run" / "logs" / "site-a-children.log").read_text()
    assert list(work.iterdir()) == []  # requests and answers cleaned up


def test_site_job_and_ingest_through_a_remote_store(tmp_path: Path) -> None:
    """With an fsspec URL as the store (memory:// stands in for s3://), a site's parts are
    uploaded and the ingest step reads them back into the database."""
    from planetcal.catalog.db import ingest_run, query
    from planetcal.flows.runs import ingest_dir

    store = ArtifactStore(f"memory://pc-{tmp_path.name}", cache_dir=tmp_path / "cache")
    cams = tuple(
        CameraTask(f"c{i}", 40.0, -80.0, str(tmp_path / f"missing{i}.jpg"), providers=("local",))
        for i in range(2)
    )
    res = run_site_job(SiteTask("site-r", 40.0, -80.0, 0.0, cams), store, "run-r", SiteJobConfig())
    assert res.counts()["failed"] == 2
    assert store.exists("runs/run-r/parts/calibrations/site-r.parquet")
    assert store.exists("runs/run-r/logs/site-r.log")
    local = ingest_dir(store, "run-r")
    assert local.is_relative_to(tmp_path / "cache")
    out = ingest_run(tmp_path / "c.duckdb", local, {"run_id": "run-r"})
    assert out.rows["calibrations"] == 2
    got = query(tmp_path / "c.duckdb", "SELECT count(*) AS n FROM calibrations").to_pylist()
    assert got == [{"n": 2}]


def test_a_crashed_child_is_told_apart_from_an_error(tmp_path: Path) -> None:
    """A child killed by a signal (a segfault, the OOM killer) is ChildCrashed, which the
    site job turns into a retryable site error; an ordinary error is not."""
    import signal
    import threading
    import time

    import psutil

    from planetcal.tasks.pipeline.children import ChildCrashed, run_child

    work = tmp_path / "work" / "site-b"
    me = psutil.Process()

    def kill_child() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            kids = [
                p
                for p in me.children()
                if "planetcal.tasks.pipeline.children" in " ".join(p.cmdline())
            ]
            if kids:
                time.sleep(0.3)
                kids[0].send_signal(signal.SIGKILL)
                return
            time.sleep(0.05)

    t = threading.Thread(target=kill_child, daemon=True)
    t.start()
    # Images that do not exist: the child would fail on them, but it is killed first
    # while it imports the reconstruction stage.
    with pytest.raises(ChildCrashed, match="killed by signal 9"):
        run_child("reconstruct", {"images": [], "out_dir": str(tmp_path), "cfg": None}, 120, work)
    t.join(timeout=5)


def test_prefect_defaults_of_the_cli_unless_the_user_says_otherwise():
    """The ephemeral Prefect server gets time to start, and Prefect's telemetry is off
    (offline, it logged two ERROR lines per run); a user's own values win."""
    import os
    import subprocess
    import sys

    code = (
        "import planetcal.flows.recalibrate\n"
        "from prefect.settings import PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS as S\n"
        "from prefect.settings import PREFECT_SERVER_ANALYTICS_ENABLED as A\n"
        "print(S.value(), A.value())\n"
    )
    keys = ("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "PREFECT_SERVER_ANALYTICS_ENABLED")
    env = {k: v for k, v in os.environ.items() if k not in keys}
    for extra, want in (
        ({}, "180 False"),
        (dict(zip(keys, ("33", "true"), strict=True)), "33 True"),
    ):
        out = subprocess.run(
            [sys.executable, "-c", code], env={**env, **extra}, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip().splitlines()[-1] == want
