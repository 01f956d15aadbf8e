"""The localization's inliers in ``planetcal inspect`` (issue 30): written beside the run's
parts by a calibration, found from the catalog, drawn coloured by reprojection error;
a run without them says so."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_inspect import frame, ground_truth, truth, truth_catalog, world
from typer.testing import CliRunner

from planetcal.tasks.export.overlay import (
    INLIERS_NOT_KEPT,
    draw_overlay,
    error_colours,
    error_scale_px,
)
from planetcal.tasks.ground.measure import road_view
from planetcal.tasks.localization.result import InlierSet
from planetcal.tasks.record import CalibrationRecord

CAM = "s00-nairobi-cam00"


def _road_inliers(n: int, seed: int = 0) -> InlierSet:
    """Road points the truth camera of CAM sees, at their exact pixels, with errors spread
    over 0..2 px."""
    view = road_view(truth(CAM))
    rng = np.random.default_rng(seed)
    w, h = view.intrinsics.width, view.intrinsics.height
    uv = np.column_stack([rng.uniform(40, w - 40, 4 * n), rng.uniform(0.55 * h, h - 120, 4 * n)])
    xyz = view.ground_points(uv)
    ok = np.isfinite(xyz).all(axis=1)
    uv, xyz = uv[ok][:n], xyz[ok][:n]
    assert len(uv) == n
    return InlierSet(uv, xyz, np.linspace(0.0, 2.0, n))


def _colour_at(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    px = np.round(uv - 0.5).astype(int)
    return img[px[:, 1], px[:, 0]].astype(int)


def _matching(
    img: np.ndarray, inl: InlierSet, tol: int = 30, keep: np.ndarray | None = None
) -> float:
    """Fraction of the inliers (those of ``keep``, a mask) whose pixel holds their error's
    colour on the scale of the whole set."""
    want = error_colours(inl.error_px, error_scale_px(inl.error_px)).astype(int)
    got = _colour_at(img, inl.uv)
    ok = np.all(np.abs(got - want) <= tol, axis=1)
    return float(np.mean(ok if keep is None else ok[keep]))


def test_inliers_are_drawn_in_their_error_colour_where_they_are() -> None:
    inl = _road_inliers(60)
    img = draw_overlay(frame(CAM), truth(CAM), inliers=inl)
    plain = draw_overlay(frame(CAM), truth(CAM))
    assert _matching(img, inl) > 0.9
    # Low errors and high errors are drawn in different colours, and not where the plain
    # overlay has them.
    c = _colour_at(img, inl.uv)
    assert np.abs(c[0] - c[-1]).max() > 100
    assert _matching(plain, inl) < 0.3


def test_error_scale_and_colours() -> None:
    assert error_scale_px(np.array([0.1, 0.2])) == 0.5
    assert error_scale_px(np.array([np.nan])) == 0.5
    assert error_scale_px(np.linspace(0, 3.1, 100)) == 3.0
    col = error_colours(np.array([0.0, 10.0, np.nan]), 2.0)
    assert col.shape == (3, 3) and col.dtype == np.uint8
    assert col[0, 0] > col[0, 2] and col[1, 2] > col[1, 0]  # blue low, red high (BGR)
    assert tuple(col[2]) == (128, 128, 128)


def test_inlier_file_round_trip_and_refusal(tmp_path: Path) -> None:
    inl = _road_inliers(10)
    back = InlierSet.read(inl.write(tmp_path / "runs" / "r" / "inliers" / f"{CAM}.npz"))
    np.testing.assert_array_equal(back.uv, inl.uv)
    np.testing.assert_array_equal(back.xyz_enu, inl.xyz_enu)
    np.testing.assert_array_equal(back.error_px, inl.error_px)
    bad = tmp_path / "bad.npz"
    np.savez(bad, uv=np.zeros((3, 2)), xyz_enu=np.zeros((2, 3)), error_px=np.zeros(3))
    with pytest.raises(ValueError, match="do not agree"):
        InlierSet.read(bad)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not an inlier file"):
        InlierSet.read(tmp_path / "junk.npz")


def test_inspect_of_a_run_without_inliers_says_so(tmp_path: Path) -> None:
    from planetcal.flows.cli import app

    db = truth_catalog(tmp_path)
    out = tmp_path / "insp"
    res = CliRunner().invoke(app, ["inspect", CAM, "--db", str(db), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert INLIERS_NOT_KEPT in (out / f"{CAM}_summary.txt").read_text()


@pytest.mark.slow
def test_calibration_writes_its_inliers_and_inspect_draws_them(tmp_path: Path) -> None:
    """`planetcal calibrate` on the tiny world keeps the solution's inliers in its run
    folder; ingested, inspect draws them; a second run reusing the cached calibration
    gets them too."""
    from planetcal.catalog.db import ingest_run
    from planetcal.flows.cli import app

    w = world()
    cam = next(c for c in ground_truth()["cameras"] if c["camera_id"] == CAM)
    image = w / "cameras" / f"{CAM}.jpg"
    store = tmp_path / "store"

    def calibrate(run_id: str) -> dict[str, object]:
        res = CliRunner().invoke(app, [
            "calibrate", "--image", str(image), "--lat", str(cam["lat"]), "--lon",
            str(cam["lon"]), "--camera-id", CAM, "--provider", "synthetic", "--imagery",
            str(w / "imagery"), "--out", str(tmp_path / run_id), "--store", str(store),
            "--preset", "small", "--features", "sift", "--run-id", run_id,
        ])  # fmt: skip
        assert res.exit_code in (0, 1), res.output
        rec: dict[str, object] = json.loads((tmp_path / run_id / f"{CAM}.json").read_text())
        return rec

    rec = calibrate("inliers-a")
    assert rec["fx"] is not None, rec["reason"]
    path = store / "runs" / "inliers-a" / "inliers" / f"{CAM}.npz"
    inl = InlierSet.read(path)
    n = len(inl.error_px)
    assert n == rec["num_inliers"] and inl.uv.shape == (n, 2) and inl.xyz_enu.shape == (n, 3)
    err = inl.error_px[np.isfinite(inl.error_px)]
    assert len(err) > 0.95 * n
    # The errors are to the site's points as built, the record's RMS to the points the
    # joint refinement moved (about 2.0 against 1.0 px on this camera): the same order.
    rms = float(np.sqrt(np.mean(err**2)))
    assert 0.0 < rms < 4.0 * float(rec["reprojection_error_px"]) + 0.5

    db = tmp_path / "c.duckdb"
    ingest_run(db, store / "runs" / "inliers-a", {"run_id": "inliers-a"})
    out = tmp_path / "insp"
    res = CliRunner().invoke(app, ["inspect", CAM, "--db", str(db), "--out", str(out),
                                   "--image", str(image)])  # fmt: skip
    assert res.exit_code in (0, 1), res.output
    img = cv2.imread(str(out / f"{CAM}_overlay.png"))
    assert img is not None
    # Those the banner (top) and the colour scale (bottom right) leave uncovered.
    img_h, img_w = img.shape[:2]
    free = (inl.uv[:, 1] > 0.15 * img_h) & ~(
        (inl.uv[:, 0] > 0.7 * img_w) & (inl.uv[:, 1] > 0.8 * img_h)
    )
    assert free.sum() >= 10
    assert _matching(img, inl, tol=40, keep=free) > 0.8
    # The errors are those of the record's camera, to the pixels.
    view = road_view(CalibrationRecord.from_row(rec))
    residual = np.linalg.norm(view.pixels_of(inl.xyz_enu) - inl.uv, axis=1)
    np.testing.assert_allclose(residual, inl.error_px, atol=1e-6)
    assert f"inliers drawn: {n}" in (out / f"{CAM}_summary.txt").read_text()

    calibrate("inliers-b")  # the calibration cache's record, and its inliers
    again = InlierSet.read(store / "runs" / "inliers-b" / "inliers" / f"{CAM}.npz")
    np.testing.assert_array_equal(again.uv, inl.uv)
