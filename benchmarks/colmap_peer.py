"""The peer: COLMAP's own panorama pipeline on the same imagery, as a user would run it.

pycolmap 4.2.1 ships ``pycolmap.panorama`` (the ``panorama_sfm`` example as a module). Its
``reconstruct`` hard-codes the render options (4 yaws x 3 pitches, or a 4-face cube), so
the paper-like recipe -- 12 yaw views at pitch 0, 90 degrees FoV -- is assembled from the
same module's pieces, step for step as ``run_perspective`` does: render the views with
``PanoProcessor`` (which also writes COLMAP's wedge masks: each panorama pixel is
extracted in one view only, the +-15 degree wedge nearest the view's axis, so that
neighbouring views share few features), SIFT extraction per rig sensor folder,
``apply_rig_config``, sequential (or exhaustive) matching with rig verification and no
pairs inside one frame, incremental mapping with fixed rig and intrinsics.

Then what a user adds to get metres: a plain Sim3 to the panoramas' reported GPS with
``pycolmap.align_reconstruction_to_locations`` (targets shifted away from the origin
first: it can fail with few positions centred on the origin), and the road plane with
our :func:`planetcal.tasks.sfm.ground_plane.fit_ground_plane` (with a wider tilt and height band than
ours: see ``PeerConfig.ground``). The result is written as a site model
(:mod:`planetcal.tasks.sfm.site_model` layout, COLMAP's own keypoints and descriptors), so the SAME
localization and evaluation as ours run on it unchanged.

    .venv/bin/python -m benchmarks.colmap_peer --world DIR --out DIR [--matcher exhaustive]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.profiling import Profiler, stage
from planetcal.tasks.sfm.features.base import FeatureConfig, Features
from planetcal.tasks.sfm.georegister import rotation_between
from planetcal.tasks.sfm.ground_plane import GroundPlaneConfig, fit_ground_plane
from planetcal.tasks.sfm.retrieval import RetrievalConfig, RetrievalIndex

log = get_logger("benchmarks.colmap_peer")

# COLMAP stores SIFT descriptors as uint8 of the unit-norm RootSIFT vector times 512; our
# SIFT (planetcal.tasks.sfm.features.sift) uses the float unit-norm RootSIFT vector: divide to compare.
COLMAP_DESCRIPTOR_SCALE = 512.0


@dataclass(frozen=True)
class PeerConfig:
    """The peer's recipe. Angles in degrees; ``localization_features`` is the feature
    config the camera frames are extracted with at localization (SIFT, like the peer)."""

    num_yaws: int = 12
    pitch_deg: float = 0.0
    hfov_deg: float = 90.0
    matcher: Literal["sequential", "exhaustive"] = "sequential"
    wedge_masks: bool = True  # COLMAP's recipe; False extracts whole views
    num_threads: int = 2
    seed: int = 0
    camera_height_m: float = 2.5  # only to place the ENU origin at road level, as ours
    align_max_error_m: float = 4.0
    min_common_images: int = 3
    # If the plain-Sim3 model yields no road plane, level it with gravity and retry.
    level_fallback: bool = True
    # Relaxed against ours (10 deg, +-1 m, 30 inliers): a plain GPS Sim3 tilts the model
    # (GPS altitude is the worst coordinate), and a user would take the road plane the
    # points give; the tilt then shows in the distance errors instead of rejecting the site.
    ground: GroundPlaneConfig = field(
        default_factory=lambda: GroundPlaneConfig(
            max_tilt_deg=30.0, height_band_m=2.5, min_inliers=15
        )  # fmt: skip
    )
    localization_features: FeatureConfig = field(default_factory=lambda: FeatureConfig(name="sift"))


@dataclass
class PeerResult:
    status: Literal["ok", "rejected"]
    reason: str
    site_dir: Path
    stats: dict[str, Any] = field(default_factory=dict)


def _safe(name: str) -> str:
    return "".join(c if (c.isalnum() or c in "._-") else "_" for c in name) or "pano"


def origin_of(images: list[tuple[ImageryRecord, Path]], camera_height_m: float) -> EnuFrame:
    """Mean reported GPS, at road level below the mean altitude (as our reconstruction)."""
    lat = float(np.mean([r.lat for r, _ in images]))
    lon = float(np.mean([r.lon for r, _ in images]))
    alts = [r.alt for r, _ in images if r.alt is not None]
    alt = float(np.mean(alts)) - camera_height_m if alts else 0.0
    return EnuFrame(lat, lon, alt)


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t for (N, 3) point sets (N >= 3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sv, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.eye(3)
    if np.linalg.det(u @ vt) < 0:
        d[2, 2] = -1
    R = u @ d @ vt
    s = float(np.trace(np.diag(sv) @ d) / max(np.mean(np.sum(a * a, axis=1)), 1e-12))
    return s, R, mu_d - s * R @ mu_s


def model_up(rec: Any) -> np.ndarray:
    """Unit up direction (3,) of a reconstruction: minus the mean image-down axis of its
    registered views (panorama cuts at pitch 0 are levelled, so that is gravity)."""
    downs = [
        np.asarray(im.cam_from_world().rotation.matrix()).T @ np.array([0.0, 1.0, 0.0])
        for im in rec.images.values()
        if im.has_pose
    ]
    up = -np.mean(downs, axis=0)
    return np.asarray(up / max(float(np.linalg.norm(up)), 1e-12))


def model_tilt_deg(rec: Any) -> float:
    """Angle (degrees) between the model's up and ENU up after registration."""
    return float(np.degrees(np.arccos(np.clip(model_up(rec)[2], -1.0, 1.0))))


