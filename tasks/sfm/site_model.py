"""The on-disk site model (docs/formats.md, "Site model") and :class:`SiteModel`, its reader.

SITE_DIR::

    site.json        status, reason, origin, enu_from_model (Sim3), plane_enu
                     {normal, d, rmse_m, inliers} or null when no road plane was found
                     (stats.plane.reason says why), stats, config, config_hash, cache_key,
                     imagery ids and dates, feature_config, views, rig
    sparse/          COLMAP binary model, already transformed to ENU metres
    features/        per-view keypoints and descriptors (<view name>.npz)
    retrieval.npz    vocabulary + per-view global descriptors (VLAD) + PCA
    points.ply       the 3D points (ENU metres, RGB)
    database.db      the pycolmap database (keypoints, matches, two-view geometries, rigs)
    pairs.txt        the matched pairs
    points_removed.ply  points the consistency filter dropped (dynamic objects, mostly)
    points_single_run.ply  those of them seen from one capture run only (two or more panoramas)
    views/           every view as JPEG at its image name, COLMAP's image folder (when
                     the config writes them)

Writes go to a temporary sibling folder renamed into place, so a half-written model never
looks valid; a rejected site is a folder with only ``site.json`` (status ``rejected``).
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, FloatArray
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import FeatureConfig, Features
from planetcal.tasks.sfm.retrieval import RetrievalIndex

log = get_logger(__name__)

SITE_JSON = "site.json"
SINGLE_RUN_PLY = "points_single_run.ply"


@dataclass
class ModelPayload:
    """What an ``ok`` site writes beside site.json (the reconstruction is in ENU already)."""

    reconstruction: Any
    features: dict[str, Features]
    index: RetrievalIndex
    database: Path | None = None
    views_dir: Path | None = None
    pairs: list[tuple[str, str]] = field(default_factory=list)
    # Points the consistency filter removed (dynamic objects, mostly), ENU (N, 3).
    removed_points: FloatArray | None = None
    # Of those, the ones seen from two or more panoramas of one capture run, ENU (K, 3):
    # the road level falls back on them (benchmarks.road_level_replay reads them).
    single_run_points: FloatArray | None = None


def features_path(site_dir: Path, image_name: str) -> Path:
    return Path(site_dir) / "features" / f"{image_name}.npz"


def save_features(path: Path, f: Features) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        keypoints=f.keypoints,
        descriptors=f.descriptors,
        scores=f.scores,
        image_size=np.array(f.image_size, np.int64),
    )


def load_features(path: Path) -> Features:
    with np.load(path, allow_pickle=False) as z:
        w, h = (int(x) for x in z["image_size"])
        return Features(z["keypoints"], z["descriptors"], z["scores"], (w, h))


# One vertex of our PLY files: position (float64) and colour (uint8), little-endian.
_PLY_VERTEX = np.dtype(
    [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
)


def write_ply(path: Path, xyz: FloatArray, rgb: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of points (N, 3) float64 with colours (N, 3) uint8 (white
    when None)."""
    n = len(xyz)
    if rgb is None:
        rgb = np.full((n, 3), 255, np.uint8)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.zeros(n, dtype=_PLY_VERTEX)
    if n:
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rec["r"], rec["g"], rec["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    with path.open("wb") as fp:
        fp.write(header.encode("ascii"))
        fp.write(rec.tobytes())


def read_ply_xyz(path: Path) -> FloatArray:
    """The points (N, 3) of a PLY written by :func:`write_ply`."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = next(
        int(line.split()[2])
        for line in data[:end].decode("ascii").splitlines()
        if line.startswith("element vertex")
    )
    rec = np.frombuffer(data[end:], dtype=_PLY_VERTEX, count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)


def read_site_json(site_dir: Path) -> dict[str, Any] | None:
    p = Path(site_dir) / SITE_JSON
    if not p.is_file():
        return None
    try:
        doc: dict[str, Any] = json.loads(p.read_text())
        return doc
    except (OSError, json.JSONDecodeError) as exc:
        log.warning("unreadable %s (%s): treating the site as absent", p, exc)
        return None


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def write_site_atomically(
    site_dir: Path, doc: dict[str, Any], payload: ModelPayload | None
) -> None:
    """Write site.json (and the model for an ``ok`` site) to a temporary sibling, then swap."""
    site_dir = Path(site_dir)
    site_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = site_dir.parent / f".{site_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        if payload is not None:
            rec = payload.reconstruction
            sparse = tmp / "sparse"
            sparse.mkdir()
            rec.write_binary(str(sparse))
            for name, f in payload.features.items():
                save_features(features_path(tmp, name), f)
            payload.index.save(tmp / "retrieval.npz")
            pts = list(rec.points3D.values())
            xyz = np.array([p.xyz for p in pts], float).reshape(-1, 3)
            rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
            write_ply(tmp / "points.ply", xyz, rgb)
            if payload.database is not None and payload.database.is_file():
                shutil.copy2(payload.database, tmp / "database.db")
            if payload.views_dir is not None and payload.views_dir.is_dir():
                shutil.copytree(payload.views_dir, tmp / "views")
            if payload.removed_points is not None:
                write_ply(tmp / "points_removed.ply", payload.removed_points)
            if payload.single_run_points is not None:
                write_ply(tmp / SINGLE_RUN_PLY, payload.single_run_points)
            (tmp / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in payload.pairs))
        # site.json last inside the temp folder: a folder without it is never valid.
        (tmp / SITE_JSON).write_text(json.dumps(doc, indent=1, default=_json_default))
        old = None
        if site_dir.exists():
            old = site_dir.parent / f".{site_dir.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(site_dir, old)
        os.replace(tmp, site_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def observed_points(
    rec: Any, image_name: str, features: Features
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """The 3D point ids (K,) a registered view of ``rec`` (a pycolmap.Reconstruction)
    observes and the view's descriptors of them (K, D) from ``features``, in keypoint
    order; empty for a view without a pose or whose keypoints do not match the model's."""
    img = rec.find_image_with_name(image_name)
    if img is None or not img.has_pose or len(features) != img.num_points2D():
        return np.zeros(0, np.int64), np.zeros((0, features.descriptors.shape[1]), np.float32)
    idx = np.asarray(img.get_observation_point2D_idxs(), dtype=np.int64)
    pids = np.array([img.point2D(int(i)).point3D_id for i in idx], dtype=np.int64)
    return pids, np.ascontiguousarray(features.descriptors[idx], dtype=np.float32)


class SiteModelError(RuntimeError):
    """A site folder that is missing, rejected or unreadable; the message says which."""


class SiteModel:
    """A site model read from SITE_DIR (all geometry in the site's ENU metres)."""

    def __init__(self, site_dir: Path, doc: dict[str, Any]) -> None:
        self.site_dir = Path(site_dir)
        self.doc = doc
        self._posed: frozenset[str] | None = None
        self._below_pitch: dict[float, frozenset[str]] = {}
        self._observed: dict[str, tuple[NDArray[np.int64], NDArray[np.float32]]] = {}

    @classmethod
    def load(cls, site_dir: str | os.PathLike[str]) -> SiteModel:
        """Read SITE_DIR/site.json; raises :class:`SiteModelError` if there is none."""
        d = Path(site_dir)
        doc = read_site_json(d)
        if doc is None:
            raise SiteModelError(
                f"{d} holds no site model (no readable {SITE_JSON}); run `planetcal reconstruct`"
            )
        return cls(d, doc)

    @property
    def status(self) -> str:
        return str(self.doc.get("status", "rejected"))

    @property
    def reason(self) -> str:
        return str(self.doc.get("reason", ""))

    @property
    def stats(self) -> dict[str, Any]:
        s: dict[str, Any] = self.doc.get("stats", {})
        return s

    def _stat(self, section: str, key: str) -> float:
        v = self.stats.get(section, {}).get(key)
        try:
            return float(v) if v is not None else float("nan")
        except (TypeError, ValueError):
            return float("nan")

    @property
    def scale_rel_sigma(self) -> float:
        """The site's final relative scale sigma (a fraction; NaN when unknown): every
        distance measured in the site shares this error."""
        v = self._stat("scale", "final_rel_sigma")
        return v if np.isfinite(v) else self._stat("registration", "scale_rel_sigma")

    @property
    def placement_sigma_m(self) -> float:
        """Horizontal sigma (metres, per axis) of the site's placement on WGS84 from the
        GPS fit (NaN when unknown): it moves every camera of the site together."""
        return self._stat("registration", "placement_sigma_m")

    @property
    def gps_inlier_fraction(self) -> float:
        """The fraction of the site's panoramas that passed the whole-site GPS check."""
        return self._stat("registration", "gps_inlier_fraction")

    def _require_ok(self) -> None:
        if self.status != "ok":
            raise SiteModelError(f"site {self.site_dir} was rejected: {self.reason}")

    @property
    def frame(self) -> EnuFrame:
        o = self.doc["origin"]
        return EnuFrame(float(o["lat"]), float(o["lon"]), float(o["alt"]))

    @property
    def has_plane(self) -> bool:
        """Whether the model found a road plane: an ``ok`` site without one localizes
        cameras, but nothing ground-derived (homography, height, distances) is made in it."""
        self._require_ok()
        return self.doc.get("plane_enu") is not None

    @property
    def plane_reason(self) -> str:
        """Why the site has no road plane ("" when it has one)."""
        if self.status != "ok" or self.has_plane:
            return ""
        return str(self.stats.get("plane", {}).get("reason", "no road plane"))

    @property
    def plane(self) -> tuple[FloatArray, float] | None:
        """The road plane ``n . p + d = 0`` in ENU: (normal (3,), d); None for a site
        without one (:attr:`has_plane`)."""
        self._require_ok()
        p = self.doc.get("plane_enu")
        if p is None:
            return None
        return np.asarray(p["normal"], float), float(p["d"])

    @property
    def enu_from_model(self) -> dict[str, Any]:
        self._require_ok()
        d: dict[str, Any] = self.doc["enu_from_model"]
        return d

    @property
    def feature_config(self) -> FeatureConfig:
        """The features the model was built with (after any fallback to SIFT)."""
        return FeatureConfig(**self.doc["feature_config"])

    @cached_property
    def reconstruction(self) -> Any:
        """pycolmap.Reconstruction in ENU metres."""
        import pycolmap

        self._require_ok()
        return pycolmap.Reconstruction(str(self.site_dir / "sparse"))

    @cached_property
    def index(self) -> RetrievalIndex:
        self._require_ok()
        return RetrievalIndex.load(self.site_dir / "retrieval.npz")

    @property
    def view_names(self) -> list[str]:
        return list(self.doc.get("views", {}))

    def features(self, image_name: str) -> Features:
        """Keypoints (+0.5 pixel centres) and descriptors of one view of the model."""
        p = features_path(self.site_dir, image_name)
        if not p.is_file():
            raise SiteModelError(f"no features for view {image_name!r} in {self.site_dir}")
        return load_features(p)

    def retrieve(
        self, features: Features, k: int, exclude: frozenset[str] = frozenset()
    ) -> list[str]:
        """Names of the ``k`` registered views most similar to ``features``, best first,
        none of ``exclude``.

        Unregistered views are skipped: they have no 3D points to lift matches through (on
        the Lund street 4 of the top 5 for one photo were unregistered)."""
        posed = self._posed_views() - exclude
        n = len(self.view_names)
        ranked = self.index.query(features.descriptors, min(n, k + (n - len(posed))))
        return [v for v in ranked if v in posed][:k]

    def observed_points(self, image_name: str) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """:func:`observed_points` of one view, remembered: guided matching asks for every
        view of the site, for every camera and round."""
        if image_name not in self._observed:
            self._observed[image_name] = observed_points(
                self.reconstruction, image_name, self.features(image_name)
            )
        return self._observed[image_name]

    def views_below_pitch(self, min_pitch_deg: float) -> frozenset[str]:
        """Registered views whose optical axis points further down than ``min_pitch_deg``
        (degrees, up +; the model is in ENU, so z is up). Remembered per threshold: every
        localization attempt of every camera of the site asks."""
        if min_pitch_deg not in self._below_pitch:
            out = set()
            for img in self.reconstruction.images.values():
                if img.has_pose:
                    axis = img.cam_from_world().rotation.matrix()[2]  # optical axis in ENU
                    if np.degrees(np.arcsin(np.clip(axis[2], -1.0, 1.0))) < min_pitch_deg:
                        out.add(str(img.name))
            self._below_pitch[min_pitch_deg] = frozenset(out)
        return self._below_pitch[min_pitch_deg]

    def _posed_views(self) -> frozenset[str]:
        if self._posed is None:
            self._posed = frozenset(
                str(img.name) for img in self.reconstruction.images.values() if img.has_pose
            )
        return self._posed

    def view_intrinsics(self, image_name: str) -> CameraIntrinsics:
        """The view's camera (from the reconstruction when registered, else as cut)."""
        img = self.reconstruction.find_image_with_name(image_name)
        if img is not None:
            cam = self.reconstruction.cameras[img.camera_id]
            p = [float(x) for x in cam.params]
            if cam.model_name == "PINHOLE":
                return CameraIntrinsics(cam.width, cam.height, p[0], p[1], p[2], p[3])
            if cam.model_name == "SIMPLE_RADIAL":
                return CameraIntrinsics(cam.width, cam.height, p[0], p[0], p[1], p[2], k1=p[3])
        v = self.doc.get("views", {}).get(image_name)
        if v is None:
            raise SiteModelError(f"no view {image_name!r} in {self.site_dir}")
        return CameraIntrinsics.from_dict(v["intrinsics"])

    def image_path(self, image_name: str) -> Path | None:
        """The view's JPEG, views/<image name>, if the model kept one."""
        p = self.site_dir / "views" / image_name
        return p if p.is_file() else None
