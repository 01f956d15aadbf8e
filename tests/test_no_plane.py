"""No plane, still a calibration (issue 33): a site whose model has no road plane is
usable for localization; its cameras are gated without the plane and their records carry
no ground-derived fields, with the reason; measurement and traffic refuse them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from ground_fixtures import FRAME, make_catalog, make_record
from test_site_checks import ENU_FROM_MODEL, build_site, register
from typer.testing import CliRunner

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import world_from_cam_rotation
from planetcal.tasks.ground.measure import NoRoadPlaneError, ground_distance, pixel_to_ground
from planetcal.tasks.localization.gates import apply_gates, site_has_plane
from planetcal.tasks.localization.result import LocalizationResult
from planetcal.tasks.pipeline.calibrate import build_record, calibrate_in_site
from planetcal.tasks.sfm.site_model import SiteModel, write_site_atomically

NO_PLANE_REASON = "no near-level plane with 15 inliers among 0 candidates"


def facades_only(rec) -> None:
    """Move every point of a :func:`build_site` model off the road onto facades 8 m either
    side of its street, 1.5-12 m up: a square whose road is hidden (parked vehicles, masks)
    and nothing near-level is left under the panoramas."""
    rng = np.random.default_rng(5)
    R, s, t = ENU_FROM_MODEL.R, ENU_FROM_MODEL.scale, ENU_FROM_MODEL.t
    for p in rec.points3D.values():
        enu = s * R @ np.asarray(p.xyz) + t
        along_a = abs(enu[1]) <= abs(enu[0])  # on the east-west street
        side = 8.0 if rng.random() < 0.5 else -8.0
        if along_a:
            enu[1] = side
        else:
            enu[0] = side
        enu[2] = rng.uniform(1.5, 12.0)
        p.xyz = R.T @ (enu - t) / s


def test_a_facade_square_registers_on_its_gps_but_has_no_road_plane():
    rec, images, group_of, _ = build_site()
    facades_only(rec)
    reg, plane, extra = register(rec, images, group_of)
    # The GPS fit does not need the road: the site is placed and scaled ...
    assert reg.ok, reg.reason
    assert reg.enu_from_model.scale == pytest.approx(ENU_FROM_MODEL.scale, rel=0.03)
    # ... but no road plane is found, and the fit says why.
    assert not plane.ok and plane.reason


def write_plane_less_site(site_dir: Path, status: str = "ok", reason: str = "") -> SiteModel:
    """A site.json as :func:`planetcal.tasks.sfm.reconstruct.reconstruct_site` writes it for
    a site without a road plane (``plane_enu`` null, ``stats.plane`` with the reason)."""
    doc = {
        "status": status,
        "reason": reason,
        "origin": {"lat": FRAME.lat_deg, "lon": FRAME.lon_deg, "alt": FRAME.alt_m},
        "plane_enu": None,
        "stats": {"plane": {"ok": False, "reason": NO_PLANE_REASON}},
        "imagery": [{"image_id": "p0", "captured_at": "2024-05-01T10:00:00+00:00"}],
    }
    write_site_atomically(site_dir, doc, None)
    return SiteModel.load(site_dir)


def good_result() -> LocalizationResult:
    cam = CameraIntrinsics(1000, 600, 700.0, 700.0, 500.0, 300.0, -0.2, 0.05, 1e-4, -2e-4)
    R = world_from_cam_rotation(30.0, 15.0, 0.0).T
    c = np.array([1.0, 2.0, 6.0])
    return LocalizationResult(
        ok=True, width=1000, height=600, intrinsics=cam, R_cam_from_enu=R, t_cam_from_enu=-R @ c,
        num_keypoints=2000, num_correspondences=800, num_inliers=600, inlier_ratio=0.75,
        reprojection_error_px=0.8, matched_views=6, focal_sigma_px=1.0, position_sigma_m=0.05,
        refined=True, viewpoint_change_deg=25.0,
    )  # fmt: skip


def test_a_site_without_a_level_plane_yields_an_accepted_calibration_without_ground_fields(
    tmp_path,
):
    site = write_plane_less_site(tmp_path / "site")
    assert site.status == "ok" and not site.has_plane and site_has_plane(site) is False
    assert site.plane is None and site.plane_reason == NO_PLANE_REASON
    res = good_result()
    status, reasons = apply_gates(res, site)
    assert (status, reasons) == ("accepted", [])
    rec = build_record("cam0", "r1", res, site, status, reasons, "h")
    assert rec.status == "accepted" and rec.reason == ""
    # Intrinsics and pose are there ...
    assert rec.fx == 700.0 and rec.k1 == -0.2 and rec.qw is not None and rec.lat is not None
    assert rec.heading_deg == pytest.approx(30.0)
    # ... the ground-derived fields are empty, and the record says why.
    assert rec.plane_nx is None and rec.plane_nz is None and rec.plane_d is None
    assert rec.camera_height_m is None and rec.ground_homography is None
    assert rec.ground_model == "none"
    assert rec.ground_reason == f"the site model has no road plane: {NO_PLANE_REASON}"


def test_the_gates_that_need_no_plane_still_reject(tmp_path):
    site = write_plane_less_site(tmp_path / "site")
    bad = good_result()
    bad.inlier_ratio = 0.2
    bad.intrinsics = CameraIntrinsics(1000, 600, 700.0, 760.0, 500.0, 300.0)
    status, reasons = apply_gates(bad, site)
    assert status == "rejected"
    assert [r.split(":")[0] for r in reasons] == ["inlier_ratio", "aspect"]


def test_a_site_rejected_for_its_gps_stays_rejected_and_a_plane_site_keeps_its_ground(
    tmp_path,
):
    gps = write_plane_less_site(tmp_path / "gps", "rejected", "geo-registration failed: bent")
    status, reasons = apply_gates(good_result(), gps)
    assert status == "rejected" and reasons[0].startswith("site_model: status 'rejected'")
    import cv2

    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.zeros((600, 1000, 3), np.uint8))
    rec = calibrate_in_site("cam0", frame, gps, "r1")
    assert rec.status == "failed" and "site model not usable" in rec.reason
    assert rec.ground_model is None

    class PlaneSite:
        status = "ok"
        plane = (np.array([0.0, 0.0, 1.0]), 0.0)

    PlaneSite.frame = FRAME  # type: ignore[attr-defined]
    rec = build_record("cam0", "r1", good_result(), PlaneSite(), "accepted", [])
    assert rec.ground_model == "plane" and rec.ground_reason is None
    assert rec.camera_height_m == pytest.approx(6.0) and rec.ground_homography is not None


def plane_less_record(camera_id: str = "cam0"):
    return make_record(
        camera_id, plane_nx=None, plane_ny=None, plane_nz=None, plane_d=None,
        camera_height_m=None, ground_homography=None, ground_model="none",
        ground_reason=f"the site model has no road plane: {NO_PLANE_REASON}",
    )  # fmt: skip


def test_measurement_and_traffic_refuse_a_calibration_without_a_plane(tmp_path):
    rec = plane_less_record()
    for measure in (
        lambda: pixel_to_ground(rec, [[480.0, 400.0]]),
        lambda: ground_distance(rec, (480.0, 400.0), (500.0, 400.0)),
    ):
        with pytest.raises(NoRoadPlaneError, match="'cam0' has no road plane") as err:
            measure()
        assert NO_PLANE_REASON in str(err.value) and "recalibrate" in str(err.value)
    from planetcal.tasks.traffic.config import TrafficConfig
    from planetcal.tasks.traffic.measure import measure_traffic

    with pytest.raises(NoRoadPlaneError, match="'cam0' has no road plane"):
        measure_traffic(tmp_path / "no-video.mp4", rec, tmp_path / "out", TrafficConfig(), [])
    # A record whose plane went missing (ground_model unset) is refused by the same error.
    partial = make_record("cam1", plane_nz=None)
    with pytest.raises(NoRoadPlaneError, match="'cam1'.*plane_nz"):
        pixel_to_ground(partial, [[480.0, 400.0]])


def test_the_measure_command_refuses_it_in_one_error_line(tmp_path):
    import typer

    from planetcal.flows import cli_measure

    path = tmp_path / "cam0.json"
    path.write_text(plane_less_record().to_json())
    app = typer.Typer()
    app.callback()(lambda: None)
    cli_measure.register(app)
    res = CliRunner().invoke(app, ["measure", "--record", str(path), "--pixels", "480,400"])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.output
    assert "has no road plane" in lines[0] and "Traceback" not in res.output


def test_sql_tells_a_plane_less_calibration_from_one_with_a_plane(tmp_path):
    from planetcal.catalog.db import query

    with_plane = make_record("cam_plane", ground_model="plane")
    db, _ = make_catalog(tmp_path, [with_plane, plane_less_record("cam_none")], with_site=False)
    rows = query(
        db,
        "SELECT camera_id, ground_model, ground_reason, plane_nz IS NULL AS no_plane, "
        "camera_height_m IS NULL AS no_height FROM latest_calibrations ORDER BY camera_id",
    ).to_pylist()
    assert [(r["camera_id"], r["ground_model"], r["no_plane"], r["no_height"]) for r in rows] == [
        ("cam_none", "none", True, True),
        ("cam_plane", "plane", False, False),
    ]
    assert NO_PLANE_REASON in rows[0]["ground_reason"] and rows[1]["ground_reason"] is None


def test_a_stored_site_rejected_for_its_plane_alone_is_built_again(tmp_path):
    from PIL import Image

    from planetcal.tasks.imagery.providers.base import ImageryRecord
    from planetcal.tasks.sfm.cache import site_cache_key
    from planetcal.tasks.sfm.config import PRESETS
    from planetcal.tasks.sfm.reconstruct import reconstruct_site

    good = tmp_path / "good.jpg"
    Image.fromarray(np.zeros((64, 128, 3), np.uint8)).save(good)
    images = [(ImageryRecord("synthetic", "good", 48.1, 11.5, 500.0), good)]
    cfg = PRESETS["small"]
    key = site_cache_key(images, cfg, None)
    site = tmp_path / "site"
    for reason, reused in (
        ("road plane not found: no near-level plane", False),
        ("geo-registration failed: bent model", True),
    ):
        doc = {"status": "rejected", "reason": reason, "cache_key": key, "stats": {}}
        write_site_atomically(site, doc, None)
        res = reconstruct_site(images, site, cfg)
        assert res.cached is reused and res.status == "rejected", (reason, res)
        kept = json.loads((site / "site.json").read_text())["reason"]
        assert (kept == reason) is reused
