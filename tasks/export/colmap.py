"""A site model as a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``)
with the site's traffic cameras registered in it.

The site's reconstruction is in its ENU metres (``SiteModel.reconstruction``); each
traffic camera is added as an ``OPENCV`` camera (COLMAP and planetcal share the pixel
convention, centres at +0.5, so the parameters are the record's) and an image named
``traffic/<camera_id>`` posed ``cam_from_world`` = the record's pose in that frame. The
traffic images have no 2D points: they are registered, not triangulated.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks.export.opencv import intrinsics_from_record
from planetcal.tasks.log import get_logger
from planetcal.tasks.record import CalibrationRecord, pose_from_record

log = get_logger(__name__)

TRAFFIC_PREFIX = "traffic/"


def traffic_image_name(camera_id: str) -> str:
    return f"{TRAFFIC_PREFIX}{camera_id}"


def add_traffic_camera(reconstruction: Any, rec: CalibrationRecord, frame: Any) -> int:
    """Add ``rec``'s camera and posed image to ``reconstruction`` (a pycolmap
    Reconstruction in the ENU frame ``frame``); returns the new image id."""
    import pycolmap

    cam = intrinsics_from_record(rec)
    R_ecef, t_ecef = pose_from_record(rec)
    R, t = frame.cam_from_enu(R_ecef, t_ecef)  # the record's pose in the site's frame
    camera_id = max(reconstruction.cameras, default=0) + 1
    image_id = max(reconstruction.images, default=0) + 1
    camera = pycolmap.Camera(
        model="OPENCV", width=cam.width, height=cam.height, params=cam.colmap_params,
        camera_id=camera_id,
    )  # fmt: skip
    reconstruction.add_camera_with_trivial_rig(camera)
    image = pycolmap.Image(
        name=traffic_image_name(rec.camera_id), camera_id=camera_id, image_id=image_id
    )
    pose = pycolmap.Rigid3d(np.hstack([np.asarray(R), np.asarray(t).reshape(3, 1)]))
    reconstruction.add_image_with_trivial_frame(image, pose)
    return int(image_id)


def write_colmap_model(site_dir: Path, records: Sequence[CalibrationRecord], out_dir: Path) -> Path:
    """Write the site model of ``site_dir`` with ``records``' cameras registered in it as a
    COLMAP text model in ``out_dir``; returns ``out_dir``. Records without intrinsics or
    pose are left out with a warning; ValueError if none is left."""
    from planetcal.tasks.sfm.site_model import SiteModel

    site = SiteModel.load(site_dir)
    reconstruction = site.reconstruction
    added = 0
    for rec in records:
        try:
            add_traffic_camera(reconstruction, rec, site.frame)
            added += 1
        except ValueError as e:
            log.warning("camera %s left out of the COLMAP model: %s", rec.camera_id, e)
    if not added:
        raise ValueError(f"no camera of site {site_dir} has a calibration to register")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    reconstruction.write_text(str(out))
    return out
