"""Cutting panoramas into a rig of perspective views (DESIGN.md, "The paper, in facts").

An equirectangular panorama (or six cube faces) becomes ``T`` pinhole views that share
the panorama's centre. View ``j`` looks at compass azimuth ``360 * j / T`` degrees
(yaw 0 is north: the provider's heading is applied when cutting) at the configured pitch,
levelled with the provider's pitch and roll, so every panorama yields the same rig: the
views differ from view 0 by fixed yaw rotations, whatever the panorama's heading.

Conventions follow :mod:`planetcal.tasks.geo`: camera axes x right, y down, z forward; pixel
centres at +0.5 (``cv2.remap`` addresses centres by integers, hence the ``-0.5``).

Speed: for a levelled panorama (provider pitch and roll 0, the usual case) view ``j`` is
view 0 of the panorama frame turned about the vertical by ``azimuth_j - heading``, and a
turn about the vertical is a horizontal shift of the equirectangular image. So the remap
grid of one (panorama size, view size, FoV, pitch) is computed once per process
(:func:`base_equirect_grid`) and every view of every panorama of that size samples it
with its own column offset, wrapped around the seam (:func:`equirect_view_maps`).
Panoramas with a provider pitch or roll take the direct path (:func:`direct_equirect_maps`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import (
    FloatArray,
    equirect_from_ray,
    rot_x,
    rot_y,
    world_from_cam_rotation,
    world_from_pano_rotation,
)
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

CUBE_FACES: tuple[str, ...] = ("front", "right", "back", "left", "up", "down")


@dataclass(frozen=True)
class PanoramaCutConfig:
    """How to cut a panorama: ``num_views`` yaws, field of view in degrees, size in pixels.

    ``hfov_deg`` is the horizontal field of view of every view; the vertical one follows
    from the aspect ratio (square pixels). ``pitch_deg`` is positive looking up.
    ``down_views`` > 0 adds a second ring of that many yaws at ``down_pitch_deg``: the
    level ring sees the road only at grazing angles from the capture height, the tilted
    ring sees it beside the vehicle at 20-60 degrees down, as a pole camera does. Views
    ``0 .. num_views - 1`` are the level ring, the rest the tilted one.
    """

    num_views: int = 12
    hfov_deg: float = 90.0
    width: int = 1024
    height: int = 1024
    pitch_deg: float = 0.0
    interpolation: str = "linear"  # "linear" or "cubic"
    down_views: int = 0
    down_pitch_deg: float = -40.0

    def __post_init__(self) -> None:
        if self.num_views < 1:
            raise ValueError(f"num_views must be >= 1, got {self.num_views}")
        if self.down_views < 0:
            raise ValueError(f"down_views must be >= 0, got {self.down_views}")
        if not -90.0 < self.down_pitch_deg < 0.0:
            raise ValueError(
                f"down_pitch_deg must be in (-90, 0) (looking down), got {self.down_pitch_deg}"
            )
        if not 0.0 < self.hfov_deg < 180.0:
            raise ValueError(f"hfov_deg must be in (0, 180), got {self.hfov_deg}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"view size too small: {self.width}x{self.height}")
        if self.interpolation not in ("linear", "cubic"):
            raise ValueError(
                f"interpolation must be 'linear' or 'cubic', got {self.interpolation!r}"
            )

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The exact pinhole of every view (no distortion, centred principal point)."""
        return CameraIntrinsics.from_fov(self.width, self.height, self.hfov_deg)

    @property
    def views_per_panorama(self) -> int:
        """Views cut from each panorama: both rings."""
        return self.num_views + self.down_views

    def view_azimuth_deg(self, j: int) -> float:
        """Compass azimuth of view ``j``'s optical axis, degrees clockwise from north."""
        if j < self.num_views:
            return 360.0 * j / self.num_views
        # Half a step off the level ring's first yaw, so the two rings' seams differ.
        return 360.0 * (j - self.num_views + 0.5) / self.down_views

    def view_pitch_deg(self, j: int) -> float:
        """Pitch of view ``j``'s optical axis, degrees, up +."""
        return self.pitch_deg if j < self.num_views else self.down_pitch_deg

    def world_from_view(self, j: int) -> FloatArray:
        """Rotation (3, 3) ENU <- view ``j`` (levelled; heading = its azimuth)."""
        return world_from_cam_rotation(self.view_azimuth_deg(j), -self.view_pitch_deg(j), 0.0)

    def rig_from_view(self, j: int) -> FloatArray:
        """Rotation (3, 3) view 0 (the rig's reference) <- view ``j``; the same for all panoramas."""
        return self.world_from_view(0).T @ self.world_from_view(j)


