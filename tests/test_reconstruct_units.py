"""Unit tests of the reconstruction stages: retrieval, registration, plane, masks, features,
site-model writing and bad input (fast; the end-to-end runs are in test_reconstruct_e2e)."""

from __future__ import annotations

import json
import logging
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import rot_z, world_from_cam_rotation
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.sfm.config import PRESETS
from planetcal.tasks.sfm.features import get_extractor, get_matcher, resolve_feature_config
from planetcal.tasks.sfm.features.base import FeatureConfig
from planetcal.tasks.sfm.georegister import (
    GeoRegistrationConfig,
    Sim3,
    register_to_enu,
    rotation_between,
)
from planetcal.tasks.sfm.ground_plane import (
    GroundPlaneConfig,
    TrackRoad,
    blended_scale_factor,
    fit_ground_plane,
    height_agrees_with_gps,
    road_level,
    road_levels_under_track,
    road_plane_from_track,
)
from planetcal.tasks.sfm.masks import MaskConfig, filter_inconsistent_points, geometric_mask
from planetcal.tasks.sfm.reconstruct import reconstruct_site
from planetcal.tasks.sfm.retrieval import (
    RetrievalConfig,
    RetrievalIndex,
    ViewGeometry,
    frustum_overlap,
    select_pairs,
)
from planetcal.tasks.sfm.site_model import SiteModel, SiteModelError

# --- retrieval ------------------------------------------------------------------------


def _descs(rng: np.random.Generator, centre: np.ndarray, n: int = 200) -> np.ndarray:
    d = centre[None] + 0.05 * rng.standard_normal((n, 16))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def test_vlad_retrieval_finds_the_image_of_the_same_place():
    rng = np.random.default_rng(0)
    pool = rng.standard_normal((40, 16))  # "visual words" of a site
    places = [rng.choice(40, 8, replace=False) for _ in range(6)]

    def image(i: int) -> np.ndarray:
        return np.concatenate([_descs(rng, pool[w], 30) for w in places[i]])

    names = [f"v00/p{i}" for i in range(6)]
    index = RetrievalIndex.build(
        names, [image(i) for i in range(6)], RetrievalConfig(vocab_size=16)
    )
    for i in range(6):
        assert index.query(image(i), 1) == [names[i]]


def test_pairs_skip_views_of_one_panorama_and_count_against_exhaustive():
    rng = np.random.default_rng(1)
    views, descs = [], []
    for p in range(4):
        for j in range(4):
            views.append(ViewGeometry(f"v{j:02d}/p{p}", f"p{p}", (10.0 * p, 0.0, 2.5), 90.0 * j))
            descs.append(_descs(rng, rng.standard_normal(16)))
    index = RetrievalIndex.build([v.name for v in views], descs, RetrievalConfig(vocab_size=8))
    rep = select_pairs(views, index, RetrievalConfig(top_k=2, gps_radius_m=15.0))
    assert rep.exhaustive == 16 * 15 // 2
    assert rep.exhaustive_cross_image == rep.exhaustive - 4 * 6
    assert 0 < rep.union < rep.exhaustive_cross_image
    assert all(a.split("/")[1] != b.split("/")[1] for a, b in rep.pairs)
    # Far-apart panoramas (30 m > 15 m) are paired only by retrieval.
    assert rep.gps < rep.exhaustive_cross_image


def test_frustum_overlap_pairs_views_that_see_the_same_place():
    # A at the origin looking north; B 8 m east looking north; C 8 m east looking south.
    views = [
        ViewGeometry("a", "A", (0.0, 0.0, 0.0), 0.0),
        ViewGeometry("b", "B", (8.0, 0.0, 0.0), 0.0),
        ViewGeometry("c", "C", (8.0, 0.0, 0.0), 180.0),
        ViewGeometry("d", "D", (100.0, 0.0, 0.0), 0.0),
    ]
    ov = frustum_overlap(views, RetrievalConfig(max_gps_pairs_per_view=0))
    assert ov[0, 1] and ov[1, 0]
    assert not ov[0, 2]
    assert not ov[0, 3]


# --- geo-registration ---------------------------------------------------------------


def _true_sim() -> Sim3:
    # A model whose "up" is -y (COLMAP-like), rotated and scaled arbitrarily about it.
    R = rot_z(np.radians(37.0)) @ rotation_between(np.array([0, -1.0, 0]), np.array([0, 0, 1.0]))
    return Sim3(2.5, R, np.array([10.0, -4.0, 1.0]))


