"""The view check on a synthetic PTZ camera of the tiny world (issue 32)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planetcal.tasks.simulate.view_sequence import (
    CONFOUNDERS,
    CameraPanoramas,
    make_view,
    rotation_of,
)
from planetcal.tasks.watch.config import WatchConfig
from planetcal.tasks.watch.view_check import check_view, view_features


@pytest.fixture(scope="module")
def camera() -> CameraPanoramas:
    from planetcal.tasks.simulate import preset_config
    from planetcal.tasks.simulate.view_sequence import camera_panoramas

    return camera_panoramas(preset_config("tiny", seed=0), 1, width=2048)[0]


@pytest.fixture(scope="module")
def reference(camera: CameraPanoramas):  # type: ignore[no-untyped-def]
    img = make_view(camera, np.eye(3), 1.0, np.random.default_rng(0)).image
    return view_features(img, camera.camera.intrinsics, WatchConfig())


@pytest.mark.parametrize("confounder", CONFOUNDERS)
def test_unmoved_camera_under_confounder_is_not_moved(camera, reference, confounder) -> None:  # type: ignore[no-untyped-def]
    view = make_view(camera, np.eye(3), 1.0, np.random.default_rng(1), confounder)
    check = check_view(reference, view.image, camera.camera.intrinsics)
    assert check.outcome in ("unchanged", "unknown"), check
    if check.outcome == "unchanged":
        assert check.rotation_deg is not None and check.rotation_deg < 0.05


@pytest.mark.parametrize(
    ("pan", "tilt", "zoom"), [(0.3, 0.0, 1.0), (0.0, 2.0, 1.0), (12.0, 5.0, 1.0), (0.0, 0.0, 1.03)]
)
def test_moves_are_measured(camera, reference, pan, tilt, zoom) -> None:  # type: ignore[no-untyped-def]
    R = rotation_of(pan, tilt)
    view = make_view(camera, R, zoom, np.random.default_rng(2))
    check = check_view(reference, view.image, camera.camera.intrinsics)
    assert check.outcome == "moved"
    err = np.degrees(Rotation.from_matrix(check.rotation_matrix() @ R.T).magnitude())
    assert err < 0.05
    assert check.zoom_ratio == pytest.approx(zoom, abs=0.005)


def test_black_frame_is_offline(camera, reference) -> None:  # type: ignore[no-untyped-def]
    black = np.zeros((540, 960, 3), np.uint8)
    check = check_view(reference, black, camera.camera.intrinsics)
    assert check.outcome == "offline" and "blank" in check.reason
