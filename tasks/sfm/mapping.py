"""Two-view verification and rig-constrained incremental mapping (pycolmap), and the final
adjustment of photos' unknown intrinsics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.config import ReconstructionConfig
from planetcal.tasks.sfm.views import _View

log = get_logger(__name__)


def verification_options(cfg: ReconstructionConfig) -> Any:
    """COLMAP's two-view geometry options for the site's pairs, from ``cfg``."""
    import pycolmap

    tv = pycolmap.TwoViewGeometryOptions()
    tv.min_num_inliers = cfg.min_matches
    tv.ransac.random_seed = cfg.seed
    tv.ransac.max_num_trials = cfg.verification_max_trials
    tv.ransac.min_num_trials = cfg.verification_min_trials
    return tv


def mapping_options(cfg: ReconstructionConfig, has_photos: bool) -> Any:
    """COLMAP's incremental mapping options from ``cfg``; ``has_photos``: the site has
    street photos (views with no rig index), which need laxer initial-pair rules."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.mapping_threads
    opts.random_seed = cfg.seed
    opts.min_model_size = 3
    opts.multiple_models = True
    opts.max_runtime_seconds = int(cfg.max_mapping_seconds)
    opts.ba_local_max_num_iterations = cfg.local_ba_max_iterations
    opts.ba_local_max_refinements = cfg.ba_local_max_refinements
    opts.ba_global_max_refinements = cfg.ba_global_max_refinements
    opts.ba_global_frames_ratio = cfg.ba_global_growth_ratio
    opts.ba_global_points_ratio = cfg.ba_global_growth_ratio
    opts.ba_refine_principal_point = False
    opts.ba_refine_sensor_from_rig = False
    opts.extract_colors = cfg.write_views
    # Intrinsics stay fixed while mapping (street photos driving forward fragment when
    # focal lengths float); unknown photo intrinsics are refined in a final adjustment.
    opts.ba_refine_focal_length = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    if has_photos:
        # Street photos are often taken driving forward: allow forward motion and small
        # triangulation angles for the initial pair (COLMAP's defaults reject both), and
        # register images on fewer inliers.
        opts.mapper.init_max_forward_motion = 0.999
        opts.mapper.init_min_tri_angle = 2.0
        opts.mapper.init_min_num_inliers = 50
        opts.mapper.abs_pose_min_num_inliers = 15
        opts.mapper.abs_pose_min_inlier_ratio = 0.1
    return opts


def verify_and_map(
    work: Path,
    db_path: Path,
    pairs: list[tuple[str, str]],
    views: list[_View],
    cfg: ReconstructionConfig,
) -> Any:
    """Geometric verification, then incremental mapping; returns the largest model or None."""
    import pycolmap

    pairs_path = work / "pairs.txt"
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    pycolmap.verify_matches(db_path, pairs_path, verification_options(cfg))
    opts = mapping_options(cfg, any(v.rig_index is None for v in views))
    with pycolmap.Database.open(db_path) as db:
        _, inliers = db.read_two_view_geometry_num_inliers()
    good = [n for n in inliers if n >= cfg.min_matches]
    log.info(
        "geometric verification: %d of %d pairs verified, mean %.0f inliers",
        len(good),
        len(pairs),
        float(np.mean(good)) if good else 0.0,
    )
    out = work / "sparse"
    out.mkdir()
    # The views' JPEGs (:func:`planetcal.tasks.sfm.views.save_view`): with ``cfg.write_views`` COLMAP
    # reads each registered view at image_dir/<image name> for the points' colours.
    image_dir = work / "views"
    image_dir.mkdir(exist_ok=True)
    recs = pycolmap.incremental_mapping(db_path, image_dir, out, opts)
    if not recs:
        return None
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    unknown = {v.name for v in views if not v.intrinsics_known}
    if unknown:
        refine_photo_intrinsics(best, unknown, cfg.mapping_threads)
    log.info("mapping: %d model(s), largest %s", len(recs), best.summary().replace("\n", " "))
    return best


def refine_photo_intrinsics(rec: Any, unknown_names: set[str], num_threads: int = 1) -> None:
    """Global bundle adjustment refining focal and k1 of the cameras of ``unknown_names``
    (photos with EXIF-only or no intrinsics); every other camera stays constant. On
    ``num_threads`` as the mapping (Ceres's default is every core, whose partial sums
    make the result differ from run to run)."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.ceres.solver_options.num_threads = num_threads
    ba.refine_focal_length = True
    ba.refine_extra_params = True
    ba.refine_principal_point = False
    ba.refine_sensor_from_rig = False
    ba.print_summary = False
    conf = pycolmap.BundleAdjustmentConfig()
    free: set[int] = set()
    for img in rec.images.values():
        if img.has_pose:
            conf.add_image(img.image_id)
            if img.name in unknown_names:
                free.add(img.camera_id)
    for cam_id in rec.cameras:
        if cam_id not in free:
            conf.set_constant_cam_intrinsics(cam_id)
    conf.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    before = {c: float(rec.cameras[c].params[0]) for c in free}
    pycolmap.create_default_bundle_adjuster(ba, conf, rec).solve()
    log.info(
        "refined intrinsics of %d photo camera(s); focal before -> after, e.g. %s",
        len(free),
        {
            c: (round(before[c], 1), round(float(rec.cameras[c].params[0]), 1))
            for c in sorted(free)[:3]
        },
    )
