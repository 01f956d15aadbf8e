"""Localization from synthetic 2D-3D correspondences: exact geometry checks."""

from __future__ import annotations

import numpy as np
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import world_from_cam_rotation
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.projection import PARAM_NAMES, project_params
from planetcal.tasks.localization.refine import huber_on_first
from planetcal.tasks.localization.solve import LocalizationError, solve_camera
from planetcal.tasks.localization.uncertainty import position_covariance

TRUE_CAM = CameraIntrinsics(960, 540, 700.0, 703.0, 490.0, 262.0, -0.28, 0.09, 0.0012, -0.0008)


def synthetic_scene(
    seed: int,
    cam: CameraIntrinsics = TRUE_CAM,
    n: int = 1200,
    noise_px: float = 0.5,
    outlier_frac: float = 0.3,
):
    """Road, facades and a far wall in ENU metres seen by a camera 7 m up, tilted down."""
    rng = np.random.default_rng(seed)
    road = np.c_[rng.uniform(-15, 15, n), rng.uniform(5, 60, n), np.zeros(n)]
    far = np.c_[rng.uniform(-20, 20, n), 60.0 + rng.uniform(0, 5, n), rng.uniform(0, 15, n)]
    side = np.c_[
        np.where(rng.random(n) < 0.5, -12.0, 12.0) + rng.uniform(-1, 1, n),
        rng.uniform(5, 60, n),
        rng.uniform(0, 10, n),
    ]
    p_in_enu = np.r_[road, far, side]
    R_enu_from_cam = world_from_cam_rotation(10.0, 18.0, 1.5)
    centre = np.array([2.0, -3.0, 7.0])
    R = R_enu_from_cam.T
    t = -R @ centre
    uv, valid = cam.project(p_in_enu @ R.T + t)
    inside = (
        valid & (uv[:, 0] > 0) & (uv[:, 0] < cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height)
    )
    uv, p_in_enu = uv[inside], p_in_enu[inside]
    clean = uv.copy()
    uv = uv + rng.normal(0.0, noise_px, uv.shape)
    out = rng.random(len(uv)) < outlier_frac
    uv[out] = rng.uniform([0, 0], [cam.width, cam.height], (int(out.sum()), 2))
    return uv, p_in_enu, R, t, centre, out, clean


