"""Reconstruction: street-level imagery -> metric, geo-registered site model (issue 4).

Stages (each a plain function below): load and check the imagery; cut panoramas into a
rig of perspective views (:mod:`tasks.panorama`); geometric masks (:mod:`tasks.masks`);
local features (:mod:`tasks.features`); pairs by retrieval and GPS/frusta
(:mod:`tasks.retrieval`); matches imported into a pycolmap database, geometric
verification, each panorama one rig frame with fixed rig-relative poses and fixed
intrinsics, incremental mapping; dynamic-object rejection by consistency;
geo-registration to ENU (:mod:`tasks.georegister`); road plane (:mod:`tasks.ground_plane`);
and the site model written atomically (:mod:`tasks.site_model`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.config import config_dict, config_hash, content_hash
from planetcal.tasks.geo import EnuFrame, FloatArray, world_from_cam_rotation
from planetcal.tasks.imagery.panorama import (
    CUBE_FACES,
    PanoramaCutConfig,
    PerspectiveView,
    cut_cubemap,
    cut_equirectangular,
    view_name,
)
from planetcal.tasks.imagery.panorama import PRESETS as CUT_PRESETS
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.profiling import stage
from planetcal.tasks.sfm.features import (
    FeatureConfig,
    Features,
    get_extractor,
    get_matcher,
    resolve_feature_config,
)
from planetcal.tasks.sfm.features.base import FeatureName, Matcher, check_feature_names
from planetcal.tasks.sfm.features.models import ort_threads_shared_by
from planetcal.tasks.sfm.features.sift import MutualNNMatcher
from planetcal.tasks.sfm.georegister import (
    GeoRegistrationConfig,
    RegistrationResult,
    Sim3,
    register_to_enu,
    rescale_about,
)
from planetcal.tasks.sfm.ground_plane import (
    GroundPlaneConfig,
    PlaneFit,
    TrackRoad,
    blended_scale_factor,
    fit_ground_plane,
    height_agrees_with_gps,
    road_level,
    road_levels_under_track,
    road_plane_from_track,
)
from planetcal.tasks.sfm.masks import (
    ConsistencyReport,
    MaskConfig,
    filter_inconsistent_points,
    geometric_mask,
)
from planetcal.tasks.sfm.retrieval import (
    PairReport,
    RetrievalConfig,
    RetrievalIndex,
    ViewGeometry,
    select_pairs,
)

log = get_logger(__name__)

_T = TypeVar("_T")
_R = TypeVar("_R")

SITE_JSON = "site.json"
# 2: file bytes in the cache key; GPS scale sigma from the error model the residuals favour.
# 3: the road level may use single-run points; the road plane follows the track's slope.
# 4: a track slope the road points near the track do not show is vetoed.
# 5: a fitted plane is the road only if its height passes the test a track level passes.
# 6: a level below the road that is weaker and farther from the GPS scale is noise.
# 7: images are built in a canonical order (provider, id, capture time), not as listed.
SITE_VERSION = 7
Status = Literal["ok", "rejected"]


PairMatcher = Literal["auto", "features", "mnn"]
PAIR_MATCHERS: tuple[PairMatcher, ...] = get_args(PairMatcher)


@dataclass(frozen=True)
class ReconstructionConfig:
    """Everything that shapes a site model; its hash is part of the cache key."""

    cut: PanoramaCutConfig = CUT_PRESETS["default"]
    features: FeatureConfig = FeatureConfig()
    retrieval: RetrievalConfig = RetrievalConfig()
    masks: MaskConfig = MaskConfig()
    georegistration: GeoRegistrationConfig = GeoRegistrationConfig()
    ground: GroundPlaneConfig = GroundPlaneConfig()
    use_rig: bool = True
    min_panoramas: int = 2
    min_images: int = 2
    min_registered_fraction: float = 0.5
    # Known height of the capture camera above the road, a scale cue (car-mounted rigs).
    camera_height_m: float = 2.5
    camera_height_sigma_m: float = 0.15
    use_height_scale: bool = True
    consistency_filter: bool = True
    min_matches: int = 15
    # How the site's view pairs are matched: "features", the features' own matcher
    # (LightGlue for ALIKED, LighterGlue for XFeat, mutual nearest neighbours for SIFT);
    # "mnn", mutual nearest neighbours with Lowe's ratio ``pair_mnn_ratio`` for learned
    # features too; "auto", "mnn" for ALIKED and "features" for the rest. Neighbouring
    # street-level views differ little in viewpoint, where nearest neighbours of ALIKED's
    # descriptors find most of what LightGlue finds at a fiftieth of its cost; the frame,
    # seen from a pole, is matched by LightGlue either way. The ratio: at 0.95 ALIKED's
    # pairs kept 77 % inliers (XFeat's 57 %), and verifying them took the standard site's
    # mapping from 62 CPU-s (LightGlue's matches) to 92; at 0.9 it took 40, with 2/3
    # cameras accepted either way and distances 0.25 % RMSE. On all of synthcutc ALIKED
    # with "mnn" pairs accepted 18/20, distances 0.41 / 0.54 / 1.83 % (median / RMSE /
    # max; the fallback prescreened, see LocalizationConfig), against session 8's
    # LightGlue pairs' 18/20, 0.44 / 0.59 / 2.27 % (older localization), at 2.5x less
    # time a site. On the held-out world (seed 2025) "mnn" gave 0.52 / 0.78 / 4.80 % and
    # LightGlue pairs 0.57 / 0.92 / 2.67 %: a lower max (one camera), every other figure
    # worse (cy 0.55 -> 1.16 %).
    pair_matcher: PairMatcher = "auto"
    pair_mnn_ratio: float = 0.9
    # (features, depth, width): the adaptive thresholds of the pairs' learned matcher for
    # these features (FeatureConfig.depth_confidence / width_confidence; the model's own
    # for the rest, and for the frame, which LocalizationConfig.frame_matcher_confidence
    # sets). A lever on LighterGlue, which has no early stop of its own.
    pair_matcher_confidence: tuple[tuple[FeatureName, float, float], ...] = ()
    # RANSAC trials of the two-view verification (COLMAP's default). Pairs that do not
    # overlap run them all: on the standard site 2,000 halved the verification's CPU
    # (13.3 -> 7.4 s) and kept 700 of 706 verified pairs, but on synthcutc one camera's
    # localization then went astray (a false accept, caught now by the aspect gate).
    verification_max_trials: int = 10_000
    # The fewest trials (COLMAP's 100). RANSAC would stop sooner at the site's typical
    # inlier ratio (89 %: about 26 trials for the 5-point model); at 20 the standard
    # site's verification took 11.8 CPU-s against 14.3, with the same 1,039 verified pairs
    # (163,087 inliers against 163,135). Alone it was neutral for SIFT on both worlds
    # (synthcutc 19/20 with one right camera more) and saved 1.9 s of the speed site's
    # mapping stage (session 18); COLMAP's until the learned features' rows are re-run.
    verification_min_trials: int = 100
    num_threads: int = 2
    # Threads of COLMAP's incremental mapping. With 2 it is not bit-reproducible: two runs
    # on one verified database gave 12,434 points each but camera centres apart in the
    # fourth decimal (and 12,433 under load), so one set of imagery gave different models
    # (the demo's Nairobi site: 3,695 or 3,675 points). With 1 the runs agree to the bit,
    # and took 11.3 s against 9.3-10.2 s with 2 on that database.
    mapping_threads: int = 1
    seed: int = 0
    max_mapping_seconds: float = 1800.0
    # Iterations of each local bundle adjustment while mapping (COLMAP's default: 100). A
    # site of a few dozen rig frames gets a global adjustment after nearly every frame,
    # which the local one only warms up. On a synthcutc site (96 views) mapping took 15.5
    # CPU-s at the default, 11.3 at 10 and 8.9 at 3, with frame-centre distances the same
    # to 0.003 % (two default runs differ by 0.002 %).
    local_ba_max_iterations: int = 5
    # Refinement rounds of each local and each global adjustment (a round re-triangulates
    # and filters, then adjusts again), and how much the model must grow (frames or
    # points) between global adjustments: COLMAP's 2, 5 and 1.1 (a global adjustment after
    # nearly every rig frame of a site of 8). On the standard site's stored database, one
    # thread, 1 / 1 / 2.0 took the mapping from 12.2 to 8.5 CPU-s with the same 128 views
    # and reprojection error, but with verification_min_trials 20 beside them both worlds
    # lost accuracy (SIFT, session 18: synthcutc accepted a camera 10 % off in distance,
    # 19/20, distance max 0.99 -> 11.1 %; held-out 17/20, distance RMSE 0.48 -> 0.81 %,
    # max 1.29 -> 2.10 %; `benchmarks/results/mapping_refinements_s18/`). Levers only.
    ba_local_max_refinements: int = 2
    ba_global_max_refinements: int = 5
    ba_global_growth_ratio: float = 1.1
    write_views: bool = True

    def with_(self, **changes: Any) -> ReconstructionConfig:
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, ReconstructionConfig] = {
    "default": ReconstructionConfig(),
    "paper": ReconstructionConfig(cut=CUT_PRESETS["paper"]),
    "fast": ReconstructionConfig(features=FeatureConfig(name="xfeat")),
    # Views matched to a 2048x1024 panorama's resolution, SIFT: tests and small sites.
    "small": ReconstructionConfig(
        cut=CUT_PRESETS["small"],
        features=FeatureConfig(name="sift", max_keypoints=2048, resize_max=640),
    ),
}


@dataclass
class SiteResult:
    """What :func:`reconstruct_site` returns: status, reason, where and the statistics."""

    status: Status
    reason: str
    site_dir: Path
    stats: dict[str, Any] = field(default_factory=dict)
    cached: bool = False


@dataclass
class _Image:
    """One usable input image; a panorama is equirectangular or a cube map (one rig frame
    either way)."""

    record: ImageryRecord
    path: Path
    group: str  # a safe id, unique in the site
    kind: Literal["panorama", "photo"]
    date: str


@dataclass
class _View:
    name: str
    group: str
    intrinsics: CameraIntrinsics
    world_from_view: FloatArray | None  # from the provider's heading; None if unknown
    rig_index: int | None  # view index within the panorama rig; None for a photo
    features: Features
    intrinsics_known: bool
    heading_known: bool


# --- inputs -------------------------------------------------------------------------


def _in_threads(fn: Callable[[_T], _R], items: list[_T], workers: int) -> list[_R]:
    """``[fn(x) for x in items]``, on up to ``workers`` threads (in order).

    The threads do not see the caller's profiler (a context variable): stages that run
    side by side cannot be told apart in process CPU time, so the caller times the whole
    phase (:func:`tasks.profiling.stage`)."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="recon") as pool:
        return list(pool.map(fn, items))


