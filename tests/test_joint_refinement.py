"""Joint refinement of a frame with the site's points: a site whose stored points are off
along the street views' rays (where two close views barely constrain them), seen by a
pole camera from the side, which does constrain them."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import world_from_cam_rotation
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.correspondences import Correspondences
from planetcal.tasks.localization.joint_refinement import (
    project_views,
    refine_with_site_points,
    view_observations,
)
from planetcal.tasks.localization.projection import params_from_camera, project_params
from planetcal.tasks.localization.solve import solve_camera

FRAME_CAM = CameraIntrinsics(960, 540, 700.0, 703.0, 505.0, 262.0, -0.25, 0.07, 0.0008, -0.0005)
VIEW_CAM = CameraIntrinsics.from_fov(1024, 1024, 90.0)
VIEW_CENTRES = (np.array([-0.6, 0.0, 2.5]), np.array([0.6, 0.0, 2.5]), np.array([0.0, 1.2, 2.5]))
FRAME_CENTRE = np.array([9.0, 2.0, 7.0])
R_FRAME = world_from_cam_rotation(-25.0, 14.0, 0.5).T


def _site(seed: int, single_every: int = 0):
    """A reconstruction of three close street views and their points, the stored points
    moved along the views' mean ray by 4 % of their depth (sigma); the true points (N, 3).
    With ``single_every`` k, every k-th point is seen by the first view alone."""
    rng = np.random.default_rng(seed)
    n = 1500
    truth = np.c_[rng.uniform(-12, 12, n), rng.uniform(12, 40, n), rng.uniform(0, 9, n)]
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE", width=1024, height=1024, camera_id=1,
        params=[VIEW_CAM.fx, VIEW_CAM.fy, VIEW_CAM.cx, VIEW_CAM.cy],
    )  # fmt: skip
    rec.add_camera_with_trivial_rig(cam)
    R_view = world_from_cam_rotation(0.0, 5.0, 0.0).T
    obs = []
    for c in VIEW_CENTRES:
        uv, ok = VIEW_CAM.project((truth - c) @ R_view.T)
        ok &= (uv >= 0).all(axis=1) & (uv < 1024).all(axis=1)
        obs.append((uv + rng.normal(0, 0.2, uv.shape), ok))
    seen = np.logical_and.reduce([ok for _, ok in obs])
    truth = truth[seen]
    mid = np.mean(VIEW_CENTRES, axis=0)
    ray = (truth - mid) / np.linalg.norm(truth - mid, axis=1, keepdims=True)
    depth = np.linalg.norm(truth - mid, axis=1)
    stored = truth + ray * (depth * rng.normal(0, 0.04, len(truth)))[:, None]
    for i, c in enumerate(VIEW_CENTRES, start=1):
        image = pycolmap.Image(
            name=f"v{i}.jpg", keypoints=obs[i - 1][0][seen], camera_id=1, image_id=i
        )
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(pycolmap.Rotation3d(R_view), -R_view @ c)
        )
    ids = []
    for k, xyz in enumerate(stored):
        seen_by = [1] if single_every and k % single_every == 0 else [1, 2, 3]
        track = pycolmap.Track()
        for i in seen_by:
            track.add_element(i, k)
        pid = rec.add_point3D(xyz, track)
        for i in seen_by:
            rec.image(i).set_point3D_for_point2D(k, pid)
        ids.append(pid)
    return rec, truth, stored, np.asarray(ids, dtype=np.int64)


def _frame_correspondences(truth, stored, ids, seed: int):
    rng = np.random.default_rng(seed + 100)
    t = -R_FRAME @ FRAME_CENTRE
    uv = project_params(params_from_camera(FRAME_CAM, R_FRAME, t), truth)
    z = (truth @ R_FRAME.T + t)[:, 2]
    inside = (z > 0) & (uv >= 0).all(axis=1) & (uv < [960, 540]).all(axis=1)
    uv = uv[inside] + rng.normal(0, 0.3, (int(inside.sum()), 2))
    views = [["v1.jpg", "v2.jpg", "v3.jpg"]] * len(uv)
    return Correspondences(uv, stored[inside], ids[inside], views), inside


def test_view_observations_reproject_the_site():
    rec, truth, stored, ids = _site(0)
    obs = view_observations(rec, ids[:50])
    assert len(obs.point) == 150 and set(obs.point) == set(range(50))
    # The views' own observations of the true points: within their 0.2 px noise.
    err = np.linalg.norm(project_views(obs, truth[:50]) - obs.uv, axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.4


@pytest.mark.parametrize("seed", [0, 1])
def test_joint_refinement_recovers_what_wrong_points_bent(seed):
    rec, truth, stored, ids = _site(seed)
    corr, inside = _frame_correspondences(truth, stored, ids, seed)
    assert len(corr.uv) > 300
    # One RANSAC seed: the camera the measured figures below start from. (With three,
    # seed 0's start is already good: focal 0.52 %, centre 0.06 m.)
    cfg = LocalizationConfig(ransac_restarts=1)
    sol = solve_camera(corr.uv, corr.xyz, 960, 540, cfg)
    joint, points = refine_with_site_points(sol, corr, rec, cfg)

    def errors(s):
        c = s.intrinsics
        centre = -s.R_cam_from_enu.T @ s.t_cam_from_enu
        return (abs(c.fx - FRAME_CAM.fx) / FRAME_CAM.fx,
                np.hypot(c.cx - FRAME_CAM.cx, c.cy - FRAME_CAM.cy),
                float(np.linalg.norm(centre - FRAME_CENTRE)))  # fmt: skip

    before, after = errors(sol), errors(joint)
    # The fixed, wrong points bend the one-image adjustment; freed, they settle where the
    # frame and the views agree. Measured: seed 0 focal 1.22 % -> 0.08 %, centre 0.45 m ->
    # 0.08 m; seed 1 (the focal not bent) centre 0.11 -> 0.08 m.
    assert after[0] < max(0.3 * before[0], 0.001), (before, after)
    assert after[2] < min(0.8 * before[2], 0.1), (before, after)
    assert after[1] < max(before[1], 3.0), (before, after)
    inl = np.flatnonzero(sol.inliers)
    t_in = truth[inside][inl]
    moved_err = np.linalg.norm(points - t_in, axis=1)
    stored_err = np.linalg.norm(corr.xyz[inl] - t_in, axis=1)
    # Measured: the points' median error 0.19 -> 0.06 m (seed 1).
    assert np.median(moved_err) < 0.4 * np.median(stored_err)
    assert joint.rms_px < sol.rms_px
    assert joint.sigma("fx") > 0 and np.isfinite(joint.sigma("cx"))


def test_points_of_a_single_view_are_held():
    rec, truth, stored, ids = _site(0, single_every=2)
    corr, inside = _frame_correspondences(truth, stored, ids, 0)
    sol = solve_camera(corr.uv, corr.xyz, 960, 540, LocalizationConfig())
    inl = np.flatnonzero(sol.inliers)
    _, points = refine_with_site_points(sol, corr, rec, LocalizationConfig())
    moved = np.linalg.norm(points - corr.xyz[inl], axis=1)
    held = np.flatnonzero(inside)[inl] % 2 == 0
    assert held.sum() > 50 and (~held).sum() > 50
    assert np.all(moved[held] == 0.0)
    assert np.median(moved[~held]) > 0.01


def test_a_refinement_that_folds_the_lens_over_is_not_kept(monkeypatch):
    """The one-image fit refits a lens that folds the frame over; the joint refinement has
    no such cascade, so a folding result gives way to the camera before it."""
    import dataclasses

    import planetcal.tasks.localization.joint_refinement as jr

    rec, truth, stored, ids = _site(0)
    corr, _ = _frame_correspondences(truth, stored, ids, 0)
    sol = solve_camera(corr.uv, corr.xyz, 960, 540, LocalizationConfig())
    assert sol.intrinsics.is_monotonic_in_frame()

    class Site:
        reconstruction = rec

    kept = jr.jointly_refined(sol, corr, Site(), LocalizationConfig(), None)
    assert kept is not sol  # a sound refinement is taken
    folded = dataclasses.replace(
        sol, intrinsics=dataclasses.replace(sol.intrinsics, k1=0.10, k2=-0.8)
    )
    assert not folded.intrinsics.is_monotonic_in_frame()
    monkeypatch.setattr(jr, "refine_with_site_points", lambda *a, **k: (folded, None))
    assert jr.jointly_refined(sol, corr, Site(), LocalizationConfig(), None) is sol