@pytest.mark.parametrize("n", [2, 3, 8])
def test_registration_recovers_the_similarity_with_a_known_up(n):
    sim = _true_sim()
    rng = np.random.default_rng(n)
    p_model = rng.uniform(-5, 5, (n, 3))
    if n == 3:
        p_model -= p_model.mean(axis=0)  # the degenerate-for-pycolmap case: centroid at 0
    p_enu = sim.apply(p_model)
    up_model = sim.R.T @ np.array([0, 0, 1.0])
    res = register_to_enu(p_model, p_enu, up_model, GeoRegistrationConfig())
    assert res.ok, res.reason
    assert res.enu_from_model.scale == pytest.approx(2.5, rel=1e-9)
    np.testing.assert_allclose(res.enu_from_model.R, sim.R, atol=1e-9)
    np.testing.assert_allclose(res.enu_from_model.apply(p_model), p_enu, atol=1e-8)


def test_registration_rejects_an_outlier_and_ignores_altitude_noise():
    sim = _true_sim()
    rng = np.random.default_rng(3)
    p_model = rng.uniform(-5, 5, (8, 3))
    p_enu = sim.apply(p_model)
    p_enu[:, 2] += rng.normal(0, 3.0, 8)  # GPS altitude: metres of noise
    p_enu[5, :2] += [30.0, -20.0]  # one wild fix
    res = register_to_enu(p_model, p_enu, sim.R.T @ [0, 0, 1.0], GeoRegistrationConfig())
    assert res.ok
    assert 5 not in res.inliers and len(res.inliers) == 7
    assert res.rmse_horizontal_m < 1e-6
    # The rotation stays exact: altitude noise cannot tilt it.
    np.testing.assert_allclose(res.enu_from_model.R, sim.R, atol=1e-9)


@pytest.mark.parametrize("independent", [True, False])
def test_scale_sigma_covers_the_actual_scale_error(independent):
    """Two GPS error structures: independent 1.5 m errors per panorama (the hard preset),
    and a 1.5 m bias shared by each capture run with 0.2 m jitter (the default). The
    reported scale sigma must cover the actual error: over many draws the error lies
    within 3 sigma at least 90 % of the time. Under the run-bias covariance alone the
    independent case was covered 34 % of the time."""
    sim = _true_sim()
    cfg = GeoRegistrationConfig()
    rng = np.random.default_rng(11)
    z_scores, run_model = [], []
    for _ in range(200):
        n = 5 if independent else 8
        runs = np.array([0, 0, 1, 1, 2]) if independent else np.repeat([0, 1], 4)
        p_model = np.c_[rng.uniform(-12, 12, (n, 2)), np.zeros(n)]
        p_enu = sim.apply(p_model)
        if independent:
            p_enu[:, :2] += rng.normal(0, 1.5, (n, 2))
        else:
            p_enu[:, :2] += rng.normal(0, 1.5, (2, 2))[runs] + rng.normal(0, 0.2, (n, 2))
        res = register_to_enu(p_model, p_enu, sim.R.T @ [0, 0, 1.0], cfg, runs=runs)
        assert res.ok
        z_scores.append((res.enu_from_model.scale / sim.scale - 1.0) / res.scale_rel_sigma)
        run_model.append(res.per_run_bias)
    assert np.mean(np.abs(np.asarray(z_scores)) <= 3.0) >= 0.9
    # The run-bias model is used where it holds (its scale is 10x better there).
    assert np.mean(run_model) <= 0.1 if independent else np.mean(run_model) >= 0.95


def test_registration_fails_cleanly_with_too_few_positions():
    res = register_to_enu(
        np.zeros((1, 3)), np.zeros((1, 3)), np.array([0, 0, 1.0]), GeoRegistrationConfig()
    )
    assert not res.ok and "at least 2" in res.reason


# --- road plane ---------------------------------------------------------------------


def test_plane_prefers_the_road_under_the_cars_to_a_raised_pavement():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0, 2.5], [6.0, 0.0, 2.5], [12.0, 0.0, 2.5]])
    road = np.c_[rng.uniform(-3, 15, 150), rng.uniform(-4, 4, 150), rng.normal(0, 0.01, 150)]
    # Pavements 15 cm up, 5-12 m to the side: more points than the road.
    pav = np.c_[
        rng.uniform(-3, 15, 400),
        rng.choice([-1, 1], 400) * rng.uniform(5, 12, 400),
        0.15 + rng.normal(0, 0.01, 400),
    ]
    wall = np.c_[rng.uniform(-3, 15, 300), np.full(300, 13.0), rng.uniform(-1, 1, 300)]
    fit = fit_ground_plane(np.concatenate([road, pav, wall]), centres, GroundPlaneConfig())
    assert fit.ok, fit.reason
    assert np.degrees(np.arccos(fit.normal[2])) < 0.5
    assert abs(fit.d) < 0.01
    assert fit.camera_height_m == pytest.approx(2.5, abs=0.01)


def test_plane_reports_missing_ground():
    fit = fit_ground_plane(np.zeros((5, 3)), np.array([[0, 0, 2.5]]), GroundPlaneConfig())
    assert not fit.ok and "road height" in fit.reason


