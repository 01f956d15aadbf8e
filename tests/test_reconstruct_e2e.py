"""End-to-end reconstruction: the `tiny` synthetic world through the CLI, and the Lund
street's real photos. Figures are compared with the ground truth; thresholds are what the
SIFT baseline reaches here, with margin (the tiny world meets the issue's targets)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.sfm.site_model import SiteModel

pytestmark = pytest.mark.slow


def _gt_site(world: Path) -> dict:
    return json.loads((world / "ground_truth.json").read_text())["sites"][0]


def test_tiny_world_cli_reconstruction_against_ground_truth(tmp_path):
    from planetcal.flows.cli import app
    from tests.synth_cache import synth_world

    world = synth_world("tiny", 0)
    site_dir = tmp_path / "site"
    res = CliRunner().invoke(
        app,
        [
            "reconstruct",
            "--provider",
            "synthetic",
            "--imagery",
            str(world),
            "--features",
            "sift",
            "--preset",
            "small",
            "--out",
            str(site_dir),
            "--format",
            "json",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    stats = out["stats"]
    assert out["status"] == "ok"
    # >= 95 % of views registered, all panoramas.
    assert stats["views_registered"] >= 0.95 * stats["views_total"]
    assert stats["panoramas_registered"] == 6
    # Retrieval: far fewer pairs than exhaustive.
    assert stats["pairs"]["pairs"] < 0.4 * stats["pairs"]["pairs_exhaustive"]

    model = SiteModel.load(site_dir)
    assert model.status == "ok"
    for name in ("sparse", "features", "retrieval.npz", "points.ply", "site.json"):
        assert (site_dir / name).exists(), name
    rec = model.reconstruction
    gt = _gt_site(world)
    o = gt["origin"]
    gt_frame = EnuFrame(o["lat"], o["lon"], o["alt"])

    def to_gt(p_in_site_enu: np.ndarray) -> np.ndarray:
        return gt_frame.enu_from_ecef(model.frame.ecef_from_enu(p_in_site_enu))

    true = {p["name"]: np.array(p["position_enu"]) for p in gt["panoramas"]}
    est = {
        img.name.split("/", 1)[1]: np.asarray(img.projection_center()).ravel()
        for img in rec.images.values()
        if img.has_pose and img.name.startswith("v00/")
    }
    names = sorted(est)
    E = to_gt(np.array([est[n] for n in names]))
    T = np.array([true[n] for n in names])
    # Centre error no worse than the simulated GPS error of the same panoramas.
    gps = np.array(
        [
            gt_frame.enu_from_wgs84(
                p["reported"]["lat"], p["reported"]["lon"], p["reported"]["alt"]
            )[0]
            for p in sorted(gt["panoramas"], key=lambda p: p["name"])
            if p["name"] in est
        ]
    )
    err_h = np.linalg.norm((E - T)[:, :2], axis=1)
    gps_h = np.linalg.norm((gps - T)[:, :2], axis=1)
    assert np.sqrt(np.mean(err_h**2)) <= np.sqrt(np.mean(gps_h**2)) + 0.1
    # Scale from pairwise distances between panorama centres.
    i, j = np.triu_indices(len(names), 1)
    scale_err = float(
        np.median(np.linalg.norm(E[i] - E[j], axis=1) / np.linalg.norm(T[i] - T[j], axis=1)) - 1
    )
    # Road plane: normal and the camera height above it (the offset that matters; absolute
    # altitude inherits the GPS altitude bias).
    n, d = model.plane
    n_gt = np.array(gt["road_plane_enu"]["normal"])
    normal_err = float(np.degrees(np.arccos(min(1.0, float(n @ n_gt)))))
    est_site = np.array([est[nm] for nm in names])
    height_err = float(np.median(est_site @ n + d) - np.median(T[:, 2]))
    figures = {
        "scale_error": scale_err,
        "normal_error_deg": normal_err,
        "camera_height_error_m": height_err,
        "centre_rmse_m": float(np.sqrt(np.mean(err_h**2))),
        "gps_rmse_m": float(np.sqrt(np.mean(gps_h**2))),
    }
    print("tiny-world figures:", figures)
    # The benchmarks' site evaluation agrees with this independent computation.
    from planetcal.tasks.evaluate.metrics import evaluate_site

    ev = evaluate_site(model, gt)
    assert ev["scale_error_pct"] == pytest.approx(100 * scale_err, abs=1e-6)
    assert ev["centre_rmse_horizontal_m"] == pytest.approx(figures["centre_rmse_m"], abs=1e-6)
    assert ev["gps_rmse_horizontal_m"] == pytest.approx(figures["gps_rmse_m"], abs=1e-6)
    assert ev["plane_normal_error_deg"] == pytest.approx(normal_err, abs=1e-3)  # frames differ
    assert ev["capture_height_error_m"] == pytest.approx(height_err, abs=1e-3)
    assert ev["views_registered"] == stats["views_registered"]
    # Targets: 1 %, 0.5 deg, 5 cm. With the scale from the road under the capture track
    # this world gives 0.25 %, 0.0 deg (the levelled rig), 0.02 m; bounds leave margin for
    # run-to-run SfM differences (the height cue's sigma is ~1 %).
    assert abs(scale_err) <= 0.02, figures
    assert normal_err <= 0.5, figures
    assert abs(height_err) <= 0.1, figures
    # Replaying the road level on the stored model (benchmarks.road_level_replay) gives
    # back the scale the pipeline chose; a narrower kernel is a different search.
    from benchmarks.road_level_replay import replay_site

    rep = replay_site(site_dir, gt, {"now": {}, "narrow": {"road_bandwidth_m": 0.005}})
    assert rep is not None and rep["stored"] == pytest.approx(scale_err, abs=1e-9)
    assert rep["variants"]["now"]["scale_error"] == pytest.approx(scale_err, abs=1e-4)
    assert len(rep["variants"]["narrow"]["levels"]) > len(rep["variants"]["now"]["levels"])
    # The model answers E's queries.
    some = model.view_names[0]
    f = model.features(some)
    assert len(f) > 0 and f.image_size == (640, 640)
    assert model.retrieve(f, 3)[0] == some
    intr = model.view_intrinsics(some)
    assert intr.fx == pytest.approx(320.0)


def test_lund_photos_register_and_match_gps(tmp_path, shared_data):
    from planetcal.tasks.imagery.providers.local import LocalProvider
    from planetcal.tasks.sfm.config import PRESETS
    from planetcal.tasks.sfm.features.base import FeatureConfig
    from planetcal.tasks.sfm.reconstruct import reconstruct_site

    prov = LocalProvider(shared_data / "opensfm-lund")
    images = [(r, Path(r.uri)) for r in prov.records]
    assert len(images) == 29
    cfg = PRESETS["default"].with_(
        features=FeatureConfig(name="sift", max_keypoints=4096, resize_max=1024, ratio=0.85)
    )
    res = reconstruct_site(images, tmp_path / "lund", cfg)
    print(
        "lund:",
        {k: res.stats.get(k) for k in ("images_registered", "registration", "points", "plane")},
    )
    assert res.stats["images_registered"] >= 25
    reg = res.stats["registration"]
    assert reg["ok"]
    assert reg["rmse_horizontal_m"] < 5.0


def test_mapping_reads_every_view_for_the_point_colours(tmp_path, capfd):
    # Issue 28: with image ids that do not end in ".jpg" (a provider's numeric ids) the
    # views were kept as "<id>.jpg", COLMAP's mapping warned "Could not read image ... at
    # path .../views" for each registered view, and every point came out black.
    import dataclasses

    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider
    from planetcal.tasks.sfm.config import PRESETS
    from planetcal.tasks.sfm.reconstruct import reconstruct_site
    from tests.synth_cache import synth_world

    records = SyntheticProvider(synth_world("tiny", 0)).records[:4]
    images = [
        (dataclasses.replace(r, image_id=r.image_id.rsplit(".", 1)[0]), Path(r.uri or ""))
        for r in records
    ]
    assert not any(r.image_id.endswith(".jpg") for r, _ in images)
    res = reconstruct_site(images, tmp_path / "site", PRESETS["small"])
    assert res.status == "ok", res.reason
    assert "Could not read image" not in capfd.readouterr().err
    model = SiteModel.load(res.site_dir)
    rec = model.reconstruction
    assert all(model.image_path(img.name) is not None for img in rec.images.values())
    colours = np.array([p.color for p in rec.points3D.values()])
    assert (colours.sum(axis=1) > 0).mean() > 0.9