def _iso(rec: ImageryRecord) -> str | None:
    return rec.captured_at.isoformat() if rec.captured_at else None


def _safe_id(image_id: str, taken: set[str]) -> str:
    base = "".join(c if (c.isalnum() or c in "._-") else "_" for c in image_id.replace("/", "__"))
    base = base.lstrip(".") or "image"
    out, k = base, 1
    while out in taken:
        k += 1
        out = f"{base}~{k}"
    taken.add(out)
    return out


def load_rgb(path: Path) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB; raises ValueError naming the file if it is corrupt or truncated."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                im.load()
                return np.asarray(im.convert("RGB"))
    except Exception as exc:
        raise ValueError(f"cannot decode image {path}: {exc}; re-fetch or remove it") from exc


def _check_inputs(
    images: list[tuple[ImageryRecord, Path]],
) -> tuple[list[_Image], list[dict[str, str]]]:
    usable: list[_Image] = []
    skipped: list[dict[str, str]] = []
    taken: set[str] = set()
    for rec, path in images:
        why = ""
        if rec.lat is None or rec.lon is None or not np.isfinite([rec.lat, rec.lon]).all():
            why = "no GPS position"
        elif not Path(path).is_file():
            why = f"file {path} not found"
        elif rec.camera_type not in ("spherical", "perspective", "cubemap"):
            why = f"camera type {rec.camera_type!r} is not spherical, cubemap or perspective"
        else:
            try:
                with Image.open(path) as im:
                    w, h = im.size
                if rec.camera_type == "spherical" and w != 2 * h:
                    why = f"panorama is {w}x{h}, not 2:1 equirectangular"
                elif rec.camera_type == "cubemap":
                    why = _cube_layout_problem(rec, w, h)
            except Exception as exc:
                why = f"not a readable image ({exc})"
        if why:
            log.warning("skipping %s (%s): %s", rec.image_id, path, why)
            skipped.append({"image_id": rec.image_id, "reason": why})
            continue
        kind: Literal["panorama", "photo"] = (
            "photo" if rec.camera_type == "perspective" else "panorama"
        )
        date = (
            (rec.captured_at.date().isoformat() if rec.captured_at else "")
            + "|"
            + (rec.sequence_id or "")
        )
        usable.append(_Image(rec, Path(path), _safe_id(rec.image_id, taken), kind, date))
    return usable, skipped


