"""Issue 34, honest uncertainty: the rotation, principal point and position sigmas are
filled, calibrated, and the position's includes the site's placement and scale."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from planetcal.tasks.geo import world_from_cam_rotation
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.result import LocalizationResult, fill_result
from planetcal.tasks.localization.solve import solve_camera
from planetcal.tasks.localization.uncertainty import apply_site_uncertainty, site_figure
from tests.test_false_accepts import scene


@dataclass
class SigmaSite:
    placement_sigma_m: float = 1.5
    scale_rel_sigma: float = 0.02
    stats: dict[str, Any] = field(default_factory=dict)


def solved() -> LocalizationResult:
    cfg = LocalizationConfig(ransac_restarts=1)
    uv, xyz = scene(400, 100)
    res = LocalizationResult(ok=True)
    fill_result(res, solve_camera(uv, xyz, 1920, 1080, cfg), [], cfg)
    return res


def moved_to(res: LocalizationResult, centre: np.ndarray) -> LocalizationResult:
    R = world_from_cam_rotation(0.0, 20.0, 0.0).T
    res.R_cam_from_enu, res.t_cam_from_enu = R, -R @ centre
    return res


def test_the_adjustment_fills_every_sigma():
    res = solved()
    assert res.refined
    for name in ("rotation_sigma_deg", "principal_point_sigma_px", "position_sigma_local_m",
                 "focal_sigma_px"):  # fmt: skip
        value = getattr(res, name)
        assert np.isfinite(value) and value > 0, name
    # 0.5 px noise on 400 points: a small fraction of a degree and a few pixels.
    assert res.rotation_sigma_deg < 0.5 and res.principal_point_sigma_px < 20.0
    assert res.position_sigma_m == res.position_sigma_local_m


def test_site_placement_and_scale_enter_the_position_sigma_and_grow_with_distance():
    cfg = LocalizationConfig()
    site = SigmaSite()
    near, far = solved(), solved()
    local = near.position_sigma_local_m
    rot, pp, focal = near.rotation_sigma_deg, near.principal_point_sigma_px, near.focal_sigma_px
    apply_site_uncertainty(moved_to(near, np.array([0.0, 0.0, 8.0])), site, cfg)
    apply_site_uncertainty(moved_to(far, np.array([60.0, 0.0, 8.0])), site, cfg)
    k = cfg.covariance_sigma_inflation
    assert near.position_sigma_local_m == pytest.approx(k * local)
    assert near.rotation_sigma_deg == pytest.approx(k * rot)
    assert near.principal_point_sigma_px == pytest.approx(k * pp)
    assert near.focal_sigma_px == pytest.approx(cfg.focal_sigma_inflation * focal)
    expected = np.sqrt((k * local) ** 2 + 1.5**2 + (0.02 * 8.0) ** 2)
    assert near.position_sigma_m == pytest.approx(expected)
    assert far.position_sigma_m > near.position_sigma_m
    assert far.position_sigma_m == pytest.approx(
        np.sqrt((k * local) ** 2 + 1.5**2 + (0.02 * np.hypot(60.0, 8.0)) ** 2), rel=1e-6
    )
    # Without a scale sigma the distance does not matter.
    flat = SigmaSite(scale_rel_sigma=0.0)
    a, b = solved(), solved()
    apply_site_uncertainty(moved_to(a, np.array([0.0, 0.0, 8.0])), flat, cfg)
    apply_site_uncertainty(moved_to(b, np.array([60.0, 0.0, 8.0])), flat, cfg)
    assert a.position_sigma_m == pytest.approx(b.position_sigma_m)


def test_site_figures_fall_back_to_the_registration_and_else_are_unknown():
    reg = {"registration": {"rmse_horizontal_m": 2.6, "scale_rel_sigma": 0.016}}
    old = SigmaSite(placement_sigma_m=float("nan"), scale_rel_sigma=float("nan"), stats=reg)
    assert site_figure(old, "placement_sigma_m") == 2.6
    assert site_figure(old, "scale_rel_sigma") == 0.016
    res = solved()
    apply_site_uncertainty(moved_to(res, np.array([0.0, 0.0, 8.0])), object(), LocalizationConfig())
    assert np.isnan(res.position_sigma_m) and np.isfinite(res.position_sigma_local_m)
