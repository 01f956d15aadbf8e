"""Image pairs by retrieval, not exhaustive matching (the paper's vocabulary-tree step).

Global descriptor per view: VLAD over its local descriptors with a k-means++ vocabulary
built per site; a KD-tree (scipy) over PCA-reduced VLADs gives each view's top-k most
similar views. These are united with GPS neighbours whose view frusta (from GPS position
and heading) can overlap, minus pairs of views cut from one panorama (the rig relates
those; they share no baseline).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from planetcal.tasks.geo import FloatArray
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class RetrievalConfig:
    """Pair selection. Distances in metres, angles in degrees."""

    vocab_size: int = 64
    max_vocab_samples: int = 20_000
    top_k: int = 10
    pca_dim: int = 128
    # GPS neighbours: views of images at most this far apart whose frusta can overlap.
    gps_radius_m: float = 25.0
    frustum_check: bool = True
    # Heading and position are noisy: widen each frustum by this much.
    frustum_margin_deg: float = 10.0
    max_depth_m: float = 25.0
    # Share of one frustum's sample points the other must see for a pair.
    min_frustum_overlap: float = 0.25
    # Keep each view's strongest GPS/frustum neighbours only (0: all).
    max_gps_pairs_per_view: int = 8
    seed: int = 0


@dataclass(frozen=True)
class ViewGeometry:
    """What GPS and heading say about one view, in the site's ENU frame.

    ``group``: the image the view was cut from (views of one group are never paired);
    ``position``: (3,) metres; ``azimuth_deg``: compass azimuth of the optical axis or None
    when unknown (then every direction counts as visible); ``pitch_deg`` up +.
    """

    name: str
    group: str
    position: tuple[float, float, float]
    azimuth_deg: float | None
    hfov_deg: float = 90.0
    vfov_deg: float = 90.0
    pitch_deg: float = 0.0


@dataclass
class PairReport:
    """Pair counts: by retrieval, by GPS/frustum, their union, and exhaustive."""

    n_views: int
    retrieval: int
    gps: int
    union: int
    exhaustive: int
    exhaustive_cross_image: int
    pairs: list[tuple[str, str]] = field(repr=False, default_factory=list)

    def summary(self) -> dict[str, int | float]:
        return {
            "views": self.n_views,
            "pairs_retrieval": self.retrieval,
            "pairs_gps_frustum": self.gps,
            "pairs": self.union,
            "pairs_exhaustive": self.exhaustive,
            "pairs_exhaustive_cross_image": self.exhaustive_cross_image,
            "pair_fraction_of_exhaustive": self.union / max(1, self.exhaustive),
        }


# --- VLAD -------------------------------------------------------------------------


def build_vocabulary(descriptors: Sequence[F32], cfg: RetrievalConfig) -> F32:
    """k-means++ vocabulary (K, D) float32 from the site's local descriptors (N_i, D)."""
    nonempty = [d for d in descriptors if len(d)]
    if not nonempty:
        raise ValueError("no local descriptors to build a vocabulary from")
    alld = np.concatenate(nonempty).astype(np.float32)
    rng = np.random.default_rng(cfg.seed)
    if len(alld) > cfg.max_vocab_samples:
        alld = alld[rng.choice(len(alld), cfg.max_vocab_samples, replace=False)]
    k = int(min(cfg.vocab_size, max(1, len(alld) // 4)))
    return kmeans_pp(alld, k, rng)


def kmeans_pp(x: F32, k: int, rng: np.random.Generator, iterations: int = 10) -> F32:
    """k-means with k-means++ seeding (Arthur and Vassilvitskii): (N, D) -> centroids (k, D).

    Distances by matrix products, so it stays fast for 128-D descriptors.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = len(x)
    xx = np.sum(x * x, axis=1)
    centres = np.empty((k, x.shape[1]), np.float32)
    centres[0] = x[rng.integers(n)]
    d2 = np.maximum(xx - 2.0 * x @ centres[0] + centres[0] @ centres[0], 0.0)
    for i in range(1, k):
        total = float(d2.sum())
        j = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres[i] = x[j]
        d2 = np.minimum(d2, np.maximum(xx - 2.0 * x @ centres[i] + centres[i] @ centres[i], 0.0))
    for _ in range(iterations):
        assign = _nearest_centroid(x, centres)
        onehot = np.zeros((k, n), np.float32)
        onehot[assign, np.arange(n)] = 1.0
        counts = onehot.sum(axis=1)
        sums = onehot @ x
        nonempty = counts > 0
        centres[nonempty] = sums[nonempty] / counts[nonempty, None]
    return centres


def _nearest_centroid(x: F32, centroids: F32) -> NDArray[np.int64]:
    # argmin |x - c|^2 = argmax (x.c - |c|^2 / 2): one matrix product, fast in any dimension.
    c = centroids.astype(np.float32)
    return np.asarray(np.argmax(x.astype(np.float32) @ c.T - 0.5 * np.sum(c * c, axis=1), axis=1))


def vlad(descriptors: F32, vocabulary: F32) -> F32:
    """VLAD (K * D,) float32 of local descriptors (N, D): residuals summed per centroid,
    intra-normalised, signed-square-rooted and L2-normalised (zero vector when N = 0)."""
    k, dim = vocabulary.shape
    out = np.zeros((k, dim), np.float64)
    if len(descriptors):
        assign = _nearest_centroid(descriptors, vocabulary)
        res = descriptors.astype(np.float32) - vocabulary[assign]
        onehot = np.zeros((k, len(descriptors)), np.float32)
        onehot[assign, np.arange(len(descriptors))] = 1.0
        out = (onehot @ res).astype(np.float64)
        norms = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.where(norms > 0, out / np.maximum(norms, 1e-12), 0.0)
    v = out.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    n = np.linalg.norm(v)
    return (v / n if n > 0 else v).astype(np.float32)


@dataclass
class RetrievalIndex:
    """Global descriptors of a site's views and a KD-tree over their PCA projections.

    vocabulary (K, D); names (N,); vlads (N, K*D); mean (K*D,); basis (K*D, P).
    """

    vocabulary: F32
    names: list[str]
    vlads: F32
    mean: F32
    basis: F32
    _tree: cKDTree | None = field(default=None, repr=False)

    @classmethod
    def build(
        cls, names: Sequence[str], descriptors: Sequence[F32], cfg: RetrievalConfig
    ) -> RetrievalIndex:
        vocab = build_vocabulary(descriptors, cfg)
        vl = (
            np.stack([vlad(d, vocab) for d in descriptors])
            if descriptors
            else np.zeros((0, 1), np.float32)
        )
        mean = vl.mean(axis=0)
        centred = vl - mean
        p = int(min(cfg.pca_dim, max(1, len(vl) - 1)))
        _, _, vt = np.linalg.svd(centred.astype(np.float64), full_matrices=False)
        basis = vt[:p].T.astype(np.float32)
        return cls(vocab, list(names), vl.astype(np.float32), mean.astype(np.float32), basis)

    def project(self, vlads: F32) -> F32:
        """VLADs (M, K*D) -> L2-normalised PCA coordinates (M, P)."""
        z = (np.atleast_2d(vlads) - self.mean) @ self.basis
        return (z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.project(self.vlads))
        return self._tree

    def query_vlad(self, v: F32, k: int) -> list[tuple[str, float]]:
        """The ``k`` views nearest to VLAD ``v`` (K*D,), best first, with distances."""
        k = min(k, len(self.names))
        if k <= 0:
            return []
        d, i = self.tree.query(self.project(v[None])[0], k=k)
        d, i = np.atleast_1d(d), np.atleast_1d(i)
        return [(self.names[int(j)], float(dd)) for dd, j in zip(d, i, strict=True)]

    def query(self, descriptors: F32, k: int) -> list[str]:
        """Names of the ``k`` views most similar to an image with local descriptors (N, D)."""
        return [n for n, _ in self.query_vlad(vlad(descriptors, self.vocabulary), k)]

    def save(self, path: Path) -> None:
        np.savez_compressed(
            path,
            vocabulary=self.vocabulary,
            names=np.array(self.names, dtype=object).astype(str),
            vlads=self.vlads,
            mean=self.mean,
            basis=self.basis,
        )

    @classmethod
    def load(cls, path: Path) -> RetrievalIndex:
        with np.load(path, allow_pickle=False) as z:
            return cls(
                z["vocabulary"], [str(n) for n in z["names"]], z["vlads"], z["mean"], z["basis"]
            )


# --- pairs ------------------------------------------------------------------------


def _direction(az_deg: FloatArray, el_deg: FloatArray) -> FloatArray:
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=-1)


def frustum_overlap(views: Sequence[ViewGeometry], cfg: RetrievalConfig) -> NDArray[np.bool_]:
    """(N, N) bool: True where some point in view a's frustum (within ``max_depth_m``) lies in
    view b's widened frustum, or either azimuth is unknown; only for GPS neighbours."""
    n = len(views)
    pos = np.array([v.position for v in views], dtype=np.float64)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    near = dist <= cfg.gps_radius_m
    if not cfg.frustum_check:
        return near
    known = np.array([v.azimuth_deg is not None for v in views])
    az = np.array([v.azimuth_deg if v.azimuth_deg is not None else 0.0 for v in views])
    half_h = np.array([v.hfov_deg / 2 for v in views])
    half_v = np.array([v.vfov_deg / 2 for v in views])
    pitch = np.array([v.pitch_deg for v in views])
    # Samples in each frustum: 5 azimuths x 3 elevations (near the horizon, where the
    # scene is) x 4 depths, relative to the axis.
    fa, fe = np.meshgrid(np.linspace(-0.9, 0.9, 5), [-10.0, 0.0, 10.0])
    depths = np.array([0.15, 0.3, 0.6, 1.0]) * cfg.max_depth_m
    s_az = az[:, None] + fa.ravel()[None] * half_h[:, None]  # (N, 15)
    s_el = pitch[:, None] + fe.ravel()[None]
    dirs = _direction(s_az, s_el)  # (N, 15, 3)
    pts = pos[:, None, None] + dirs[:, :, None] * depths[None, None, :, None]  # (N, 15, 4, 3)
    pts = pts.reshape(n, -1, 3)
    frac = np.zeros((n, n))
    margin = cfg.frustum_margin_deg
    for b in range(n):
        rel = pts - pos[b]  # (N, S, 3)
        rng = np.linalg.norm(rel, axis=-1)
        raz = np.degrees(np.arctan2(rel[..., 0], rel[..., 1]))
        rel_h = np.linalg.norm(rel[..., :2], axis=-1)
        rel_el = np.degrees(np.arctan2(rel[..., 2], rel_h))
        daz = np.abs((raz - az[b] + 180.0) % 360.0 - 180.0)
        vis = (daz <= half_h[b] + margin) & (np.abs(rel_el - pitch[b]) <= half_v[b] + margin)
        vis &= rng <= 1.5 * cfg.max_depth_m
        frac[:, b] = vis.mean(axis=1) if known[b] else 1.0
    score = np.maximum(frac, frac.T)
    score[~known, :] = 1.0
    score[:, ~known] = 1.0
    score = np.where(near, score, 0.0)
    np.fill_diagonal(score, 0.0)
    overlap = score >= cfg.min_frustum_overlap
    if cfg.max_gps_pairs_per_view > 0:
        groups = np.array([v.group for v in views])
        masked = np.where(groups[:, None] == groups[None], 0.0, score)
        keep = np.zeros_like(overlap)
        for a in range(n):
            order = np.argsort(-masked[a], kind="stable")[: cfg.max_gps_pairs_per_view]
            keep[a, order] = True
        overlap &= keep | keep.T
    return overlap & near


def select_pairs(
    views: Sequence[ViewGeometry], index: RetrievalIndex, cfg: RetrievalConfig
) -> PairReport:
    """Pairs (name_a, name_b) to match: retrieval top-k united with GPS/frustum neighbours,
    minus pairs within one image. ``index.names`` must list the views in the same order."""
    names = [v.name for v in views]
    if names != index.names:
        raise ValueError("retrieval index and view geometry list different views")
    n = len(views)
    groups = np.array([v.group for v in views])
    same = groups[:, None] == groups[None]
    retr = np.zeros((n, n), bool)
    if n > 1 and cfg.top_k > 0:
        z = index.project(index.vlads)
        tree = cKDTree(z)
        # Ask for enough neighbours that top_k survive the same-image exclusion.
        per_group = int(np.max(np.unique(groups, return_counts=True)[1]))
        kq = min(n, cfg.top_k + per_group)
        _, idx = tree.query(z, k=kq)
        idx = np.atleast_2d(idx)
        for a in range(n):
            cand = [int(b) for b in idx[a] if b != a and not same[a, b]][: cfg.top_k]
            retr[a, cand] = True
        retr |= retr.T
    geo = frustum_overlap(views, cfg)
    union = (retr | geo) & ~same
    np.fill_diagonal(union, False)
    iu = np.triu_indices(n, 1)
    sel = union[iu]
    pairs = [(names[int(a)], names[int(b)]) for a, b in zip(iu[0][sel], iu[1][sel], strict=True)]
    report = PairReport(
        n_views=n,
        retrieval=int(np.triu(retr & ~same, 1).sum()),
        gps=int(np.triu(geo & ~same, 1).sum()),
        union=len(pairs),
        exhaustive=n * (n - 1) // 2,
        exhaustive_cross_image=int(np.triu(~same, 1).sum()),
        pairs=pairs,
    )
    log.info("pairs: %s", report.summary())
    return report
