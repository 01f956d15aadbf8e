"""Reconstruction from cube maps (Bing-style) and from panoramas mixed with perspective
street photos: cube faces give the same rig views as the equirectangular panorama, a
cube-map site registers like the equirectangular one, and EXIF-tagged photos join the
panoramas' model without spoiling its scale or road plane."""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from PIL import Image

from planetcal.tasks.geo import EnuFrame, equirect_from_ray
from planetcal.tasks.imagery.panorama import PRESETS as CUT_PRESETS
from planetcal.tasks.imagery.panorama import cut_equirectangular
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.imagery.providers.pano_math import FACES, ray_from_cube_face
from planetcal.tasks.sfm.inputs import _check_inputs, cube_face_order
from planetcal.tasks.sfm.views import cube_faces_from_strip, cut_panorama

log = logging.getLogger(__name__)

# --- helpers ----------------------------------------------------------------------------


def cube_faces_from_equirect(pano: np.ndarray, size: int) -> dict[str, np.ndarray]:
    """Six S x S faces (planetcal.tasks.imagery.providers.pano_math's orientation) sampled from an
    equirectangular panorama (H, 2H, 3); bilinear, columns wrapping at the seam."""
    h, w = pano.shape[:2]
    u, v = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    padded = np.concatenate([pano[:, -2:], pano, pano[:, :2]], axis=1)
    out = {}
    for f in FACES:
        src = equirect_from_ray(ray_from_cube_face(f, uv, size), w, h)
        mx = (src[:, 0] - 0.5 + 2.0).reshape(size, size).astype(np.float32)
        my = (src[:, 1] - 0.5).reshape(size, size).astype(np.float32)
        out[f] = cv2.remap(padded, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out


def _records(folder: Path) -> list[tuple[ImageryRecord, Path]]:
    from planetcal.tasks.imagery.providers.local import LocalProvider

    prov = LocalProvider(folder)
    assert not prov.errors, prov.errors
    return [(r, Path(r.uri or "")) for r in prov.records]


def cubemap_folder(world: Path, dest: Path) -> Path:
    """A local-provider folder with the world's panoramas as ``cubemap`` strips (S, 6S):
    faces side by side in :data:`FACES` order, S = W / 4, same names, GPS and heading."""
    src = world / "imagery"
    (dest / "images").mkdir(parents=True, exist_ok=True)
    with (src / "images.csv").open() as fp:
        rows = list(csv.DictReader(fp))
    for row in rows:
        if row["camera_type"] != "spherical":
            continue
        pano = np.asarray(Image.open(src / "images" / row["name"]).convert("RGB"))
        faces = cube_faces_from_equirect(pano, pano.shape[1] // 4)
        strip = np.concatenate([faces[f] for f in FACES], axis=1)
        Image.fromarray(strip).save(dest / "images" / row["name"], quality=95)
        row["camera_type"] = "cubemap"
    with (dest / "images.csv").open("w", newline="") as fp:
        wr = csv.DictWriter(fp, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows([r for r in rows if r["camera_type"] == "cubemap"])
    return dest


def world_with_photos(n_photos: int, seed: int = 0) -> Path:
    """The ``tiny`` world with ``n_photos`` perspective street photos (EXIF GPS, compass,
    focal), cached by :func:`tests.synth_cache.synth_world`."""
    from tests.synth_cache import synth_world

    return synth_world("tiny", seed, photos=n_photos)


def site_figures(site_dir: Path, world: Path) -> dict[str, Any]:
    """Panorama centre, scale and road-plane errors of a site model against the world's
    ground truth (as in test_reconstruct_e2e), plus the photos' registration."""
    from planetcal.tasks.sfm.site_model import SiteModel

    model = SiteModel.load(site_dir)
    gt = json.loads((world / "ground_truth.json").read_text())["sites"][0]
    o = gt["origin"]
    gt_frame = EnuFrame(o["lat"], o["lon"], o["alt"])

    def to_gt(p: np.ndarray) -> np.ndarray:
        return gt_frame.enu_from_ecef(model.frame.ecef_from_enu(p))

    rec = model.reconstruction
    est = {
        img.name.split("/", 1)[1]: np.asarray(img.projection_center()).ravel()
        for img in rec.images.values()
        if img.has_pose and img.name.startswith("v00/")
    }
    panos = {p["name"]: p for p in gt["panoramas"]}
    names = sorted(set(est) & set(panos))
    E = to_gt(np.array([est[n] for n in names]))
    T = np.array([panos[n]["position_enu"] for n in names])
    gps = np.array(
        [
            gt_frame.enu_from_wgs84(*(panos[n]["reported"][k] for k in ("lat", "lon", "alt")))[0]
            for n in names
        ]
    )
    i, j = np.triu_indices(len(names), 1)
    scale = np.linalg.norm(E[i] - E[j], axis=1) / np.linalg.norm(T[i] - T[j], axis=1)
    n, d = model.plane
    n_gt = np.array(gt["road_plane_enu"]["normal"])
    est_site = np.array([est[nm] for nm in names])
    fig: dict[str, Any] = {
        "panoramas_registered": len(names),
        "scale_error": float(np.median(scale) - 1.0),
        "centre_rmse_m": float(np.sqrt(np.mean(np.sum((E - T)[:, :2] ** 2, axis=1)))),
        "gps_rmse_m": float(np.sqrt(np.mean(np.sum((gps - T)[:, :2] ** 2, axis=1)))),
        "normal_error_deg": float(np.degrees(np.arccos(min(1.0, float(n @ n_gt))))),
        "camera_height_error_m": float(np.median(est_site @ n + d) - np.median(T[:, 2])),
    }
    photos = {p["name"]: p for p in gt.get("street_photos", [])}
    if photos:
        reg = {
            img.name.split("/", 1)[1]: img
            for img in rec.images.values()
            if img.has_pose and img.name.startswith("photo/")
        }
        errs, focal = [], []
        for name, img in reg.items():
            c = to_gt(np.asarray(img.projection_center()).reshape(1, 3))[0]
            errs.append(float(np.linalg.norm(c - np.array(photos[name]["position_enu"]))))
            focal.append(float(img.camera.params[0]) / photos[name]["intrinsics"]["fx"] - 1.0)
        fig.update(
            photos_total=len(photos),
            photos_registered=len(reg),
            photo_centre_error_m=errs,
            photo_focal_error=focal,
        )
    return fig


def _cfg() -> Any:
    from planetcal.tasks.sfm.config import PRESETS

    return PRESETS["small"]


# --- cube faces -> the rig's views -------------------------------------------------------


def _tile_shifts(a: np.ndarray, b: np.ndarray, tiles: int = 4) -> np.ndarray:
    """Sub-pixel shifts (tiles*tiles, 2) between two grey images, tile by tile (phase
    correlation): a rotation or scale between them shows as shifts that vary over tiles."""
    h, w = a.shape
    out = []
    win = cv2.createHanningWindow((w // tiles, h // tiles), cv2.CV_64F)
    for ty in range(tiles):
        for tx in range(tiles):
            sl = np.s_[
                ty * h // tiles : (ty + 1) * h // tiles, tx * w // tiles : (tx + 1) * w // tiles
            ]
            (dx, dy), resp = cv2.phaseCorrelate(
                a[sl].astype(np.float64), b[sl].astype(np.float64), win
            )
            # Textureless tiles (sky, a plain wall) give no reliable peak: leave them out.
            if resp > 0.3:
                out.append((dx, dy))
    return np.array(out).reshape(-1, 2)


def test_views_cut_from_cube_faces_equal_views_cut_from_the_panorama():
    from tests.synth_cache import synth_world

    world = synth_world("tiny", 0)
    rows = list(csv.DictReader((world / "imagery" / "images.csv").open()))
    row = next(r for r in rows if r["camera_type"] == "spherical")
    pano = np.asarray(Image.open(world / "imagery" / "images" / row["name"]).convert("RGB"))
    heading = float(row["heading_deg"])
    cut = CUT_PRESETS["small"]
    faces = cube_faces_from_equirect(pano, pano.shape[1] // 4)
    strip = np.concatenate([faces[f] for f in FACES], axis=1)
    rec = ImageryRecord("local", row["name"], 0.0, 0.0, camera_type="cubemap", heading_deg=heading)
    from_cube = cut_panorama(strip, rec, cut)
    from_pano = cut_equirectangular(pano, cut, heading)
    assert len(from_cube) == len(from_pano) == cut.views_per_panorama
    worst_shift, worst_diff = 0.0, 0.0
    for vc, ve in zip(from_cube, from_pano, strict=True):
        np.testing.assert_allclose(vc.world_from_view, ve.world_from_view, atol=1e-12)
        assert vc.valid.all()
        gc = cv2.cvtColor(np.asarray(vc.image), cv2.COLOR_RGB2GRAY).astype(np.float64)
        ge = cv2.cvtColor(np.asarray(ve.image), cv2.COLOR_RGB2GRAY).astype(np.float64)
        shifts = _tile_shifts(gc, ge)
        assert len(shifts) >= 4
        # Sub-pixel agreement in the bulk (phase correlation itself scatters by ~0.1 px
        # on weakly textured tiles, so single tiles get a looser bound).
        worst_shift = max(worst_shift, float(np.median(np.abs(shifts))))
        assert np.abs(shifts).max() < 0.35, shifts
        # Two resamplings (panorama -> face -> view) blur a little more than one.
        worst_diff = max(worst_diff, float(np.mean(np.abs(gc - ge))))
    log.info(
        "cube vs equirect views: worst median tile shift %.3f px, mean |diff| %.2f",
        worst_shift,
        worst_diff,
    )
    assert worst_shift < 0.1, worst_shift
    assert worst_diff < 4.0, worst_diff
    # A wrong face orientation is caught: swap two faces and the views no longer agree.
    wrong = dict(faces, left=faces["right"], right=faces["left"])
    strip_w = np.concatenate([wrong[f] for f in FACES], axis=1)
    bad = cut_panorama(strip_w, rec, cut)
    diffs = [
        float(np.mean(np.abs(b.image.astype(float) - e.image.astype(float))))
        for b, e in zip(bad, from_pano, strict=True)
    ]
    assert max(diffs) > 5 * worst_diff


def test_cube_strip_layout_and_bad_cube_maps(tmp_path: Path):
    faces = {f: np.full((8, 8, 3), k, np.uint8) for k, f in enumerate(FACES)}
    order = ("right", "front", "back", "left", "up", "down")
    strip = np.concatenate([faces[f] for f in order], axis=1)
    got = cube_faces_from_strip(strip, order)
    assert all(int(got[f][0, 0, 0]) == k for k, f in enumerate(FACES))
    rec = ImageryRecord("bing", "1", 0.0, 0.0, camera_type="cubemap", extra={"face_order": order})
    assert cube_face_order(rec) == order
    with pytest.raises(ValueError, match="six square faces"):
        cube_faces_from_strip(strip[:, :40])
    # A cube map that is not 6:1 is skipped with its reason; a good one is a panorama.
    good, bad = tmp_path / "good.png", tmp_path / "bad.png"
    Image.fromarray(strip).save(good)
    Image.fromarray(strip[:, :40]).save(bad)
    usable, skipped = _check_inputs(
        [
            (ImageryRecord("local", "g", 1.0, 2.0, camera_type="cubemap"), good),
            (ImageryRecord("local", "b", 1.0, 2.0, camera_type="cubemap"), bad),
        ]
    )
    assert [u.kind for u in usable] == ["panorama"]
    assert [s["image_id"] for s in skipped] == ["b"]
    assert "not six square faces" in skipped[0]["reason"]


# --- end to end ---------------------------------------------------------------------------


@pytest.mark.slow
def test_cubemap_site_registers_like_the_equirectangular_one(tmp_path: Path):
    from planetcal.tasks.sfm.reconstruct import reconstruct_site
    from tests.synth_cache import synth_world

    world = synth_world("tiny", 0)
    images = _records(cubemap_folder(world, tmp_path / "cube"))
    assert {r.camera_type for r, _ in images} == {"cubemap"}
    res = reconstruct_site(images, tmp_path / "site", _cfg())
    assert res.status == "ok", res.reason
    fig = site_figures(res.site_dir, world)
    log.info("cube-map tiny-world figures: %s", fig)
    assert res.stats["panoramas"] == 6 and res.stats["photos"] == 0
    assert res.stats["views_registered"] >= 0.95 * res.stats["views_total"]
    assert fig["panoramas_registered"] == 6
    # The equirectangular run's targets (test_reconstruct_e2e): 1 % scale (2 % bound),
    # centres no worse than GPS, level plane, camera height within 10 cm.
    assert abs(fig["scale_error"]) <= 0.02, fig
    assert fig["centre_rmse_m"] <= fig["gps_rmse_m"] + 0.1, fig
    assert fig["normal_error_deg"] <= 0.5, fig
    assert abs(fig["camera_height_error_m"]) <= 0.1, fig


@pytest.mark.slow
def test_panoramas_and_street_photos_reconstruct_together(tmp_path: Path):
    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider
    from planetcal.tasks.sfm.reconstruct import reconstruct_site

    world = world_with_photos(6)
    prov = SyntheticProvider(world)
    images = [(r, Path(r.uri or "")) for r in prov.records]
    photos = [r for r, _ in images if r.camera_type == "perspective"]
    assert len(photos) == 6
    # The photos' intrinsics come from EXIF: a prior to refine, not a known camera.
    assert all(r.fx is not None and r.extra.get("intrinsics_source") == "exif" for r in photos)
    res = reconstruct_site(images, tmp_path / "site", _cfg())
    assert res.status == "ok", res.reason
    fig = site_figures(res.site_dir, world)
    log.info("panoramas + photos figures: %s; registration %s", fig, res.stats.get("registration"))
    assert res.stats["photos"] == 6
    assert fig["panoramas_registered"] == 6
    # On this world (seed 0) 1 of the 6 photos registers: the other five face facades a
    # few metres away from the sidewalk and have at most 17 raw SIFT matches with ANY
    # panorama view (checked exhaustively), a feature limit rather than a pairing one.
    assert fig["photos_registered"] >= 1, fig
    # A registered photo is placed by SfM within its phone GPS error (sigma 3 m per axis)
    # and its EXIF focal (rounded 35 mm equivalent) is refined to within 3 %.
    assert max(fig["photo_centre_error_m"]) < 2.5, fig
    assert float(np.max(np.abs(fig["photo_focal_error"]))) < 0.03, fig
    # The site still meets the panoramas-only targets.
    assert abs(fig["scale_error"]) <= 0.02, fig
    assert fig["centre_rmse_m"] <= fig["gps_rmse_m"] + 0.1, fig
    assert fig["normal_error_deg"] <= 0.5, fig
    assert abs(fig["camera_height_error_m"]) <= 0.1, fig


# --- the tilted ring -------------------------------------------------------------------


def test_tilted_ring_views_join_the_rig_and_register(tmp_path: Path):
    """Panoramas cut into the level ring plus 4 views pitched 40 degrees down (the
    default preset's cut): one rig frame of 16 views per panorama, registered, the
    site's figures as good as the level ring's targets, and the site tells its tilted
    views apart by their registered pose."""
    import dataclasses

    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider
    from planetcal.tasks.sfm.reconstruct import reconstruct_site
    from planetcal.tasks.sfm.site_model import SiteModel
    from tests.synth_cache import synth_world

    world = synth_world("tiny", 0)
    images = [(r, Path(r.uri or "")) for r in SyntheticProvider(world).records]
    cfg = _cfg()
    cfg = cfg.with_(cut=dataclasses.replace(cfg.cut, down_views=4, down_pitch_deg=-40.0))
    res = reconstruct_site(images, tmp_path / "site", cfg)
    assert res.status == "ok", res.reason
    assert res.stats["views_total"] == 6 * 16
    assert res.stats["views_registered"] >= 0.95 * res.stats["views_total"]
    doc = json.loads((res.site_dir / "site.json").read_text())
    assert doc["rig"]["num_views"] == 16
    fig = site_figures(res.site_dir, world)
    log.info("tilted-ring tiny-world figures: %s", fig)
    assert fig["panoramas_registered"] == 6
    assert abs(fig["scale_error"]) <= 0.02, fig
    assert fig["normal_error_deg"] <= 0.5, fig
    assert abs(fig["camera_height_error_m"]) <= 0.1, fig
    site = SiteModel.load(res.site_dir)
    tilted = site.views_below_pitch(-20.0)
    registered = {n for n, v in doc["views"].items() if v["registered"]}
    want = {n for n in registered if int(n[1:3]) >= 12}
    assert tilted == want and len(want) >= 0.9 * 6 * 4
    assert not set(site.retrieve(site.features(sorted(want)[0]), 10, tilted)) & tilted