PRESETS: dict[str, PanoramaCutConfig] = {
    # The level ring and 4 views pitched 40 degrees down. The tilted views see the road
    # beside the capture track, which gives every benchmark site a road level under the
    # track, the capture-height scale cue: scale errors within 0.4 % against up to 2.2 %
    # with the level ring alone, for a third more views and pairs.
    "default": PanoramaCutConfig(down_views=4),
    # The paper's cuts: 12 yaws, 90 degrees horizontal FoV, 1920x1080.
    "paper": PanoramaCutConfig(width=1920, height=1080),
    # Matched to a 2048x1024 panorama's resolution (326 px/rad): for tests and small sites.
    # With the tilted ring, as the default: the road points near a camera that pin its
    # tilt are seen from the tilted views (without them a demo camera came out 1.5 deg
    # tilted, its distances up to 11 % off, and was accepted).
    "small": PanoramaCutConfig(width=640, height=640, down_views=4),
}


@dataclass
class PerspectiveView:
    """One perspective cut of a panorama.

    ``image``: (H, W, C) array of the input's dtype; ``valid``: (H, W) bool, False where the
    source had no pixels (never for equirectangular input); ``pano_from_view``: rotation
    (3, 3) panorama frame <- view; ``world_from_view``: ENU <- view (the provider's heading,
    pitch and roll applied).
    """

    index: int
    azimuth_deg: float
    intrinsics: CameraIntrinsics
    pano_from_view: FloatArray
    world_from_view: FloatArray
    image: NDArray[np.generic]
    valid: NDArray[np.bool_] = field(repr=False)


