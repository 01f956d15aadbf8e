"""Group cameras into sites: cameras close enough to share one street-level site model.

Two cameras belong to the same site when a chain of cameras joins them with no link longer
than ``max_gap_m`` (single linkage). A KD-tree on ECEF positions finds every close pair in
O(N log N); connected components of that pair graph are the groups. Single linkage can snake:
a row of cameras 50 m apart along a highway would become one km-long "site" whose imagery
search no longer fits one model, so a group whose span (largest pairwise distance) exceeds
``max_span_m`` is split by complete-linkage clustering into pieces no wider than that.

A site's id is a hash of its sorted member camera ids, so the same cameras give the same
site id on every run (and a site whose membership changed gets a new one).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from planetcal.tasks.config import content_hash
from planetcal.tasks.geo import ecef_from_wgs84, haversine_m, wgs84_from_ecef
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

DEFAULT_MAX_GAP_M = 60.0
DEFAULT_MAX_SPAN_M = 150.0
# Complete linkage needs all pairwise distances of a group (N^2 / 2 floats); a larger group
# is first cut in two along its longest axis until pieces are this small.
_MAX_LINKAGE_GROUP = 1500


class HasPosition(Protocol):
    """Anything with a camera id and a WGS84 position in degrees (e.g. ``CameraRow``)."""

    @property
    def camera_id(self) -> str: ...

    @property
    def lat(self) -> float: ...

    @property
    def lon(self) -> float: ...


@dataclass(frozen=True)
class SitePlan:
    """One site: cameras that share a site model.

    ``lat``/``lon`` (degrees) is the members' centroid on the ellipsoid; ``radius_m`` is the
    distance from it to the farthest member (0 for a one-camera site), so an imagery search
    covering every member's surroundings uses ``radius_m + per-camera radius``.
    """

    site_id: str
    camera_ids: tuple[str, ...]
    lat: float
    lon: float
    radius_m: float

    @property
    def n_cameras(self) -> int:
        return len(self.camera_ids)


def site_id_for(camera_ids: Iterable[str]) -> str:
    """The stable id of the site holding exactly these cameras: ``site-<12 hex>``."""
    return "site-" + content_hash(*sorted(camera_ids), length=12)


def group_sites(
    cameras: Sequence[HasPosition],
    max_gap_m: float = DEFAULT_MAX_GAP_M,
    max_span_m: float = DEFAULT_MAX_SPAN_M,
) -> list[SitePlan]:
    """Group ``cameras`` into sites (single linkage at ``max_gap_m`` metres, span-capped).

    Every camera lands in exactly one site. Sites are returned sorted by ``site_id``.
    ``max_span_m`` bounds the largest distance between two cameras of one site; it must be
    at least ``max_gap_m``. Raises ``ValueError`` naming the cameras for duplicate ids or
    non-finite / out-of-range coordinates (a validated catalog has none).
    """
    if not (max_gap_m > 0 and math.isfinite(max_gap_m)):
        raise ValueError(f"max_gap_m must be a positive number of metres, got {max_gap_m}")
    if not (max_span_m >= max_gap_m and math.isfinite(max_span_m)):
        raise ValueError(f"max_span_m ({max_span_m}) must be finite and >= max_gap_m ({max_gap_m})")
    if not cameras:
        return []

    ids = [str(c.camera_id) for c in cameras]
    dupes = sorted(k for k, n in Counter(ids).items() if n > 1)
    if dupes:
        raise ValueError(f"duplicate camera ids cannot be grouped: {dupes[:10]}; fix the catalog")
    lat = np.array([float(c.lat) for c in cameras], dtype=np.float64)
    lon = np.array([float(c.lon) for c in cameras], dtype=np.float64)
    bad = ~(np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180))
    if bad.any():
        named = [ids[i] for i in np.flatnonzero(bad)[:10]]
        raise ValueError(f"cameras with invalid lat/lon cannot be grouped: {named}")

    # Road-level heights are unknown here; on the ellipsoid a 60 m chord and a 60 m geodesic
    # differ by far less than a millimetre, so chord distance in ECEF is the distance we want.
    p_in_ecef = ecef_from_wgs84(lat, lon, 0.0)
    n = len(ids)
    tree = cKDTree(p_in_ecef)
    pairs = tree.query_pairs(r=max_gap_m, output_type="ndarray")
    graph = coo_matrix(
        (np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n)
    )
    n_groups, labels = connected_components(graph, directed=False)

    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    groups = np.split(order, bounds)

    pieces: list[NDArray[np.intp]] = []
    n_split = 0
    for members in groups:
        if len(members) == 1:
            pieces.append(members)
            continue
        # Sorted by id, so that splitting (tie-breaks in the clustering) depends only on
        # which cameras there are, not on their order in the catalog.
        members = members[np.argsort(np.array([ids[i] for i in members]), kind="stable")]
        capped = _cap_span(members, p_in_ecef, max_span_m)
        n_split += len(capped) > 1
        pieces.extend(capped)
    sites = _site_plans(pieces, ids, p_in_ecef, lat, lon)
    sites.sort(key=lambda s: s.site_id)
    log.debug(
        "grouped %d cameras into %d sites (%d linked groups, %d split for span > %.0f m)",
        n,
        len(sites),
        n_groups,
        n_split,
        max_span_m,
    )
    return sites


def _cap_span(
    members: NDArray[np.intp], p_in_ecef: NDArray[np.float64], max_span_m: float
) -> list[NDArray[np.intp]]:
    """Split one linked group into pieces whose span is at most ``max_span_m``."""
    if len(members) == 1:
        return [members]
    pts = p_in_ecef[members]
    # Cheap upper bound first: the bounding-box diagonal bounds the span.
    if float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) <= max_span_m:
        return [members]
    if len(members) > _MAX_LINKAGE_GROUP:
        # Halve along the principal axis; each half is capped recursively.
        centred = pts - pts.mean(axis=0)
        axis = np.linalg.svd(centred, full_matrices=False)[2][0]
        proj = centred @ axis
        cut = proj <= np.median(proj)
        if cut.all() or not cut.any():
            cut = np.arange(len(members)) < len(members) // 2
        return _cap_span(members[cut], p_in_ecef, max_span_m) + _cap_span(
            members[~cut], p_in_ecef, max_span_m
        )
    dists = pdist(pts)
    if float(dists.max()) <= max_span_m:
        return [members]
    # Complete linkage: a cluster's merge height is its diameter, so cutting the tree at
    # max_span_m gives the fewest pieces this greedy method finds, each within the cap.
    labels = fcluster(linkage(dists, method="complete"), t=max_span_m, criterion="distance")
    return [members[labels == k] for k in np.unique(labels)]


def _site_plans(
    pieces: list[NDArray[np.intp]],
    ids: list[str],
    p_in_ecef: NDArray[np.float64],
    lat: NDArray[np.float64],
    lon: NDArray[np.float64],
) -> list[SitePlan]:
    """One SitePlan per piece (indices into ids/lat/lon); centres computed in one batch."""
    multi = [k for k, m in enumerate(pieces) if len(m) > 1]
    centres = np.empty((len(pieces), 2))
    for k, m in enumerate(pieces):
        if len(m) == 1:
            centres[k] = lat[m[0]], lon[m[0]]
    if multi:
        # Mean in ECEF, projected back to the ellipsoid: no trouble at the antimeridian.
        means = np.stack([p_in_ecef[pieces[k]].mean(axis=0) for k in multi])
        centres[multi] = wgs84_from_ecef(means)[:, :2]
    sites = []
    for k, members in enumerate(pieces):
        camera_ids = tuple(sorted(ids[i] for i in members))
        c_lat, c_lon = float(centres[k, 0]), float(centres[k, 1])
        radius = 0.0
        if len(members) > 1:
            radius = float(np.max(haversine_m(c_lat, c_lon, lat[members], lon[members])))
        sites.append(SitePlan(site_id_for(camera_ids), camera_ids, c_lat, c_lon, radius))
    return sites


def cameras_per_site(sites: Iterable[SitePlan]) -> dict[int, int]:
    """Distribution ``{cameras in a site: number of such sites}``, sorted by size."""
    counts = Counter(s.n_cameras for s in sites)
    return dict(sorted(counts.items()))
