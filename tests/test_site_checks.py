"""Site models are checked as a whole (issue 34): GPS residuals under the GPS error model,
mirrored and flipped panoramas, and the capture-height scale cue per run. Small pycolmap
reconstructions built here from a symmetric crossroads with known geometry."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import pytest

from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.sfm.config import ReconstructionConfig
from planetcal.tasks.sfm.georegister import GeoRegistrationConfig, Sim3
from planetcal.tasks.sfm.georegister_site import combine_scale_cues, georegister_and_fit_plane
from planetcal.tasks.sfm.inputs import _Image
from planetcal.tasks.sfm.site_checks import check_site, chi2_limit, gps_residuals
from planetcal.tasks.sfm.site_model import SiteModel

FRAME = EnuFrame(48.1, 11.5, 500.0)
# The model is the ENU site shrunk, turned and tilted: registration must undo all three.
_c, _s = np.cos(0.5), np.sin(0.5)
R_TRUE = np.array([[_c, -_s, 0.0], [_s, _c, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
    [[1.0, 0.0, 0.0], [0.0, np.cos(0.2), -np.sin(0.2)], [0.0, np.sin(0.2), np.cos(0.2)]]
)
ENU_FROM_MODEL = Sim3(4.0, R_TRUE, np.array([3.0, -2.0, 1.0]))


def crossroads() -> tuple[np.ndarray, list[str]]:
    """Panorama centres (8, 2) in ENU metres on two streets crossing at the origin, and
    their capture runs: run A drives west to east, run B south to north."""
    a = [(-19.5, 0.0), (-7.0, 0.0), (5.0, 0.0), (17.0, 0.0)]
    b = [(0.0, -19.5), (0.0, -8.0), (0.0, 6.0), (0.0, 18.0)]
    return np.array(a + b), ["2024-05-01"] * 4 + ["2024-06-02"] * 4


def build_site(
    height_m: float = 2.5,
    misplace: dict[int, tuple[np.ndarray, float]] | None = None,
    run_bias: dict[str, tuple[float, float]] | None = None,
    metadata_height: float | None = None,
    seed: int = 0,
) -> tuple[Any, dict[str, _Image], dict[str, str], np.ndarray]:
    """A pycolmap model of the crossroads in the model frame (``ENU_FROM_MODEL``).

    Every panorama is one levelled view looking north (its cut was turned by its metadata
    heading), ``height_m`` above a road of 600 points at z = 0 seen by its two nearest
    panoramas. ``misplace``: index -> (where SfM put it, ENU xy; its yaw error, degrees).
    GPS: 0.2 m jitter plus ``run_bias`` (metres east, north) per run. Returns (model,
    images by group, group of each view name, true ENU centres (8, 3))."""
    rng = np.random.default_rng(seed)
    xy, runs = crossroads()
    truth = np.column_stack([xy, np.full(len(xy), height_m)])
    placed = truth.copy()
    yaw_err = np.zeros(len(xy))
    for i, (where, yaw) in (misplace or {}).items():
        placed[i, :2] = where
        yaw_err[i] = yaw
    placed[:, :2] += rng.normal(0.0, 0.03, (len(xy), 2))
    road = np.column_stack(
        [rng.uniform(-24, 24, 600), rng.uniform(-5, 5, 600), rng.normal(0, 0.004, 600)]
    )
    road[300:, :2] = road[300:, [1, 0]]  # half along each street
    inv_R, inv_s = ENU_FROM_MODEL.R.T, 1.0 / ENU_FROM_MODEL.scale

    def to_model(p: np.ndarray) -> np.ndarray:
        return np.asarray(inv_s * (np.atleast_2d(p) - ENU_FROM_MODEL.t) @ inv_R.T)

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE", width=640, height=640, params=[320.0, 320.0, 320.0, 320.0], camera_id=1
    )
    rec.add_camera_with_trivial_rig(cam)
    # Each road point is seen by the panoramas nearest it, where SfM placed them.
    d = np.linalg.norm(road[:, None, :2] - placed[None, :, :2], axis=-1)
    seen_by = np.argsort(d, axis=1)[:, :2]
    images: dict[str, _Image] = {}
    group_of: dict[str, str] = {}
    t0 = datetime(2024, 5, 1, 10, tzinfo=UTC)
    bias = run_bias or {}
    for i in range(len(xy)):
        g = f"p{i}"
        name = f"v00/{g}"
        world_from_cam = world_from_cam_rotation(float(yaw_err[i]), 0.0, 0.0)
        cam_from_model = (inv_R @ world_from_cam).T
        c_model = to_model(placed[i])[0]
        mine = np.flatnonzero((seen_by == i).any(axis=1))
        img = pycolmap.Image(
            name=name,
            keypoints=np.full((len(mine), 2), 320.0),
            camera_id=1,
            image_id=i + 1,
        )
        rec.add_image_with_trivial_frame(
            img, pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_model), -cam_from_model @ c_model)
        )
        gps = truth[i].copy()
        gps[:2] += rng.normal(0.0, 0.2, 2) + np.asarray(bias.get(runs[i], (0.0, 0.0)))
        gps[2] += rng.normal(0.0, 1.0)
        lat, lon, alt = FRAME.wgs84_from_enu(gps)[0]
        extra = {} if metadata_height is None else {"capture_height_m": metadata_height}
        record = ImageryRecord(
            "synthetic",
            g,
            float(lat),
            float(lon),
            float(alt),
            captured_at=t0 + timedelta(days=0 if runs[i] == runs[0] else 32, minutes=i),
            heading_deg=float(rng.normal(0.0, 2.0)) % 360.0,
            extra=extra,
        )
        images[g] = _Image(record, Path(f"{g}.jpg"), g, "panorama", runs[i])
        group_of[name] = g
    slot = dict.fromkeys(range(len(xy)), 0)
    for k, p in enumerate(road):
        track = pycolmap.Track()
        for i in seen_by[k]:
            track.add_element(int(i) + 1, slot[int(i)])
            slot[int(i)] += 1
        rec.add_point3D(to_model(p)[0], track)
    return rec, images, group_of, truth


def register(rec: Any, images: dict[str, _Image], group_of: dict[str, str], **cfg: Any):
    return georegister_and_fit_plane(rec, images, group_of, FRAME, ReconstructionConfig(**cfg))


def _registered_groups(rec: Any, group_of: dict[str, str]) -> set[str]:
    return {group_of[img.name] for img in rec.images.values() if img.has_pose}


def test_a_panorama_mirrored_across_a_symmetric_crossroads_is_removed_and_the_site_repaired():
    # The south leg's last panorama placed on the north leg, turned half round: 39 m off.
    rec, images, group_of, truth = build_site(misplace={4: (np.array([0.0, 19.5]), 180.0)})
    before = rec.num_points3D()
    reg, plane, extra = register(rec, images, group_of)
    assert reg.ok, reg.reason
    assert set(extra["removed_panoramas"]) == {"p4"}
    assert extra["gps_inlier_fraction"] == pytest.approx(7 / 8)
    assert extra["panorama_checks"]["p4"]["residual_m"] == pytest.approx(39.0, abs=0.5)
    assert "p4" not in _registered_groups(rec, group_of)
    # Its points went with it, and no remaining point is seen by it.
    assert rec.num_points3D() < before
    for p in rec.points3D.values():
        assert all(el.image_id != 5 for el in p.track.elements)
    # The rest registered right: centres within decimetres of the truth.
    for img in rec.images.values():
        if img.has_pose:
            i = int(group_of[img.name][1:])
            assert np.linalg.norm(img.projection_center()[:2] - truth[i, :2]) < 0.5
    # The site's altitude is the GPS's; the road is the camera height under the track.
    assert plane.ok and np.median(plane.camera_heights_m) == pytest.approx(2.5, abs=0.05)
    for g, c in extra["panorama_checks"].items():
        if g != "p4":
            assert c["normalised_residual"] < c["limit"]


def test_a_site_with_most_panoramas_misplaced_is_rejected():
    rng = np.random.default_rng(3)
    bad = {i: (rng.uniform(-25, 25, 2), 0.0) for i in (0, 2, 3, 5, 7)}
    rec, images, group_of, _ = build_site(misplace=bad)
    reg, plane, extra = register(rec, images, group_of)
    assert not reg.ok
    assert not plane.ok
    # Whichever check speaks first (a consensus of misplaced ones turns the registration,
    # which the headings see), the site is not ok and says why.
    assert any(w in reg.reason for w in ("agree with their GPS", "bent", "heading:")), reg.reason


def test_a_flipped_rig_is_caught_by_its_heading():
    rec, images, group_of, truth = build_site(misplace={6: (crossroads()[0][6], 180.0)})
    reg, _, extra = register(rec, images, group_of)
    assert reg.ok, reg.reason
    assert list(extra["removed_panoramas"]) == ["p6"]
    assert extra["removed_panoramas"]["p6"].startswith("heading:")
    assert "flipped rig" in extra["removed_panoramas"]["p6"]
    # Its position was right: the GPS test alone would have kept it.
    c = extra["panorama_checks"]["p6"]
    assert c["normalised_residual"] < c["limit"]


def test_a_3_m_bias_on_one_run_does_not_remove_its_panoramas():
    rec, images, group_of, _ = build_site(run_bias={"2024-06-02": (3.0, 0.0)})
    reg, plane, extra = register(rec, images, group_of)
    assert reg.ok, reg.reason
    assert extra["removed_panoramas"] == {}
    assert extra["gps_inlier_fraction"] == 1.0
    assert plane.ok
    assert np.isfinite(reg.placement_sigma_m) and 0.1 < reg.placement_sigma_m < 3.0


def test_a_height_cue_that_disagrees_with_the_gps_scale_rejects_the_site():
    # The metadata says 2.5 m, the road lies 2.3 m below the track: 8.7 % against a GPS
    # scale good to about 1 %.
    rec, images, group_of, _ = build_site(height_m=2.3)
    reg, plane, extra = register(
        rec, images, group_of, camera_height_m=2.5, camera_height_sigma_m=0.02
    )
    assert not reg.ok and not plane.ok
    assert reg.reason.startswith("scale:")
    assert "camera 2.3" in reg.reason and "height 2.50 +/- 0.02 m" in reg.reason
    assert extra["scale"]["cues_agree"] is False


def test_a_capture_height_of_1_4_m_from_metadata_gives_the_right_scale():
    rec, images, group_of, truth = build_site(height_m=1.4, metadata_height=1.4)
    reg, plane, extra = register(rec, images, group_of)
    assert reg.ok, reg.reason
    scale = extra["scale"]
    runs = scale["runs"]
    assert {r["source"] for r in runs.values()} == {"metadata"}
    for r in runs.values():
        assert r["measured_m"] == pytest.approx(1.4, rel=0.02)
        assert r["agrees"] is True
        # One fixed 2.5 m for every capture would have scaled this site 79 % too large.
        assert 2.5 / r["measured_m"] - 1.0 == pytest.approx(0.79, abs=0.03)
    assert scale["cues_agree"] is True
    assert reg.enu_from_model.scale == pytest.approx(ENU_FROM_MODEL.scale, rel=0.01)
    assert scale["final_rel_sigma"] < scale["gps_factor_rel_sigma"]
    assert plane.ok and np.median(plane.camera_heights_m) == pytest.approx(1.4, abs=0.03)


def test_without_a_known_height_it_is_estimated_per_run_and_not_a_scale_cue():
    rec, images, group_of, _ = build_site(height_m=1.4)
    reg, plane, extra = register(rec, images, group_of)
    assert reg.ok, reg.reason
    scale = extra["scale"]
    assert scale["applied_factor"] == 1.0 and scale["cue_source"] == "none"
    for r in scale["runs"].values():
        assert r["source"] == "unknown"
        assert r["measured_m"] == pytest.approx(1.4, rel=0.02)
        assert 0.0 < r["measured_sigma_m"] < 0.1
    assert plane.ok and np.median(plane.camera_heights_m) == pytest.approx(1.4, abs=0.05)


def test_gps_residuals_remove_the_run_bias_estimated_from_the_others():
    cfg = GeoRegistrationConfig()
    gps = np.array([[0.0, 0], [10, 0], [20, 0], [0, 10], [10, 10]])
    pred = gps + np.array([3.0, 0.0])  # one shared 3 m bias
    runs = np.zeros(5, np.int64)
    _, norm = gps_residuals(pred, gps, runs, True, cfg)
    assert np.all(norm < 1e-9)
    pred[4] += [0.0, 4.0]  # one panorama 4 m off its run
    raw, norm = gps_residuals(pred, gps, runs, True, cfg)
    assert norm[4] > chi2_limit(2, cfg.check_false_alarm)
    assert np.all(norm[:4] < chi2_limit(2, cfg.check_false_alarm))
    assert raw[4] == pytest.approx(5.0)
    # Under independent errors the same 4 m is within what a 1.5 m GPS allows.
    _, norm_ind = gps_residuals(pred - [3.0, 0.0], gps, runs, False, cfg)
    assert norm_ind[4] < chi2_limit(2, cfg.check_false_alarm)


def test_the_track_order_catches_two_swapped_captures():
    cfg = GeoRegistrationConfig()
    gps = np.column_stack([np.arange(6) * 8.0, np.zeros(6), np.zeros(6)])
    pred = gps.copy()
    pred[[2, 3]] = pred[[3, 2]]  # reconstructed in the other order
    check = check_site(
        [f"p{i}" for i in range(6)],
        pred,
        gps,
        np.zeros(6, np.int64),
        list(range(6)),
        np.full(6, np.nan),
        True,
        cfg,
    )
    assert {p.group for p in check.failing} >= {"p2", "p3"}
    assert not check.failing or all(p.group in ("p2", "p3") for p in check.failing)


def test_scale_cues_combine_only_when_they_agree():
    factor, sig, agree, _ = combine_scale_cues([(1.01, 0.01)], 0.01, 1e-3)
    assert agree and factor == pytest.approx(1.005) and sig == pytest.approx(0.01 / np.sqrt(2))
    _, _, agree, _ = combine_scale_cues([(1.08, 0.01)], 0.01, 1e-3)
    assert not agree
    # Two runs that each agree with the GPS but not with each other.
    _, _, agree, _ = combine_scale_cues([(1.035, 0.005), (0.965, 0.005)], 0.02, 1e-3)
    assert not agree


def test_site_model_exposes_the_sites_own_uncertainty(tmp_path):
    doc = {
        "status": "ok",
        "stats": {
            "registration": {"placement_sigma_m": 0.9, "gps_inlier_fraction": 0.875},
            "scale": {"final_rel_sigma": 0.004},
        },
    }
    site = SiteModel(tmp_path, doc)
    assert site.placement_sigma_m == 0.9
    assert site.scale_rel_sigma == 0.004
    assert site.gps_inlier_fraction == 0.875
    empty = SiteModel(tmp_path, {"status": "ok"})
    assert np.isnan(empty.placement_sigma_m) and np.isnan(empty.scale_rel_sigma)


def test_the_local_folder_reads_the_capture_height_columns(tmp_path):
    from PIL import Image

    from planetcal.tasks.imagery.providers.local import LocalProvider

    (tmp_path / "images").mkdir()
    for name in ("a.jpg", "b.jpg"):
        Image.new("RGB", (64, 32)).save(tmp_path / "images" / name)
    (tmp_path / "images.csv").write_text(
        "name,lat,lon,capture_height_m,capture_height_sigma_m\n"
        "a.jpg,48.1,11.5,1.35,0.04\n"
        "b.jpg,48.1,11.5001,,\n"
    )
    by_name = {r.image_id: r for r in LocalProvider(tmp_path).records}
    assert by_name["a.jpg"].extra["capture_height_m"] == 1.35
    assert by_name["a.jpg"].extra["capture_height_sigma_m"] == 0.04
    assert "capture_height_m" not in by_name["b.jpg"].extra