def test_road_under_the_track_is_the_lowest_supported_level_not_the_pavement():
    # Few road points near the track, more pavement points (15 cm up) beside it, car-roof
    # clutter higher up and scattered strays below the road: the road level wins.
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0, 2.5], [6.0, 0.0, 2.52], [12.0, 1.0, 2.54]])
    road = np.c_[rng.uniform(-2, 14, 12), rng.uniform(-3, 3, 12), rng.normal(0, 0.015, 12)]
    side = rng.choice([-1, 1], 30)
    pav = np.c_[rng.uniform(-2, 14, 30), side * rng.uniform(5, 8, 30), rng.normal(0.15, 0.01, 30)]
    clutter = np.c_[rng.uniform(0, 8, 15), rng.uniform(-3, 3, 15), rng.uniform(0.4, 1.2, 15)]
    strays = np.c_[rng.uniform(0, 12, 5), rng.uniform(-2, 2, 5), rng.uniform(-0.45, -0.25, 5)]
    far_road = np.c_[rng.uniform(30, 40, 50), rng.uniform(30, 40, 50), np.full(50, -0.5)]
    pts = np.concatenate([road, pav, clutter, strays, far_road])
    road_fit = road_level(
        road_levels_under_track(pts, centres, [(0, 1), (1, 2)], GroundPlaneConfig()), 2.5, 0.02
    )
    assert road_fit is not None
    assert road_fit.height == pytest.approx(2.52, abs=0.02)
    assert road_fit.support >= 8
    assert 0.005 < road_fit.sigma < 0.05
    # Nothing under the track: no cue (the caller falls back to the plane fit).
    assert road_levels_under_track(far_road, centres, [(0, 1)], GroundPlaneConfig()) == []


@pytest.mark.parametrize("grade", [0.0, 0.04])
def test_the_road_plane_follows_the_capture_track_slope(grade):
    # Two runs on crossing streets of a road falling toward the north-east (4 % east, 2 %
    # north), each with its own camera height (2.45 and 2.58 m) and 2 cm of scatter.
    rng = np.random.default_rng(4)
    g = np.array([grade, grade / 2])  # dz/dx, dz/dy of the road
    n_true = np.array([g[0], g[1], 1.0]) / np.linalg.norm([g[0], g[1], 1.0])
    along_x = np.c_[np.arange(-12.0, 13.0, 6.0), np.full(5, 2.0)]
    along_y = np.c_[np.full(4, -3.0), np.arange(-9.0, 10.0, 6.0)]
    xy = np.concatenate([along_x, along_y])
    runs = np.array([0] * 5 + [1] * 4)
    height = np.where(runs == 0, 2.45, 2.58)
    centres = np.c_[xy, -(xy @ g) + height + rng.normal(0, 0.02, len(xy))]
    level = TrackRoad(2.5, 0.02, 20, 100, 0.02)
    fit = road_plane_from_track(centres, runs, level, GroundPlaneConfig())
    if grade == 0.0:
        assert fit is None  # not significant: the level road stands
        return
    assert fit is not None
    assert np.degrees(np.arccos(min(1.0, float(fit.normal @ n_true)))) < 0.2
    # The plane lies the level's depth below the centres.
    assert fit.camera_height_m == pytest.approx(2.5, abs=0.01)
    # The road points near the track can veto a slope they do not show: on the sloped
    # road the plane stands; with the same centres over level road points it does not.
    segs = [(0, 1), (1, 2), (2, 3), (3, 4), (5, 6), (6, 7), (7, 8)]
    pxy = xy[rng.integers(0, len(xy), 60)] + rng.normal(0, 2.0, (60, 2))
    on_slope = np.c_[pxy, -(pxy @ g) + rng.normal(0, 0.01, 60)]
    assert road_plane_from_track(centres, runs, level, GroundPlaneConfig(), on_slope, segs)
    z_level = float(np.median(centres[:, 2])) - 2.5
    on_level = np.c_[pxy, np.full(60, z_level) + rng.normal(0, 0.01, 60)]
    assert road_plane_from_track(centres, runs, level, GroundPlaneConfig(), on_level, segs) is None
    # One street only: its cross slope is not known and stays level.
    one = road_plane_from_track(centres[:5], runs[:5], level, GroundPlaneConfig())
    assert one is not None
    assert one.normal[1] == pytest.approx(0.0, abs=1e-3)
    assert -one.normal[0] / one.normal[2] == pytest.approx(-g[0], abs=0.003)  # dz/dx


