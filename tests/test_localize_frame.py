"""Localizing rendered frames in a site model with exact geometry, and the quality gates.

The site here is a street of textured planes (facades, a far wall, an asphalt road with
lane markings) rendered by ray casting; its model holds the real SIFT features of 24
pinhole views and, for every keypoint, the exact 3D point its ray hits. That isolates
localization from reconstruction error: what the tests measure is this module's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cache

import cv2
import numpy as np
import pycolmap
import pytest

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.gates import GateConfig, apply_gates
from planetcal.tasks.localization.localize import localize_frame
from planetcal.tasks.sfm.features import get_extractor
from planetcal.tasks.sfm.features.base import FeatureConfig, Features
from planetcal.tasks.sfm.retrieval import RetrievalConfig, RetrievalIndex

FCFG = FeatureConfig(name="sift", max_keypoints=4000, resize_max=1600)
ORIGIN = EnuFrame(40.4433, -79.9436, 260.0)
SKY = np.array([170, 200, 235], np.float32)


@dataclass
class Plane:
    origin: np.ndarray  # (3,) ENU m
    a: np.ndarray  # (3,) unit, texture column direction
    b: np.ndarray  # (3,) unit, texture row direction
    size: tuple[float, float]  # metres along a, b
    texel_m: float
    texture: np.ndarray = field(repr=False)  # (H, W, 3) uint8


def _blobs(rng, h, w, n, rmin, rmax):
    img = np.zeros((h, w), np.float32)
    for _ in range(n):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        r = int(rng.integers(rmin, rmax))
        if rng.random() < 0.5:
            cv2.circle(img, c, r, float(rng.uniform(-1, 1)), -1)
        else:
            cv2.rectangle(
                img,
                c,
                (c[0] + r, c[1] + int(r * rng.uniform(0.5, 2))),
                float(rng.uniform(-1, 1)),
                -1,
            )
    return img


def facade_texture(rng, h, w):
    low = cv2.resize(
        rng.normal(0, 1, (max(2, h // 64), max(2, w // 64))).astype(np.float32), (w, h)
    )
    g = 0.5 * low + _blobs(rng, h, w, (h * w) // 900, 4, 40)
    g = cv2.GaussianBlur(g, (0, 0), 1.2)
    g = (g - g.min()) / (np.ptp(g) + 1e-9)
    tint = rng.uniform(0.6, 1.0, 3)
    return np.clip(40 + 200 * g[..., None] * tint, 0, 255).astype(np.uint8)


def road_texture(rng, h, w, texel_m):
    # Asphalt: fine grain that aliases differently in every view (nothing to match) plus
    # dashed lane lines (repetitive): a frame of road alone has little to localize on.
    g = 95 + rng.normal(0, 6, (h, w)).astype(np.float32)
    img = np.repeat(g[..., None], 3, axis=2)
    for x_m in (-5.0, 0.0, 5.0):
        col = int((x_m + 15.0) / texel_m)
        for y0 in np.arange(0, h * texel_m, 6.0):
            r0, r1 = int(y0 / texel_m), int((y0 + 3.0) / texel_m)
            img[r0:r1, col - 4 : col + 4] = 235
    return np.clip(img, 0, 255).astype(np.uint8)


@cache
def street(seed: int) -> tuple[Plane, ...]:
    rng = np.random.default_rng(seed)
    ex, ey, ez = np.eye(3)
    planes = [
        Plane(np.array([-15.0, -10.0, 0.0]), ex, ey, (30.0, 75.0), 0.02, np.zeros(0)),
        Plane(np.array([-10.0, -10.0, 12.0]), ey, -ez, (75.0, 12.0), 0.02, np.zeros(0)),
        Plane(np.array([10.0, 65.0, 12.0]), -ey, -ez, (75.0, 12.0), 0.02, np.zeros(0)),
        Plane(np.array([-15.0, 65.0, 16.0]), ex, -ez, (30.0, 16.0), 0.02, np.zeros(0)),
        Plane(np.array([10.0, -10.0, 16.0]), -ex, -ez, (20.0, 16.0), 0.02, np.zeros(0)),
    ]
    out = []
    for i, p in enumerate(planes):
        h, w = int(p.size[1] / p.texel_m), int(p.size[0] / p.texel_m)
        tex = road_texture(rng, h, w, p.texel_m) if i == 0 else facade_texture(rng, h, w)
        out.append(Plane(p.origin, p.a, p.b, p.size, p.texel_m, tex))
    return tuple(out)


def cast(planes, centre, dirs):
    """Nearest hit of rays (N, 3) from ``centre``: points (N, 3), plane index (-1 none), uv."""
    n = len(dirs)
    best = np.full(n, np.inf)
    idx = np.full(n, -1)
    uv = np.zeros((n, 2), np.float32)
    for k, p in enumerate(planes):
        nrm = np.cross(p.a, p.b)
        den = dirs @ nrm
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((p.origin - centre) @ nrm) / den
        hit = centre + lam[:, None] * dirs
        u = (hit - p.origin) @ p.a
        v = (hit - p.origin) @ p.b
        ok = (
            np.isfinite(lam)
            & (lam > 0.05)
            & (u >= 0)
            & (u < p.size[0])
            & (v >= 0)
            & (v < p.size[1])
        )
        ok &= lam < best
        best[ok] = lam[ok]
        idx[ok] = k
        uv[ok] = np.c_[u[ok], v[ok]] / p.texel_m
    pts = centre + np.where(np.isfinite(best), best, 0.0)[:, None] * dirs
    return pts, idx, uv


def _sample(texture, uv):
    """Bilinear samples (N, 3) of a texture at texel coordinates uv (N, 2)."""
    n = len(uv)
    rows = -(-n // 1024)
    pad = np.zeros((rows * 1024, 2), np.float32)
    pad[:n] = uv
    mx = pad[:, 0].reshape(rows, 1024) - 0.5
    my = pad[:, 1].reshape(rows, 1024) - 0.5
    out = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out.reshape(-1, 3)[:n]


def render(planes, cam: CameraIntrinsics, R_cam_from_enu, centre):
    """(H, W, 3) uint8 RGB image of the street through ``cam`` (distortion included)."""
    jj, ii = np.mgrid[0 : cam.height, 0 : cam.width]
    px = np.c_[ii.ravel() + 0.5, jj.ravel() + 0.5]
    rays = cam.ray_from_pixel(px) @ R_cam_from_enu  # ENU directions
    good = np.isfinite(rays).all(axis=1)
    rays[~good] = [0, 0, 1.0]
    _, idx, uv = cast(planes, centre, rays)
    idx[~good] = -1
    img = np.broadcast_to(SKY, (len(px), 3)).copy()
    for k, p in enumerate(planes):
        m = idx == k
        if m.any():
            img[m] = _sample(p.texture, uv[m])
    return img.reshape(cam.height, cam.width, 3).astype(np.uint8)


class PlanarSite:
    """A site model of the street: views with features and exact 3D points (ENU)."""

    status = "ok"
    reason = ""

    def __init__(self, seed: int = 0) -> None:
        self.planes = street(seed)
        self.frame = ORIGIN
        self.plane = (np.array([0.0, 0.0, 1.0]), 0.0)
        self.feature_config = FCFG
        self.reconstruction = pycolmap.Reconstruction()
        self._features: dict[str, Features] = {}
        ext = get_extractor(FCFG)
        vcam = CameraIntrinsics.from_fov(640, 480, 90.0)
        cam = pycolmap.Camera(model="PINHOLE", width=640, height=480,
                              params=[vcam.fx, vcam.fy, vcam.cx, vcam.cy], camera_id=1)  # fmt: skip
        self.reconstruction.add_camera_with_trivial_rig(cam)
        image_id = 1
        for y in (0.0, 15.0, 30.0):
            for yaw in range(0, 360, 45):
                centre = np.array([2.0 if y % 30 else -2.0, y, 2.5])
                R = world_from_cam_rotation(float(yaw), 5.0, 0.0).T
                img = render(self.planes, vcam, R, centre)
                f = ext.extract(img)
                name = f"v{y:02.0f}_{yaw:03d}.jpg"
                rays = vcam.ray_from_pixel(f.keypoints) @ R
                pts, idx, _ = cast(self.planes, centre, rays)
                image = pycolmap.Image(name=name, keypoints=f.keypoints.astype(np.float64),
                                       camera_id=1, image_id=image_id)  # fmt: skip
                self.reconstruction.add_image_with_trivial_frame(
                    image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ centre)
                )
                for k in np.flatnonzero(idx >= 0):
                    track = pycolmap.Track()
                    track.add_element(image_id, int(k))
                    pid = self.reconstruction.add_point3D(pts[k], track)
                    self.reconstruction.image(image_id).set_point3D_for_point2D(int(k), pid)
                self._features[name] = f
                image_id += 1
        names = list(self._features)
        self.index = RetrievalIndex.build(
            names, [self._features[n].descriptors for n in names], RetrievalConfig(vocab_size=32)
        )

    def features(self, image_name: str) -> Features:
        return self._features[image_name]

    def retrieve(
        self, features: Features, k: int, exclude: frozenset[str] = frozenset()
    ) -> list[str]:
        return [v for v in self.index.query(features.descriptors, k + len(exclude))
                if v not in exclude][:k]  # fmt: skip


TRAFFIC_CAM = CameraIntrinsics(960, 540, 640.0, 642.0, 492.0, 264.0, -0.22, 0.06, 0.0008, -0.0006)
CAM_CENTRE = np.array([1.5, -4.0, 7.0])
R_TRUE = world_from_cam_rotation(8.0, 14.0, 1.0).T


@pytest.fixture(scope="module")
def site() -> PlanarSite:
    return PlanarSite(0)


@pytest.fixture(scope="module")
def frame_image() -> np.ndarray:
    return render(street(0), TRAFFIC_CAM, R_TRUE, CAM_CENTRE)


def test_localizes_rendered_frame(site, frame_image):
    res = localize_frame(frame_image, site, LocalizationConfig(), prior_latlon=None)
    assert res.ok, res.reason
    cam = res.intrinsics
    assert cam is not None
    for k in ("fx", "fy"):
        assert abs(getattr(cam, k) - getattr(TRAFFIC_CAM, k)) / getattr(TRAFFIC_CAM, k) < 0.01
    assert abs(cam.cx - TRAFFIC_CAM.cx) < 0.01 * TRAFFIC_CAM.cx
    assert abs(cam.cy - TRAFFIC_CAM.cy) < 0.01 * TRAFFIC_CAM.cy
    assert abs(cam.k1 - TRAFFIC_CAM.k1) < 0.02
    assert np.linalg.norm(res.center_in_enu - CAM_CENTRE) < 0.1
    assert res.matched_views >= 2 and res.num_inliers >= 100
    status, reasons = apply_gates(res, site, GateConfig())
    assert status == "accepted", reasons
    lat, lon, _ = ORIGIN.wgs84_from_enu(CAM_CENTRE)[0]
    res.prior_latlon = (lat, lon)
    assert apply_gates(res, site)[0] == "accepted"
    # The same result, with a catalog location 200 m away, is outside the search radius.
    far = ORIGIN.wgs84_from_enu([200.0, 0.0, 0.0])[0]
    res.prior_latlon = (far[0], far[1])
    status, reasons = apply_gates(res, site)
    assert status == "rejected" and any(r.startswith("position:") for r in reasons)


def _gate(site, image):
    res = localize_frame(image, site, LocalizationConfig())
    return res, apply_gates(res, site, GateConfig())


def test_gates_reject_sky_only_frame(site):
    sky = render(street(0), TRAFFIC_CAM, world_from_cam_rotation(8.0, -80.0, 0.0).T, CAM_CENTRE)
    res, (status, reasons) = _gate(site, sky)
    assert status == "rejected"
    assert "keypoints: 0 < 100" in reasons, reasons
    assert not res.ok and res.intrinsics is None


def test_gates_reject_road_only_frame(site):
    road = render(street(0), TRAFFIC_CAM, world_from_cam_rotation(8.0, 89.0, 0.0).T,
                  np.array([0.0, 20.0, 6.0]))  # fmt: skip
    res, (status, reasons) = _gate(site, road)
    assert status == "rejected", res.summary()
    # Asphalt and repeated lane marks: too little matches the model.
    assert any(r.startswith("inliers: ") for r in reasons), reasons
    assert any(r.startswith("matched_views: ") for r in reasons), reasons


def test_gates_reject_heavily_blurred_frame(site, frame_image):
    blurred = cv2.GaussianBlur(frame_image, (0, 0), 12.0)
    res, (status, reasons) = _gate(site, blurred)
    assert status == "rejected"
    assert any(r.startswith("keypoints: ") for r in reasons), reasons
    assert any(r.startswith("inliers: ") for r in reasons), reasons


def test_gates_reject_frame_of_another_site(site):
    other = render(street(7), TRAFFIC_CAM, R_TRUE, CAM_CENTRE)
    res, (status, reasons) = _gate(site, other)
    assert status == "rejected"
    # Plenty of keypoints, but they do not belong to this site.
    assert res.num_keypoints > 500 and not any(r.startswith("keypoints") for r in reasons)
    assert any(r.startswith("inliers: ") for r in reasons), reasons


# --- the camera's record, and bad input -------------------------------------------


def test_calibrate_in_site_writes_an_accepted_record(site, frame_image, tmp_path):
    from planetcal.tasks.pipeline.calibrate import calibrate_in_site, write_record

    path = tmp_path / "cam.jpg"
    cv2.imwrite(str(path), frame_image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    lat, lon, _ = ORIGIN.wgs84_from_enu(CAM_CENTRE)[0]
    rec = calibrate_in_site("cam0", path, site, "run1", lat=lat, lon=lon, expected_size=(960, 540))
    assert rec.status == "accepted", rec.reason
    assert abs(rec.fx - TRAFFIC_CAM.fx) / TRAFFIC_CAM.fx < 0.01
    assert rec.camera_height_m == pytest.approx(7.0, abs=0.1)
    assert rec.heading_deg == pytest.approx(8.0, abs=0.2) and rec.tilt_deg == pytest.approx(
        14.0, abs=0.2
    )
    assert rec.frame_sha256 and rec.config_hash and rec.ground_homography
    assert write_record(rec, tmp_path / "out").name == "cam0.json"


def _no_calibration(rec):
    assert rec.status == "failed" and rec.reason
    assert all(
        getattr(rec, k) is None
        for k in ("fx", "fy", "cx", "k1", "qw", "tx", "lat", "ground_homography")
    )


def test_bad_input_fails_with_a_reason(site, frame_image, tmp_path):
    from planetcal.tasks.pipeline.calibrate import calibrate_in_site

    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"not a jpeg at all")
    rec = calibrate_in_site("c1", junk, site, "run1")
    _no_calibration(rec)
    assert "cannot read frame" in rec.reason and str(junk) in rec.reason

    rec = calibrate_in_site("c2", tmp_path / "missing.jpg", site, "run1")
    _no_calibration(rec)

    good = tmp_path / "cam.png"
    cv2.imwrite(str(good), frame_image[..., ::-1])
    rec = calibrate_in_site("c3", good, site, "run1", expected_size=(1920, 1080))
    _no_calibration(rec)
    assert "960x540" in rec.reason and "1920x1080" in rec.reason


class _RejectedSite(PlanarSite):
    status = "rejected"
    reason = "only 2 panoramas registered"

    def __init__(self) -> None:  # a site whose reconstruction failed: nothing to load
        self.reconstruction = pycolmap.Reconstruction()
        self.frame = ORIGIN
        self.plane = None


def test_no_site_model_or_too_few_points(frame_image, tmp_path):
    from planetcal.tasks.pipeline.calibrate import calibrate_in_site

    good = tmp_path / "cam.png"
    cv2.imwrite(str(good), frame_image[..., ::-1])
    site = _RejectedSite()
    rec = calibrate_in_site("c4", good, site, "run1")
    _no_calibration(rec)
    assert "site model not usable" in rec.reason and "2 panoramas" in rec.reason
    site.status = "ok"
    rec = calibrate_in_site("c5", good, site, "run1")
    _no_calibration(rec)
    assert "only 0 3D points" in rec.reason


def test_guided_matching_keeps_the_camera(site, frame_image):
    res = localize_frame(frame_image, site, LocalizationConfig(guided_radii_px=(40.0, 15.0)))
    plain = localize_frame(frame_image, site, LocalizationConfig(guided_radii_px=()))
    assert res.ok and plain.ok
    assert res.num_inliers > plain.num_inliers  # more of the model's points found
    assert abs(res.intrinsics.fx - TRAFFIC_CAM.fx) / TRAFFIC_CAM.fx < 0.005
    assert np.linalg.norm(res.center_in_enu - CAM_CENTRE) < 0.1


def test_focal_jackknife_over_views_sees_one_view_with_wrong_points(site, frame_image):
    """The leave-one-view-out focal sigma: small for a consistent site, large when one
    view's 3D points are off (which the covariance, taking the points as exact, misses);
    the reported focal sigma is the larger of the two."""
    from planetcal.tasks.localization.correspondences import Correspondences
    from planetcal.tasks.localization.projection import params_from_camera, project_params
    from planetcal.tasks.localization.solve import solve_camera
    from planetcal.tasks.localization.uncertainty import view_jackknife_focal_sigma

    res = localize_frame(frame_image, site, LocalizationConfig())
    assert res.ok and np.isfinite(res.focal_sigma_jackknife_px)
    assert res.focal_sigma_jackknife_px < 0.01 * res.intrinsics.fx
    assert res.focal_sigma_px >= res.focal_sigma_jackknife_px

    # Exact correspondences on the street, split over four views; then view "d" gets its
    # points spread 1 % wider across the camera's axis (a part of the model that is off,
    # yet whose points stay inliers and pull the focal; at 4 % they become outliers).
    rng = np.random.default_rng(3)
    t_true = -R_TRUE @ CAM_CENTRE
    xyz = np.c_[rng.uniform(-8, 8, 400), rng.uniform(5, 40, 400), rng.uniform(0, 6, 400)]
    uv = project_params(params_from_camera(TRAFFIC_CAM, R_TRUE, t_true), xyz)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 960) & (uv[:, 1] > 0) & (uv[:, 1] < 540)
    uv, xyz = uv[inside] + rng.normal(0, 0.3, (int(inside.sum()), 2)), xyz[inside]
    views = [["abcd"[i % 4]] for i in range(len(uv))]
    cfg = LocalizationConfig()

    def jackknife(points: np.ndarray) -> tuple[float, float]:
        sol = solve_camera(uv, points, 960, 540, cfg)
        corr = Correspondences(uv, points, np.arange(len(uv)), views)
        return view_jackknife_focal_sigma(sol, corr, cfg, 8), sol.intrinsics.fx

    clean, _ = jackknife(xyz)
    bent = xyz.copy()
    d = np.array([v == ["d"] for v in views])
    in_cam = (bent[d] - CAM_CENTRE) @ R_TRUE.T
    bent[d] = CAM_CENTRE + (in_cam * [1.01, 1.01, 1.0]) @ R_TRUE
    off, fx = jackknife(bent)
    assert clean < 0.002 * fx, clean
    assert off > 3 * clean, (off, clean)  # measured: 1.7 px against 0.3
    # Fewer than three views: no jackknife.
    two = Correspondences(
        uv, xyz, np.arange(len(uv)), [["a" if i % 2 else "b"] for i in range(len(uv))]
    )
    assert np.isnan(view_jackknife_focal_sigma(solve_camera(uv, xyz, 960, 540, cfg), two, cfg, 8))


def test_fallbacks_match_each_frame_part_to_each_view_once(site, frame_image, monkeypatch):
    """Every attempt runs (a camera is never good enough here): retrieval's views, then
    every view, then every view with the tilts. The untilted part meets each view once."""
    import dataclasses

    from planetcal.tasks.localization.frame import frame_feature_config
    from planetcal.tasks.sfm.features import get_matcher

    cfg = dataclasses.replace(LocalizationConfig(), retry_below_inliers=10**9)
    matcher = get_matcher(frame_feature_config(site.feature_config, cfg))
    calls: list[tuple[int, int]] = []
    original = type(matcher).match

    def counting(self, f0, f1):
        calls.append((id(f0), id(f1)))
        return original(self, f0, f1)

    monkeypatch.setattr(type(matcher), "match", counting)
    monkeypatch.setattr(site, "view_names", sorted(site._features), raising=False)
    res = localize_frame(frame_image, site, cfg)
    assert res.attempts == ["retrieval", "all views", "all views + tilts"]
    n_views = len(site.view_names)
    assert len(calls) == 3 * n_views  # three parts (tilts 1, 2, 3) against every view
    assert len(set(calls)) == len(calls)


def test_no_fallback_when_the_retrieved_views_give_no_camera(site, frame_image, monkeypatch):
    """A retrieval that returns no view gives no camera: the fallbacks are skipped by
    default (the frame is rejected with the first attempt's reason), and run with
    ``fallback_without_camera``, which finds the camera among every view here."""
    monkeypatch.setattr(site, "view_names", sorted(site._features), raising=False)
    monkeypatch.setattr(site, "retrieve", lambda features, k, exclude=frozenset(): [])
    cfg = LocalizationConfig(fallback_tilts=())
    res = localize_frame(frame_image, site, cfg)
    assert not res.ok and res.base_inliers < 0
    assert res.attempts == ["retrieval"]
    assert "only 0 2D-3D correspondences" in res.reason
    rescued = localize_frame(
        frame_image, site, dataclasses.replace(cfg, fallback_without_camera=True)
    )
    assert rescued.attempts == ["retrieval", "all views"]
    assert rescued.ok, rescued.reason
    assert abs(rescued.intrinsics.fx - TRAFFIC_CAM.fx) / TRAFFIC_CAM.fx < 0.01


def test_joint_refinement_holds_points_of_one_view_and_not_the_jackknife(site, frame_image):
    """The joint refinement (on by default) runs last; every point of this site is seen by
    one view, so none is freed and the camera stays the one-image adjustment's. The view
    jackknife refits from that camera either way. (The frame's vertical lines are left
    out here: they join the joint refinement and move the camera by themselves.)"""
    on = localize_frame(frame_image, site, LocalizationConfig(vertical_line_weight=0.0))
    off = localize_frame(
        frame_image, site, LocalizationConfig(joint_refinement=False, vertical_line_weight=0.0)
    )
    assert on.ok and off.ok
    assert "joint" in on.timings_s and "joint" not in off.timings_s
    assert on.focal_sigma_jackknife_px == pytest.approx(off.focal_sigma_jackknife_px)
    assert on.intrinsics.fx == pytest.approx(off.intrinsics.fx, rel=1e-4)
    assert on.intrinsics.cx == pytest.approx(off.intrinsics.cx, abs=0.5)  # solvers differ
    assert np.linalg.norm(on.center_in_enu - off.center_in_enu) < 1e-3


def test_guided_matching_over_every_view_finds_more_of_the_frame(site, frame_image, monkeypatch):
    """Guided over every view of the site, not only the matched ones, the camera keeps
    points the retrieved views do not see."""
    monkeypatch.setattr(site, "view_names", sorted(site._features), raising=False)
    few = LocalizationConfig(top_k=3, guided_all_views=False, fallback_tilts=())
    matched = localize_frame(frame_image, site, few)
    every = localize_frame(
        frame_image, site, LocalizationConfig(top_k=3, guided_all_views=True, fallback_tilts=())
    )
    assert matched.ok and every.ok
    assert every.num_inliers > matched.num_inliers
    assert len(every.view_inliers) > len(matched.view_inliers)
    assert abs(every.intrinsics.fx - TRAFFIC_CAM.fx) / TRAFFIC_CAM.fx < 0.01
    assert np.linalg.norm(every.center_in_enu - CAM_CENTRE) < 0.1


def test_fallback_tilts_are_for_sift_unless_asked():
    """The learned matchers skip the tilts (they rescued no camera, at 2x every view's
    matching); SIFT keeps them, and a config can ask for them with learned features too."""
    import dataclasses

    from planetcal.tasks.localization.fallback import fallback_tilts_for

    cfg = LocalizationConfig()
    assert fallback_tilts_for(cfg, "sift") == (1.0, 2.0, 3.0)
    assert fallback_tilts_for(cfg, "xfeat") == ()
    assert fallback_tilts_for(cfg, "aliked") == ()
    asked = dataclasses.replace(cfg, fallback_tilts_learned=True)
    assert fallback_tilts_for(asked, "aliked") == (1.0, 2.0, 3.0)
    same = dataclasses.replace(cfg, frame_tilts=(1.0, 2.0, 3.0))
    assert fallback_tilts_for(same, "sift") == ()


def test_seeds_are_compared_after_the_guided_rounds(site, frame_image, monkeypatch):
    """The seed whose camera leads at the solve is not kept when another seed's camera
    ends the guided rounds with more inliers; seeds with one inlier set are guided once."""
    import dataclasses

    import planetcal.tasks.localization.localize as loc
    from planetcal.tasks.localization.guided import guided_round as real_round

    real_seeds = loc._seed_solutions
    calls: list[float] = []

    def seeds(corr, w, h, cfg, plausible):
        (sol, sub), *_ = real_seeds(corr, w, h, cfg, plausible)
        wrong = dataclasses.replace(
            sol, intrinsics=dataclasses.replace(sol.intrinsics, fx=sol.intrinsics.fx * 1.05)
        )
        fewer = dataclasses.replace(
            sol, inliers=sol.inliers & (np.arange(len(sol.inliers)) % 2 == 0)
        )
        return [(wrong, sub), (fewer, sub)]

    def guided_round(feats, site_, views, sol, corr, radius, cfg, plausible):
        calls.append(sol.intrinsics.fx)
        if sol.intrinsics.fx > TRAFFIC_CAM.fx * 1.03:
            return sol, corr, False  # the wrong camera grows nothing
        return real_round(feats, site_, views, sol, corr, radius, cfg, plausible)

    monkeypatch.setattr(loc, "_seed_solutions", seeds)
    monkeypatch.setattr(loc, "guided_round", guided_round)
    cfg = LocalizationConfig(guided_all_views=False, joint_refinement=False, fallback_tilts=())
    res = localize_frame(frame_image, site, cfg)
    assert res.ok
    assert abs(res.intrinsics.fx - TRAFFIC_CAM.fx) / TRAFFIC_CAM.fx < 0.01
    assert len(calls) >= 2  # both candidates went through the guided rounds
    monkeypatch.undo()
    # On this site every seed finds one inlier set: one candidate.
    corr_seen: list[int] = []

    def count(corr, w, h, cfg, plausible):
        out = real_seeds(corr, w, h, cfg, plausible)
        corr_seen.append(len(out))
        return out

    monkeypatch.setattr(loc, "_seed_solutions", count)
    assert localize_frame(frame_image, site, LocalizationConfig(fallback_tilts=())).ok
    assert corr_seen and corr_seen[0] == 1


def test_prescreen_ranks_views_by_mutual_neighbours_of_their_points():
    """The views whose observed points share the most descriptors with the frame come
    first; a view with none is left out."""
    from types import SimpleNamespace

    import planetcal.tasks.localization.fallback as fallback

    rng = np.random.default_rng(3)
    desc = rng.normal(size=(300, 64)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    frame = Features(np.zeros((300, 2), np.float32), desc, np.zeros(300, np.float32), (1, 1))
    other = rng.normal(size=(200, 64)).astype(np.float32)
    other /= np.linalg.norm(other, axis=1, keepdims=True)
    observed = {"none": other[:100], "few": np.r_[desc[:10], other[100:190]],
                "many": np.r_[desc[50:130], other[:20]]}  # fmt: skip
    site = SimpleNamespace(
        observed_points=lambda name: (np.arange(len(observed[name])), observed[name])
    )
    assert fallback.prescreened_views(frame, site, ["none", "few", "many"], 2, 0.95) == [
        "many",
        "few",
    ]


def test_all_views_fallback_of_a_learned_matcher_matches_the_prescreened_views(
    site, frame_image, monkeypatch
):
    """With prescreened features, the all-views attempt matches the retrieved views and
    ``fallback_prescreen_views`` more, not every view; other features match every view."""
    import dataclasses

    from planetcal.tasks.localization.fallback import prescreens
    from planetcal.tasks.localization.frame import frame_feature_config
    from planetcal.tasks.sfm.features import get_matcher

    default = LocalizationConfig()
    assert not prescreens(FCFG, default)
    assert not prescreens(FeatureConfig(name="xfeat"), default)
    with pytest.raises(ValueError, match="fallback_prescreen_features.*alikd"):
        prescreens(FCFG, dataclasses.replace(default, fallback_prescreen_features=("alikd",)))

    cfg = dataclasses.replace(default, retry_below_inliers=10**9, fallback_tilts=(),
                              fallback_prescreen_views=5,
                              fallback_prescreen_features=("sift",))  # fmt: skip
    matcher = get_matcher(frame_feature_config(site.feature_config, cfg))
    calls: list[int] = []
    original = matcher.match

    def counting(f0, f1):
        calls.append(id(f1))
        return original(f0, f1)

    monkeypatch.setattr(matcher, "match", counting)
    monkeypatch.setattr(site, "view_names", sorted(site._features), raising=False)
    res = localize_frame(frame_image, site, cfg)
    assert res.attempts == ["retrieval", "all views"]
    assert len(site.view_names) > cfg.top_k + 5
    assert len(calls) == cfg.top_k + 5
    assert res.ok
    calls.clear()  # not prescreened: every view
    localize_frame(frame_image, site, dataclasses.replace(cfg, fallback_prescreen_features=()))
    assert len(calls) == len(site.view_names)


def test_frame_features_keep_the_frames_pixels_up_to_1080p() -> None:
    """Every feature's frame is extracted at its own size up to 1920 px, with 4,096
    keypoints (or its own budget, ``frame_max_keypoints_by_feature``); features left out
    of ``frame_resize_features`` at the views' size."""
    from planetcal.tasks.localization.frame import frame_feature_config
    from planetcal.tasks.sfm.features.learned import network_size

    cfg = LocalizationConfig()
    for name, budget in (("sift", 4096), ("xfeat", 4096), ("aliked", 4096)):
        site_cfg = FeatureConfig(name=name, max_keypoints=1024, resize_max=1024)  # type: ignore[arg-type]
        fcfg = frame_feature_config(site_cfg, cfg)
        assert (fcfg.name, fcfg.max_keypoints, fcfg.resize_max) == (name, budget, 1920)
    assert network_size(1920, 1080, 1920) == (1920, 1088)
    assert network_size(3840, 2160, 1920) == (1920, 1088)
    assert network_size(1280, 720, 1920) == (1280, 704)

    aliked = FeatureConfig(name="aliked", max_keypoints=1024, resize_max=1024)
    views_size = dataclasses.replace(cfg, frame_resize_features=("sift", "xfeat"))
    assert frame_feature_config(aliked, views_size).resize_max == 1024
    own_budget = dataclasses.replace(cfg, frame_max_keypoints_by_feature=(("aliked", 2048),))
    assert frame_feature_config(aliked, own_budget).max_keypoints == 2048
    assert frame_feature_config(FeatureConfig(name="sift"), own_budget).max_keypoints == 4096
    sift = FeatureConfig(name="sift", resize_max=1024)
    off = dataclasses.replace(cfg, frame_resize_max=None)
    assert frame_feature_config(sift, off).resize_max == 1024
    with pytest.raises(ValueError, match="frame_resize_features.*choose from"):
        frame_feature_config(sift, dataclasses.replace(cfg, frame_resize_features=("orb",)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="frame_max_keypoints_by_feature.*choose from"):
        bad = dataclasses.replace(cfg, frame_max_keypoints_by_feature=(("orb", 10),))  # type: ignore[arg-type]
        frame_feature_config(sift, bad)


def test_frame_matcher_thresholds_come_from_the_config_per_feature() -> None:
    """``frame_matcher_confidence`` sets the frame's LightGlue / LighterGlue adaptive
    thresholds for the features it names; the others keep the site's (the model's own)."""
    from planetcal.tasks.localization.frame import frame_feature_config

    cfg = LocalizationConfig()  # ALIKED's (0.9, 0.95) by default
    aliked = frame_feature_config(FeatureConfig(name="aliked"), cfg)
    assert (aliked.depth_confidence, aliked.width_confidence) == (0.9, 0.95)
    xfeat = frame_feature_config(FeatureConfig(name="xfeat"), cfg)
    assert (xfeat.depth_confidence, xfeat.width_confidence) == (None, None)
    own = dataclasses.replace(cfg, frame_matcher_confidence=(("xfeat", 0.8, 0.9),))
    aliked = frame_feature_config(FeatureConfig(name="aliked"), own)
    assert (aliked.depth_confidence, aliked.width_confidence) == (None, None)
    xfeat = frame_feature_config(FeatureConfig(name="xfeat"), own)
    assert (xfeat.depth_confidence, xfeat.width_confidence) == (0.8, 0.9)
    with pytest.raises(ValueError, match="frame_matcher_confidence.*choose from"):
        bad = dataclasses.replace(cfg, frame_matcher_confidence=(("orb", 0.9, 0.9),))  # type: ignore[arg-type]
        frame_feature_config(FeatureConfig(name="sift"), bad)