def test_projection_matches_camera_model():
    uv, p, R, t, _, out, clean = synthetic_scene(0, noise_px=0.0, outlier_frac=0.0)
    from scipy.spatial.transform import Rotation

    params = np.array([*TRUE_CAM.colmap_params, *Rotation.from_matrix(R).as_rotvec(), *t])
    np.testing.assert_allclose(project_params(params, p), clean, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_intrinsics_and_pose_with_noise_and_outliers(seed):
    uv, p, R, t, centre, out, _ = synthetic_scene(seed)
    sol = solve_camera(uv, p, 960, 540)
    cam = sol.intrinsics
    assert abs(cam.fx - TRUE_CAM.fx) / TRUE_CAM.fx < 0.002
    assert abs(cam.fy - TRUE_CAM.fy) / TRUE_CAM.fy < 0.002
    # The principal point, which pose-only refinement cannot move off the centre (480, 270).
    assert abs(cam.cx - TRUE_CAM.cx) < 2.0
    assert abs(cam.cy - TRUE_CAM.cy) < 2.0
    assert abs(cam.k1 - TRUE_CAM.k1) < 0.005
    assert abs(cam.k2 - TRUE_CAM.k2) < 0.01
    assert abs(cam.p1 - TRUE_CAM.p1) < 5e-4
    assert abs(cam.p2 - TRUE_CAM.p2) < 5e-4
    c = -sol.R_cam_from_enu.T @ sol.t_cam_from_enu
    assert np.linalg.norm(c - centre) < 0.03
    ang = np.degrees(np.arccos(np.clip((np.trace(sol.R_cam_from_enu @ R.T) - 1) / 2, -1, 1)))
    assert ang < 0.05
    # Outliers rejected, inliers kept.
    assert (sol.inliers & out).sum() < 0.01 * out.sum() + 3
    assert (sol.inliers & ~out).sum() > 0.97 * (~out).sum()
    # RMS of 2-D noise with sigma 0.5 px per axis is 0.5 * sqrt(2).
    assert 0.6 < sol.rms_px < 0.8
    # Uncertainty is consistent with the actual errors (within a factor of a few).
    f_sigma = sol.sigma("fx")
    assert 0.01 < f_sigma < 2.0
    assert abs(cam.fx - TRUE_CAM.fx) < 5 * f_sigma
    pos_sigma = float(np.sqrt(np.trace(position_covariance(sol))))
    assert 1e-4 < pos_sigma < 0.1


def test_exact_data_gives_exact_camera():
    uv, p, R, t, centre, _, _ = synthetic_scene(3, noise_px=0.0, outlier_frac=0.0)
    # Without the priors (principal point, tangential distortion, aspect) it is exact ...
    cfg = LocalizationConfig(
        tangential_prior_sigma=None, aspect_prior_sigma=None, principal_point_prior_frac=None
    )
    sol = solve_camera(uv, p, 960, 540, cfg)
    got = np.array(sol.intrinsics.colmap_params)
    np.testing.assert_allclose(got, TRUE_CAM.colmap_params, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(-sol.R_cam_from_enu.T @ sol.t_cam_from_enu, centre, atol=1e-5)
    assert sol.rms_px < 1e-3
    # ... and with them (the default) it moves by a negligible amount on good data: the
    # principal point, 10 px off centre here, by under a tenth of a pixel.
    dflt = solve_camera(uv, p, 960, 540)
    np.testing.assert_allclose(dflt.intrinsics.colmap_params[:4], TRUE_CAM.colmap_params[:4],
                               rtol=0, atol=0.1)  # fmt: skip
    assert dflt.rms_px < 0.05


def test_priors_keep_degenerate_data_from_wild_tangential_distortion():
    # Points bunched in one corner of the frame: p1, p2, cx and the aspect trade off.
    uv, p, *_ = synthetic_scene(5, noise_px=0.5, outlier_frac=0.0)
    corner = (uv[:, 0] < 300) & (uv[:, 1] < 200)
    assert corner.sum() >= 20
    free = LocalizationConfig(tangential_prior_sigma=None, aspect_prior_sigma=None,
                              min_inliers_full_model=10)  # fmt: skip
    wild = solve_camera(uv[corner], p[corner], 960, 540, free)
    held = solve_camera(uv[corner], p[corner], 960, 540,
                        LocalizationConfig(min_inliers_full_model=10))  # fmt: skip
    tang = lambda s: max(abs(s.intrinsics.p1), abs(s.intrinsics.p2))  # noqa: E731
    assert tang(held) <= 0.01
    assert tang(held) <= tang(wild) + 1e-9
    assert abs(held.intrinsics.fy / held.intrinsics.fx - 1.0) <= 0.03


def test_principal_point_needs_its_refinement_step():
    uv, p, *_ = synthetic_scene(4, outlier_frac=0.1)
    cfg = LocalizationConfig(refine_principal_point=False)
    sol = solve_camera(uv, p, 960, 540, cfg)
    assert (sol.intrinsics.cx, sol.intrinsics.cy) == (480.0, 270.0)
    full = solve_camera(uv, p, 960, 540)
    # The off-centre truth is fit worse with the principal point held at the centre.
    assert full.rms_px < sol.rms_px - 0.02
    assert abs(full.intrinsics.cx - TRUE_CAM.cx) < 2.0


def test_wide_pinhole_without_distortion():
    cam = CameraIntrinsics.from_fov(1280, 720, 100.0)
    uv, p, R, t, centre, _, _ = synthetic_scene(5, cam=cam, outlier_frac=0.2)
    sol = solve_camera(uv, p, 1280, 720)
    assert abs(sol.intrinsics.fx - cam.fx) / cam.fx < 0.003
    assert abs(sol.intrinsics.k1) < 0.005
    assert np.linalg.norm(-sol.R_cam_from_enu.T @ sol.t_cam_from_enu - centre) < 0.05


def test_too_few_or_random_correspondences_raise():
    rng = np.random.default_rng(0)
    with pytest.raises(LocalizationError, match="correspondences"):
        solve_camera(rng.uniform(0, 500, (5, 2)), rng.uniform(-5, 5, (5, 3)), 960, 540)
    uv = rng.uniform([0, 0], [960, 540], (300, 2))
    xyz = rng.uniform(-20, 20, (300, 3)) + [0, 40, 0]
    with pytest.raises(LocalizationError):
        solve_camera(uv, xyz, 960, 540)


def test_an_implausible_lens_is_refit_with_the_principal_point_centred():
    """A principal point beyond the bound (here 0.5 % of the frame, so the truth's 1-1.5 %
    offset trips it) is the fit bending, not a lens: the refinement runs again from the
    first camera with the principal point centred and p1 = p2 = 0."""
    uv, p, *_ = synthetic_scene(4, outlier_frac=0.1)
    sol = solve_camera(uv, p, 960, 540, LocalizationConfig(max_principal_offset_frac=0.005))
    cam = sol.intrinsics
    assert (cam.cx, cam.cy, cam.p1, cam.p2) == (480.0, 270.0, 0.0, 0.0)
    assert not sol.free[[PARAM_NAMES.index("cx"), PARAM_NAMES.index("cy")]].any()
    assert sol.rms_px < 1.5
    assert abs(cam.fx - TRUE_CAM.fx) / TRUE_CAM.fx < 0.02
    # The default bound keeps the true, slightly off-centre principal point.
    full = solve_camera(uv, p, 960, 540)
    assert abs(full.intrinsics.cx - TRUE_CAM.cx) < 2.0


def test_a_barrel_lens_just_past_the_monotonic_edge_keeps_its_distortion():
    """A fit whose barrel distortion folds the frame's corners over by a hair (k2 just
    under 9 k1^2 / 20) is refit with k2 held at that edge, not stripped of k2: without k2
    a barrel lens folds over sooner, and the cascade ended with no distortion at all (a
    synthcutc jackknife refit at 9.7 px RMS, fx 36 % off)."""
    edge_cam = CameraIntrinsics(1280, 720, 698.0, 698.0, 642.0, 361.0, -0.206, 0.0185, 0.0, 0.0)
    assert not edge_cam.is_monotonic_in_frame()
    uv, p, *_ = synthetic_scene(5, cam=edge_cam, outlier_frac=0.1)
    sol = solve_camera(uv, p, 1280, 720)
    cam = sol.intrinsics
    assert cam.is_monotonic_in_frame()
    assert cam.k2 == pytest.approx(1.05 * 9 * cam.k1**2 / 20, rel=0.05)
    assert abs(cam.k1 - edge_cam.k1) < 0.01
    assert abs(cam.fx - edge_cam.fx) / edge_cam.fx < 0.005
    # The truth folds over in the corners, so no monotonic lens fits there to the noise.
    assert sol.rms_px < 2.0


def test_huber_on_the_data_and_squares_on_the_priors():
    z = np.array([0.25, 4.0, 9.0, 4.0, 9.0])
    rho = huber_on_first(3)(z)
    # Huber (scipy's, in z = r^2 / f^2) on the first three ...
    np.testing.assert_allclose(rho[0, :3], [0.25, 3.0, 5.0])
    np.testing.assert_allclose(rho[1, :3], [1.0, 0.5, 1.0 / 3.0])
    np.testing.assert_allclose(rho[2, :3], [0.0, -0.5 / 8.0, -0.5 / 27.0])
    # ... squared (rho = z) on the rest, however large.
    np.testing.assert_allclose(rho[:, 3:], [[4.0, 9.0], [1.0, 1.0], [0.0, 0.0]])
    uv, p, *_ = synthetic_scene(0)
    a = solve_camera(uv, p, 960, 540)
    b = solve_camera(uv, p, 960, 540, LocalizationConfig(robust_priors=False))
    assert (
        abs(a.intrinsics.fx - b.intrinsics.fx) < 0.1
        and abs(a.intrinsics.cx - b.intrinsics.cx) < 0.1
    )


def test_restarts_keep_the_seed_whose_camera_has_the_most_inliers(monkeypatch):
    import dataclasses

    import planetcal.tasks.localization.solve as solve

    uv, p, *_ = synthetic_scene(3, n=300, outlier_frac=0.5)
    cfg = LocalizationConfig()
    assert cfg.ransac_restarts > 1
    single = [
        solve_camera(uv, p, 960, 540, dataclasses.replace(cfg, ransac_seed=k, ransac_restarts=1))
        for k in range(cfg.ransac_restarts)
    ]
    best = solve_camera(uv, p, 960, 540, cfg)
    assert int(best.inliers.sum()) == max(int(s.inliers.sum()) for s in single)
    # Each seed's camera is refined and compared: here the second seed is made the best.
    seen: list[int] = []
    real = solve._ransac_pose_focal

    def ransac(uv_, xyz_, w, h, c):
        seen.append(c.ransac_seed)
        cam, R, t, inl = real(uv_, xyz_, w, h, c)
        if c.ransac_seed != 1:
            inl = inl & (np.arange(len(inl)) % 3 == 0)  # a weak start: fewer inliers to refine
            cam = dataclasses.replace(cam, fx=cam.fx * 1.3, fy=cam.fy * 1.3)
        return cam, R, t, inl

    monkeypatch.setattr(solve, "_ransac_pose_focal", ransac)
    chosen = solve_camera(uv, p, 960, 540, cfg)
    assert seen == [0, 1, 2]
    assert abs(chosen.intrinsics.fx - TRUE_CAM.fx) / TRUE_CAM.fx < 0.002
    # One seed only: no restart.
    seen.clear()
    solve_camera(uv, p, 960, 540, dataclasses.replace(cfg, ransac_restarts=1))
    assert seen == [0]