def test_road_level_is_the_deepest_that_agrees_with_the_gps_scale():
    # Measured on synthcutc (s01, s02): the asphalt's level was a weak peak of 4-5 points
    # at 2.50-2.52 m, the paving's a strong one at 2.34-2.37 m. The strongest-peak rule
    # took the paving (plane 15 cm high, distances 1.5-2.7 % short).
    from planetcal.tasks.sfm.ground_plane import TrackRoad

    road = TrackRoad(2.524, 0.02, 4, 200, 0.01, strength=0.10)
    paving = TrackRoad(2.369, 0.02, 31, 200, 0.01, strength=1.0)
    kerb_top = TrackRoad(2.206, 0.02, 9, 200, 0.01, strength=0.33)
    strays = TrackRoad(2.95, 0.03, 4, 200, 0.02, strength=0.05)  # below the road
    assert road_level([road, paving, kerb_top], 2.5, 0.011) is road
    # A deeper level that the GPS scale rules out is skipped, not taken for the road.
    assert road_level([strays, road, paving], 2.5, 0.011) is road
    # No level agrees (the road is not seen): none, the plane fit decides.
    assert road_level([paving, kerb_top], 2.5, 0.011) is None
    assert road_level([], 2.5, 0.011) is None


def test_a_weaker_level_below_the_road_that_the_gps_disfavours_is_noise():
    from planetcal.tasks.sfm.ground_plane import TrackRoad

    # Held-out synthcutc (seed 2025) s02-mumbai, with single-run points: 18 points 9 cm
    # below the road (no surface there in the world) passed the GPS test at 2.4 sigma and
    # put the site's scale 2.7 % off; the road is the stronger peak and 1.3 sigma off.
    below = TrackRoad(2.556, 0.02, 18, 200, 0.02, strength=0.46)
    road = TrackRoad(2.472, 0.02, 31, 200, 0.02, strength=0.68)
    paving = TrackRoad(2.318, 0.02, 62, 200, 0.02, strength=1.0)
    assert road_level([below, road, paving], 2.5, 0.0087) is road
    # Hard world s00 (GPS scale good to 10 %): the deepest level is the strongest, the
    # paving 20 cm above it is closer to the GPS scale but weaker: the deepest stands.
    deep_road = TrackRoad(3.187, 0.02, 19, 200, 0.02, strength=1.0)
    deep_paving = TrackRoad(2.990, 0.02, 13, 200, 0.02, strength=0.61)
    other = TrackRoad(2.669, 0.02, 5, 200, 0.02, strength=0.24)
    assert road_level([deep_road, deep_paving, other], 2.5, 0.101) is deep_road
    # A weak road under a strong paving that the GPS scale prefers: with a GPS scale good
    # to 1 % the paving fails the test; it is never taken for being the stronger alone.
    weak_road = TrackRoad(2.51, 0.02, 5, 200, 0.01, strength=0.1)
    strong_paving = TrackRoad(2.36, 0.02, 40, 200, 0.01, strength=1.0)
    assert road_level([weak_road, strong_paving], 2.5, 0.01) is weak_road


def test_a_fitted_plane_must_pass_the_road_levels_test_not_the_capture_heights():
    # synthcutc s04 without a road level under the track: the RANSAC plane was the
    # pavement, 2.357 m below the track, with the GPS scale good to 0.8 %. Against the
    # capture height's own 6 % sigma it passed and became the road (14 cm high); against
    # a level's 2 cm it does not, and the nominal height stands.
    cfg = GroundPlaneConfig()
    sig_gps = 0.008
    assert height_agrees_with_gps(2.357, 2.5, sig_gps, 0.15 / 2.5)  # the old, loose test
    assert not height_agrees_with_gps(2.357, 2.5, sig_gps, cfg.road_systematic_m / 2.357)
    assert height_agrees_with_gps(2.49, 2.5, sig_gps, cfg.road_systematic_m / 2.49)


# --- masks ----------------------------------------------------------------------------


def test_geometric_mask_removes_borders_nadir_and_flat_bright_sky():
    intr = CameraIntrinsics.from_fov(200, 200, 90.0)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 120, (200, 200, 3)).astype(np.uint8)  # textured scene
    img[:60] = 220  # flat bright sky at the top
    wfv = world_from_cam_rotation(0.0, 0.0, 0.0)
    m = geometric_mask(img, intr, wfv, MaskConfig(nadir_deg=40.0))
    assert not m[:8].any() and not m[:, :8].any()
    assert not m[20:50, 50:150].any()  # sky (away from its edge, where the window sees texture)
    assert m[100:120, 50:150].all()  # horizon band, textured
    # Below -40 degrees (rows past cy + f tan 40 = 183.9): the capture vehicle.
    assert not m[186:192, 100].any()
    assert m[150:182, 100].all()


