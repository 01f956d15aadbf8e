"""Vertical lines as a cue to the frame's tilt and roll: the residual vanishes for the true
camera through its lens distortion, grows with a tilt error, picks vertical segments
from slanted ones, and pulls a camera that biased points tilted back toward the truth."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw
from scipy.spatial.transform import Rotation

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.joint_refinement import refine_with_site_points
from planetcal.tasks.localization.projection import params_from_camera, project_params
from planetcal.tasks.localization.solve import solve_camera
from planetcal.tasks.localization.vertical_lines import (
    angles_deg,
    detect_segments,
    residuals_px,
    select_vertical,
)
from tests.test_joint_refinement import (
    FRAME_CAM,
    FRAME_CENTRE,
    R_FRAME,
    _frame_correspondences,
    _site,
)

T_FRAME = -R_FRAME @ FRAME_CENTRE


def _vertical_segments(params: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(S, 2, 2) distorted end points of poles 2-6 m tall standing on the road in front
    of the frame camera, as the camera ``params`` sees them (those wholly in the frame)."""
    rng = np.random.default_rng(seed)
    base = np.c_[rng.uniform(-10, 25, n), rng.uniform(-10, 25, n), np.zeros(n)]
    top = base + np.c_[np.zeros((n, 2)), rng.uniform(2, 6, n)]
    a, b = project_params(params, base), project_params(params, top)
    segs = np.stack([a, b], axis=1)
    inside = (segs >= 0).all(axis=(1, 2)) & (segs[..., 0] < 960).all(axis=1)
    inside &= (segs[..., 1] < 540).all(axis=1)
    in_front = ((np.r_[base, top] @ Rotation.from_rotvec(params[8:11]).as_matrix().T
                 + params[11:])[:, 2] > 0).reshape(2, -1).all(axis=0)  # fmt: skip
    return segs[inside & in_front]


def test_true_camera_sees_its_verticals_through_the_lens_and_a_tilt_error_does_not():
    p = params_from_camera(FRAME_CAM, R_FRAME, T_FRAME)
    segs = _vertical_segments(p, 200, 0)
    assert len(segs) > 30
    # The frame's lens bends them (k1 -0.25), and the end points still line up.
    assert np.abs(residuals_px(p, segs, 1.0)).max() < 1e-6
    assert angles_deg(p, segs).max() < 1e-6
    tilted = p.copy()
    tilted[8:11] = (
        Rotation.from_rotvec([np.radians(1.0), 0, 0]) * Rotation.from_rotvec(p[8:11])
    ).as_rotvec()
    ang = angles_deg(tilted, segs)
    assert 0.05 < np.median(ang) < 1.0, np.median(ang)
    assert np.sqrt(np.mean(residuals_px(tilted, segs, 1.0) ** 2)) > 0.3
    # The weight is 1 / sigma.
    np.testing.assert_allclose(
        residuals_px(tilted, segs, 0.5), 2.0 * residuals_px(tilted, segs, 1.0)
    )


def test_select_keeps_the_verticals_and_drops_slanted_segments():
    p = params_from_camera(FRAME_CAM, R_FRAME, T_FRAME)
    vertical = _vertical_segments(p, 100, 1)
    rng = np.random.default_rng(2)
    # Road markings: segments along the road, not up.
    start = np.c_[rng.uniform(-5, 20, 60), rng.uniform(0, 20, 60), np.zeros(60)]
    along = start + np.c_[rng.uniform(1, 3, 60), rng.uniform(-1, 1, 60), np.zeros(60)]
    road = np.stack([project_params(p, start), project_params(p, along)], axis=1)
    road = road[angles_deg(p, road) > 3.0]
    chosen = select_vertical(p, np.concatenate([vertical, road]), 0.5)
    assert len(chosen) == len(vertical)
    np.testing.assert_allclose(chosen, vertical)
    assert len(select_vertical(p, np.zeros((0, 2, 2)), 0.5)) == 0


