"""2D-3D correspondences of a frame in a site model: the frame matched to the site's views
and the matches lifted to 3D points through the views' tracks.

``uv`` (N, 2) distorted frame pixels (centres at +0.5); ``xyz`` (N, 3) ENU metres.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import FeatureConfig, Features

log = get_logger(__name__)

FloatArray = NDArray[np.float64]


class SiteLike(Protocol):
    """What localization needs of a site model
    (:class:`planetcal.tasks.sfm.site_model.SiteModel`)."""

    @property
    def reconstruction(self) -> Any: ...  # pycolmap.Reconstruction in ENU metres

    @property
    def feature_config(self) -> FeatureConfig: ...

    def features(self, image_name: str) -> Features: ...

    def retrieve(
        self, features: Features, k: int, exclude: frozenset[str] = frozenset()
    ) -> list[str]: ...


@dataclass
class Correspondences:
    """2D-3D pairs of a frame: uv (N, 2) px, xyz (N, 3) ENU m, point ids (N,), and for
    each pair the views that voted for it."""

    uv: FloatArray
    xyz: FloatArray
    point3D_ids: NDArray[np.int64]
    views: list[list[str]]


def collect_correspondences(
    frame_features: Features | list[Features],
    site: SiteLike,
    view_names: list[str],
    matcher: Any,
    match_memo: dict[tuple[int, str], NDArray[np.int64]] | None = None,
) -> Correspondences:
    """Match the frame to each view and lift the matches through the views' tracks.

    ``match_memo`` keeps each (part, view) match, keyed by the part object's id and the
    view name, for the next call with the same parts (the caller keeps the parts alive).

    ``frame_features`` may be several extractions of the frame (scales, simulated tilts),
    each matched to the views on its own so that a point found twice does not fail the
    ratio test against itself. A frame keypoint matched to several views may reach
    different 3D points; it keeps the one most views agree on (ties: the longer track).
    Then each 3D point keeps one keypoint (most votes; ties: the first part), so no point
    is counted twice by RANSAC.
    """
    parts = frame_features if isinstance(frame_features, list) else [frame_features]
    offsets = np.cumsum([0] + [len(f) for f in parts])
    keypoints = (
        np.concatenate([f.keypoints for f in parts]) if parts else np.zeros((0, 2), np.float32)
    )
    rec = site.reconstruction
    votes: dict[int, dict[int, list[str]]] = defaultdict(lambda: defaultdict(list))
    for name in view_names:
        image = rec.find_image_with_name(name)
        if image is None:
            log.warning("view %s is not in the reconstruction; skipped", name)
            continue
        vf = site.features(name)
        pts2d = image.points2D
        if len(vf) != len(pts2d):
            log.warning(
                "view %s has %d keypoints but %d points2D in the model; skipped",
                name, len(vf), len(pts2d),
            )  # fmt: skip
            continue
        for part, off in zip(parts, offsets[:-1], strict=True):
            memo_key = (id(part), name)
            if match_memo is not None and memo_key in match_memo:
                matches = match_memo[memo_key]
            else:
                matches = np.asarray(matcher.match(part, vf), dtype=np.int64).reshape(-1, 2)
                if match_memo is not None:
                    match_memo[memo_key] = matches
            for qi, vi in matches:
                p2 = pts2d[int(vi)]
                if p2.has_point3D():
                    votes[int(qi) + int(off)][int(p2.point3D_id)].append(name)
    best_of_point: dict[int, tuple[int, int, list[str]]] = {}  # pid -> (votes, -qi, views)
    for qi, cands in votes.items():
        pid, vs = max(cands.items(), key=lambda kv: (len(kv[1]), rec.point3D(kv[0]).track.length()))
        key = (len(set(vs)), -qi)
        if pid not in best_of_point or key > best_of_point[pid][:2]:
            best_of_point[pid] = (key[0], key[1], vs)
    uv, xyz, ids, views = [], [], [], []
    for pid, (_, neg_qi, vs) in sorted(best_of_point.items(), key=lambda kv: -kv[1][1]):
        uv.append(keypoints[-neg_qi].astype(np.float64))
        xyz.append(np.asarray(rec.point3D(pid).xyz, dtype=np.float64))
        ids.append(pid)
        views.append(sorted(set(vs)))
    if not uv:
        return Correspondences(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64), [])
    return Correspondences(np.array(uv), np.array(xyz), np.array(ids, dtype=np.int64), views)


def view_observed_points(
    site: SiteLike, name: str
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """3D point ids (K,) a view observes and its descriptors of them (K, D): the site's
    memo where it keeps one (:meth:`planetcal.tasks.sfm.site_model.SiteModel.
    observed_points`)."""
    from planetcal.tasks.sfm.site_model import observed_points

    memo = getattr(site, "observed_points", None)
    if memo is not None:
        out: tuple[NDArray[np.int64], NDArray[np.float32]] = memo(name)
        return out
    return observed_points(site.reconstruction, name, site.features(name))


def inliers_per_view(inliers: NDArray[np.bool_], views: list[list[str]]) -> dict[str, int]:
    """Inlier correspondences per view (a correspondence counts for each view it came from)."""
    per_view: dict[str, int] = defaultdict(int)
    for ok, vs in zip(inliers, views, strict=False):
        if ok:
            for v in vs:
                per_view[v] += 1
    return dict(per_view)