def _three_view_model() -> pycolmap.Reconstruction:
    """Views 1 and 2 (panoramas a, b: run 1) and 3 (panorama c: run 2); point 0 seen by
    a and c, point 1 by a and b, point 2 by a alone."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=64, height=64, params=[32, 32, 32, 32],
                          camera_id=1)  # fmt: skip
    rec.add_camera_with_trivial_rig(cam)
    kps = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0]])
    for i, name in enumerate(["a/v0", "b/v0", "c/v0"], start=1):
        image = pycolmap.Image(name=name, keypoints=kps, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    for k, viewers in enumerate([(1, 3), (1, 2), (1,)]):
        track = pycolmap.Track()
        for i in viewers:
            track.add_element(i, k)
        pid = rec.add_point3D(np.array([0.0, float(k), 5.0]), track)
        for i in viewers:
            rec.image(i).set_point3D_for_point2D(k, pid)
    return rec


def test_consistency_filter_keeps_the_single_run_points_apart_for_the_road_level():
    rec = _three_view_model()
    groups = {"a/v0": "a", "b/v0": "b", "c/v0": "c"}
    dates = {"a": "run1", "b": "run1", "c": "run2"}
    rep = filter_inconsistent_points(rec, groups, dates, MaskConfig())
    assert (rep.points_before, rep.points_after) == (3, 1)
    assert (rep.removed_single_image, rep.removed_single_date) == (1, 1)
    assert [p.xyz[1] for p in rec.points3D.values()] == [0.0]
    # Seen by two panoramas of one run: not multi-date, but a candidate for the road
    # under that run's own track; the single-image point is no candidate at all.
    np.testing.assert_allclose(rep.single_date_xyz, [[0.0, 1.0, 5.0]])
    assert len(rep.removed_xyz) == 2 and "single_date_xyz" not in rep.to_dict()


# --- features -------------------------------------------------------------------------


def test_sift_matches_a_shifted_image_consistently():
    rng = np.random.default_rng(0)
    base = (rng.random((300, 400)) * 255).astype(np.uint8)
    import cv2

    base = cv2.GaussianBlur(base, (5, 5), 1.5)
    img0 = np.dstack([base[:, :360]] * 3)
    img1 = np.dstack([base[:, 40:]] * 3)
    cfg = FeatureConfig(name="sift", max_keypoints=1000)
    ex, mt = get_extractor(cfg), get_matcher(cfg)
    f0, f1 = ex.extract(img0), ex.extract(img1)
    m = mt.match(f0, f1)
    assert len(m) > 50
    d = f0.keypoints[m[:, 0]] - f1.keypoints[m[:, 1]]
    assert np.mean(np.abs(d - [40.0, 0.0]).max(axis=1) < 1.0) > 0.9
    # RootSIFT descriptors are unit vectors and take the in-place path; the general path
    # (any descriptor norms) finds the same matches.
    assert np.allclose(np.linalg.norm(f0.descriptors, axis=1), 1.0, atol=1e-4)
    general = mt._match_general(f0.descriptors, f1.descriptors,
                                np.sum(f0.descriptors**2, 1), np.sum(f1.descriptors**2, 1))  # fmt: skip
    np.testing.assert_array_equal(m, general)

    # Descriptors that are not unit vectors take the general path: scaled alike, every
    # distance ratio stands, and so do the matches.
    def tripled(f):
        return type(f)(f.keypoints, f.descriptors * 3.0, f.scores, f.image_size)

    np.testing.assert_array_equal(mt.match(tripled(f0), tripled(f1)), m)


def test_sift_one_product_matcher_agrees_with_the_general_path_with_ties():
    """The unit-descriptor path ranks both directions with one product; on random
    descriptors, near matches and exact duplicates (a tie for a column's best, which the
    ratio test fails) it returns what the general path's two-sided search does."""
    rng = np.random.default_rng(3)
    d1 = rng.random((500, 128)).astype(np.float32)
    d0 = np.concatenate([d1[:200] + rng.normal(0, 0.02, (200, 128)), rng.random((300, 128))])
    d0 = d0.astype(np.float32)
    d0[250] = d0[10]  # two rows of d0 tie for d1[10]'s best
    d1[400] = d1[20]  # two columns tie for d0[20]'s best
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    mt = get_matcher(FeatureConfig(name="sift", ratio=0.9))
    unit = mt._match_unit(d0.copy(), d1.copy())
    general = mt._match_general(d0, d1, np.sum(d0**2, 1), np.sum(d1**2, 1))
    assert len(unit) > 150
    np.testing.assert_array_equal(unit, general)
    assert 10 not in unit[:, 0] and 250 not in unit[:, 0] and 20 not in unit[:, 0]


def test_dispatch_falls_back_to_sift_with_a_log_line(monkeypatch, caplog):
    import planetcal.tasks.sfm.features as feats

    monkeypatch.setattr(feats, "_learned_available", lambda name: (False, "models are not built"))
    feats.resolve_feature_config.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger="planetcal"):
            used = resolve_feature_config(FeatureConfig(name="xfeat", max_keypoints=999))
        assert used.name == "sift" and used.max_keypoints == 999
        assert "planetcal models build" in caplog.text and "SIFT" in caplog.text
    finally:
        feats.resolve_feature_config.cache_clear()


# --- bad input and the on-disk contract ------------------------------------------------