def cube_face_order(rec: ImageryRecord) -> tuple[str, ...]:
    """The faces of a ``cubemap`` record's strip, left to right: the record's
    ``extra["face_order"]`` (Bing writes it) or :data:`tasks.panorama.CUBE_FACES`."""
    order = rec.extra.get("face_order") or CUBE_FACES
    return tuple(str(f) for f in order)


def _cube_layout_problem(rec: ImageryRecord, w: int, h: int) -> str:
    """Why a ``cubemap`` file of w x h pixels cannot be read as six faces ('' if it can)."""
    order = cube_face_order(rec)
    if sorted(order) != sorted(CUBE_FACES):
        return f"cube map face order {list(order)} is not a permutation of {list(CUBE_FACES)}"
    if w != 6 * h:
        return (
            f"cube map is {w}x{h}, not six square faces side by side (6:1, faces "
            f"{', '.join(order)})"
        )
    return ""


def cube_faces_from_strip(
    strip: NDArray[np.generic], order: tuple[str, ...] = CUBE_FACES
) -> dict[str, NDArray[np.generic]]:
    """Six S x S faces from a ``cubemap`` image (S, 6 S, C): faces side by side in ``order``
    (how the ``bing`` provider stores them; face orientation as in :mod:`tasks.panorama`
    and :mod:`tasks.providers.pano_math`). Raises ValueError naming the expected layout."""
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


def default_origin(images: list[_Image], camera_height_m: float) -> EnuFrame:
    """The mean GPS position, at road level below the panoramas' mean altitude."""
    lat = float(np.mean([i.record.lat for i in images]))
    lon = float(np.mean([i.record.lon for i in images]))
    alts = [i.record.alt for i in images if i.record.alt is not None]
    alt = (
        float(np.mean(alts))
        - (camera_height_m if any(i.kind == "panorama" for i in images) else 0.0)
        if alts
        else 0.0
    )
    return EnuFrame(lat, lon, alt)


# --- views and features ------------------------------------------------------------------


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
                p = views_dir / name
                p.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(np.asarray(v.image)).save(p.with_suffix(".jpg"), quality=92)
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
        out.append(_View(name, img.group, intr, wfv, None, feats, known, heading_known))
    return out


def _view_geometry(v: _View, pos: FloatArray) -> ViewGeometry:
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


# --- pycolmap ------------------------------------------------------------------------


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


# --- registration ------------------------------------------------------------------


