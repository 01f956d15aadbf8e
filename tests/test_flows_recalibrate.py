"""The recalibrate flow on real multi-process Dask clusters on loopback, with one Prefect
test harness for the session: failure isolation, idempotence, a worker killed mid-run,
and a flow process killed and resumed."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import flows_fixtures
import pytest
from flows_fixtures import (
    REPO,
    FrameServer,
    LoopbackCluster,
    empty_imagery_folder,
    spread_cameras,
    textured_jpeg,
)

from planetcal.catalog.cameras import write_cameras
from planetcal.catalog.db import query

# The fixtures this module uses (flows_fixtures is shared; the harness lives here only).
booting_cluster = flows_fixtures.booting_cluster
prefect_harness = flows_fixtures.prefect_harness
session_cluster = flows_fixtures.session_cluster
frame_server = flows_fixtures.frame_server


def _scalar(db: Path, sql: str) -> Any:
    return next(iter(query(db, sql).to_pylist()[0].values()))


def _run(address: str, **params: Any) -> dict[str, Any]:
    from planetcal.flows.recalibrate import make_task_runner, recalibrate

    flow = recalibrate.with_options(task_runner=make_task_runner(address=address))
    return flow(**{"site_retries": 0, **params})  # type: ignore[no-any-return]


def _slow_catalog(tmp: Path, server: FrameServer, n: int) -> Path:
    """``n`` cameras ~1 km apart (n sites) whose frames come slowly over HTTP and whose
    imagery folder holds no images: each site fetches a real frame, searches, and fails
    with 'no images'."""
    imagery = empty_imagery_folder(tmp / "imagery")
    rows = [
        {
            "camera_id": f"slow{i:02d}",
            "lat": lat,
            "lon": lon,
            "image_uri": f"{server.url}/slow/slow{i:02d}.jpg",
            "providers": ["local"],
            "imagery_uri": str(imagery),
        }
        for i, (lat, lon) in enumerate(spread_cameras(n))
    ]
    return Path(write_cameras(rows, tmp / "slow.parquet"))


def test_failure_isolation_and_idempotence(
    tmp_path: Path,
    prefect_harness: str,
    session_cluster: LoopbackCluster,
    frame_server: FrameServer,
) -> None:
    frames = tmp_path / "frames"
    textured_jpeg(frames / "good_a.jpg", 2)
    textured_jpeg(frames / "good_b.jpg", 3)
    (frames / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0" + b"not really a jpeg" * 20)
    imagery = empty_imagery_folder(tmp_path / "imagery")
    base = {"providers": ["local"], "imagery_uri": "imagery"}
    rows = [
        {"camera_id": "corrupt", "lat": 40.00, "lon": -80.0, "image_uri": "frames/corrupt.jpg", **base},
        {"camera_id": "html", "lat": 40.01, "lon": -80.0,
         "image_uri": f"{frame_server.url}/html/cam.jpg", **base},
        {"camera_id": "noimagery", "lat": 40.02, "lon": -80.0, "image_uri": "frames/good_a.jpg",
         "providers": ["local"], "imagery_uri": "no_such_folder"},
        # Two cameras 20 m apart: one site; both get through frames and search.
        {"camera_id": "goes_on_a", "lat": 40.03, "lon": -80.0, "image_uri": "frames/good_a.jpg", **base},
        {"camera_id": "goes_on_b", "lat": 40.03018, "lon": -80.0, "image_uri": "frames/good_b.jpg", **base},
        {"camera_id": "off", "lat": 40.04, "lon": -80.0, "image_uri": "frames/good_a.jpg",
         "enabled": False, **base},
    ]  # fmt: skip
    assert imagery.is_dir()
    catalog = Path(write_cameras(rows, tmp_path / "cams.parquet"))
    db = tmp_path / "catalog.duckdb"

    s1 = _run(session_cluster.address, catalog=str(catalog), db=str(db))
    assert s1["cameras_due"] == 5 and s1["sites"] == 4
    assert s1["counts"] == {"accepted": 0, "rejected": 0, "failed": 5}
    reasons = {
        r["camera_id"]: r["reason"]
        for r in query(db, f"SELECT camera_id, reason FROM calibrations WHERE run_id = '{s1['run_id']}'").to_pylist()
    }  # fmt: skip
    assert set(reasons) == {"corrupt", "html", "noimagery", "goes_on_a", "goes_on_b"}
    assert "not_image" in reasons["corrupt"]
    assert "html_page" in reasons["html"]
    assert "no_such_folder" in reasons["noimagery"] and "does not exist" in reasons["noimagery"]
    # These two passed the frame and search stages and failed on the imagery found.
    assert "no images within" in reasons["goes_on_a"]
    assert reasons["goes_on_a"] == reasons["goes_on_b"]
    # Frames were hashed into the failure records (the frame-changed rule needs them).
    assert _scalar(db, "SELECT count(*) FROM calibrations WHERE frame_sha256 IS NOT NULL") == 3
    run_log = Path(s1["run_dir"]) / "run.log"
    assert "run " + s1["run_id"] in run_log.read_text()
    assert _scalar(db, "SELECT n_failed FROM runs") == 5

    # Idempotence: nothing changed, failures not yet due for retry -> a run row, no rows.
    before = {
        t: _scalar(db, f"SELECT count(*) FROM {t}")
        for t in ("calibrations", "metrics", "imagery", "cameras")
    }
    s2 = _run(session_cluster.address, catalog=str(catalog), db=str(db))
    assert s2["run_id"] != s1["run_id"] and s2["cameras_due"] == 0 and s2["sites"] == 0
    after = {t: _scalar(db, f"SELECT count(*) FROM {t}") for t in before}
    assert after == before
    assert _scalar(db, "SELECT count(*) FROM runs") == 2
    assert _scalar(db, f"SELECT n_cameras FROM runs WHERE run_id = '{s2['run_id']}'") == 0

    # Failures whose retry time has come are due again (retry_after_hours=0).
    s3 = _run(session_cluster.address, catalog=str(catalog), db=str(db), retry_after_hours=0.0)
    assert s3["cameras_due"] == 5 and s3["due_reasons"] == {"retry": 5}
    assert _scalar(db, "SELECT count(*) FROM calibrations") == before["calibrations"] + 5


def test_resume_after_killing_flow_process(
    tmp_path: Path,
    prefect_harness: str,
    session_cluster: LoopbackCluster,
    frame_server: FrameServer,
) -> None:
    n = 6
    frame_server.delay_s = 1.5
    catalog = _slow_catalog(tmp_path, frame_server, n)
    db = tmp_path / "catalog.duckdb"
    store = tmp_path / "store"
    code = (
        "from planetcal.flows.recalibrate import make_task_runner, recalibrate\n"
        f"recalibrate.with_options(task_runner=make_task_runner(address={session_cluster.address!r}))"
        f"(catalog={str(catalog)!r}, db={str(db)!r}, store={str(store)!r}, site_retries=0)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "PREFECT_API_URL": prefect_harness}
    log = open(tmp_path / "flow.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(REPO), env=env, stdout=log,
                            stderr=subprocess.STDOUT)  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        markers: list[Path] = []
        while time.monotonic() < deadline and proc.poll() is None:
            markers = list(store.glob("runs/*/sites/*.json"))
            if len(markers) >= 2:
                break
            time.sleep(0.1)
        assert proc.poll() is None, (tmp_path / "flow.log").read_text()[-3000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(markers) >= 2
    killed_run = markers[0].parents[1].name
    assert not db.exists() or _scalar(db, "SELECT count(*) FROM runs") == 0

    summary = _run(session_cluster.address, catalog=str(catalog), db=str(db), store=str(store))
    assert summary["resumed"] and summary["run_id"] == killed_run
    assert summary["sites_reused"] >= 2
    assert summary["cameras_due"] == n and sum(summary["counts"].values()) == n
    assert _scalar(db, "SELECT count(*) FROM runs") == 1
    assert _scalar(db, "SELECT count(DISTINCT camera_id) FROM calibrations") == n
    assert _scalar(db, "SELECT count(*) FROM calibrations") == n


def test_serve_registers_a_cron_deployment(tmp_path: Path, prefect_harness: str) -> None:
    """`planetcal serve --cron` registers the flow with its schedule on the Prefect API."""
    from prefect.client.orchestration import get_client

    code = "import sys; from planetcal.flows.cli import main; sys.argv[0] = 'planetcal'; main()"
    # serve validates the catalog before it registers anything.
    write_cameras([{"camera_id": "c0", "lat": 40.0, "lon": -80.0, "image_uri": "c0.jpg"}],
                  tmp_path / "cams.parquet")  # fmt: skip
    args = ["serve", "--catalog", str(tmp_path / "cams.parquet"), "--db", str(tmp_path / "c.duckdb"),
            "--cron", "15 2 * * *", "--name", "test-nightly", "--workers", "1"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO), "PREFECT_API_URL": prefect_harness}
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-c", code, *args], cwd=str(REPO), env=env,
                            stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
    dep = None
    try:
        deadline = time.monotonic() + 120
        with get_client(sync_client=True) as client:
            while dep is None and time.monotonic() < deadline and proc.poll() is None:
                try:
                    dep = client.read_deployment_by_name("recalibrate/test-nightly")
                except Exception:
                    time.sleep(0.5)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert dep is not None, (tmp_path / "serve.log").read_text()[-3000:]
    assert [s.schedule.cron for s in dep.schedules] == ["15 2 * * *"]  # type: ignore[union-attr]
    assert dep.parameters["catalog"] == str(tmp_path / "cams.parquet")
    assert dep.parameters["db"] == str((tmp_path / "c.duckdb").resolve())


@pytest.mark.slow
def test_end_to_end_tiny_world_via_cli(
    tmp_path: Path, prefect_harness: str, session_cluster: LoopbackCluster
) -> None:
    """`planetcal run` on the synthetic `tiny` world plus two broken cameras: the world's
    cameras go through imagery -> reconstruction -> localization -> gates for real, the
    broken ones fail with their reasons, and a second run reuses the cached site model."""

    from synth_cache import synth_world
    from typer.testing import CliRunner

    from planetcal.catalog.cameras import read_cameras
    from planetcal.flows.cli import app
    from planetcal.tasks.evaluate.metrics import evaluate, records_from_db

    world = synth_world("tiny", 0)
    cat = read_cameras(world / "cameras.parquet")
    rows: list[dict[str, Any]] = []
    for r in cat.rows:
        row = r.to_row()
        row.update(image_uri=cat.resolve(r.image_uri), imagery_uri=cat.resolve(r.imagery_uri or ""))
        rows.append(row)
    world_ids = sorted(r["camera_id"] for r in rows)
    (tmp_path / "corrupt.jpg").write_bytes(b"\xff\xd8\xff" + b"\x00" * 300)
    far = {"lat": rows[0]["lat"] + 0.05, "lon": rows[0]["lon"], "providers": ["synthetic"]}
    rows.append({**far, "camera_id": "broken_frame", "image_uri": str(tmp_path / "corrupt.jpg"),
                 "imagery_uri": rows[0]["imagery_uri"]})  # fmt: skip
    rows.append({**far, "lat": far["lat"] + 0.05, "camera_id": "no_imagery",
                 "image_uri": rows[0]["image_uri"], "imagery_uri": str(tmp_path / "gone")})  # fmt: skip
    catalog = write_cameras(rows, tmp_path / "cams.parquet")
    db = tmp_path / "catalog.duckdb"
    store = tmp_path / "store"
    args = ["run", "--catalog", str(catalog), "--db", str(db), "--store", str(store),
            "--dask-address", session_cluster.address, "--preset", "small", "--retries", "0"]  # fmt: skip

    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output  # ran, and some cameras failed
    assert "site models built" in res.output
    (first,) = [json.loads(p.read_text()) for p in store.glob("runs/*/summary.json")]
    assert first["cameras_due"] == len(world_ids) + 2 and first["site_models_built"] == 1
    recs = {r.camera_id: r for r in records_from_db(db, first["run_id"])}
    assert "not_image" in recs["broken_frame"].reason
    assert recs["no_imagery"].reason.startswith("imagery: synthetic:")
    assert str(tmp_path / "gone") in recs["no_imagery"].reason
    for cid in world_ids:
        # The real chain ran: the camera was localized and gated (accepted or rejected with
        # the gates' reasons), not failed by a stage.
        assert recs[cid].status in ("accepted", "rejected"), recs[cid].reason
        assert recs[cid].site_id and recs[cid].imagery_ids
    report = evaluate(world / "ground_truth.json", list(recs.values()))
    assert len(report.cameras) == len(world_ids)
    assert _scalar(db, "SELECT count(*) FROM imagery") == 6

    # A second run over every camera: the site model comes from the store.
    res2 = CliRunner().invoke(app, [*args, "--all"])
    assert res2.exit_code == 1, res2.output
    summaries = [json.loads(p.read_text()) for p in store.glob("runs/*/summary.json")]
    (second,) = [s for s in summaries if s["run_id"] != first["run_id"]]
    assert second["site_models_cached"] == 1 and second["site_models_built"] == 0
    assert second["seconds"] < 0.5 * first["seconds"], (first["seconds"], second["seconds"])
    assert _scalar(db, "SELECT count(*) FROM runs") == 2


def test_worker_killed_mid_run_loses_no_camera(
    tmp_path: Path,
    prefect_harness: str,
    session_cluster: LoopbackCluster,
    frame_server: FrameServer,
) -> None:
    """Kill one of the two worker processes while both are busy (this test runs last: it
    leaves the session's cluster with a replacement worker)."""
    n = 8
    frame_server.delay_s = 1.5
    catalog = _slow_catalog(tmp_path, frame_server, n)
    db = tmp_path / "catalog.duckdb"
    cluster = session_cluster
    victim = cluster.workers[0]
    killed = threading.Event()

    def killer() -> None:
        deadline = time.monotonic() + 120
        # Wait until both workers are inside a frame request (one worker thread each),
        # so that the victim is certainly in the middle of a site.
        while time.monotonic() < deadline and not (
            frame_server.count() >= 3 and frame_server.inflight == 2
        ):
            time.sleep(0.01)
        victim.send_signal(signal.SIGKILL)
        killed.set()

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    summary = _run(cluster.address, catalog=str(catalog), db=str(db))
    cluster.add_worker("w-replacement")
    assert killed.is_set() and victim.poll() is not None
    assert summary["cameras_due"] == n
    rows = query(db, "SELECT camera_id, status, reason FROM calibrations").to_pylist()
    assert sorted(r["camera_id"] for r in rows) == [f"slow{i:02d}" for i in range(n)]
    # Every camera went through its real chain (no 'site job failed' from a lost worker).
    assert all("no images within" in r["reason"] for r in rows), rows
    # The site the dead worker was fetching was run again on the other worker.
    assert frame_server.count() > n


@pytest.mark.slow
def test_mixed_real_and_synthetic_catalog(
    tmp_path: Path,
    prefect_harness: str,
    session_cluster: LoopbackCluster,
    shared_data: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 9's check: the synthetic world's cameras plus 20 real cameras imported from
    OpenTrafficCamMap in one run. The synthetic ones calibrate; the real ones, whose URLs
    cannot be reached from here, fail with a network reason; the run completes."""
    from synth_cache import synth_world
    from typer.testing import CliRunner

    from planetcal.catalog.cameras import read_cameras
    from planetcal.catalog.importers import import_list
    from planetcal.flows.cli import app
    from planetcal.tasks.evaluate.metrics import records_from_db

    # Fence every frame fetch to loopback, so no process of this test reaches the internet.
    monkeypatch.setenv("PLANETCAL_ALLOWED_HOSTS", "127.0.0.1,localhost")
    world = synth_world("tiny", 0)
    cat = read_cameras(world / "cameras.parquet")
    rows: list[dict[str, Any]] = []
    for r in cat.rows:
        row = r.to_row()
        row.update(image_uri=cat.resolve(r.image_uri), imagery_uri=cat.resolve(r.imagery_uri or ""))
        rows.append(row)
    synthetic_ids = {r["camera_id"] for r in rows}
    report = import_list("opentrafficcammap", shared_data / "opentrafficcammap" / "USA.json")
    real = [r.to_row() for r in report.rows[::300][:20]]
    assert len(real) == 20
    real_ids = {r["camera_id"] for r in real}
    catalog = write_cameras(rows + real, tmp_path / "mixed.parquet")
    db = tmp_path / "catalog.duckdb"
    args = ["run", "--catalog", str(catalog), "--db", str(db), "--store", str(tmp_path / "store"),
            "--dask-address", session_cluster.address, "--preset", "small", "--retries", "0"]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output  # the run completed, and some cameras failed
    run_id = _scalar(db, "SELECT run_id FROM runs")
    recs = {r.camera_id: r for r in records_from_db(db, run_id)}
    assert set(recs) == synthetic_ids | real_ids
    for cid in real_ids:
        assert recs[cid].status == "failed"
        assert "network" in recs[cid].reason or "host" in recs[cid].reason, recs[cid].reason
        assert recs[cid].fx is None  # nothing that could pass for a calibration
    for cid in synthetic_ids:
        assert recs[cid].status in ("accepted", "rejected"), recs[cid].reason
    assert any(recs[cid].status == "accepted" for cid in synthetic_ids)


def test_config_and_set_reach_the_worker(
    tmp_path: Path, prefect_harness: str, session_cluster: LoopbackCluster
) -> None:
    """`planetcal run --config cfg.toml --set localization.ransac_restarts=2`: the run
    folder's config.toml holds both, and the records the workers wrote carry the hash of
    the calibration config with both applied (what the worker's site job used)."""
    import tomllib

    from typer.testing import CliRunner

    from planetcal.flows.cli import app
    from planetcal.flows.recalibrate import job_config
    from planetcal.tasks.config import config_hash
    from planetcal.tasks.config_file import Overrides, RunOptions
    from planetcal.tasks.pipeline.site_task import record_config_hash, resolve_config

    frames = tmp_path / "frames"
    imagery = empty_imagery_folder(tmp_path / "imagery")
    rows = [{"camera_id": f"cam{i}", "lat": lat, "lon": lon, "providers": ["local"],
             "image_uri": str(textured_jpeg(frames / f"cam{i}.jpg", 30 + i)),
             "imagery_uri": str(imagery)}
            for i, (lat, lon) in enumerate(spread_cameras(2))]  # fmt: skip
    catalog = write_cameras(rows, tmp_path / "cams.parquet")
    db, store = tmp_path / "r.duckdb", tmp_path / "store"
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        "[gates]\nmin_inliers = 41\n[localization]\nransac_restarts = 5\n[run]\nsite_retries = 0\n"
    )
    res = CliRunner().invoke(app, [
        "run", "--catalog", str(catalog), "--db", str(db), "--store", str(store),
        "--dask-address", session_cluster.address, "--no-progress",
        "--config", str(cfg), "--set", "localization.ransac_restarts=2", "--format", "json",
    ])  # fmt: skip
    assert res.exit_code == 1, res.output  # ran; the cameras failed (no imagery)
    summary = json.loads(res.stdout)
    written = tomllib.loads((Path(summary["run_dir"]) / "config.toml").read_text())
    assert written["localization"]["ransac_restarts"] == 2  # --set beats the file
    assert written["gates"]["min_inliers"] == 41 and written["run"]["site_retries"] == 0

    overrides = Overrides.from_cli(cfg, ["localization.ransac_restarts=2"])
    options = RunOptions(site_retries=0)
    job, _ = job_config(options, None, overrides)
    assert job.calibrate.localization.ransac_restarts == 2
    want = record_config_hash(resolve_config(job))
    hashes = query(db, "SELECT DISTINCT config_hash FROM calibrations").to_pylist()
    assert [r["config_hash"] for r in hashes] == [want]
    assert _scalar(db, "SELECT config_hash FROM runs") == config_hash(job)
    assert want in (Path(summary["run_dir"]) / "config.toml").read_text()


def test_an_offline_run_logs_no_telemetry_errors_and_one_line_records(tmp_path: Path) -> None:
    """A run as `make demo` starts it (its own ephemeral Prefect server, a local cluster)
    on a machine without network: no 'Failed to send telemetry' ERROR lines from Prefect,
    and the run log has one line per record."""
    frames = tmp_path / "frames"
    imagery = empty_imagery_folder(tmp_path / "imagery")
    rows = [{"camera_id": "cam0", "lat": 40.0, "lon": -80.0, "providers": ["local"],
             "image_uri": str(textured_jpeg(frames / "cam0.jpg", 40)),
             "imagery_uri": str(imagery)}]  # fmt: skip
    catalog = write_cameras(rows, tmp_path / "cams.parquet")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("PREFECT_") and k != "DO_NOT_TRACK"}  # fmt: skip
    env["PREFECT_HOME"] = str(tmp_path / "prefect-home")
    env["PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"] = "180"
    proc = subprocess.run(
        [str(Path(sys.executable).parent / "planetcal"), "run", "--catalog", str(catalog),
         "--db", str(tmp_path / "r.duckdb"), "--store", str(tmp_path / "store"),
         "--workers", "1", "--no-progress", "--retries", "0"],
        cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out[-3000:]  # ran; the camera failed (no imagery)
    assert "telemetry" not in out.lower(), out[-3000:]
    (run_log,) = (tmp_path / "store" / "runs").glob("*/run.log")
    lines = run_log.read_text().splitlines()
    assert lines and all(
        re.match(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} [A-Z]+ ", ln) for ln in lines
    )