def _rec(name: str, path: Path, **kw) -> tuple[ImageryRecord, Path]:
    base = dict(
        provider="local",
        image_id=name,
        lat=52.0,
        lon=13.0,
        alt=40.0,
        camera_type="spherical",
        heading_deg=0.0,
        captured_at=datetime(2024, 1, 1, tzinfo=UTC),
        uri=str(path),
    )
    base.update(kw)
    return ImageryRecord(**base), path  # type: ignore[arg-type]


def test_bad_input_is_skipped_counted_and_the_site_rejected(tmp_path):
    good = tmp_path / "good.jpg"
    Image.fromarray(np.zeros((64, 128, 3), np.uint8)).save(good)
    not21 = tmp_path / "wide.jpg"
    Image.fromarray(np.zeros((64, 100, 3), np.uint8)).save(not21)
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    images = [
        _rec("good", good),
        _rec("wide", not21),
        _rec("corrupt", corrupt),
        _rec("nogps", good, lat=float("nan")),
    ]
    site = tmp_path / "site"
    res = reconstruct_site(images, site, PRESETS["small"])
    assert res.status == "rejected"
    assert "too little imagery" in res.reason
    assert res.stats["images_skipped"] == 3
    reasons = {s["image_id"]: s["reason"] for s in res.stats["skipped"]}
    assert (
        "not 2:1" in reasons["wide"]
        and "readable" in reasons["corrupt"]
        and "GPS" in reasons["nogps"]
    )
    # A rejected site is a folder with site.json only: nothing that looks like a model.
    assert sorted(p.name for p in site.iterdir()) == ["site.json"]
    doc = json.loads((site / "site.json").read_text())
    assert doc["status"] == "rejected" and doc["config_hash"]
    model = SiteModel.load(site)
    assert model.status == "rejected"
    with pytest.raises(SiteModelError, match="rejected"):
        _ = model.reconstruction
    # Same inputs and config: the cached answer comes back without work.
    again = reconstruct_site(images, site, PRESETS["small"])
    assert again.cached and again.status == "rejected"


def test_site_is_built_in_one_order_whatever_order_the_imagery_came_in(tmp_path):
    # COLMAP's incremental mapping depends on image order; callers list imagery as they
    # selected it. The build (here visible through what it records and skips) must not.
    good = tmp_path / "good.jpg"
    Image.fromarray(np.zeros((64, 128, 3), np.uint8)).save(good)
    names = ["p3", "p1", "mapillary-9", "p2", "a0"]
    images = [_rec(n, tmp_path / f"missing-{n}.jpg") for n in names] + [_rec("g", good)]
    docs = []
    for k, order in enumerate([images, images[::-1], images[2:] + images[:2]]):
        res = reconstruct_site(order, tmp_path / f"site{k}", PRESETS["small"])
        assert res.status == "rejected"
        doc = json.loads((tmp_path / f"site{k}" / "site.json").read_text())
        docs.append((doc["imagery"], doc["stats"]["skipped"], doc["cache_key"]))
    assert docs[0] == docs[1] == docs[2]
    assert [d["image_id"] for d in docs[0][0]] == sorted(names + ["g"])


def test_views_are_kept_at_the_names_colmap_reads_them_by(tmp_path):
    # Issue 28: a view kept under another name than its image name in the model (an id
    # without ".jpg" saved as "<id>.jpg", or a photo not kept at all) made COLMAP's
    # mapping warn "Could not read image" for each registered view and left its points
    # black. Every view is now at views/<its name>, where COLMAP reads it.
    from planetcal.tasks.sfm.inputs import _check_inputs
    from planetcal.tasks.sfm.views import make_views

    rng = np.random.default_rng(0)
    pano, photo = tmp_path / "pano.png", tmp_path / "photo.png"
    Image.fromarray(rng.integers(0, 255, (256, 512, 3), dtype=np.uint8)).save(pano)
    Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(photo)
    usable, skipped = _check_inputs(
        [_rec("12345", pano), _rec("IMG_1.png", photo, camera_type="perspective")]
    )
    assert not skipped
    views_dir = tmp_path / "views"
    views = [v for img in usable for v in make_views(img, PRESETS["small"], views_dir)]
    assert {"v00/12345", "photo/IMG_1.png"} <= {v.name for v in views}
    for v in views:
        bitmap = pycolmap.Bitmap.read(str(views_dir / v.name), True)
        assert bitmap is not None and bitmap.width == v.intrinsics.width, v.name
    assert not (views_dir / "v00" / "12345.jpg").exists()


def test_site_model_load_names_a_missing_folder(tmp_path):
    with pytest.raises(SiteModelError, match="planetcal reconstruct"):
        SiteModel.load(tmp_path / "nothing")