def _group_centres(rec: Any, group_of: dict[str, str]) -> tuple[list[str], FloatArray, FloatArray]:
    """Per registered group (panorama or photo): its centre (G, 3) and down direction (G, 3)
    in the model, averaged over its registered views (a rig's views share the centre)."""
    acc: dict[str, list[FloatArray]] = {}
    down: dict[str, list[FloatArray]] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        g = group_of[img.name]
        cfw = img.cam_from_world()
        R = np.asarray(cfw.rotation.matrix())
        acc.setdefault(g, []).append(np.asarray(img.projection_center()).ravel())
        down.setdefault(g, []).append(R.T @ np.array([0.0, 1.0, 0.0]))
    groups = sorted(acc)
    c = np.array([np.mean(acc[g], axis=0) for g in groups]) if groups else np.zeros((0, 3))
    d = np.array([np.mean(down[g], axis=0) for g in groups]) if groups else np.zeros((0, 3))
    return groups, c, d


def _sim3_to_pycolmap(sim: Sim3) -> Any:
    import pycolmap

    return pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t)


def _plane_from_track_road(road: TrackRoad, pano_centres: FloatArray, fit: PlaneFit) -> PlaneFit:
    """The level road plane (ENU up) ``road.height`` below the panorama centres (M, 3)."""
    z_road = float(np.median(pano_centres[:, 2])) - road.height
    n = np.array([0.0, 0.0, 1.0])
    heights = [float(z - z_road) for z in pano_centres[:, 2]]
    return PlaneFit(
        True,
        "",
        n,
        -z_road,
        road.spread,
        road.support,
        max(fit.candidates, road.candidates),
        heights,
    )


