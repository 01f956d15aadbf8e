"""The site's COLMAP database: one camera per rig sensor or photo, the views' keypoints,
their raw matches and the rig configuration, written for verification and mapping."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.sfm.config import ReconstructionConfig
from planetcal.tasks.sfm.features import Features
from planetcal.tasks.sfm.views import _View


def _colmap_keypoints(f: Features) -> NDArray[np.float32]:
    # COLMAP's keypoints use the same +0.5 pixel-centre convention as ours.
    return np.ascontiguousarray(f.keypoints[:, :2], dtype=np.float32)


def build_database(
    db_path: Path,
    views: list[_View],
    matches: dict[tuple[str, str], NDArray[np.int64]],
    cfg: ReconstructionConfig,
) -> dict[str, int]:
    """Write cameras (one per view), images, keypoints, raw matches and the rig config.

    Returns image name -> database image id.
    """
    import pycolmap

    ids: dict[str, int] = {}
    # One camera per rig sensor (view index j, shared by all panoramas: apply_rig_config
    # needs one camera per image prefix) and one per photo.
    sensor_cams: dict[int, int] = {}
    with pycolmap.Database.open(db_path) as db:
        for v in views:
            intr = v.intrinsics
            if v.rig_index is not None and v.rig_index in sensor_cams:
                cam_id = sensor_cams[v.rig_index]
            else:
                if v.intrinsics_known:
                    cam = pycolmap.Camera.create_from_model_name(
                        0, "PINHOLE", intr.fx, intr.width, intr.height
                    )
                    cam.params = [intr.fx, intr.fy, intr.cx, intr.cy]
                else:
                    cam = pycolmap.Camera.create_from_model_name(
                        0, "SIMPLE_RADIAL", intr.fx, intr.width, intr.height
                    )
                    cam.params = [intr.fx, intr.cx, intr.cy, 0.0]
                cam.has_prior_focal_length = True
                cam_id = db.write_camera(cam)
                if v.rig_index is not None:
                    sensor_cams[v.rig_index] = cam_id
            image = pycolmap.Image(name=v.name, camera_id=cam_id)
            iid = db.write_image(image)
            ids[v.name] = iid
            db.write_keypoints(iid, _colmap_keypoints(v.features))
        for (a, b), m in matches.items():
            if len(m) >= cfg.min_matches:
                db.write_matches(ids[a], ids[b], np.ascontiguousarray(m, dtype=np.uint32))
        rig_configs = []
        if cfg.use_rig and any(v.rig_index is not None for v in views):
            rig_cams = []
            for j in range(cfg.cut.views_per_panorama):
                # cam_from_rig = view_j <- view_0 (the reference), a pure rotation.
                R_rig_from_view = cfg.cut.rig_from_view(j)
                rig_cams.append(
                    pycolmap.RigConfigCamera(
                        ref_sensor=j == 0,
                        image_prefix=f"v{j:02d}/",
                        cam_from_rig=None
                        if j == 0
                        else pycolmap.Rigid3d(pycolmap.Rotation3d(R_rig_from_view.T), np.zeros(3)),
                    )
                )
            rig_configs.append(pycolmap.RigConfig(cameras=rig_cams))
        pycolmap.apply_rig_config(rig_configs, db)
    return ids
