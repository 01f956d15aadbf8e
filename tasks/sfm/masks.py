"""Masks: where features may be taken, and which 3D points to keep.

No street-scene segmentation model ships in a registry package we can reach, so masking
is geometric and by consistency:

* **Geometric masks** per view (before feature extraction): image borders; the capture
  vehicle at the nadir (rays steeper than ``nadir_deg`` below the horizon); the sky
  (above the horizon, bright and textureless).
* **Dynamic objects** (after mapping): a 3D point must be seen from at least
  ``min_images`` distinct panoramas/photos, and, where the site has imagery from several
  capture dates (runs), from at least two of them. A parked car or a passing van is
  seen by one run only; the buildings, poles and road markings by all.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import FloatArray
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


@dataclass(frozen=True)
class MaskConfig:
    """Geometric mask and consistency settings; angles in degrees, sizes in pixels."""

    border_px: int = 8
    nadir_deg: float = 55.0
    sky: bool = True
    sky_min_elevation_deg: float = 2.0
    sky_min_brightness: float = 150.0
    sky_max_std: float = 6.0
    sky_window_px: int = 15
    min_images: int = 2
    require_two_dates: bool = True


def elevation_map(intr: CameraIntrinsics, world_from_view: FloatArray) -> FloatArray:
    """Elevation (H, W) in degrees above the horizon of every pixel centre's ray."""
    u = np.arange(intr.width) + 0.5
    v = np.arange(intr.height) + 0.5
    uu, vv = np.meshgrid(u, v)
    x = (uu - intr.cx) / intr.fx
    y = (vv - intr.cy) / intr.fy
    # z component (up) of world_from_view @ [x, y, 1], normalised.
    r = world_from_view[2]
    up = r[0] * x + r[1] * y + r[2]
    return np.asarray(np.degrees(np.arcsin(up / np.sqrt(x * x + y * y + 1.0))), dtype=np.float64)


def geometric_mask(
    image: NDArray[np.uint8],
    intr: CameraIntrinsics,
    world_from_view: FloatArray | None,
    cfg: MaskConfig,
    valid: NDArray[np.bool_] | None = None,
) -> NDArray[np.bool_]:
    """(H, W) bool, True where features are allowed. ``world_from_view`` None (a photo of
    unknown orientation) masks the borders only."""
    h, w = image.shape[:2]
    allowed = np.ones((h, w), bool) if valid is None else valid.copy()
    b = cfg.border_px
    if b > 0:
        allowed[:b] = allowed[-b:] = False
        allowed[:, :b] = allowed[:, -b:] = False
    if world_from_view is None:
        return allowed
    el = elevation_map(intr, world_from_view)
    allowed &= el > -cfg.nadir_deg
    if cfg.sky:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        g = gray.astype(np.float32)
        k = (cfg.sky_window_px, cfg.sky_window_px)
        mean = cv2.blur(g, k)
        std = np.sqrt(np.maximum(cv2.blur(g * g, k) - mean * mean, 0.0))
        sky = (
            (el > cfg.sky_min_elevation_deg)
            & (mean >= cfg.sky_min_brightness)
            & (std <= cfg.sky_max_std)
        )
        allowed &= ~sky
    return allowed


@dataclass
class ConsistencyReport:
    """Counts, and the removed points (N, 3) in the reconstruction's frame at filter time."""

    points_before: int
    points_after: int
    removed_single_image: int
    removed_single_date: int
    removed_xyz: FloatArray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    # The removed points seen from two or more panoramas, all of one capture date (a
    # subset of removed_xyz), in the model frame.
    single_date_xyz: FloatArray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if not k.endswith("_xyz")}


def filter_inconsistent_points(
    reconstruction: Any,
    group_of_image: Mapping[str, str],
    date_of_group: Mapping[str, str],
    cfg: MaskConfig,
) -> ConsistencyReport:
    """Delete 3D points of a pycolmap Reconstruction (in place) seen from fewer than
    ``cfg.min_images`` groups (panoramas/photos) or, when several capture dates exist,
    from a single date. ``group_of_image``: image name -> group; ``date_of_group``: group ->
    capture date (any string; one per run)."""
    names = {img_id: img.name for img_id, img in reconstruction.images.items()}
    dates_present = {date_of_group[g] for g in group_of_image.values() if g in date_of_group}
    multi_date = cfg.require_two_dates and len(dates_present) >= 2
    before = reconstruction.num_points3D()
    drop_img, drop_date = [], []
    for pid, pt in reconstruction.points3D.items():
        groups = {
            group_of_image.get(names[el.image_id], names[el.image_id]) for el in pt.track.elements
        }
        if len(groups) < cfg.min_images:
            drop_img.append(pid)
            continue
        if multi_date and len({date_of_group.get(g, "") for g in groups}) < 2:
            drop_date.append(pid)
    removed = np.array(
        [reconstruction.points3D[pid].xyz for pid in drop_img + drop_date], float
    ).reshape(-1, 3)
    for pid in drop_img + drop_date:
        reconstruction.delete_point3D(pid)
    rep = ConsistencyReport(
        before,
        reconstruction.num_points3D(),
        len(drop_img),
        len(drop_date),
        removed,
        removed[len(drop_img) :],
    )
    log.info("consistency filter: %s", rep.to_dict())
    return rep