def view_rays(intr: CameraIntrinsics) -> FloatArray:
    """Unit rays (H, W, 3) in the view frame through every pixel centre of a pinhole."""
    u = np.arange(intr.width, dtype=np.float64) + 0.5
    v = np.arange(intr.height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def _interp(cfg: PanoramaCutConfig) -> int:
    return cv2.INTER_CUBIC if cfg.interpolation == "cubic" else cv2.INTER_LINEAR


# Columns copied from the other side of the seam on each side of the panorama (bicubic
# taps reach 2 pixels out). Rows must clamp at the poles, not wrap to the other pole, so
# cv2's BORDER_WRAP (which wraps rows too) is not used; the copy costs ~4 ms CPU per
# 4096 x 2048 panorama, a few % of cutting its 12 views.
_SEAM_PAD = 2


def direct_equirect_maps(
    pano_width: int,
    pano_height: int,
    intr: CameraIntrinsics,
    pano_from_view: FloatArray,
    rays: FloatArray | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """cv2.remap maps (H, W) float32 of one view, computed ray by ray (any rotation).

    ``rays`` (H * W, 3) are :func:`view_rays` of ``intr`` flattened, when the caller has
    them already (they are the same for every view of a rig).

    ``map_x`` is in [-0.5, pano_width - 0.5) and ``map_y`` in [-0.5, pano_height - 0.5],
    pixel centres at integers (the module's ``-0.5`` already applied); the caller adds
    the seam padding to ``map_x``.
    """
    if rays is None:
        rays = view_rays(intr).reshape(-1, 3)
    uv = equirect_from_ray(rays @ np.asarray(pano_from_view).T, pano_width, pano_height)
    map_x = (uv[:, 0] - 0.5).reshape(intr.height, intr.width).astype(np.float32)
    map_y = (uv[:, 1] - 0.5).reshape(intr.height, intr.width).astype(np.float32)
    return map_x, map_y


def _base_pano_from_view(pitch_deg: float) -> FloatArray:
    """Rotation (3, 3) panorama frame <- the view at yaw 0 (the panorama's centre column)
    and ``pitch_deg`` (up +) of a levelled panorama."""
    return world_from_pano_rotation(0.0).T @ world_from_cam_rotation(0.0, -pitch_deg, 0.0)


@lru_cache(maxsize=8)
def base_equirect_grid(
    pano_width: int,
    pano_height: int,
    view_width: int,
    view_height: int,
    hfov_deg: float,
    pitch_deg: float,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """cv2.remap maps (H, W) float32 of the yaw-0 view (looking at the centre column) of a
    levelled ``pano_width`` x ``pano_height`` panorama, as :func:`direct_equirect_maps`
    gives them. Cached per process (8 entries, 8 MB each at 1024 x 1024); read-only.
    """
    intr = CameraIntrinsics.from_fov(view_width, view_height, hfov_deg)
    map_x, map_y = direct_equirect_maps(
        pano_width, pano_height, intr, _base_pano_from_view(pitch_deg)
    )
    map_x.setflags(write=False)
    map_y.setflags(write=False)
    return map_x, map_y


def view_column_offset(pano_width: int, view_yaw_deg: float) -> float:
    """Equirectangular column shift (px, in [0, pano_width)) of a view turned by
    ``view_yaw_deg`` (clockwise, degrees) about the vertical of a levelled panorama:
    azimuth grows to the right at ``pano_width / 360`` px per degree."""
    return float(np.mod(view_yaw_deg / 360.0 * pano_width, pano_width))


def equirect_view_maps(
    pano_width: int,
    pano_height: int,
    cfg: PanoramaCutConfig,
    view_yaw_deg: float,
    view_pitch_deg: float | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """cv2.remap maps (H, W) float32 of the view at ``view_yaw_deg`` (the view's azimuth
    minus the panorama's heading, degrees) and ``view_pitch_deg`` (default: the level
    ring's ``cfg.pitch_deg``) of a levelled panorama, from the cached grid.

    The same maps as :func:`direct_equirect_maps` to within 1e-3 px (float32 rounding of
    the offset and the sum; the 0.1 px accuracy budget is 100 times that): ``map_x`` is
    the base grid shifted by :func:`view_column_offset` and wrapped into
    [-0.5, pano_width - 0.5). ``map_x`` is a new array; ``map_y`` is the cached one
    (read-only).
    """
    pitch = cfg.pitch_deg if view_pitch_deg is None else view_pitch_deg
    base_x, map_y = base_equirect_grid(
        pano_width, pano_height, cfg.width, cfg.height, cfg.hfov_deg, pitch
    )
    # float32 throughout: a float64 pass costs as much as the remap itself.
    map_x = base_x + np.float32(view_column_offset(pano_width, view_yaw_deg))
    # Both terms lie in [-0.5, W - 0.5) and [0, W): one conditional subtraction wraps.
    np.subtract(map_x, np.float32(pano_width), out=map_x, where=map_x >= pano_width - 0.5)
    return map_x, map_y


def pano_from_view_rotations(
    cfg: PanoramaCutConfig, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> list[FloatArray]:
    """Rotations (3, 3) panorama frame <- view ``j`` for a panorama's provider orientation."""
    world_from_pano = world_from_pano_rotation(heading_deg, pitch_deg, roll_deg)
    return [world_from_pano.T @ cfg.world_from_view(j) for j in range(cfg.views_per_panorama)]


def cut_equirectangular(
    pano: NDArray[np.generic],
    cfg: PanoramaCutConfig,
    heading_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
    use_cache: bool = True,
) -> list[PerspectiveView]:
    """Cut a full-resolution equirectangular panorama (H, 2H, C) into its
    ``cfg.views_per_panorama`` views.

    Angles in degrees are the provider's: compass heading of the centre column, pitch (up +)
    and roll of the panorama. Works for uint8 and float32 images (cv2.remap types).
    ``use_cache=False`` computes every view's grid ray by ray (the reference the cached,
    shifted grids are tested against); the views are the same either way.
    """
    if pano.ndim not in (2, 3):
        raise ValueError(f"panorama must be (H, W) or (H, W, C), got shape {pano.shape}")
    height, width = pano.shape[:2]
    if width != 2 * height:
        raise ValueError(
            f"panorama is {width}x{height}, not 2:1 equirectangular; give a full 360x180 image"
        )
    intr = cfg.intrinsics
    world_from_pano = world_from_pano_rotation(heading_deg, pitch_deg, roll_deg)
    # Only a levelled panorama's views are shifts of one grid; any pitch or roll tilts the
    # vertical, and those views are computed ray by ray.
    levelled = use_cache and pitch_deg == 0.0 and roll_deg == 0.0
    rays = None if levelled else view_rays(intr).reshape(-1, 3)
    # Columns wrap around the seam (_SEAM_PAD columns each side); rows clamp.
    pad = _SEAM_PAD
    padded = np.concatenate([pano[:, -pad:], pano, pano[:, :pad]], axis=1)
    views = []
    for j, pano_from_view in enumerate(
        pano_from_view_rotations(cfg, heading_deg, pitch_deg, roll_deg)
    ):
        if levelled:
            yaw = cfg.view_azimuth_deg(j) - heading_deg
            map_x, map_y = equirect_view_maps(width, height, cfg, yaw, cfg.view_pitch_deg(j))
        else:
            map_x, map_y = direct_equirect_maps(width, height, intr, pano_from_view, rays)
        # In place: map_x is this view's own array (never the cached grid).
        map_x += float(pad)
        image = cv2.remap(padded, map_x, map_y, _interp(cfg), borderMode=cv2.BORDER_REPLICATE)
        views.append(
            PerspectiveView(
                index=j,
                azimuth_deg=cfg.view_azimuth_deg(j),
                intrinsics=intr,
                pano_from_view=pano_from_view,
                world_from_view=world_from_pano @ pano_from_view,
                image=image,
                valid=np.ones((intr.height, intr.width), dtype=bool),
            )
        )
    return views


def pano_from_cube_face(face: str) -> FloatArray:
    """Rotation (3, 3) panorama frame <- cube face camera.

    Faces are 90-degree pinholes at the panorama centre: ``front`` looks along the
    panorama's heading, ``right``/``back``/``left`` at +90/180/270 degrees of azimuth,
    ``up`` with its image bottom toward the front, ``down`` with its image top toward the
    front (the usual cube-map layout, Bing Streetside's too).
    """
    table = {
        "front": np.eye(3),
        "right": rot_y(np.pi / 2),
        "back": rot_y(np.pi),
        "left": rot_y(3 * np.pi / 2),
        "up": rot_x(np.pi / 2),
        "down": rot_x(-np.pi / 2),
    }
    if face not in table:
        raise ValueError(f"unknown cube face {face!r}; expected one of {CUBE_FACES}")
    return np.asarray(table[face], dtype=np.float64)


def cut_cubemap(
    faces: Mapping[str, NDArray[np.generic]],
    cfg: PanoramaCutConfig,
    heading_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
) -> list[PerspectiveView]:
    """Six square cube faces (S, S, C), keyed by :data:`CUBE_FACES`, -> the same views.

    ``heading_deg`` is the compass azimuth of the ``front`` face. Each view pixel samples
    the face its ray hits; ``valid`` is False only where a face is missing.
    """
    sizes = {f: img.shape[:2] for f, img in faces.items()}
    unknown = set(faces) - set(CUBE_FACES)
    if unknown:
        raise ValueError(f"unknown cube faces {sorted(unknown)}; expected names from {CUBE_FACES}")
    if any(h != w for h, w in sizes.values()) or len({s for s in sizes.values()}) > 1:
        raise ValueError(f"cube faces must be square and of one size, got {sizes}")
    if not faces:
        raise ValueError("no cube faces given")
    size = next(iter(sizes.values()))[0]
    face_intr = CameraIntrinsics.from_fov(size, size, 90.0)
    intr = cfg.intrinsics
    rays = view_rays(intr).reshape(-1, 3)
    world_from_pano = world_from_pano_rotation(heading_deg, pitch_deg, roll_deg)
    sample = next(iter(faces.values()))
    views = []
    for j, pano_from_view in enumerate(
        pano_from_view_rotations(cfg, heading_deg, pitch_deg, roll_deg)
    ):
        rays_in_pano = rays @ pano_from_view.T
        # The face a ray hits is the one whose axis is closest to it.
        axes = np.stack([pano_from_cube_face(f)[:, 2] for f in CUBE_FACES])
        best = np.argmax(rays_in_pano @ axes.T, axis=1)
        out_shape = (intr.height, intr.width) + sample.shape[2:]
        image = np.zeros(out_shape, dtype=sample.dtype)
        valid = np.zeros((intr.height, intr.width), dtype=bool)
        for fi, face in enumerate(CUBE_FACES):
            sel = (best == fi).reshape(intr.height, intr.width)
            if face not in faces or not sel.any():
                continue
            r = rays_in_pano @ pano_from_cube_face(face)  # rays in the face frame
            z = np.where(r[:, 2] > 1e-9, r[:, 2], 1.0)
            u = r[:, 0] / z * face_intr.fx + face_intr.cx - 0.5
            v = r[:, 1] / z * face_intr.fy + face_intr.cy - 0.5
            sampled = cv2.remap(
                np.asarray(faces[face], dtype=sample.dtype),  # type: ignore[arg-type]
                u.reshape(intr.height, intr.width).astype(np.float32),
                v.reshape(intr.height, intr.width).astype(np.float32),
                _interp(cfg),
                borderMode=cv2.BORDER_REPLICATE,
            )
            image[sel] = sampled[sel]
            valid |= sel
        views.append(
            PerspectiveView(
                index=j,
                azimuth_deg=cfg.view_azimuth_deg(j),
                intrinsics=intr,
                pano_from_view=pano_from_view,
                world_from_view=world_from_pano @ pano_from_view,
                image=image,
                valid=valid,
            )
        )
    return views


def view_name(j: int, image_id: str) -> str:
    """Database name of view ``j`` of a panorama: ``v{j:02d}/<image_id>`` (the rig prefix)."""
    return f"v{j:02d}/{image_id}"


def split_view_name(name: str) -> tuple[int | None, str]:
    """Inverse of :func:`view_name`: (view index or None for a photo, image id)."""
    head, sep, rest = name.partition("/")
    if sep and len(head) == 3 and head[0] == "v" and head[1:].isdigit():
        return int(head[1:]), rest
    if head == "photo" and sep:
        return None, rest
    return None, name