def test_per_run_gps_bias_is_estimated_so_it_cannot_distort_scale():
    sim = _true_sim()
    rng = np.random.default_rng(4)
    # Two capture runs along crossing streets, each with its own GPS bias.
    run0 = np.c_[np.linspace(-6, 6, 4), np.zeros(4), np.zeros(4)]
    run1 = np.c_[np.zeros(4), np.linspace(-6, 6, 4), np.zeros(4)]
    p_true = np.concatenate([run0, run1])
    p_model = (sim.R.T @ ((p_true - sim.t) / sim.scale).T).T
    bias = np.concatenate([np.tile([2.0, -1.5, 0.0], (4, 1)), np.tile([-1.0, 2.5, 0.0], (4, 1))])
    p_gps = p_true + bias + np.c_[rng.normal(0, 0.01, (8, 2)), np.zeros(8)]
    runs = np.array([0] * 4 + [1] * 4)
    up = sim.R.T @ [0, 0, 1.0]
    plain = register_to_enu(
        p_model, p_gps, up, GeoRegistrationConfig(per_run_bias=False), runs=runs
    )
    per_run = register_to_enu(
        p_model, p_gps, up, GeoRegistrationConfig(jitter_sigma_m=0.01), runs=runs
    )
    assert per_run.per_run_bias and not plain.per_run_bias
    err_plain = abs(plain.enu_from_model.scale / sim.scale - 1)
    err_run = abs(per_run.enu_from_model.scale / sim.scale - 1)
    assert err_run < 0.005 < err_plain
    assert per_run.rmse_within_runs_m < 0.05


def test_cli_help_and_bad_usage(tmp_path):
    from typer.testing import CliRunner

    from planetcal.flows.cli import app

    r = CliRunner().invoke(app, ["reconstruct", "--help"])
    assert r.exit_code == 0 and "--no-rig" in r.output
    r = CliRunner().invoke(
        app,
        [
            "reconstruct",
            "--provider",
            "gsv",
            "--imagery",
            str(tmp_path),
            "--out",
            str(tmp_path / "s"),
        ],
    )
    assert r.exit_code == 2 and "synthetic or local" in r.output
    r = CliRunner().invoke(
        app,
        [
            "reconstruct",
            "--provider",
            "local",
            "--imagery",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "s"),
        ],
    )
    assert r.exit_code == 2 and "cannot read imagery folder" in r.output


def test_site_cache_key_follows_the_image_bytes(tmp_path):
    """A provider that republishes a corrected image under the same id must not get the
    model built from the old one."""
    from planetcal.tasks.sfm.cache import site_cache_key

    path = tmp_path / "p.jpg"
    Image.fromarray(np.zeros((64, 128, 3), np.uint8)).save(path)
    images = [_rec("p", path)]
    key = site_cache_key(images, PRESETS["default"], None)
    assert site_cache_key(images, PRESETS["default"], None) == key
    Image.fromarray(np.full((64, 128, 3), 9, np.uint8)).save(path)
    assert site_cache_key(images, PRESETS["default"], None) != key
    path.unlink()
    assert site_cache_key(images, PRESETS["default"], None) != key


def test_registration_rejects_a_bent_model_but_not_a_few_wild_fixes():
    sim = _true_sim()
    rng = np.random.default_rng(5)
    p_model = np.c_[np.linspace(-20, 20, 28), rng.uniform(-1, 1, 28), np.zeros(28)]
    p_enu = sim.apply(p_model)
    p_enu[:, :2] += rng.normal(0, 3.0, (28, 2))  # phone GPS
    up = sim.R.T @ [0, 0, 1.0]
    wild = p_enu.copy()
    wild[[3, 17], :2] += [[60.0, 0.0], [0.0, -45.0]]  # two wild fixes
    res = register_to_enu(p_model, wild, up, GeoRegistrationConfig())
    assert res.ok, res.reason
    # The last third of the street folded back on itself: its images are placed 30-100 m
    # from where their GPS says they are, while the first two thirds still agree.
    bent = p_model.copy()
    bent[19:, 0] = bent[18, 0] - 1.5 * (bent[19:, 0] - bent[18, 0])
    res = register_to_enu(bent, p_enu, up, GeoRegistrationConfig())
    assert not res.ok and "bent or in pieces" in res.reason


def test_work_in_threads_keeps_the_input_order():
    import time

    from planetcal.tasks.sfm.reconstruct import _in_threads

    def slow_square(x: int) -> int:
        time.sleep(0.02 * (5 - x))  # the first items finish last
        return x * x

    assert _in_threads(slow_square, list(range(6)), 3) == [0, 1, 4, 9, 16, 25]
    assert _in_threads(slow_square, [3], 4) == [9]
    assert _in_threads(slow_square, [], 2) == []


def test_blended_scale_factor_weighs_the_cues_by_inverse_variance():
    """Equal sigmas meet halfway; a height cue four times as sure (half the sigma) takes
    four fifths of the way."""
    assert blended_scale_factor(2.0, 2.5, 0.01, 0.01) == pytest.approx(1.125)
    assert blended_scale_factor(2.0, 2.5, 0.02, 0.01) == pytest.approx(1.0 + 0.8 * 0.25)
    assert blended_scale_factor(2.5, 2.5, 0.05, 0.01) == pytest.approx(1.0)


