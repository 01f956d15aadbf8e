"""PTZ presets (issue 32): a camera back at an earlier calibrated view is recognised and
that calibration becomes current again; a different view is not taken for one."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from planetcal.tasks.record import CalibrationRecord
from planetcal.tasks.simulate.view_sequence import CameraPanoramas, make_view, rotation_of
from planetcal.tasks.watch.config import WatchConfig
from planetcal.tasks.watch.presets import intrinsics_of, match_preset
from planetcal.tasks.watch.view_check import ViewFeatures, view_features

CFG = WatchConfig()
# Preset 0 is the reference view, preset 1 panned and tilted, preset 2 zoomed in.
PRESETS = {
    "cal-a": (np.eye(3), 1.0),
    "cal-b": (rotation_of(14.0, 4.0), 1.0),
    "cal-c": (rotation_of(-6.0, 0.0), 1.6),
}


@pytest.fixture(scope="module")
def camera() -> CameraPanoramas:
    from planetcal.tasks.simulate import preset_config
    from planetcal.tasks.simulate.view_sequence import camera_panoramas

    return camera_panoramas(preset_config("tiny", seed=0), 1, width=2048)[0]


def _record(camera: CameraPanoramas, run_id: str, sha: str) -> CalibrationRecord:
    i = camera.camera.intrinsics
    zoom = PRESETS[run_id][1]
    return CalibrationRecord(
        camera.camera.camera_id, run_id, "accepted", width=i.width, height=i.height,
        fx=i.fx * zoom, fy=i.fy * zoom, cx=i.cx, cy=i.cy, k1=i.k1, k2=i.k2, p1=i.p1,
        p2=i.p2, frame_sha256=sha, created_at="2025-01-01T00:00:00+00:00",
    )  # fmt: skip


@pytest.fixture(scope="module")
def references(camera: CameraPanoramas) -> dict[str, tuple[CalibrationRecord, np.ndarray]]:
    rng = np.random.default_rng(0)
    out = {}
    for run_id, (R, zoom) in PRESETS.items():
        img = make_view(camera, R, zoom, rng).image
        out[run_id] = (_record(camera, run_id, f"{run_id:0<64}"), img)
    return out


def _features(refs: dict[str, tuple[CalibrationRecord, np.ndarray]]):  # type: ignore[no-untyped-def]
    cache: dict[str, ViewFeatures] = {}

    def features(rec: CalibrationRecord) -> ViewFeatures | None:
        if rec.run_id not in refs:
            return None
        if rec.run_id not in cache:
            r, img = refs[rec.run_id]
            cache[rec.run_id] = view_features(img, intrinsics_of(r), CFG)
        return cache[rec.run_id]

    return features


def _current(camera: CameraPanoramas, R: np.ndarray, zoom: float, conf: str) -> ViewFeatures:
    """Features of the view ``(R, zoom)``, read with the unzoomed camera's intrinsics (as a
    camera calibrated at another preset reads it)."""
    img = make_view(camera, R, zoom, np.random.default_rng(5), conf).image
    return view_features(img, camera.camera.intrinsics, CFG)


@pytest.mark.parametrize(
    ("run_id", "confounder"), [("cal-a", ""), ("cal-a", "traffic"), ("cal-b", "jpeg"),
                               ("cal-c", "")]
)  # fmt: skip
def test_return_to_an_earlier_view_is_recognised(camera, references, run_id, confounder) -> None:  # type: ignore[no-untyped-def]
    R, zoom = PRESETS[run_id]
    earlier = [references[k][0] for k in PRESETS]
    match = match_preset(_current(camera, R, zoom, confounder), earlier, _features(references), CFG)
    assert match is not None and match.record.run_id == run_id
    assert match.check.rotation_deg is not None and match.check.rotation_deg < 0.05


@pytest.mark.parametrize(("pan", "tilt", "zoom"), [(0.6, 0.0, 1.0), (14.0, 6.0, 1.0),
                                                   (0.0, 0.0, 1.05), (40.0, 0.0, 1.0)])  # fmt: skip
def test_a_different_view_is_no_preset(camera, references, pan, tilt, zoom) -> None:  # type: ignore[no-untyped-def]
    earlier = [references[k][0] for k in PRESETS]
    cur = _current(camera, rotation_of(pan, tilt), zoom, "")
    assert match_preset(cur, earlier, _features(references), CFG) is None


def test_an_earlier_calibration_without_its_frame_is_skipped(camera, references) -> None:  # type: ignore[no-untyped-def]
    lost = replace(references["cal-a"][0], run_id="cal-lost")
    match = match_preset(_current(camera, np.eye(3), 1.0, ""), [lost, references["cal-a"][0]],
                         _features(references), CFG)  # fmt: skip
    assert match is not None and match.record.run_id == "cal-a"


@pytest.mark.parametrize("back_at", ["cal-a", "cal-c"])
def test_check_camera_makes_the_preset_current_again(  # type: ignore[no-untyped-def]
    tmp_path: Path, camera, references, back_at: str
) -> None:
    """The worker path: the camera, calibrated at preset b, is back at preset a (or the
    zoomed c); its row names that run and a copy of that calibration comes back under the
    watch run."""
    from planetcal.tasks.config import file_sha256
    from planetcal.tasks.pipeline.store import ArtifactStore
    from planetcal.tasks.watch.check_camera import WatchTask, check_camera, reference_frame_key

    store = ArtifactStore(tmp_path / "store")
    recs = {}
    for run_id, (rec, img) in references.items():
        path = tmp_path / f"{run_id}.jpg"
        cv2.imwrite(str(path), img)
        sha = file_sha256(path)
        store.write_bytes(reference_frame_key(sha), path.read_bytes())
        recs[run_id] = replace(rec, frame_sha256=sha)
    now = tmp_path / "now.jpg"
    R, zoom = PRESETS[back_at]
    cv2.imwrite(str(now), make_view(camera, R, zoom, np.random.default_rng(9), "dusk").image)
    task = WatchTask(camera.camera.camera_id, str(now), recs["cal-b"],
                     (recs["cal-c"], recs["cal-a"]))  # fmt: skip
    work = tmp_path / "work"
    work.mkdir()
    row, restored = check_camera(task, store, "watch-1", CFG, work)
    assert row["outcome"] == "moved" and row["preset_run_id"] == back_at
    assert restored is not None
    assert (restored.run_id, restored.fx, restored.frame_sha256) == (
        "watch-1",
        recs[back_at].fx,
        recs[back_at].frame_sha256,
    )
    assert back_at in restored.reason