def georegister_and_fit_plane(
    rec: Any,
    images: dict[str, _Image],
    group_of: dict[str, str],
    frame: EnuFrame,
    cfg: ReconstructionConfig,
    single_run_model: FloatArray | None = None,
) -> tuple[RegistrationResult, PlaneFit, dict[str, Any]]:
    """Register ``rec`` to ENU in place (transform applied), then fit the road plane and use
    the capture height as a second scale cue (panorama sites): measured on the road under
    the capture track when it has points there; the road plane is then level (the levelled
    panoramas' up) at that road height, else the RANSAC plane.

    ``single_run_model`` (K, 3), model frame: points the consistency filter removed because
    one capture run alone saw them. Where the consistent points hold no road level, they
    join them for the road level under the track (and for nothing else): where the runs
    cross a junction on different arms, the road right under each run's track is seen by
    that run alone, and a moving object stands above the road, never in it, so it cannot
    pass for the deepest level."""
    groups, c_model, down_model = _group_centres(rec, group_of)
    gps = np.array(
        [
            frame.enu_from_wgs84(
                images[g].record.lat, images[g].record.lon, images[g].record.alt or frame.alt_m
            )[0]
            for g in groups
        ]
    ).reshape(-1, 3)
    is_pano = np.array([images[g].kind == "panorama" for g in groups], bool)
    extra: dict[str, Any] = {}
    if is_pano.any():
        up_model = -np.mean(down_model[is_pano], axis=0)
        up_source = "levelled panoramas"
    else:
        up_model = -np.mean(down_model, axis=0) if len(down_model) else np.array([0.0, -1.0, 0.0])
        up_source = "upright photos (mean image-down axis)"
    up_model = up_model / max(np.linalg.norm(up_model), 1e-12)
    run_names = sorted({images[g].date for g in groups})
    runs = np.array([run_names.index(images[g].date) for g in groups], np.int64)
    # Phone GPS (photos) is metres worse than a capture vehicle's fused GPS and would only
    # pull the fit: with two or more registered panoramas they alone fix the transform and
    # the photos are placed by SfM (their GPS residuals are reported).
    fit = is_pano if int(is_pano.sum()) >= 2 else np.ones(len(groups), bool)
    extra["registration_positions"] = "panoramas" if not fit.all() else "all images"
    reg = register_to_enu(
        c_model[fit], gps[fit], up_model, cfg.georegistration, up_source, runs[fit]
    )
    if not reg.ok:
        return reg, PlaneFit(False, "not registered"), extra
    sim = reg.enu_from_model
    pts_model = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    pts = sim.apply(pts_model) if len(pts_model) else pts_model
    centres = sim.apply(c_model)
    pano_centres = centres[is_pano] if is_pano.any() else centres
    gcfg = (
        cfg.ground
        if not is_pano.any()
        else dataclasses.replace(cfg.ground, camera_height_m=cfg.camera_height_m)
    )
    plane = fit_ground_plane(pts, pano_centres, gcfg)
    extra["scale_gps"] = sim.scale
    # The capture track: consecutive panoramas of one run (by capture time).
    pano_groups = [g for g, p in zip(groups, is_pano, strict=True) if p]
    order = sorted(
        range(len(pano_groups)),
        key=lambda k: (images[pano_groups[k]].date, _iso(images[pano_groups[k]].record) or ""),
    )
    segments = [
        (a, b)
        for a, b in zip(order, order[1:], strict=False)
        if images[pano_groups[a]].date == images[pano_groups[b]].date
    ]
    sig_gps = reg.scale_rel_sigma if np.isfinite(reg.scale_rel_sigma) else 0.05
    sig_gps = max(sig_gps, 1e-3)
    # The points the road level is measured on, in the model frame and in ENU (kept in
    # step with ``sim``).
    road_pts_model, road_pts = pts_model, pts
    levels = (
        road_levels_under_track(pts, pano_centres, segments, gcfg)
        if is_pano.any() and cfg.use_height_scale
        else []
    )
    road = road_level(levels, cfg.camera_height_m, sig_gps, gcfg.road_yield_ratio)
    if (
        road is None
        and is_pano.any()
        and cfg.use_height_scale
        and single_run_model is not None
        and len(single_run_model)
    ):
        # Only then: on synthcutc s04 the single-run points smeared the road's level (a
        # weak peak) into spurious ones 10 cm deeper, and the pavement plane won.
        road_pts_model = np.concatenate([pts_model, np.asarray(single_run_model, float)])
        road_pts = sim.apply(road_pts_model)
        levels = road_levels_under_track(road_pts, pano_centres, segments, gcfg)
        road = road_level(levels, cfg.camera_height_m, sig_gps, gcfg.road_yield_ratio)
        if road is not None:
            extra["road_level_points"] = "with single-run points"
    run_of_pano = np.array([runs[groups.index(g)] for g in pano_groups], np.int64)
    sloped = (
        road_plane_from_track(pano_centres, run_of_pano, road, gcfg, road_pts, segments)
        if road is not None
        else None
    )
    if levels:
        extra["road_levels"] = [
            {"height": lv.height, "support": lv.support, "strength": lv.strength} for lv in levels
        ]
    plane_disagrees = False
    if (plane.ok or road is not None) and is_pano.any() and cfg.use_height_scale:
        # Second scale cue: the capture camera's known height above the road, measured on
        # the road right under the capture track when it has points there (the car drives
        # on it: no pavement), else on the fitted plane. Combine with the GPS scale by
        # inverse variance (relative sigmas).
        if road is not None:
            # The level's depth is vertical; the capture height stands along the normal.
            tilt_cos = float(sloped.normal[2]) if sloped is not None else 1.0
            h, sig_h = road.height * tilt_cos, road.sigma / road.height
            sig_agree = sig_h
        else:
            h = plane.camera_height_m
            sig_h = cfg.camera_height_sigma_m / cfg.camera_height_m
            # The fitted plane must pass the test a level under the track passes (the
            # capture height known to centimetres): on synthcutc s04 a pavement plane
            # 14 cm above the road, 6 % off a GPS scale good to 0.8 %, passed the loose
            # test and put every ground distance of the site off by its height.
            sig_agree = cfg.ground.road_systematic_m / max(h, 1e-6)
        factor_h = cfg.camera_height_m / h
        factor = blended_scale_factor(h, cfg.camera_height_m, sig_gps, sig_h)
        if not height_agrees_with_gps(h, cfg.camera_height_m, sig_gps, sig_agree):
            # The two cues disagree beyond their errors: the plane is likely not the road
            # (a pavement or car tops): keep the GPS scale.
            log.warning(
                "camera-height scale cue %.3f disagrees with GPS (sigma %.3f): not used",
                factor_h,
                sig_gps,
            )
            factor = 1.0
            plane_disagrees = road is None
        pivot = pano_centres.mean(axis=0)
        sim = rescale_about(sim, factor, pivot)
        extra.update(
            {
                "scale_height_factor": factor_h,
                "scale_height_source": "road under track" if road is not None else "plane",
                "scale_sigma_gps": sig_gps,
                "scale_sigma_height": sig_h,
                "scale_factor_applied": factor,
            }
        )
        reg.enu_from_model = sim
        pts = sim.apply(pts_model)
        road_pts = sim.apply(road_pts_model)
        centres = sim.apply(c_model)
        pano_centres = centres[is_pano]
        plane = fit_ground_plane(pts, pano_centres, gcfg)
        if road is not None:
            # The same level, measured again in the rescaled frame.
            again = road_levels_under_track(road_pts, pano_centres, segments, gcfg)
            want = road.height * factor
            near = [lv for lv in again if abs(lv.height - want) <= gcfg.road_window_m]
            road = min(near, key=lambda lv: abs(lv.height - want)) if near else None
            sloped = None
        if road is not None:
            sloped = road_plane_from_track(
                pano_centres, run_of_pano, road, gcfg, road_pts, segments
            )
            # Unless the capture track shows a significant slope, the levelled panoramas'
            # up is far better than a plane through a few dozen noisy road points
            # (hundredths of a degree against tenths): the road plane is level, at the
            # road's height under the track.
            plane = sloped or _plane_from_track_road(road, pano_centres, plane)
    if (
        is_pano.any()
        and cfg.use_height_scale
        and road is None
        and (plane_disagrees or not plane.ok)
    ):
        # Neither the track's road nor the fitted plane agrees with the GPS scale (the
        # fit found car roofs or paving; on synthcutc's s05 it was 0.95 m up): the road is
        # where the capture camera's nominal height puts it, level. Its error is the GPS
        # scale's times that height plus the height's own uncertainty -- centimetres,
        # against the decimetres of a wrong surface.
        assumed = TrackRoad(cfg.camera_height_m, cfg.camera_height_sigma_m, 0, 0, 0.0)
        plane = _plane_from_track_road(assumed, pano_centres, plane)
        extra["plane_source"] = "nominal capture height (no surface agreed with the GPS scale)"
        log.warning("road plane from the nominal %.2f m capture height: %s",
                    cfg.camera_height_m, extra["plane_source"])  # fmt: skip
    elif road is not None:
        extra["plane_source"] = "road under the capture track" + (
            " (sloped)" if sloped is not None else ""
        )
    else:
        extra["plane_source"] = "plane fit"
    rec.transform(_sim3_to_pycolmap(sim))
    extra["centre_error_vs_gps_m"] = {
        g: float(np.linalg.norm(centres[i] - gps[i])) for i, g in enumerate(groups)
    }
    if (~is_pano).any():
        d_photo = np.linalg.norm((centres[~is_pano] - gps[~is_pano])[:, :2], axis=1)
        extra["photo_gps_rmse_horizontal_m"] = float(np.sqrt(np.mean(d_photo**2)))
    return reg, plane, extra


