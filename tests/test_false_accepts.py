"""Issue 34, no false accepts: a camera from an unrefined attempt, one with a 146 deg
field of view and an untouched lens, and one facing the opposite way are rejected, and
the winner among attempts is chosen on more than its inlier count."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.fallback import attempt_evidence, convincing, is_good
from planetcal.tasks.localization.gates import apply_gates
from planetcal.tasks.localization.result import LocalizationResult, fill_result
from planetcal.tasks.localization.solve import solve_camera
from planetcal.tasks.localization.viewpoint import observer_centres, viewpoint_change_deg

ORIGIN = EnuFrame(40.44, -79.99, 250.0)
CAM = CameraIntrinsics(1920, 1080, 1067.0, 1069.0, 965.0, 536.0, -0.2, 0.05, 0.0008, -0.0005)


@dataclass
class PlaneSite:
    frame: EnuFrame = ORIGIN
    plane: tuple[np.ndarray, float] | None = (np.array([0.0, 0.0, 1.0]), 0.0)
    status: str = "ok"
    reason: str = ""


def scene(n_inliers: int, n_outliers: int, seed: int = 3):
    """A pole camera 8 m up over a street (road and facades, ENU metres): ``n_inliers``
    projected points with 0.5 px noise and ``n_outliers`` random pixels."""
    rng = np.random.default_rng(seed)
    n = 4000
    road = np.c_[rng.uniform(-12, 12, n), rng.uniform(6, 50, n), np.zeros(n)]
    side = np.c_[np.where(rng.random(n) < 0.5, -10.0, 10.0), rng.uniform(6, 50, n),
                 rng.uniform(0, 10, n)]  # fmt: skip
    xyz = np.r_[road, side]
    R = world_from_cam_rotation(0.0, 20.0, 0.0).T
    t = -R @ np.array([0.0, 0.0, 8.0])
    uv, valid = CAM.project(xyz @ R.T + t)
    inside = valid & (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    uv, xyz = uv[inside][:n_inliers], xyz[inside][:n_inliers]
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    bad_uv = rng.uniform([0, 0], [1920, 1080], (n_outliers, 2))
    bad_xyz = xyz[rng.integers(0, len(xyz), n_outliers)] + rng.normal(0, 3.0, (n_outliers, 3))
    return np.r_[uv, bad_uv], np.r_[xyz, bad_xyz]


def localized(n_inliers: int, n_outliers: int) -> LocalizationResult:
    cfg = LocalizationConfig(ransac_restarts=1)
    uv, xyz = scene(n_inliers, n_outliers)
    sol = solve_camera(uv, xyz, 1920, 1080, cfg)
    res = LocalizationResult(ok=True, num_keypoints=4000)
    fill_result(res, sol, [["v1", "v2", "v3", "v4"]] * len(uv), cfg)
    return res


def test_a_camera_from_an_unrefined_attempt_is_not_accepted():
    # The first attempt: 71 of 113 correspondences, below the 80 inliers the full
    # model needs, so the principal point stayed at the centre and p1 = p2 = 0.
    res = localized(71, 42)
    cam = res.intrinsics
    assert cam is not None and not res.refined
    assert (cam.cx, cam.cy, cam.p1, cam.p2) == (960.0, 540.0, 0.0, 0.0)
    status, reasons = apply_gates(res, PlaneSite())
    assert status == "rejected"
    assert [r for r in reasons if r.startswith("refinement: ")], reasons
    assert not is_good(res, False, 1.6)
    # With enough inliers the same camera is refined and passes.
    full = localized(400, 100)
    assert full.refined and full.intrinsics is not None and full.intrinsics.cx != 960.0
    assert apply_gates(full, PlaneSite()) == ("accepted", [])


def test_the_146_degree_camera_with_an_untouched_lens_is_rejected():
    # fx 292 px at 1,920 px wide (truth 1,067), principal point at the centre, p1 = p2 = 0,
    # 71 of 113 inliers from 4 views, 2.37 px RMS: it passed every gate before.
    wrong = CameraIntrinsics(1920, 1080, 292.0, 292.0, 960.0, 540.0)
    res = LocalizationResult(
        ok=True, width=1920, height=1080, intrinsics=wrong,
        R_cam_from_enu=world_from_cam_rotation(0.0, 20.0, 0.0).T,
        t_cam_from_enu=-world_from_cam_rotation(0.0, 20.0, 0.0).T @ np.array([0, 0, 8.0]),
        num_keypoints=3000, num_correspondences=113, num_inliers=71, inlier_ratio=71 / 113,
        reprojection_error_px=2.37, matched_views=4, focal_sigma_px=0.023 * 292,
        position_sigma_m=0.03, refined=False,
    )  # fmt: skip
    status, reasons = apply_gates(res, PlaneSite())
    assert status == "rejected"
    assert {r.split(":")[0] for r in reasons} == {"focal", "refinement"}, reasons
    assert [r for r in reasons if r.startswith("focal: horizontal FoV 146.")]


def test_the_winner_among_attempts_is_not_the_one_with_most_inliers_alone():
    cfg = LocalizationConfig()
    base = localized(400, 100)
    unrefined = dataclasses.replace(base, refined=False, base_inliers=71, base_matched_views=4)
    refined = dataclasses.replace(base, base_inliers=70, base_matched_views=4)
    ev_unrefined = attempt_evidence(unrefined, is_good(unrefined, False, 1.6), cfg)
    ev_refined = attempt_evidence(refined, is_good(refined, False, 1.6), cfg)
    assert ev_refined > ev_unrefined
    # A camera whose inliers the views saw from behind loses to fewer agreeing ones.
    flipped = dataclasses.replace(base, base_inliers=187, viewpoint_change_deg=170.0)
    facing = dataclasses.replace(base, base_inliers=150, viewpoint_change_deg=30.0)
    assert attempt_evidence(facing, True, cfg) > attempt_evidence(flipped, True, cfg)
    assert not convincing(flipped, True, cfg)
    # So does one whose leave-one-view-out focal spreads 9 % of the focal.
    assert base.intrinsics is not None
    shaky = dataclasses.replace(base, base_inliers=300,
                                focal_sigma_jackknife_px=0.09 * base.intrinsics.fx)  # fmt: skip
    steady = dataclasses.replace(base, base_inliers=200, focal_sigma_jackknife_px=2.0)
    assert attempt_evidence(steady, True, cfg) > attempt_evidence(shaky, True, cfg)


@dataclass
class _Element:
    image_id: int


@dataclass
class _Track:
    elements: list[_Element]


@dataclass
class _Point:
    track: _Track


@dataclass
class _Image:
    centre: np.ndarray
    has_pose: bool = True

    def projection_center(self) -> np.ndarray:
        return self.centre


@dataclass
class TrackTable:
    """The part of a pycolmap Reconstruction that observer_centres reads: tracks and the
    centres of the images in them."""

    images: dict[int, _Image] = field(default_factory=dict)
    tracks: dict[int, list[int]] = field(default_factory=dict)

    def exists_point3D(self, pid: int) -> bool:
        return pid in self.tracks

    def point3D(self, pid: int) -> _Point:
        return _Point(_Track([_Element(i) for i in self.tracks[pid]]))

    def image(self, iid: int) -> _Image:
        return self.images[iid]


def test_a_camera_facing_the_opposite_way_is_rejected_by_the_viewpoint_gate():
    # A street alike both ways: a facade's points at y = 0 seen by the site's views from
    # the south (y = -12, 2.5 m up); the right camera stands south too, 8 m up. The wrong
    # one stands north and looks south: rotated 180 deg about up, it still projects every
    # point into its frame.
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(-8, 8, 200), np.zeros(200), rng.uniform(0.5, 8, 200)]
    views = {i: _Image(np.array([x, -12.0, 2.5])) for i, x in enumerate(range(-12, 13, 4))}
    table = TrackTable(views, {pid: [i for i in views if rng.random() < 0.6] or [0]
                               for pid in range(200)})  # fmt: skip
    observers = observer_centres(table, np.arange(200))
    cam = CameraIntrinsics(1920, 1080, 900.0, 900.0, 960.0, 540.0)
    poses = {
        "right": (world_from_cam_rotation(0.0, 10.0, 0.0), np.array([1.0, -18.0, 8.0])),
        "flipped": (world_from_cam_rotation(180.0, 10.0, 0.0), np.array([-1.0, 18.0, 8.0])),
    }
    verdicts = {}
    for name, (R_enu_from_cam, centre) in poses.items():
        R = R_enu_from_cam.T
        t = -R @ centre
        uv, valid = cam.project(xyz @ R.T + t)
        assert valid.all() and (uv[:, 0] > 0).all() and (uv[:, 0] < 1920).all()
        res = LocalizationResult(
            ok=True, width=1920, height=1080, intrinsics=cam, R_cam_from_enu=R,
            t_cam_from_enu=t, num_keypoints=3000, num_correspondences=600, num_inliers=187,
            inlier_ratio=0.6, reprojection_error_px=1.5, matched_views=5, focal_sigma_px=5.0,
            position_sigma_m=0.05, refined=True,
        )  # fmt: skip
        res.viewpoint_change_deg = viewpoint_change_deg(centre, xyz, observers)
        verdicts[name] = (res.viewpoint_change_deg, apply_gates(res, PlaneSite()))
    assert verdicts["right"][0] < 40.0 and verdicts["right"][1] == ("accepted", [])
    angle, (status, reasons) = verdicts["flipped"]
    assert angle > 110.0 and status == "rejected"
    assert len(reasons) == 1 and reasons[0].startswith("viewpoint: "), reasons


def test_viewpoint_change_of_known_rays():
    # One point at the origin seen from the east; a camera to the north sees it 90 deg
    # away, one to the north-east 45 deg away; a point with no observers is left out.
    obs = [np.array([[10.0, 0.0, 0.0]]), np.zeros((0, 3))]
    xyz = np.zeros((2, 3))
    assert np.isclose(viewpoint_change_deg(np.array([0.0, 5.0, 0.0]), xyz, obs), 90.0)
    assert np.isclose(viewpoint_change_deg(np.array([3.0, 3.0, 0.0]), xyz, obs), 45.0)
    assert np.isnan(viewpoint_change_deg(np.zeros(3), xyz[:0], []))
