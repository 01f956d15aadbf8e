"""``planetcal export`` from a catalog: OpenCV files that straighten a distorted frame's
lines, a COLMAP model pycolmap reads and projects as planetcal does, valid GeoJSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import typer
from ground_fixtures import DISTORTED, make_catalog, make_record
from typer.testing import CliRunner

from planetcal.flows import cli_export
from planetcal.tasks.ground.measure import ground_to_pixel, road_view


def cli() -> typer.Typer:
    app = typer.Typer()
    app.callback()(lambda: None)
    cli_export.register(app)
    return app


@pytest.fixture
def catalog(tmp_path: Path) -> tuple[Path, Path]:
    recs = [
        make_record("cam0"),
        make_record("cam1", heading_deg=200.0, tilt_deg=15.0, centre_enu=(10.0, 5.0, 6.0)),
        make_record("cam2", status="rejected", heading_deg=100.0),
        make_record("cam3", status="failed", reason="frame: cannot read", fx=None, qw=None),
    ]
    return make_catalog(tmp_path, recs)


def export(db: Path, fmt: str, out: Path, *args: str):
    return CliRunner().invoke(cli(), ["export", "--db", str(db), "--format", fmt, "--out",
                                      str(out), *args])  # fmt: skip


def _line_residual_px(img: np.ndarray) -> float:
    """RMS distance (px) of a drawn line's centre from its best straight line: the
    intensity-weighted centre across the line, per pixel step along it."""
    v, u = np.nonzero(img > 32)
    wgt = img[v, u].astype(np.float64)
    pts = np.c_[u, v].astype(np.float64)
    mean = np.average(pts, axis=0, weights=wgt)
    _, _, axes = np.linalg.svd((pts - mean) * np.sqrt(wgt)[:, None], full_matrices=False)
    along, across = (pts - mean) @ axes[0], (pts - mean) @ axes[1]
    bins = np.round(along).astype(int)
    keys = np.unique(bins)
    centres = np.array([np.average(across[bins == k], weights=wgt[bins == k]) for k in keys])
    fit = np.polyval(np.polyfit(keys, centres, 1), keys)
    return float(np.sqrt(np.mean((centres - fit) ** 2)))


def test_opencv_files_undistort_a_frame_straight(catalog, tmp_path):
    import cv2

    db, _ = catalog
    res = export(db, "opencv", tmp_path / "cv", "--camera", "cam0")
    assert res.exit_code == 0, res.output
    path = tmp_path / "cv" / "cam0.opencv.yaml"
    assert (tmp_path / "cv" / "cam0.opencv.json").is_file()
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("dist_coeffs").mat()
    w, h = int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())
    fs.release()
    # Straight lines of the world through the record's distortion, drawn in the frame.
    cam = DISTORTED.with_(k1=-0.3, k2=0.08)
    rec = make_record("camD", cam=cam)
    lines_norm = [((-0.6, -0.25), (0.6, -0.3)), ((-0.55, 0.28), (0.6, 0.25)),
                  ((-0.5, -0.3), (-0.45, 0.3))]  # fmt: skip
    res = export(make_catalog(tmp_path / "d", [rec], with_site=False)[0], "opencv",
                 tmp_path / "cvd")  # fmt: skip
    assert res.exit_code == 0, res.output
    fs = cv2.FileStorage(str(tmp_path / "cvd" / "camD.opencv.yaml"), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("dist_coeffs").mat()
    fs.release()
    np.testing.assert_allclose(dist.ravel(), [-0.3, 0.08, 0.001, -0.001])
    before, after = [], []
    for a, b in lines_norm:
        s = np.linspace(0, 1, 400)[:, None]
        xy = np.asarray(a) + s * (np.asarray(b) - np.asarray(a))
        uv = cam.pixel_from_normalized(cam.distort(xy)) - 0.5  # OpenCV pixel centres
        img = np.zeros((h, w), np.uint8)
        cv2.polylines(img, [np.round(uv * 16).astype(np.int32)], False, 255, 2, cv2.LINE_AA, 4)
        und = cv2.undistort(img, K, dist)
        before.append(_line_residual_px(img))
        after.append(_line_residual_px(und))
    assert min(before) > 2.0, before  # the distortion bends them by pixels...
    assert max(after) < 0.25, after  # ...and the exported file straightens them


def test_colmap_model_projects_site_points_as_planetcal(catalog, tmp_path):
    import pycolmap

    db, _ = catalog
    res = export(db, "colmap", tmp_path / "colmap")
    assert res.exit_code == 0, res.output
    model_dir = tmp_path / "colmap" / "site0"
    assert {"cameras.txt", "images.txt", "points3D.txt"} <= {p.name for p in model_dir.iterdir()}
    model = pycolmap.Reconstruction()
    model.read_text(str(model_dir))
    names = {img.name for img in model.images.values()}
    assert {"traffic/cam0", "traffic/cam1", "pano0/view00.jpg"} <= names
    assert "traffic/cam2" not in names  # rejected: only with --include-rejected
    xyz = np.array([p.xyz for p in model.points3D.values()])
    assert len(xyz) == 60
    for cid in ("cam0", "cam1"):
        rec = make_record(cid) if cid == "cam0" else make_record(
            cid, heading_deg=200.0, tilt_deg=15.0, centre_enu=(10.0, 5.0, 6.0))  # fmt: skip
        img = model.find_image_with_name(f"traffic/{cid}")
        ours = ground_to_pixel(rec, xyz)
        inside = np.isfinite(ours).all(1) & (ours[:, 0] > 0) & (ours[:, 0] < 960)
        inside &= (ours[:, 1] > 0) & (ours[:, 1] < 540)
        assert inside.sum() >= 5
        theirs = np.array([img.project_point(p) for p in xyz[inside]])
        assert np.max(np.linalg.norm(theirs - ours[inside], axis=1)) < 1.0
    res = export(db, "colmap", tmp_path / "colmap2", "--include-rejected")
    model = pycolmap.Reconstruction()
    model.read_text(str(tmp_path / "colmap2" / "site0"))
    assert "traffic/cam2" in {img.name for img in model.images.values()}


def test_geojson_is_valid_wgs84_with_right_hand_footprints(catalog, tmp_path):
    from shapely.geometry import shape

    db, _ = catalog
    res = export(db, "geojson", tmp_path / "gj", "--range", "40")
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "gj" / "cameras.geojson").read_text())
    assert doc["type"] == "FeatureCollection"
    feats = {f["id"]: f for f in doc["features"]}
    assert set(feats) == {"cam0/camera", "cam0/footprint", "cam1/camera", "cam1/footprint"}
    rec = make_record("cam0")
    lon, lat, alt = feats["cam0/camera"]["geometry"]["coordinates"]
    assert (lon, lat) == pytest.approx((rec.lon, rec.lat)) and alt == pytest.approx(rec.alt)
    props = feats["cam0/camera"]["properties"]
    assert props["fx"] == 700.0 and props["status"] == "accepted" and props["k1"] == -0.2
    fp = feats["cam0/footprint"]["geometry"]
    geom = shape(fp)
    assert geom.is_valid and geom.geom_type == "Polygon" and geom.area > 0
    assert geom.exterior.is_ccw and all(not r.is_ccw for r in geom.interiors)
    ring = np.array(fp["coordinates"][0])
    assert (ring[0] == ring[-1]).all()
    # Lon/lat order, within the range of the camera's foot on the road, seen by it.
    view = road_view(rec)
    enu = view.frame.enu_from_wgs84(ring[:, 1], ring[:, 0], ring[:, 2])
    foot = view.centre_in_enu[:2]
    assert np.linalg.norm(enu[:, :2] - foot, axis=1).max() < 40.0 + 1e-3
    assert np.linalg.norm(enu[:, :2] - foot, axis=1).max() > 39.0
    assert np.abs(enu[:, 2]).max() < 1e-3  # on the road plane
    inner = np.array(geom.representative_point().coords)[0]
    p = view.frame.enu_from_wgs84([inner[1]], [inner[0]], [view.frame.alt_m])
    p[:, 2] = 0.0
    uv = ground_to_pixel(rec, p)[0]
    assert 0 <= uv[0] <= 960 and 0 <= uv[1] <= 540


def test_export_errors_are_one_line(catalog, tmp_path):
    db, _ = catalog
    res = export(db, "geojson", tmp_path / "x", "--camera", "nope")
    assert res.exit_code == 2 and "'nope' has no calibration" in res.output
    res = export(db, "opencv", tmp_path / "x", "--camera", "cam3")
    assert res.exit_code == 1 and "no calibration to export" in res.output
    res = export(tmp_path / "missing.duckdb", "opencv", tmp_path / "x")
    assert res.exit_code == 2 and "does not exist" in res.output
    res = export(db, "shapefile", tmp_path / "x")
    assert res.exit_code == 2