# --- the stage ----------------------------------------------------------------------


def _file_digest(path: Path) -> str:
    """sha256 of a file's bytes, "missing" when it cannot be read. The key is computed by
    the caller and again by :func:`reconstruct_site`, for every camera of a site: the
    digest is remembered per (path, size, mtime) so each image is read once."""
    try:
        st = Path(path).stat()
    except OSError:
        return "missing"
    return _digest_of(str(path), st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=4096)
def _digest_of(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return "missing"
    return h.hexdigest()


def pair_matcher_for(cfg: ReconstructionConfig) -> Matcher:
    """The matcher of the site's view pairs (``cfg.pair_matcher``)."""
    if cfg.pair_matcher not in PAIR_MATCHERS:
        raise ValueError(
            f"ReconstructionConfig.pair_matcher={cfg.pair_matcher!r}: choose "
            f"{' or '.join(PAIR_MATCHERS)}"
        )
    used = resolve_feature_config(cfg.features)
    own = cfg.pair_matcher == "features" or (cfg.pair_matcher == "auto" and used.name != "aliked")
    confidence = {name: (depth, width) for name, depth, width in cfg.pair_matcher_confidence}
    check_feature_names(confidence, "ReconstructionConfig.pair_matcher_confidence")
    if own and used.name in confidence:
        depth, width = confidence[used.name]
        return get_matcher(
            dataclasses.replace(cfg.features, depth_confidence=depth, width_confidence=width)
        )
    if own or used.name == "sift":
        return get_matcher(cfg.features)
    if not 0.0 < cfg.pair_mnn_ratio <= 1.0:
        raise ValueError(
            f"ReconstructionConfig.pair_mnn_ratio={cfg.pair_mnn_ratio} must be in (0, 1]"
        )
    return MutualNNMatcher(dataclasses.replace(used, ratio=cfg.pair_mnn_ratio))


def canonical_image_order(item: tuple[ImageryRecord, Path]) -> tuple[str, str, str, str]:
    """Sort key of one (record, file) pair: provider, image id, capture time, file path."""
    rec, path = item
    return (rec.provider, rec.image_id, _iso(rec) or "", str(path))


def site_cache_key(
    images: list[tuple[ImageryRecord, Path]], cfg: ReconstructionConfig, origin: EnuFrame | None
) -> str:
    """Content hash of the imagery (provider, id, capture time and the file's bytes) +
    config + origin + the features actually used (SIFT stands in when learned models are
    missing) and, for learned ones, the models' manifest digest, so a rebuilt or newly
    built model misses. ``SITE_VERSION`` moves when the algorithm changes what it builds.
    An unreadable file hashes as missing; the build then skips it with its reason."""
    from planetcal.tasks.sfm.features import resolve_feature_config
    from planetcal.tasks.sfm.features.models import feature_models_digest

    used = resolve_feature_config(cfg.features).name
    fv = used if used == "sift" else f"{used}:{feature_models_digest()}"
    ids = sorted(
        f"{r.provider}:{r.image_id}:{r.captured_at.isoformat() if r.captured_at else ''}"
        f":{_file_digest(p)}"
        for r, p in images
    )
    o = "" if origin is None else f"{origin.lat_deg!r},{origin.lon_deg!r},{origin.alt_m!r}"
    return content_hash(f"v{SITE_VERSION}", "\n".join(ids), config_hash(cfg), o, fv)


def _write_rejected(
    site_dir: Path, reason: str, stats: dict[str, Any], base: dict[str, Any]
) -> SiteResult:
    from planetcal.tasks.sfm.site_model import write_site_atomically

    log.warning("site %s rejected: %s", site_dir, reason)
    doc = dict(base, status="rejected", reason=reason, stats=stats)
    write_site_atomically(site_dir, doc, None)
    return SiteResult("rejected", reason, site_dir, stats)


def reconstruct_site(
    images: list[tuple[ImageryRecord, Path]],
    out_dir: Path,
    cfg: ReconstructionConfig | None = None,
    origin: EnuFrame | None = None,
) -> SiteResult:
    """Build the site model in ``out_dir`` (written atomically) from (record, local file) pairs.

    Reuses an existing model whose cache key (imagery ids + config + origin) matches. Never
    raises for the site's own failure: returns status ``rejected`` with the reason.
    """
    from planetcal.tasks.sfm.site_model import ModelPayload, read_site_json, write_site_atomically

    cfg = cfg or ReconstructionConfig()
    out_dir = Path(out_dir)
    # COLMAP's incremental mapping depends on the order of its images, and callers list
    # them as they selected them (per camera, per provider page). One set of imagery must
    # give one model whoever selected it, so build in a canonical order.
    images = sorted(images, key=canonical_image_order)
    key = site_cache_key(images, cfg, origin)
    old = read_site_json(out_dir)
    if old is not None and old.get("cache_key") == key:
        log.info("site model %s is up to date (cache key %s)", out_dir, key)
        return SiteResult(
            old["status"], old.get("reason", ""), out_dir, old.get("stats", {}), cached=True
        )
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    used_features = resolve_feature_config(cfg.features)
    base: dict[str, Any] = {
        "version": SITE_VERSION,
        "cache_key": key,
        "config": config_dict(cfg),
        "config_hash": config_hash(cfg),
        "feature_config": dataclasses.asdict(used_features),
        "imagery": [
            {
                "provider": r.provider,
                "image_id": r.image_id,
                "captured_at": r.captured_at.isoformat() if r.captured_at else None,
                "camera_type": r.camera_type,
            }
            for r, _ in images
        ],
    }
    usable, skipped = _check_inputs(images)
    stats: dict[str, Any] = {
        "images_total": len(images),
        "images_skipped": len(skipped),
        "skipped": skipped,
    }
    n_pano = sum(i.kind == "panorama" for i in usable)
    n_photo = len(usable) - n_pano
    stats.update(
        {"panoramas": n_pano, "photos": n_photo, "features": used_features.name, "rig": cfg.use_rig}
    )
    if n_pano < cfg.min_panoramas and (n_photo == 0 or len(usable) < cfg.min_images):
        return _write_rejected(
            out_dir,
            f"too little imagery: {n_pano} usable panorama(s) and {n_photo} photo(s); need at least "
            f"{cfg.min_panoramas} panoramas (or {cfg.min_images} images)",
            stats,
            base,
        )
    frame = origin or default_origin(usable, cfg.camera_height_m)
    base["origin"] = {"lat": frame.lat_deg, "lon": frame.lon_deg, "alt": frame.alt_m}
    by_group = {i.group: i for i in usable}
    with tempfile.TemporaryDirectory(
        prefix=".recon-", dir=out_dir.parent if out_dir.parent.exists() else None
    ) as tmp:
        work = Path(tmp)
        views_dir = work / "views" if cfg.write_views else None
        views: list[_View] = []
        t = time.perf_counter()

        todo = list(usable)
        workers = cfg.num_threads if len(todo) > 1 else 1

        def views_of(img: _Image) -> list[_View] | ValueError:
            try:
                with ort_threads_shared_by(workers):
                    return make_views(img, cfg, views_dir)
            except ValueError as exc:
                return exc

        # Images in parallel threads (decoding, remapping, SIFT and onnxruntime release
        # the GIL); results in input order, so the site is the same for any thread count.
        with stage("views"):
            made = _in_threads(views_of, todo, cfg.num_threads)
        # The views' arenas go back: the cameras localized next would carry them (learned
        # extractors only; the next site's views grow them again).
        release_arenas = getattr(get_extractor(cfg.features), "release_arenas", None)
        if release_arenas is not None:
            release_arenas()
        for img, got in zip(todo, made, strict=True):
            if isinstance(got, ValueError):
                log.warning("skipping %s: %s", img.record.image_id, got)
                skipped.append({"image_id": img.record.image_id, "reason": str(got)})
                usable.remove(img)
                del by_group[img.group]
            else:
                views.extend(got)
        stats["images_skipped"] = len(skipped)
        timings["cut_mask_features_s"] = time.perf_counter() - t
        n_pano = sum(i.kind == "panorama" for i in usable)
        stats["panoramas"] = n_pano
        if len(usable) < cfg.min_images or (n_pano < cfg.min_panoramas and n_pano == len(usable)):
            return _write_rejected(
                out_dir, f"too little decodable imagery: {len(usable)} image(s)", stats, base
            )
        # Retrieval and pairs.
        t = time.perf_counter()
        pos = {
            g: frame.enu_from_wgs84(
                i.record.lat,
                i.record.lon,
                i.record.alt if i.record.alt is not None else frame.alt_m,
            )[0]
            for g, i in by_group.items()
        }
        index = RetrievalIndex.build(
            [v.name for v in views], [v.features.descriptors for v in views], cfg.retrieval
        )
        geoms = [_view_geometry(v, pos[v.group]) for v in views]
        pair_report: PairReport = select_pairs(geoms, index, cfg.retrieval)
        timings["retrieval_s"] = time.perf_counter() - t
        # Matching.
        t = time.perf_counter()
        matcher = pair_matcher_for(cfg)
        by_name = {v.name: v for v in views}
        with stage("matching"):
            found = _in_threads(
                lambda ab: matcher.match(by_name[ab[0]].features, by_name[ab[1]].features),
                list(pair_report.pairs),
                cfg.num_threads,
            )
        matches = dict(zip(pair_report.pairs, found, strict=True))
        timings["matching_s"] = time.perf_counter() - t
        stats["pairs"] = pair_report.summary()
        stats["raw_matches_mean"] = (
            float(np.mean([len(m) for m in matches.values()])) if matches else 0.0
        )
        # SfM.
        t = time.perf_counter()
        db_path = work / "database.db"
        build_database(db_path, views, matches, cfg)
        rec = verify_and_map(work, db_path, pair_report.pairs, views, cfg)
        timings["mapping_s"] = time.perf_counter() - t
        stats["views_total"] = len(views)
        if rec is None:
            stats["timings"] = timings
            return _write_rejected(
                out_dir, "mapping produced no model (too few verified matches)", stats, base
            )
        group_of = {v.name: v.group for v in views}
        reg_names = {img.name for img in rec.images.values() if img.has_pose}
        reg_groups = {group_of[n] for n in reg_names}
        stats["views_registered"] = len(reg_names)
        stats["images_registered"] = len(reg_groups)
        stats["panoramas_registered"] = sum(by_group[g].kind == "panorama" for g in reg_groups)
        stats["registered_fraction"] = len(reg_names) / max(1, len(views))
        # Dynamic objects: consistency across panoramas and capture dates.
        cons: ConsistencyReport | None = None
        if cfg.consistency_filter:
            # Capture dates are those of the panorama runs: a photo is a capture of its own
            # (it counts as a second date for the points it sees), but photos taken on other
            # days must not make every point seen by one panorama run look dynamic.
            pano_dates = {g: i.date for g, i in by_group.items() if i.kind == "panorama"}
            cons = filter_inconsistent_points(
                rec, group_of, pano_dates or {g: i.date for g, i in by_group.items()}, cfg.masks
            )
            stats["consistency"] = cons.to_dict()
        # Geo-registration and plane.
        t = time.perf_counter()
        reg, plane, extra = georegister_and_fit_plane(
            rec,
            by_group,
            group_of,
            frame,
            cfg,
            cons.single_date_xyz if cons is not None else None,
        )
        timings["georegistration_plane_s"] = time.perf_counter() - t
        stats["registration"] = reg.summary()
        stats["registration"].update(
            {k: v for k, v in extra.items() if k != "centre_error_vs_gps_m"}
        )
        stats["centre_error_vs_gps_m"] = extra.get("centre_error_vs_gps_m", {})
        stats["points"] = rec.num_points3D()
        stats["plane"] = plane.to_dict() if plane.ok else {"ok": False, "reason": plane.reason}
        timings["total_s"] = time.perf_counter() - t0
        stats["timings"] = timings
        reasons = []
        if stats["registered_fraction"] < cfg.min_registered_fraction:
            reasons.append(
                f"only {stats['views_registered']} of {len(views)} views registered "
                f"(< {cfg.min_registered_fraction:.0%})"
            )
        if (
            n_pano >= 1
            and stats["panoramas_registered"] < min(cfg.min_panoramas, n_pano)
            and n_photo == 0
        ):
            reasons.append(f"only {stats['panoramas_registered']} panorama(s) registered")
        if not reg.ok:
            reasons.append(f"geo-registration failed: {reg.reason}")
        if reg.ok and not plane.ok:
            reasons.append(f"road plane not found: {plane.reason}")
        if reasons:
            return _write_rejected(out_dir, "; ".join(reasons), stats, base)
        doc = dict(
            base,
            status="ok",
            reason="",
            enu_from_model=reg.enu_from_model.to_dict(),
            plane_enu={
                "normal": [float(x) for x in plane.normal],
                "d": float(plane.d),
                "rmse_m": plane.rmse_m,
                "inliers": plane.inliers,
            },
            stats=stats,
            views={
                v.name: {
                    "image_id": by_group[v.group].record.image_id,
                    "group": v.group,
                    "kind": by_group[v.group].kind,
                    "rig_index": v.rig_index,
                    "captured_at": _iso(by_group[v.group].record),
                    "intrinsics": v.intrinsics.to_dict(),
                    "registered": v.name in reg_names,
                }
                for v in views
            },
            rig={
                "num_views": cfg.cut.views_per_panorama,
                "rig_from_view": [
                    cfg.cut.rig_from_view(j).tolist() for j in range(cfg.cut.views_per_panorama)
                ],
            }
            if n_pano
            else None,
        )
        payload = ModelPayload(
            reconstruction=rec,
            features={v.name: v.features for v in views},
            index=index,
            database=db_path,
            views_dir=views_dir,
            pairs=pair_report.pairs,
            removed_points=reg.enu_from_model.apply(cons.removed_xyz)
            if cons is not None and len(cons.removed_xyz)
            else None,
            single_run_points=reg.enu_from_model.apply(cons.single_date_xyz)
            if cons is not None and len(cons.single_date_xyz)
            else None,
        )
        write_site_atomically(out_dir, doc, payload)
        with contextlib.suppress(Exception):
            shutil.rmtree(work / "sparse")
    log.info(
        "site %s: %s", out_dir, {k: stats[k] for k in ("views_registered", "views_total", "points")}
    )
    return SiteResult("ok", "", out_dir, stats)