def _alt(r: ImageryRecord, frame: EnuFrame) -> float:
    return float(r.alt) if r.alt is not None else frame.alt_m


def _write_rejected(site_dir: Path, reason: str, stats: dict[str, Any]) -> PeerResult:
    from planetcal.tasks.sfm.site_model import write_site_atomically

    log.warning("peer site %s rejected: %s", site_dir, reason)
    write_site_atomically(site_dir, {"version": 1, "status": "rejected", "reason": reason,
                                     "stats": stats, "peer": "colmap_panorama"}, None)  # fmt: skip
    return PeerResult("rejected", reason, site_dir, stats)


def run_peer(
    images: list[tuple[ImageryRecord, Path]],
    out_dir: Path,
    cfg: PeerConfig = PeerConfig(),
    origin: EnuFrame | None = None,
) -> PeerResult:
    """COLMAP's panorama pipeline on ``images`` (spherical ones; others are skipped), then
    GPS Sim3 + road plane, written as a site model in ``out_dir`` (atomically).

    Stages are recorded in the current :class:`~planetcal.tasks.pipeline.profiling.Profiler`, if any, as
    cutting, extraction, matching, mapping, registration, plane, write. Never raises for
    the site's own failure: returns status ``rejected`` with the reason.
    """
    import pycolmap
    from pycolmap import panorama as pp

    from planetcal.tasks.sfm.site_model import ModelPayload, write_site_atomically

    out_dir = Path(out_dir)
    panos = [(r, Path(p)) for r, p in images if r.camera_type == "spherical"]
    stats: dict[str, Any] = {"panoramas": len(panos), "matcher": cfg.matcher,
                             "num_yaws": cfg.num_yaws, "wedge_masks": cfg.wedge_masks}  # fmt: skip
    if len(panos) < 2:
        return _write_rejected(out_dir, f"{len(panos)} panorama(s); the peer needs 2", stats)
    frame = origin or origin_of(panos, cfg.camera_height_m)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".peer-", dir=out_dir.parent) as tmp:
        work = Path(tmp)
        pano_dir, image_dir, mask_dir = work / "panos", work / "images", work / "masks"
        pano_dir.mkdir()
        rec_of: dict[str, ImageryRecord] = {}
        for r, p in panos:
            name = _safe(r.image_id) + p.suffix.lower()
            os.symlink(p.resolve(), pano_dir / name)
            rec_of[name] = r
        render = pp.PanoRenderOptions(
            num_steps_yaw=cfg.num_yaws, pitches_deg=(cfg.pitch_deg,),
            hfov_deg=cfg.hfov_deg, vfov_deg=cfg.hfov_deg,
        )  # fmt: skip
        with stage("cutting"):
            proc = pp.render_perspective_images(
                sorted(rec_of), pano_dir, image_dir, mask_dir, render, show_progress=False
            )
        rig_config = proc.rig_config
        cam = rig_config.cameras[0].camera
        assert cam is not None
        db_path = work / "database.db"
        with stage("extraction"):
            reader = pycolmap.ImageReaderOptions(
                camera_model=cam.model_name, camera_params=cam.params_to_string()
            )
            if cfg.wedge_masks:
                reader.mask_path = str(mask_dir)
            ext = pycolmap.FeatureExtractionOptions(use_gpu=False, num_threads=cfg.num_threads)
            pycolmap.extract_features(
                db_path, image_dir, reader_options=reader,
                camera_mode=pycolmap.CameraMode.PER_FOLDER, extraction_options=ext,
                device=pycolmap.Device.cpu,
            )  # fmt: skip
            with pycolmap.Database.open(db_path) as db:
                pycolmap.apply_rig_config([rig_config], db)
        with stage("matching"):
            mopts = pycolmap.FeatureMatchingOptions()
            mopts.use_gpu = False
            mopts.num_threads = cfg.num_threads
            mopts.rig_verification = True
            mopts.skip_image_pairs_in_same_frame = True
            if cfg.matcher == "sequential":
                pycolmap.match_sequential(
                    db_path, matching_options=mopts,
                    pairing_options=pycolmap.SequentialPairingOptions(),
                    device=pycolmap.Device.cpu,
                )  # fmt: skip
            else:
                pycolmap.match_exhaustive(db_path, matching_options=mopts,
                                          device=pycolmap.Device.cpu)  # fmt: skip
            with pycolmap.Database.open(db_path) as db:
                stats["pairs_matched"] = int(db.num_matched_image_pairs())
                stats["pairs_verified"] = int(db.num_verified_image_pairs())
                n_views = int(db.num_images())
        with stage("mapping"):
            opts = pycolmap.IncrementalPipelineOptions(
                num_threads=cfg.num_threads, random_seed=cfg.seed,
                ba_refine_sensor_from_rig=False, ba_refine_focal_length=False,
                ba_refine_principal_point=False, ba_refine_extra_params=False,
            )  # fmt: skip
            sparse = work / "sparse"
            sparse.mkdir()
            recs = pycolmap.incremental_mapping(db_path, image_dir, sparse, opts)
        stats["views_total"] = n_views
        stats["models"] = len(recs)
        if not recs:
            stats["views_registered"] = 0
            stats["registered_fraction"] = 0.0
            return _write_rejected(out_dir, "COLMAP mapping produced no model", stats)
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        reg_images = [im for im in rec.images.values() if im.has_pose]
        stats["views_registered"] = len(reg_images)
        stats["registered_fraction"] = len(reg_images) / max(1, n_views)
        stats["model_sizes_views"] = sorted(
            (r.num_reg_images() for r in recs.values()), reverse=True
        )
        by_pano: dict[str, Any] = {}
        for im in reg_images:
            by_pano.setdefault(proc.split_image_name(im.name)[1], im)
        stats["panoramas_registered"] = len(by_pano)
        if len(by_pano) < max(2, cfg.min_common_images):
            return _write_rejected(
                out_dir, f"only {len(by_pano)} panorama(s) in the largest model", stats
            )
        with stage("registration"):
            names = sorted(by_pano)
            gps = np.array(
                [
                    frame.enu_from_wgs84(rec_of[n].lat, rec_of[n].lon, _alt(rec_of[n], frame))[0]
                    for n in names
                ]
            )  # fmt: skip
            # Shift the targets off the origin (see the module docstring), undo after.
            shift = np.array([1000.0, 1000.0, 100.0])
            ransac = pycolmap.RANSACOptions()
            ransac.max_error = cfg.align_max_error_m
            ransac.random_seed = cfg.seed
            sim = pycolmap.align_reconstruction_to_locations(
                rec, [by_pano[n].name for n in names], gps + shift, cfg.min_common_images, ransac
            )
            centres_model = np.array(
                [np.asarray(by_pano[n].projection_center()).ravel() for n in names]
            )
            if sim is not None:
                scale = float(sim.scale)
                R = np.asarray(sim.rotation.matrix())
                t = np.asarray(sim.translation).ravel() - shift
                stats["align"] = "pycolmap.align_reconstruction_to_locations"
            else:  # what a user would fall back to: least squares on all positions
                scale, R, t = _umeyama(centres_model, gps)
                stats["align"] = "umeyama (pycolmap alignment failed)"
            rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
            centres = scale * centres_model @ R.T + t
            resid = np.linalg.norm(centres - gps, axis=1)
            stats["registration"] = {
                "scale": scale,
                "rmse_horizontal_m": float(
                    np.sqrt(np.mean(np.sum((centres - gps)[:, :2] ** 2, 1)))
                ),
                "rmse_vertical_m": float(np.sqrt(np.mean((centres - gps)[:, 2] ** 2))),
                "residuals_m": resid.tolist(),
            }
        tilt = model_tilt_deg(rec)
        stats["registration"]["model_tilt_deg"] = tilt
        with stage("plane"):
            pts = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
            plane = fit_ground_plane(pts, centres, cfg.ground)
            stats["levelled"] = False
            if not plane.ok and cfg.level_fallback:
                # The plain Sim3 left the model tilted (GPS altitudes): level it with the
                # panoramas' gravity about their centroid, as a careful user would, and
                # say so; the comparison then favours the peer, never us.
                stats["plane_plain_sim3"] = {"ok": False, "reason": plane.reason}
                R_fix = rotation_between(model_up(rec), np.array([0.0, 0.0, 1.0]))
                pivot = centres.mean(axis=0)
                t_fix = pivot - R_fix @ pivot
                rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(R_fix), t_fix))
                R, t = R_fix @ R, R_fix @ t + t_fix
                centres = centres @ R_fix.T + t_fix
                pts = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
                plane = fit_ground_plane(pts, centres, cfg.ground)
                stats["levelled"] = True
                stats["registration"]["model_tilt_after_levelling_deg"] = model_tilt_deg(rec)
        stats["points"] = int(rec.num_points3D())
        stats["plane"] = (
            plane.to_dict()
            if plane.ok
            else {"ok": False, "reason": plane.reason, "candidates": plane.candidates}
        )
        if not plane.ok:
            return _write_rejected(out_dir, f"road plane not found: {plane.reason}", stats)
        with stage("write"):
            feats: dict[str, Features] = {}
            w, h = int(cam.width), int(cam.height)
            with pycolmap.Database.open(db_path) as db:
                for im in db.read_all_images():
                    kp = np.asarray(db.read_keypoints(im.image_id), np.float32).reshape(-1, 6)
                    desc = np.asarray(db.read_descriptors(im.image_id).data, np.float32)
                    desc = desc.reshape(len(kp), -1) / COLMAP_DESCRIPTOR_SCALE
                    feats[im.name] = Features(
                        np.ascontiguousarray(kp[:, :2]), desc, np.ones(len(kp), np.float32), (w, h)
                    )
            names_all = sorted(feats)
            index = RetrievalIndex.build(
                names_all, [feats[n].descriptors for n in names_all], RetrievalConfig(seed=cfg.seed)
            )
            f = float(cam.params[0])
            intr = CameraIntrinsics(w, h, f, f, w / 2.0, h / 2.0).to_dict()
            reg_names = {im.name for im in reg_images}
            doc = {
                "version": 1,
                "status": "ok",
                "reason": "",
                "peer": "colmap_panorama",
                "origin": {"lat": frame.lat_deg, "lon": frame.lon_deg, "alt": frame.alt_m},
                "enu_from_model": {"scale": scale, "R": R.tolist(), "t": t.tolist()},
                "plane_enu": {
                    "normal": [float(x) for x in plane.normal],
                    "d": float(plane.d),
                    "rmse_m": plane.rmse_m,
                    "inliers": plane.inliers,
                },  # fmt: skip
                "stats": stats,
                "config": dataclasses.asdict(cfg),
                "feature_config": dataclasses.asdict(cfg.localization_features),
                "imagery": [
                    {
                        "provider": r.provider,
                        "image_id": r.image_id,
                        "captured_at": r.captured_at.isoformat() if r.captured_at else None,
                        "camera_type": r.camera_type,
                    }
                    for r, _ in panos
                ],  # fmt: skip
                "views": {
                    n: {
                        "image_id": rec_of[proc.split_image_name(n)[1]].image_id,
                        "group": proc.split_image_name(n)[1],
                        "kind": "panorama",
                        "rig_index": proc.split_image_name(n)[0],
                        "intrinsics": intr,
                        "registered": n in reg_names,
                    }
                    for n in names_all
                },
            }
            payload = ModelPayload(
                reconstruction=rec, features=feats, index=index, database=db_path
            )
            write_site_atomically(out_dir, doc, payload)
        shutil.rmtree(image_dir, ignore_errors=True)
    log.info("peer site %s: %d/%d views registered", out_dir, stats["views_registered"], n_views)
    return PeerResult("ok", "", out_dir, stats)


def main(argv: list[str] | None = None) -> int:
    from planetcal.tasks.log import configure

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--world", type=Path, required=True, help="a `planetcal synth` folder")
    ap.add_argument("--out", type=Path, required=True, help="site model folder to write")
    ap.add_argument("--site", default=None, help="site id (default: the first)")
    ap.add_argument("--matcher", choices=["sequential", "exhaustive"], default="sequential")
    args = ap.parse_args(argv)
    configure(logging.INFO)
    from benchmarks.site_speed import site_images

    images = site_images(args.world, args.site)
    with Profiler() as prof:
        res = run_peer(images, args.out, PeerConfig(matcher=args.matcher))
    log.info("peer: %s %s; stages %s", res.status, res.reason,
             {k: round(v["wall_s"], 1) for k, v in prof.to_dict()["stages"].items()})  # fmt: skip
    return 0 if res.status == "ok" else 1


if __name__ == "__main__":
    raise SystemExit(main())