def test_detect_segments_finds_a_drawn_line_in_our_pixel_convention():
    im = Image.new("RGB", (400, 300))
    draw = ImageDraw.Draw(im)
    draw.rectangle([200, 40, 209, 260], fill=(255, 255, 255))  # a 10 px wide pole
    draw.line([(20, 20), (20, 30)], fill=(255, 255, 255), width=3)  # too short
    segs = detect_segments(np.asarray(im), 0.1)
    assert len(segs) >= 1
    # Its edges: x = 200 and 210 in pixel-edge terms (centres at +0.5 in ours).
    xs = np.sort(segs[..., 0].mean(axis=1))
    assert np.all(np.min(np.abs(xs[:, None] - np.array([200.0, 210.0])[None]), axis=1) < 1.0)
    assert np.all(np.abs(segs[:, 0, 1] - segs[:, 1, 1]) > 150)
    assert len(detect_segments(np.zeros((50, 60, 3), np.uint8), 0.1)) == 0


def test_vertical_lines_pull_a_camera_that_biased_points_tilted_back():
    # Every stored point turned 1.5 deg about the frame camera's centre: the points alone
    # then fit a camera pitched by that much, exactly. The poles, seen by the true camera,
    # do not agree with it.
    rec, truth, stored, ids = _site(0, single_every=1)  # points held: one view each
    turn = Rotation.from_rotvec(np.radians(1.5) * (R_FRAME.T @ [1.0, 0.0, 0.0]))
    bent = turn.apply(truth - FRAME_CENTRE) + FRAME_CENTRE
    corr, _ = _frame_correspondences(truth, bent, ids, 0)
    cfg = LocalizationConfig()
    sol = solve_camera(corr.uv, corr.xyz, 960, 540, cfg)
    segs = _vertical_segments(params_from_camera(FRAME_CAM, R_FRAME, T_FRAME), 300, 3)
    assert len(segs) > 40

    def rot_err(s) -> float:
        d = Rotation.from_matrix(s.R_cam_from_enu @ R_FRAME.T)
        return float(np.degrees(d.magnitude()))

    plain, _ = refine_with_site_points(sol, corr, rec, cfg)
    chosen = select_vertical(
        params_from_camera(plain.intrinsics, plain.R_cam_from_enu, plain.t_cam_from_enu),
        segs,
        2.0,
    )
    lined, _ = refine_with_site_points(sol, corr, rec, cfg, vertical_segments=chosen)
    assert rot_err(plain) > 1.0, rot_err(plain)
    # Measured: 1.51 -> 0.91 deg. Here about 1,500 points agree on the wrong camera exactly, so
    # the lines (weight 5 each) only pull it part of the way.
    assert rot_err(lined) < 0.75 * rot_err(plain), (rot_err(plain), rot_err(lined))
    assert len(chosen) > 0.8 * len(segs)
    # Without segments it is the plain refinement, to the bit.
    same, _ = refine_with_site_points(sol, corr, rec, cfg, vertical_segments=np.zeros((0, 2, 2)))
    np.testing.assert_array_equal(same.R_cam_from_enu, plain.R_cam_from_enu)


def test_segment_residuals_keep_the_undistortion_only_for_the_same_intrinsics(monkeypatch):
    import planetcal.tasks.localization.vertical_lines as vl

    p = params_from_camera(FRAME_CAM, R_FRAME, T_FRAME)
    segs = _vertical_segments(p, 100, 2)
    lines = vl.SegmentResiduals(segs, 0.2)
    calls: list[int] = []
    real = vl._undistorted_ends

    def counted(params, segments):
        calls.append(1)
        return real(params, segments)

    monkeypatch.setattr(vl, "_undistorted_ends", counted)
    rng = np.random.default_rng(0)
    for k in range(14):  # one pass of finite differences, as the joint refinement takes
        q = p.copy()
        q[k] += 1e-3 * max(1.0, abs(q[k]))
        q[8:11] += rng.normal(0.0, 0.01, 3)
        # The same figures as the function without a memory, bit for bit.
        assert np.array_equal(lines(q), vl.residuals_px(q, segs, 0.2))
    # Two calls per step above; the pose steps (8-13) reuse the base intrinsics.
    assert len(calls) == 14 + 8 + 1
