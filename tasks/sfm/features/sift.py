"""SIFT (OpenCV) keypoints with RootSIFT descriptors, and a mutual-nearest-neighbour matcher
with Lowe's ratio test: the baseline features and the fallback when no learned models exist."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.sfm.features.base import FeatureConfig, Features


def _gray(image: NDArray[np.uint8]) -> NDArray[Any]:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    raise ValueError(f"expected an (H, W) or (H, W, 3) uint8 image, got shape {image.shape}")


class SiftExtractor:
    """OpenCV SIFT on the image resized so its longest side is at most ``cfg.resize_max``.

    Keypoints come back in full-size pixels with centres at +0.5 (planetcal.tasks.geo); descriptors
    are RootSIFT (L1-normalised, square-rooted: Euclidean distance then compares them as the
    Hellinger kernel does), (N, 128) float32; scores are the detector responses.
    """

    name = "sift"

    def __init__(self, cfg: FeatureConfig) -> None:
        self.cfg = cfg
        self._sift = cv2.SIFT.create(nfeatures=cfg.max_keypoints)

    def extract(self, image: NDArray[np.uint8], mask: NDArray[np.bool_] | None = None) -> Features:
        gray = _gray(np.asarray(image))
        if gray.dtype != np.uint8:
            raise ValueError(f"SIFT needs a uint8 image, got {gray.dtype}")
        h, w = gray.shape
        scale = min(1.0, self.cfg.resize_max / max(h, w))
        small: NDArray[Any] = gray
        small_mask: NDArray[Any] | None = None if mask is None else mask.astype(np.uint8) * 255
        if scale < 1.0:
            size = (max(1, round(w * scale)), max(1, round(h * scale)))
            small = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
            if small_mask is not None:
                small_mask = cv2.resize(small_mask, size, interpolation=cv2.INTER_NEAREST)
        kps, desc = self._sift.detectAndCompute(small, small_mask)
        if desc is None or len(kps) == 0:
            return Features(
                np.zeros((0, 2), np.float32),
                np.zeros((0, 128), np.float32),
                np.zeros((0,), np.float32),
                (w, h),
            )
        # OpenCV keypoints put pixel centres on integers: +0.5 to our convention.
        xy = np.array([k.pt for k in kps], dtype=np.float64) + 0.5
        sx, sy = w / small.shape[1], h / small.shape[0]
        xy = xy * [sx, sy]
        scores = np.array([k.response for k in kps], dtype=np.float32)
        d = desc.astype(np.float32)
        d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
        d = np.sqrt(d)
        order = np.argsort(-scores)[: self.cfg.max_keypoints]
        return Features(xy[order].astype(np.float32), d[order], scores[order], (w, h))


class MutualNNMatcher:
    """Mutual nearest neighbours in descriptor space that also pass Lowe's ratio test
    (``cfg.ratio``) in both directions; returns (M, 2) int64 index pairs."""

    name = "mnn"

    def __init__(self, cfg: FeatureConfig) -> None:
        self.cfg = cfg

    def match(self, f0: Features, f1: Features) -> NDArray[np.int64]:
        if len(f0) < 2 or len(f1) < 2:
            return np.zeros((0, 2), np.int64)
        d0 = f0.descriptors.astype(np.float32, copy=False)
        d1 = f1.descriptors.astype(np.float32, copy=False)
        n0 = np.sum(d0 * d0, axis=1)
        n1 = np.sum(d1 * d1, axis=1)
        if np.all(np.abs(n0 - 1.0) < 1e-3) and np.all(np.abs(n1 - 1.0) < 1e-3):
            return self._match_unit(d0, d1)
        return self._match_general(d0, d1, n0, n1)

    def _match_unit(self, d0: NDArray[np.float32], d1: NDArray[np.float32]) -> NDArray[np.int64]:
        """Unit descriptors (RootSIFT's are): the squared distance is 2 - 2 a.b, so both
        directions rank by one similarity matrix (N0, N1). Only reductions numpy does fast
        are used on it: argmax and max along rows, max down the columns (an argmax down
        the columns of a C-ordered matrix takes 4-5 times the product itself). A row's best
        is mutual when it is its column's maximum too; a column's second best is its
        maximum once the column's maximum is masked."""
        sim = d0 @ d1.T
        idx0 = np.arange(len(d0))
        nn01 = np.argmax(sim, axis=1)
        best01 = sim[idx0, nn01]
        col_best = np.max(sim, axis=0)
        sim[idx0, nn01] = -np.inf
        second01 = np.max(sim, axis=1)
        sim[idx0, nn01] = best01
        at_best = sim >= col_best[None, :]
        tied = None
        if np.count_nonzero(at_best) > sim.shape[1]:
            tied = np.count_nonzero(at_best, axis=0) > 1
        np.putmask(sim, at_best, -np.inf)
        col_second = np.max(sim, axis=0)
        if tied is not None:
            # A tie for a column's best is its second best too: the ratio test fails it.
            col_second[tied] = col_best[tied]

        def dist(s: NDArray[np.float32]) -> NDArray[np.float32]:
            return np.maximum(2.0 - 2.0 * s, 0.0)

        r2 = self.cfg.ratio**2
        ok = best01 >= col_best[nn01]
        ok &= dist(best01) < r2 * dist(second01)
        ok &= dist(best01) < r2 * dist(col_second[nn01])
        return np.stack([idx0[ok], nn01[ok]], axis=1).astype(np.int64)

    def _match_general(
        self,
        d0: NDArray[np.float32],
        d1: NDArray[np.float32],
        n0: NDArray[np.float32],
        n1: NDArray[np.float32],
    ) -> NDArray[np.int64]:
        # Squared Euclidean distance = |a|^2 + |b|^2 - 2 a.b: one matrix product.
        sim = d0 @ d1.T
        idx0 = np.arange(len(d0))
        idx1 = np.arange(len(d1))
        nn01 = np.argmax(sim - 0.5 * n1[None, :], axis=1)
        nn10 = np.argmax(sim - 0.5 * n0[:, None], axis=0)

        def dist(i: NDArray[np.int64], j: NDArray[np.int64]) -> NDArray[np.float32]:
            return np.maximum(n0[i] + n1[j] - 2.0 * sim[i, j], 0.0)

        best01 = dist(idx0, nn01)
        best10 = dist(nn10, idx1)
        # Second-best distances: mask the best and take the next.
        tmp = sim - 0.5 * n1[None, :]
        tmp[idx0, nn01] = -np.inf
        second01 = np.maximum(n0 - 2.0 * np.max(tmp, axis=1), 0.0)
        tmp = sim - 0.5 * n0[:, None]
        tmp[nn10, idx1] = -np.inf
        second10 = np.maximum(n1 - 2.0 * np.max(tmp, axis=0), 0.0)
        r2 = self.cfg.ratio**2
        ok = nn10[nn01] == idx0
        ok &= best01 < r2 * second01
        ok &= best10[nn01] < r2 * second10[nn01]
        return np.stack([idx0[ok], nn01[ok]], axis=1).astype(np.int64)
