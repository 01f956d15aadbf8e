"""Learned features on the CPU through onnxruntime: ALIKED-n16 + LightGlue, XFeat + LighterGlue.

The ONNX graphs come from ``planetcal models build`` (tasks.features.export); this module
needs no torch. Sessions are created once per process (tasks.features.models.get_session).

Image handling, the same for both extractors: the (H, W, 3) uint8 RGB image is resized so
that its longest side is at most ``cfg.resize_max`` and both sides are multiples of 32 (the
networks' stride; the aspect ratio changes by at most 16 px per side), keypoints are found
there and mapped back to full-size pixels with tasks.geo's convention (pixel centres at
+0.5): ``u_full = (x_resized + 0.5) * W / w``. The optional mask (H, W) bool, True where
features are allowed, is applied before keypoint selection, so masked regions do not use
up the ``cfg.max_keypoints`` budget.
"""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np
from numpy.typing import NDArray

from tasks.features.base import FeatureConfig, Features
from tasks.features.models import MODEL_SETS, get_session, models_available
from tasks.log import get_logger

log = get_logger(__name__)

STRIDE = 32

__all__ = [
    "AlikedExtractor",
    "LightGlueMatcher",
    "LighterGlueMatcher",
    "XFeatExtractor",
    "models_available",
    "network_size",
]


def network_size(width: int, height: int, resize_max: int) -> tuple[int, int]:
    """(w, h) the network sees for a (width, height) image: multiples of 32, longest <= max."""
    if width < 1 or height < 1:
        raise ValueError(f"image size {width}x{height} is empty")
    if resize_max < STRIDE:
        raise ValueError(f"FeatureConfig.resize_max={resize_max} must be at least {STRIDE}")
    scale = min(1.0, resize_max / max(width, height))
    cap = (resize_max // STRIDE) * STRIDE

    def snap(v: float) -> int:
        return int(min(cap, max(STRIDE, round(v / STRIDE) * STRIDE)))

    return snap(width * scale), snap(height * scale)


def _check_image(image: Any) -> NDArray[np.uint8]:
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(
            f"image must be (H, W, 3) RGB uint8, got shape {arr.shape}; convert with "
            "cv2.cvtColor(img, cv2.COLOR_BGR2RGB) or drop the alpha channel"
        )
    if arr.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (0..255), got {arr.dtype}")
    if arr.shape[0] < 8 or arr.shape[1] < 8:
        raise ValueError(f"image of {arr.shape[1]}x{arr.shape[0]} px is too small for features")
    return arr


def _check_mask(mask: Any, shape: tuple[int, int]) -> NDArray[np.bool_] | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"mask shape {m.shape} differs from the image's (H, W) {shape}")
    return m.astype(bool, copy=False)


def _empty(image_size: tuple[int, int], dim: int) -> Features:
    return Features(
        keypoints=np.zeros((0, 2), np.float32),
        descriptors=np.zeros((0, dim), np.float32),
        scores=np.zeros((0,), np.float32),
        image_size=image_size,
    )