def test_a_line_beside_the_track_does_not_outweigh_the_road():
    # Road points at 2.579 m, 3-8 m from the track, and the points of one line 3.7-3.8 m
    # from it, 6 cm higher (a painted line or kerb seen along the run, its matches slid
    # along it in its epipolar plane; the levels are tiny-0's with the tilted ring). The
    # GPS scale (1.5 %) prefers the line; the line's points share one weight, so the
    # road's peak is the stronger and stands.
    rng = np.random.default_rng(3)
    centres = np.array([[0.0, 0.0, 0.0], [8.0, 0.0, 0.0], [16.0, 0.0, 0.0]])
    n_road, n_line = 15, 20
    road = np.c_[
        rng.uniform(0, 16, n_road),
        rng.choice([-1, 1], n_road) * rng.uniform(3, 8, n_road),
        -2.579 + rng.normal(0, 0.006, n_road),
    ]
    line = np.c_[rng.uniform(0, 16, n_line), rng.uniform(3.7, 3.8, n_line), np.full(n_line, -2.519)]
    line[:, 2] += rng.normal(0, 0.004, n_line)
    pts = np.concatenate([road, line])
    segs = [(0, 1), (1, 2)]
    cfg = GroundPlaneConfig()
    levels = road_levels_under_track(pts, centres, segs, cfg)
    assert [round(lv.height, 2) for lv in levels] == [2.58, 2.52]
    pick = road_level(levels, 2.5, 0.0148, cfg.road_yield_ratio)
    assert pick is not None and pick.height == pytest.approx(2.579, abs=0.005)
    # Counted point by point, the line is much the stronger peak and the GPS scale takes it.
    import dataclasses

    each = dataclasses.replace(cfg, road_line_tol_m=0.0)
    pick_each = road_level(road_levels_under_track(pts, centres, segs, each), 2.5, 0.0148)
    assert pick_each is not None and pick_each.height == pytest.approx(2.519, abs=0.005)


def test_a_level_under_the_road_of_near_equal_strength_is_not_noise():
    from planetcal.tasks.sfm.ground_plane import TrackRoad

    # Two levels 6 cm apart, both within 3 sigma of a GPS scale good to 1.5 %: the upper is
    # closer to it and a little stronger (1.18x). Too little to call the deeper one noise.
    deep = TrackRoad(2.579, 0.02, 15, 120, 0.01, strength=0.85)
    upper = TrackRoad(2.519, 0.02, 12, 120, 0.01, strength=1.0)
    assert road_level([deep, upper], 2.5, 0.0148) is deep
    assert road_level([deep, upper], 2.5, 0.0148, yield_ratio=1.0) is upper


def test_ply_points_round_trip(tmp_path):
    from planetcal.tasks.sfm.site_model import read_ply_xyz, write_ply

    xyz = np.random.default_rng(0).normal(size=(7, 3)) * 100
    write_ply(tmp_path / "p.ply", xyz, np.zeros((7, 3), np.uint8))
    np.testing.assert_array_equal(read_ply_xyz(tmp_path / "p.ply"), xyz)
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert read_ply_xyz(tmp_path / "empty.ply").shape == (0, 3)


def test_mapping_and_verification_options_come_from_the_config():
    from planetcal.tasks.sfm.config import ReconstructionConfig
    from planetcal.tasks.sfm.mapping import mapping_options, verification_options

    cfg = ReconstructionConfig(
        ba_local_max_refinements=3,
        ba_global_max_refinements=4,
        ba_global_growth_ratio=1.5,
        verification_min_trials=60,
        verification_max_trials=700,
        mapping_threads=1,
        seed=9,
    )
    rigs = mapping_options(cfg, has_photos=False)
    assert (rigs.ba_local_max_refinements, rigs.ba_global_max_refinements) == (3, 4)
    assert rigs.ba_global_frames_ratio == rigs.ba_global_points_ratio == 1.5
    assert rigs.num_threads == 1 and rigs.random_seed == 9
    assert not rigs.ba_refine_focal_length and not rigs.ba_refine_sensor_from_rig
    # COLMAP's initial-pair rules for rigs; the laxer ones only where photos are mapped.
    default = pycolmap.IncrementalPipelineOptions().mapper
    assert rigs.mapper.init_min_tri_angle == default.init_min_tri_angle
    photos = mapping_options(cfg, has_photos=True)
    assert photos.mapper.init_min_tri_angle < default.init_min_tri_angle
    assert photos.mapper.abs_pose_min_num_inliers < default.abs_pose_min_num_inliers
    tv = verification_options(cfg)
    assert (tv.ransac.min_num_trials, tv.ransac.max_num_trials) == (60, 700)
    assert tv.ransac.random_seed == 9 and tv.min_num_inliers == cfg.min_matches
