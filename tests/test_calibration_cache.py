"""The per-camera calibration cache: its key, its entries, and its use by the site job
(``planetcal run``) and by :func:`planetcal.tasks.pipeline.calibrate.calibrate_camera` (``planetcal
calibrate``). Localization and reconstruction are replaced by fakes that count their
calls; what is tested is which inputs make a hit and which a miss."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
from flows_fixtures import textured_jpeg

import planetcal.tasks.pipeline.calibrate as cal
import planetcal.tasks.pipeline.site_job as sj
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.gates import GateConfig
from planetcal.tasks.pipeline.calibrate import (
    CalibrateConfig,
    cache_calibration,
    cached_calibration,
    calibrate_camera,
    calibration_cache_key,
    calibration_cache_path,
    reuse_calibration,
    site_content_hash,
)
from planetcal.tasks.pipeline.site_job import run_site_job
from planetcal.tasks.pipeline.site_task import CameraTask, SiteJobConfig, SiteTask
from planetcal.tasks.pipeline.store import COMPLETE_MARKER, ArtifactStore, dir_content_hash
from planetcal.tasks.record import CalibrationRecord

SHA_A = "a" * 64
SHA_B = "b" * 64


def _record(camera_id: str, run_id: str, status: str = "accepted") -> CalibrationRecord:
    return CalibrationRecord(
        camera_id=camera_id, run_id=run_id, status=status,  # type: ignore[arg-type]
        fx=1000.0, fy=1001.0, cx=640.0, cy=360.0, k1=-0.1, qw=1.0, qx=0.0, qy=0.0, qz=0.0,
        tx=1.0, ty=2.0, tz=3.0, num_inliers=321, created_at="2026-01-01T00:00:00+00:00",
        reason="" if status == "accepted" else "gates: too few inliers",
    )  # fmt: skip


def _site_dir(root: Path, points: bytes = b"points-v1") -> Path:
    d = root / "site"
    (d / "sparse").mkdir(parents=True, exist_ok=True)
    (d / "site.json").write_text(json.dumps({"status": "ok"}))
    (d / "sparse" / "points3D.bin").write_bytes(points)
    return d


# -- key and entries --------------------------------------------------------------------


def test_dir_content_hash_follows_content_not_markers(tmp_path: Path) -> None:
    d = _site_dir(tmp_path)
    h = dir_content_hash(d)
    (d / COMPLETE_MARKER).write_text("")
    (d / "database.db-journal").write_bytes(b"sqlite side file")
    (d / ".tmp-x").write_bytes(b"hidden")
    assert dir_content_hash(d) == h
    assert site_content_hash(d) == h
    # (Another size: a rewrite in place within the clock's granularity keeps the mtime.)
    (d / "sparse" / "points3D.bin").write_bytes(b"points-v2-longer")
    assert dir_content_hash(d) != h
    assert site_content_hash(d) == dir_content_hash(d)  # the memo saw the change
    (d / "sparse" / "points3D.bin").rename(d / "sparse" / "points.bin")
    assert dir_content_hash(d) != h


def test_every_input_of_a_calibration_changes_the_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = CalibrateConfig()
    base = calibration_cache_key(SHA_A, "site1", cfg, (40.0, -80.0), (1280, 720))
    assert calibration_cache_key(SHA_A, "site1", cfg, (40.0, -80.0), (1280, 720)) == base
    changed = [
        calibration_cache_key(SHA_B, "site1", cfg, (40.0, -80.0), (1280, 720)),  # frame
        calibration_cache_key(SHA_A, "site2", cfg, (40.0, -80.0), (1280, 720)),  # site model
        calibration_cache_key(SHA_A, "site1", cfg, (40.0000001, -80.0), (1280, 720)),  # prior
        calibration_cache_key(SHA_A, "site1", cfg, None, (1280, 720)),
        calibration_cache_key(SHA_A, "site1", cfg, (40.0, -80.0), (1920, 1080)),  # size
        calibration_cache_key(
            SHA_A, "site1", dataclasses.replace(cfg, localization=LocalizationConfig(top_k=7)),
            (40.0, -80.0), (1280, 720),
        ),  # localization config
        calibration_cache_key(
            SHA_A, "site1", dataclasses.replace(cfg, gates=GateConfig(min_inliers=41)),
            (40.0, -80.0), (1280, 720),
        ),  # gates
    ]  # fmt: skip
    assert base not in changed and len(set(changed)) == len(changed)
    # What only shapes the site model (its content is in the key already) does not count.
    other = dataclasses.replace(cfg, search_radius_m=55.0)
    assert calibration_cache_key(SHA_A, "site1", other, (40.0, -80.0), (1280, 720)) == base

    # The ONNX models: a (re)built manifest is a new key.
    monkeypatch.setenv("PLANETCAL_MODELS", str(tmp_path / "models"))
    no_models = calibration_cache_key(SHA_A, "site1", cfg, (40.0, -80.0), (1280, 720))
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "manifest.json").write_text('{"models": {"x": {"sha256": "1"}}}')
    built = calibration_cache_key(SHA_A, "site1", cfg, (40.0, -80.0), (1280, 720))
    (tmp_path / "models" / "manifest.json").write_text('{"models": {"x": {"sha256": "2"}}}')
    rebuilt = calibration_cache_key(SHA_A, "site1", cfg, (40.0, -80.0), (1280, 720))
    assert len({no_models, built, rebuilt}) == 3

    # The code: its version constant, the package version and the sources.
    keys = set()
    for name, value in (
        ("CALIBRATION_CACHE_VERSION", cal.CALIBRATION_CACHE_VERSION + 1),
        ("__version__", "999.0"),
        ("localization_code_digest", lambda: "edited"),
        ("localization_library_versions", lambda: "numpy=0.0"),
    ):
        with monkeypatch.context() as m:
            m.setattr(cal, name, value)
            keys.add(calibration_cache_key(SHA_A, "site1", cfg, (40.0, -80.0), (1280, 720)))
    assert rebuilt not in keys and len(keys) == 4


def test_entries_round_trip_and_failures_are_not_kept(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "store")
    rec = _record("cam1", "run-1")
    assert cached_calibration(store, "k1") is None
    assert cache_calibration(store, "k1", rec, {"frame_sha256": SHA_A})
    assert cached_calibration(store, "k1") == rec
    # Rejected is a result too; failed (a crash, a time-out) may not recur.
    assert cache_calibration(store, "k2", _record("cam1", "run-1", "rejected"))
    assert not cache_calibration(store, "k3", _record("cam1", "run-1", "failed"))
    assert not store.exists(calibration_cache_path("k3"))
    # A damaged entry, or one filed under another key, is a miss (and gets rewritten).
    store.write_bytes(calibration_cache_path("k4"), b"{not json")
    assert cached_calibration(store, "k4") is None
    store.write_bytes(calibration_cache_path("k5"), store.read_bytes(calibration_cache_path("k1")))
    assert cached_calibration(store, "k5") is None

    again = reuse_calibration(rec, "cam1-renamed", "run-2", "site-9", "cfg-2")
    assert (again.camera_id, again.run_id, again.site_id, again.config_hash) == (
        "cam1-renamed", "run-2", "site-9", "cfg-2",
    )  # fmt: skip
    assert again.created_at != rec.created_at  # the catalog orders records by it
    assert (again.fx, again.qw, again.tz, again.num_inliers) == (rec.fx, rec.qw, rec.tz, 321)


# -- the site job (planetcal run) --------------------------------------------------------


class _FakeSite:
    """Stands in for the imagery, reconstruction and localization stages of a site job."""

    def __init__(self, tmp: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        self.site_dir = _site_dir(tmp / "model")
        self.localized: list[str] = []
        self.status = "accepted"
        imgs = [
            (ImageryRecord("local", f"img{i}", 40.0, -80.0), textured_jpeg(tmp / f"i{i}.jpg", i))
            for i in range(2)
        ]
        monkeypatch.setattr(
            sj, "search_imagery", lambda site, live, cfg, cache: ([(None, r) for r, _ in imgs], {})
        )
        monkeypatch.setattr(sj, "_gather_images", lambda site, found, cfg, dest: imgs)
        monkeypatch.setattr(
            sj, "build_site_model",
            lambda store, images, cfg, work, deadline=None: ("sites/fake", self.site_dir, True,
                                                             {"status": "ok"}),
        )  # fmt: skip
        monkeypatch.setattr(sj, "localize_camera", self.localize)

    def localize(
        self, cam: CameraTask, frame: Path, site_dir: Path, site_id: str, run_id: str,
        cfg: SiteJobConfig, work: Path, deadline: object = None, inliers_out: object = None,
    ) -> CalibrationRecord:  # fmt: skip
        assert site_dir == self.site_dir and frame.is_file()
        self.localized.append(cam.camera_id)
        rec = _record(cam.camera_id, run_id, self.status)
        rec.site_id = site_id
        rec.config_hash = sj.record_config_hash(cfg)
        return rec


def _site(tmp: Path, lat_b: float = 40.0002) -> SiteTask:
    cams = (
        CameraTask("cam_a", 40.0, -80.0, str(tmp / "frames" / "a.jpg"), providers=("local",)),
        CameraTask("cam_b", lat_b, -80.0, str(tmp / "frames" / "b.jpg"), providers=("local",)),
    )
    return SiteTask("site-1", 40.0001, -80.0, 25.0, cams)


def _metrics(store: ArtifactStore, run_id: str) -> dict[str, float]:
    import pyarrow.parquet as pq

    path = Path(store.root) / "runs" / run_id / "parts" / "metrics" / "site-1.parquet"
    rows = pq.read_table(path).to_pylist()
    return {r["camera_id"]: r["value"] for r in rows if r["name"] == "camera.calibration_cached"}


def _calibrations(store: ArtifactStore, run_id: str) -> dict[str, dict[str, Any]]:
    import pyarrow.parquet as pq

    path = Path(store.root) / "runs" / run_id / "parts" / "calibrations" / "site-1.parquet"
    return {r["camera_id"]: r for r in pq.read_table(path).to_pylist()}


def test_site_job_reuses_calibrations_of_unchanged_inputs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = _FakeSite(tmp_path, monkeypatch)
    textured_jpeg(tmp_path / "frames" / "a.jpg", 10)
    textured_jpeg(tmp_path / "frames" / "b.jpg", 11)
    store = ArtifactStore(tmp_path / "store")
    site = _site(tmp_path)

    first = run_site_job(site, store, "run-1")
    assert sorted(fake.localized) == ["cam_a", "cam_b"]
    assert first.cameras_cached == 0 and not any(c.cached for c in first.cameras)
    assert _metrics(store, "run-1") == {"cam_a": 0.0, "cam_b": 0.0}

    # Nothing changed: no camera is localized again; the records are the same calibration.
    fake.localized.clear()
    second = run_site_job(site, store, "run-2")
    assert fake.localized == []
    assert second.cameras_cached == 2 and all(c.cached for c in second.cameras)
    assert "localize" not in second.timings_s and "calibration_cache" in second.timings_s
    assert [(c.camera_id, c.status) for c in second.cameras] == [
        ("cam_a", "accepted"), ("cam_b", "accepted"),
    ]  # fmt: skip
    assert _metrics(store, "run-2") == {"cam_a": 1.0, "cam_b": 1.0}
    one, two = _calibrations(store, "run-1"), _calibrations(store, "run-2")
    for cid in ("cam_a", "cam_b"):
        assert two[cid]["run_id"] == "run-2" and two[cid]["site_id"] == "site-1"
        assert two[cid]["created_at"] > one[cid]["created_at"]
        same = {k for k in one[cid] if k not in ("run_id", "created_at")}
        assert {k: two[cid][k] for k in same} == {k: one[cid][k] for k in same}
        assert two[cid]["frame_sha256"] == one[cid]["frame_sha256"] is not None

    # A changed frame misses, for that camera only.
    textured_jpeg(tmp_path / "frames" / "b.jpg", 12)
    run_site_job(site, store, "run-3")
    assert fake.localized == ["cam_b"]

    # A moved camera (its prior) misses.
    fake.localized.clear()
    run_site_job(_site(tmp_path, lat_b=40.00021), store, "run-4")
    assert fake.localized == ["cam_b"]

    # A changed localization or gate config misses for every camera.
    for i, calib in enumerate(
        (
            CalibrateConfig(localization=LocalizationConfig(ransac_seed=1)),
            CalibrateConfig(gates=GateConfig(min_inliers=41)),
        )
    ):
        fake.localized.clear()
        run_site_job(site, store, f"run-5{i}", SiteJobConfig(calibrate=calib))
        assert sorted(fake.localized) == ["cam_a", "cam_b"]

    # A changed site model (same store key, other content: a rebuild) misses.
    fake.localized.clear()
    (fake.site_dir / "sparse" / "points3D.bin").write_bytes(b"points-v2-longer")
    run_site_job(site, store, "run-6")
    assert sorted(fake.localized) == ["cam_a", "cam_b"]
    fake.localized.clear()
    run_site_job(site, store, "run-7")
    assert fake.localized == []


def test_site_job_does_not_keep_failed_calibrations(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = _FakeSite(tmp_path, monkeypatch)
    fake.status = "failed"
    textured_jpeg(tmp_path / "frames" / "a.jpg", 10)
    textured_jpeg(tmp_path / "frames" / "b.jpg", 11)
    store = ArtifactStore(tmp_path / "store")
    run_site_job(_site(tmp_path), store, "run-1")
    run_site_job(_site(tmp_path), store, "run-2")
    assert sorted(fake.localized) == ["cam_a", "cam_a", "cam_b", "cam_b"]
    assert store.list("calibrations") == []


def test_site_job_cache_works_through_a_remote_store(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = _FakeSite(tmp_path, monkeypatch)
    textured_jpeg(tmp_path / "frames" / "a.jpg", 10)
    textured_jpeg(tmp_path / "frames" / "b.jpg", 11)
    store = ArtifactStore(f"memory://calcache-{tmp_path.name}", cache_dir=tmp_path / "cache")
    run_site_job(_site(tmp_path), store, "run-1")
    fake.localized.clear()
    res = run_site_job(_site(tmp_path), store, "run-2")
    assert fake.localized == [] and res.cameras_cached == 2


# -- calibrate_camera (planetcal calibrate) -----------------------------------------------


class _Provider:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp

    def search(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        return [ImageryRecord("synthetic", f"p{i}", lat, lon) for i in range(2)]

    def fetch(self, rec: ImageryRecord, dest: Path) -> Path:
        return textured_jpeg(self.tmp / "imagery" / f"{rec.image_id}.jpg", int(rec.image_id[1:]))


def test_calibrate_camera_reuses_its_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import planetcal.tasks.imagery.providers.selection as selection

    calls: list[tuple[str, tuple[int, int] | None]] = []
    sites: list[Path] = []

    def build(images: Any, work: Path, recon: Any, origin: Any) -> tuple[Any, Path]:
        d = work / "sites" / "k" / "site"
        if not d.is_dir():  # built once, then reused as build_or_load_site does
            _site_dir(d.parent)
        sites.append(d)
        return type("Site", (), {"site_dir": d, "status": "ok"})(), d

    def localize(camera_id: str, frame: Path, site: Any, run_id: str, *a: Any) -> CalibrationRecord:
        calls.append((camera_id, a[3]))
        return _record(camera_id, run_id)

    monkeypatch.setattr(selection, "select_imagery", lambda found, lat, lon, cfg: list(found))
    monkeypatch.setattr(cal, "build_or_load_site", build)
    monkeypatch.setattr(cal, "_calibrate_in_site", localize)
    frame = textured_jpeg(tmp_path / "frame.jpg", 5)
    prov, work = _Provider(tmp_path), tmp_path / "out" / "work"

    r1 = calibrate_camera(
        "cam", frame, 40.0, -80.0, prov, work, run_id="r1", expected_size=(320, 240)
    )
    r2 = calibrate_camera(
        "cam", frame, 40.0, -80.0, prov, work, run_id="r2", expected_size=(320, 240)
    )
    assert calls == [("cam", (320, 240))]
    assert r2.run_id == "r2" and r2.site_id == "site" and r2.fx == r1.fx
    assert len(list(ArtifactStore(work).list("calibrations"))) == 1
    # A changed frame, catalog size or site model each miss.
    calibrate_camera("cam", frame, 40.0, -80.0, prov, work, run_id="r3", expected_size=(640, 480))
    textured_jpeg(frame, 6)
    calibrate_camera("cam", frame, 40.0, -80.0, prov, work, run_id="r4", expected_size=(320, 240))
    (sites[-1] / "sparse" / "points3D.bin").write_bytes(b"rebuilt")
    calibrate_camera("cam", frame, 40.0, -80.0, prov, work, run_id="r5", expected_size=(320, 240))
    assert len(calls) == 4
