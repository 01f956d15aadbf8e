"""Views: what a site's images become before matching.

A panorama (equirectangular or a cube map) is cut into the rig's perspective views; a
photo is one view with its provider's intrinsics or a prior to refine. Each view is masked
and its local features extracted, and its pixels are kept as a JPEG at the view's own name
(:func:`save_view`), where COLMAP reads them for the points' colours.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import FloatArray, world_from_cam_rotation
from planetcal.tasks.imagery.panorama import (
    CUBE_FACES,
    PanoramaCutConfig,
    PerspectiveView,
    cut_cubemap,
    cut_equirectangular,
    view_name,
)
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.sfm.config import ReconstructionConfig
from planetcal.tasks.sfm.features import Features, get_extractor
from planetcal.tasks.sfm.inputs import _Image, cube_face_order, load_rgb
from planetcal.tasks.sfm.masks import geometric_mask
from planetcal.tasks.sfm.retrieval import ViewGeometry


@dataclass
class _View:
    """One view of the site: a cut of a panorama (one sensor of its rig) or a whole photo,
    with its features; ``name`` is its image name in the COLMAP database and model."""

    name: str
    group: str
    intrinsics: CameraIntrinsics
    world_from_view: FloatArray | None  # from the provider's heading; None if unknown
    rig_index: int | None  # view index within the panorama rig; None for a photo
    features: Features
    intrinsics_known: bool
    heading_known: bool


def cube_faces_from_strip(
    strip: NDArray[np.generic], order: tuple[str, ...] = CUBE_FACES
) -> dict[str, NDArray[np.generic]]:
    """Six S x S faces from a ``cubemap`` image (S, 6 S, C): faces side by side in ``order``
    (how the ``bing`` provider stores them; face orientation as in :mod:`planetcal.tasks.imagery.panorama`
    and :mod:`planetcal.tasks.imagery.providers.pano_math`). Raises ValueError naming the expected layout."""
    h, w = strip.shape[:2]
    if w != 6 * h or sorted(order) != sorted(CUBE_FACES):
        raise ValueError(
            f"cube map image is {w}x{h} with faces {list(order)}; expected six square faces "
            f"side by side (6:1), one each of {list(CUBE_FACES)}"
        )
    # Contiguous copies: cv2.remap reads a face as its own image.
    return {f: np.ascontiguousarray(strip[:, k * h : (k + 1) * h]) for k, f in enumerate(order)}


def cut_panorama(
    rgb: NDArray[np.uint8], rec: ImageryRecord, cut: PanoramaCutConfig
) -> list[PerspectiveView]:
    """The rig's views of one panorama record, equirectangular (H, 2H, 3) or a cube map
    (S, 6S, 3): the same views either way (view j at azimuth 360 j / T, the provider's
    heading, pitch and roll applied)."""
    h, p, r = rec.heading_deg or 0.0, rec.pitch_deg or 0.0, rec.roll_deg or 0.0
    if rec.camera_type == "cubemap":
        return cut_cubemap(cube_faces_from_strip(rgb, cube_face_order(rec)), cut, h, p, r)
    return cut_equirectangular(rgb, cut, h, p, r)


def _photo_intrinsics(rec: ImageryRecord, w: int, h: int) -> tuple[CameraIntrinsics, bool]:
    """Provider intrinsics (known) or an EXIF/default prior (refined)."""
    known = (
        None not in (rec.fx, rec.fy, rec.cx, rec.cy)
        and rec.extra.get("intrinsics_source") != "exif"
    )
    if rec.fx is not None:
        fx = float(rec.fx)
        fy = float(rec.fy if rec.fy is not None else fx)
        cx = float(rec.cx) if rec.cx is not None else w / 2.0
        cy = float(rec.cy) if rec.cy is not None else h / 2.0
        return CameraIntrinsics(w, h, fx, fy, cx, cy), known
    # Unknown: a 60-degree prior, refined by bundle adjustment.
    return CameraIntrinsics.from_fov(w, h, 60.0), False


def save_view(views_dir: Path, name: str, image: NDArray[np.uint8]) -> None:
    """Write one view's pixels (H, W, 3) uint8 RGB as a JPEG at ``views_dir / name``.

    At the view's own name, suffix or none, because that is where COLMAP's mapping reads
    it for the points' colours: a view kept under another name (a provider's numeric id
    given a ``.jpg``, or a photo not kept at all) made it warn "Could not read image" for
    every registered view and leave their points black."""
    p = views_dir / name
    p.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(image)).save(p, format="JPEG", quality=92)


def make_views(img: _Image, cfg: ReconstructionConfig, views_dir: Path | None) -> list[_View]:
    """Cut (panorama) or take (photo) the views of one image, mask and extract features."""
    rgb = load_rgb(img.path)
    extractor = get_extractor(cfg.features)
    out: list[_View] = []
    rec = img.record
    heading_known = rec.heading_deg is not None
    if img.kind == "panorama":
        views = cut_panorama(rgb, rec, cfg.cut)
        for v in views:
            name = view_name(v.index, img.group)
            mask = geometric_mask(v.image, v.intrinsics, v.world_from_view, cfg.masks, v.valid)  # type: ignore[arg-type]
            feats = extractor.extract(v.image, mask)  # type: ignore[arg-type]
            if views_dir is not None:
                save_view(views_dir, name, np.asarray(v.image))
            out.append(
                _View(
                    name,
                    img.group,
                    v.intrinsics,
                    v.world_from_view,
                    v.index,
                    feats,
                    True,
                    heading_known,
                )
            )
    else:
        h, w = rgb.shape[:2]
        intr, known = _photo_intrinsics(rec, w, h)
        wfv = None
        if heading_known:
            wfv = world_from_cam_rotation(
                rec.heading_deg or 0.0, -(rec.pitch_deg or 0.0), rec.roll_deg or 0.0
            )
        mask = geometric_mask(rgb, intr, None, cfg.masks)
        feats = extractor.extract(rgb, mask)
        name = f"photo/{img.group}"
        if views_dir is not None:
            save_view(views_dir, name, rgb)
        out.append(_View(name, img.group, intr, wfv, None, feats, known, heading_known))
    return out


def _view_geometry(v: _View, pos: FloatArray) -> ViewGeometry:
    """What pair selection knows of a view: its image's position ``pos`` (3,) in ENU metres,
    and its axis' azimuth and pitch (degrees) when the provider's heading is known."""
    az = pitch = None
    if v.world_from_view is not None and v.heading_known:
        z = v.world_from_view[:, 2]
        az = float(np.degrees(np.arctan2(z[0], z[1])) % 360.0)
        pitch = float(np.degrees(np.arcsin(np.clip(z[2], -1, 1))))
    return ViewGeometry(
        name=v.name,
        group=v.group,
        position=(float(pos[0]), float(pos[1]), float(pos[2])),
        azimuth_deg=az,
        hfov_deg=v.intrinsics.hfov_deg,
        vfov_deg=float(np.degrees(2 * np.arctan(v.intrinsics.height / (2 * v.intrinsics.fy)))),
        pitch_deg=pitch or 0.0,
    )