class _OnnxExtractor:
    """Shared preprocessing and post-processing of the two extractor graphs."""

    name: str = ""
    model_set: ClassVar[str] = ""
    descriptor_dim: ClassVar[int] = 0

    def __init__(self, cfg: FeatureConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else FeatureConfig(name=self.name)  # type: ignore[arg-type]
        if self.cfg.max_keypoints < 1:
            raise ValueError(f"FeatureConfig.max_keypoints={self.cfg.max_keypoints} must be >= 1")
        network_size(STRIDE, STRIDE, self.cfg.resize_max)  # validates resize_max
        self.session = get_session(MODEL_SETS[self.model_set][0])

    def prepare(
        self, image: NDArray[np.uint8], mask: NDArray[np.bool_] | None
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], tuple[float, float]]:
        """Network input (1,3,h,w) in [0,1], allowed map (1,1,h,w) and the (sx, sy) scale."""
        height, width = image.shape[:2]
        w, h = network_size(width, height, self.cfg.resize_max)
        if (w, h) != (width, height):
            shrink = w < width or h < height
            interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            small = cv2.resize(image, (w, h), interpolation=interp)
        else:
            small = image
        tensor = (small.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        if mask is None:
            allowed = np.ones((1, 1, h, w), np.float32)
        else:
            m = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
            allowed = m.astype(np.float32)[None, None]
        return np.ascontiguousarray(tensor), allowed, (width / w, height / h)

    def run(
        self, tensor: NDArray[np.float32], allowed: NDArray[np.float32], max_keypoints: int
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
        """Raw graph outputs: keypoints (N,2) in network pixels (centres at integers),
        scores (N,), descriptors (N,D); best score first."""
        kpts, scores, desc = self.session.run(
            None,
            {
                "image": tensor,
                "allowed": allowed,
                "max_keypoints": np.array([max_keypoints], np.int64),
            },
        )
        return kpts, scores, desc

    def extract(self, image: NDArray[np.uint8], mask: NDArray[np.bool_] | None = None) -> Features:
        """Keypoints of one image.

        image: (H, W, 3) uint8 RGB; mask: (H, W) bool, True where features are allowed.
        Returns at most ``cfg.max_keypoints`` keypoints (N, 2) float32 in full-size pixels
        (centres at +0.5), best score first, with (N, D) unit descriptors.
        """
        img = _check_image(image)
        height, width = img.shape[:2]
        m = _check_mask(mask, (height, width))
        if m is not None and not m.any():
            return _empty((width, height), self.descriptor_dim)
        tensor, allowed, (sx, sy) = self.prepare(img, m)
        if not allowed.any():
            return _empty((width, height), self.descriptor_dim)
        kpts, scores, desc = self.run(tensor, allowed, self.cfg.max_keypoints)
        keep = self.keep(scores)
        kpts, scores, desc = kpts[keep], scores[keep], desc[keep]
        # Selection ranks by the detection score; report in order of the returned score.
        order = np.argsort(-scores, kind="stable")
        kpts, scores, desc = kpts[order], scores[order], desc[order]
        full = (kpts.astype(np.float64) + 0.5) * np.array([sx, sy])
        if m is not None and len(full):
            # The network-size mask is nearest-resized; recheck at full resolution.
            col = np.clip(np.floor(full[:, 0]).astype(np.int64), 0, width - 1)
            row = np.clip(np.floor(full[:, 1]).astype(np.int64), 0, height - 1)
            inside = m[row, col]
            full, scores, desc = full[inside], scores[inside], desc[inside]
        return Features(
            keypoints=full.astype(np.float32),
            descriptors=np.ascontiguousarray(desc, dtype=np.float32),
            scores=scores.astype(np.float32),
            image_size=(width, height),
        )

    def keep(self, scores: NDArray[np.float32]) -> NDArray[np.bool_]:
        return np.ones(scores.shape, bool)


class AlikedExtractor(_OnnxExtractor):
    """ALIKED-n16 keypoints (detection threshold 0.2, NMS radius 2) and 128-d descriptors."""

    name = "aliked"
    model_set = "aliked"
    descriptor_dim = 128


class XFeatExtractor(_OnnxExtractor):
    """XFeat keypoints (threshold 0.05, 5x5 NMS) and 64-d descriptors."""

    name = "xfeat"
    model_set = "xfeat"
    descriptor_dim = 64

    def keep(self, scores: NDArray[np.float32]) -> NDArray[np.bool_]:
        # XFeat keeps only positive reliability scores (its padding gets -1).
        return np.asarray(scores > 0)


class _OnnxMatcher:
    """LightGlue-family matcher over ONNX graphs.

    ``adaptive=True`` (default) repeats LightGlue's own adaptive inference: after each layer
    it stops when enough points are confident (depth) and drops points that are confidently
    unmatchable (width), with the packages' settings, so easy or non-overlapping pairs cost a
    fraction of the full depth. ``adaptive=False`` runs every layer on every point, one graph.
    """

    name: str = ""
    model_set: ClassVar[str] = ""
    descriptor_dim: ClassVar[int] = 0
    n_layers: ClassVar[int] = 0
    depth_confidence: ClassVar[float] = -1.0  # early stop; <= 0 disables
    width_confidence: ClassVar[float] = -1.0  # point pruning; <= 0 disables

    def __init__(self, cfg: FeatureConfig | None = None, adaptive: bool = True) -> None:
        self.cfg = cfg if cfg is not None else FeatureConfig(name=self.model_set)  # type: ignore[arg-type]
        if not 0.0 <= self.cfg.match_threshold < 1.0:
            raise ValueError(
                f"FeatureConfig.match_threshold={self.cfg.match_threshold} must be in [0, 1)"
            )
        files = MODEL_SETS[self.model_set]
        self.adaptive = adaptive
        if adaptive:
            self.enc, self.layer, self.assign = (get_session(f) for f in files[2:5])
        else:
            self.session = get_session(files[1])
        # LightGlue's per-layer confidence thresholds (float32, as its buffer).
        idx = np.arange(self.n_layers, dtype=np.float64)
        self.thresholds = np.clip(0.8 + 0.1 * np.exp(-4.0 * idx / self.n_layers), 0, 1).astype(
            np.float32
        )

    def _check(self, f0: Features, f1: Features) -> None:
        for label, f in (("f0", f0), ("f1", f1)):
            if f.descriptors.ndim != 2 or f.descriptors.shape[1] != self.descriptor_dim:
                raise ValueError(
                    f"{self.name}: {label} descriptors are {f.descriptors.shape}, expected "
                    f"(N, {self.descriptor_dim}); extract them with the matching extractor"
                )
            if len(f.keypoints) != len(f.descriptors):
                raise ValueError(f"{self.name}: {label} has unequal keypoint/descriptor counts")

    @staticmethod
    def _pair_feeds(f0: Features, f1: Features) -> dict[str, NDArray[Any]]:
        return {
            "kpts0": np.ascontiguousarray(f0.keypoints, np.float32)[None],
            "kpts1": np.ascontiguousarray(f1.keypoints, np.float32)[None],
            "desc0": np.ascontiguousarray(f0.descriptors, np.float32)[None],
            "desc1": np.ascontiguousarray(f1.descriptors, np.float32)[None],
            "size0": np.array([f0.image_size], np.float32),
            "size1": np.array([f1.image_size], np.float32),
        }

    def _full(self, f0: Features, f1: Features) -> NDArray[np.int64]:
        m0, ms0 = self.session.run(None, self._pair_feeds(f0, f1))
        valid = ms0[0] > self.cfg.match_threshold
        return np.stack([np.flatnonzero(valid), m0[0][valid]], axis=1).astype(np.int64)

    def _adaptive(self, f0: Features, f1: Features) -> NDArray[np.int64]:
        m, n = len(f0), len(f1)
        d0, d1, e0, e1 = self.enc.run(None, self._pair_feeds(f0, f1))
        ind0 = np.arange(m)
        ind1 = np.arange(n)
        early = self.depth_confidence > 0
        prune = self.width_confidence > 0
        i = 0
        for i in range(self.n_layers):
            if d0.shape[1] == 0 or d1.shape[1] == 0:
                return np.zeros((0, 2), np.int64)
            d0, d1, t0, t1, s0, s1 = self.layer.run(
                None,
                {"desc0": d0, "desc1": d1, "enc0": e0, "enc1": e1, "layer": np.array([i])},
            )
            if i == self.n_layers - 1:
                break  # no early stop or pruning after the last layer
            thr = self.thresholds[i]
            if early:
                conf = np.concatenate([t0[0], t1[0]])
                ratio_confident = 1.0 - np.float32((conf < thr).sum()) / np.float32(m + n)
                if ratio_confident > self.depth_confidence:
                    break
            if prune:
                keep0 = s0[0] > 1 - self.width_confidence
                keep1 = s1[0] > 1 - self.width_confidence
                if early:  # low-confidence points are never pruned
                    keep0 |= t0[0] <= thr
                    keep1 |= t1[0] <= thr
                ind0, d0, e0 = ind0[keep0], d0[:, keep0], e0[:, :, :, keep0]
                ind1, d1, e1 = ind1[keep1], d1[:, keep1], e1[:, :, :, keep1]
        if d0.shape[1] == 0 or d1.shape[1] == 0:
            return np.zeros((0, 2), np.int64)
        m0, ms0 = self.assign.run(
            None,
            {
                "desc0": np.ascontiguousarray(d0),
                "desc1": np.ascontiguousarray(d1),
                "layer": np.array([i]),
            },
        )
        valid = ms0[0] > self.cfg.match_threshold
        return np.stack([ind0[valid], ind1[m0[0][valid]]], axis=1).astype(np.int64)

    def match(self, f0: Features, f1: Features) -> NDArray[np.int64]:
        """Index pairs (M, 2) int64 of mutually matched keypoints with score > threshold.

        Keypoints are normalised by each image's ``image_size`` (width, height).
        """
        self._check(f0, f1)
        if len(f0) == 0 or len(f1) == 0:
            return np.zeros((0, 2), np.int64)
        return self._adaptive(f0, f1) if self.adaptive else self._full(f0, f1)


class LightGlueMatcher(_OnnxMatcher):
    """LightGlue trained for ALIKED: 9 layers, depth confidence 0.95, width 0.99."""

    name = "lightglue"
    model_set = "aliked"
    descriptor_dim = 128
    n_layers = 9
    depth_confidence = 0.95
    width_confidence = 0.99


class LighterGlueMatcher(_OnnxMatcher):
    """LighterGlue for XFeat: 6 layers, no early stop, width confidence 0.95 (its defaults)."""

    name = "lighterglue"
    model_set = "xfeat"
    descriptor_dim = 64
    n_layers = 6
    depth_confidence = -1.0
    width_confidence = 0.95
