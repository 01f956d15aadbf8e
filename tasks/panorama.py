"""Cutting panoramas into a rig of perspective views (DESIGN.md, "The paper, in facts").

An equirectangular panorama (or six cube faces) becomes ``T`` pinhole views that share
the panorama's centre. View ``j`` looks at compass azimuth ``360 * j / T`` degrees
(yaw 0 is north: the provider's heading is applied when cutting) at the configured pitch,
levelled with the provider's pitch and roll, so every panorama yields the same rig: the
views differ from view 0 by fixed yaw rotations, whatever the panorama's heading.

Conventions follow :mod:`tasks.geo`: camera axes x right, y down, z forward; pixel
centres at +0.5 (``cv2.remap`` addresses centres by integers, hence the ``-0.5``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from tasks.camera import CameraIntrinsics
from tasks.geo import (
    FloatArray,
    equirect_from_ray,
    rot_x,
    rot_y,
    world_from_cam_rotation,
    world_from_pano_rotation,
)
from tasks.log import get_logger

log = get_logger(__name__)

CUBE_FACES: tuple[str, ...] = ("front", "right", "back", "left", "up", "down")


@dataclass(frozen=True)
class PanoramaCutConfig:
    """How to cut a panorama: ``num_views`` yaws, field of view in degrees, size in pixels.

    ``hfov_deg`` is the horizontal field of view of every view; the vertical one follows
    from the aspect ratio (square pixels). ``pitch_deg`` is positive looking up.
    """

    num_views: int = 12
    hfov_deg: float = 90.0
    width: int = 1024
    height: int = 1024
    pitch_deg: float = 0.0
    interpolation: str = "linear"  # "linear" or "cubic"

    def __post_init__(self) -> None:
        if self.num_views < 1:
            raise ValueError(f"num_views must be >= 1, got {self.num_views}")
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

    def view_azimuth_deg(self, j: int) -> float:
        """Compass azimuth of view ``j``'s optical axis, degrees clockwise from north."""
        return 360.0 * j / self.num_views

    def world_from_view(self, j: int) -> FloatArray:
        """Rotation (3, 3) ENU <- view ``j`` (levelled; heading = its azimuth)."""
        return world_from_cam_rotation(self.view_azimuth_deg(j), -self.pitch_deg, 0.0)

    def rig_from_view(self, j: int) -> FloatArray:
        """Rotation (3, 3) view 0 (the rig's reference) <- view ``j``; the same for all panoramas."""
        return self.world_from_view(0).T @ self.world_from_view(j)


PRESETS: dict[str, PanoramaCutConfig] = {
    "default": PanoramaCutConfig(),
    # The paper's cuts: 12 yaws, 90 degrees horizontal FoV, 1920x1080.
    "paper": PanoramaCutConfig(width=1920, height=1080),
    # Matched to a 2048x1024 panorama's resolution (326 px/rad): for tests and small sites.
    "small": PanoramaCutConfig(width=640, height=640),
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


def pano_from_view_rotations(
    cfg: PanoramaCutConfig, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> list[FloatArray]:
    """Rotations (3, 3) panorama frame <- view ``j`` for a panorama's provider orientation."""
    world_from_pano = world_from_pano_rotation(heading_deg, pitch_deg, roll_deg)
    return [world_from_pano.T @ cfg.world_from_view(j) for j in range(cfg.num_views)]


def cut_equirectangular(
    pano: NDArray[np.generic],
    cfg: PanoramaCutConfig,
    heading_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
) -> list[PerspectiveView]:
    """Cut a full-resolution equirectangular panorama (H, 2H, C) into ``cfg.num_views`` views.

    Angles in degrees are the provider's: compass heading of the centre column, pitch (up +)
    and roll of the panorama. Works for uint8 and float32 images (cv2.remap types).
    """
    if pano.ndim not in (2, 3):
        raise ValueError(f"panorama must be (H, W) or (H, W, C), got shape {pano.shape}")
    height, width = pano.shape[:2]
    if width != 2 * height:
        raise ValueError(
            f"panorama is {width}x{height}, not 2:1 equirectangular; give a full 360x180 image"
        )
    intr = cfg.intrinsics
    rays = view_rays(intr).reshape(-1, 3)
    world_from_pano = world_from_pano_rotation(heading_deg, pitch_deg, roll_deg)
    # Columns wrap around the seam (2 columns each side cover bicubic taps); rows clamp.
    padded = np.concatenate([pano[:, -2:], pano, pano[:, :2]], axis=1)
    views = []
    for j, pano_from_view in enumerate(
        pano_from_view_rotations(cfg, heading_deg, pitch_deg, roll_deg)
    ):
        uv = equirect_from_ray(rays @ pano_from_view.T, width, height)
        # cv2.remap samples integer positions at pixel centres: shift by -0.5.
        map_x = (uv[:, 0] - 0.5).reshape(intr.height, intr.width).astype(np.float32)
        map_y = (uv[:, 1] - 0.5).reshape(intr.height, intr.width).astype(np.float32)
        image = cv2.remap(padded, map_x + 2.0, map_y, _interp(cfg), borderMode=cv2.BORDER_REPLICATE)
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
