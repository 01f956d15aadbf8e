"""Learned features on the CPU through onnxruntime: ALIKED-n16 + LightGlue, XFeat + LighterGlue.

The ONNX graphs come from ``planetcal models build`` (planetcal.tasks.model_build.build); this module
needs no torch. Sessions are created once per process (planetcal.tasks.sfm.features.models.get_session).
Matchers run LightGlue's adaptive depth and width by default (``FeatureConfig.matcher_mode``)
and compute each view's pair-independent part once for all its pairs (:class:`_ViewCache`);
``python -m benchmarks.features_speed`` measures every mode on a synthetic site's pairs.

Image handling, the same for both extractors: the (H, W, 3) uint8 RGB image is resized so
that its longest side is at most ``cfg.resize_max`` and both sides are multiples of 32 (the
networks' stride; the aspect ratio changes by at most 16 px per side), keypoints are found
there and mapped back to full-size pixels with planetcal.tasks.geo's convention (pixel centres at
+0.5): ``u_full = (x_resized + 0.5) * W / w``. The optional mask (H, W) bool, True where
features are allowed, is applied before keypoint selection, so masked regions do not use
up the ``cfg.max_keypoints`` budget.

The extractors and their matchers stay in one module of about 620 lines because each pair
is one network's two halves: a matcher reads only its own extractor's descriptors,
keypoint layout and image size (``get_matcher`` pairs them by feature name), and both run
through the same session, thread-share and arena handling.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import FeatureConfig, Features
from planetcal.tasks.sfm.features.models import (
    MODEL_SETS,
    SPLIT_LAYER_MODELS,
    ModelsNotBuiltError,
    OrtSettings,
    arena_released_after_runs,
    extractor_settings,
    get_session,
    models_available,
    ort_settings,
    run_options,
    sessions_of,
    split_layers_available,
)

log = get_logger(__name__)

STRIDE = 32

__all__ = [
    "AlikedExtractor",
    "LightGlueMatcher",
    "LighterGlueMatcher",
    "MatchStats",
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
        # The session of this thread's share of the cores (planetcal.tasks.sfm.features.models.
        # ort_threads_shared_by): the default one unless views are extracted side by side.
        settings = extractor_settings()
        session = (
            self.session
            if settings == ort_settings()
            else get_session(MODEL_SETS[self.model_set][0], settings=settings)
        )
        kpts, scores, desc = session.run(
            None,
            {
                "image": tensor,
                "allowed": allowed,
                "max_keypoints": np.array([max_keypoints], np.int64),
            },
            run_options(),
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

    def release_arenas(self) -> None:
        """Give back the memory arena of every session of this extractor's graph: after a
        site's views, whose arenas (about 1.4 GB for ALIKED's 1,024-px views on two
        threads) the site's cameras would otherwise carry through their localization. A
        blank 32 px image runs with arena shrinkage (planetcal.tasks.sfm.features.models.
        arena_released_after_runs), which frees every chunk no run holds."""
        tensor, allowed, _ = self.prepare(np.zeros((STRIDE, STRIDE, 3), np.uint8), None)
        feeds = {"image": tensor, "allowed": allowed, "max_keypoints": np.array([1], np.int64)}
        with arena_released_after_runs():
            for session in sessions_of(MODEL_SETS[self.model_set][0]):
                session.run(None, feeds, run_options())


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


@dataclass(frozen=True)
class MatchStats:
    """How one pair was matched: ``layers`` run (1..n_layers), the points of each image
    left at the assignment (``kept0``/``kept1``; pruning drops the others), and whether the
    per-view state of each image came from the view cache (``cached0``/``cached1``)."""

    layers: int
    kept0: int
    kept1: int
    cached0: bool = False
    cached1: bool = False


@dataclass(frozen=True)
class _ViewState:
    """What a matcher computes from one view alone, reused by every pair it is in.

    desc: (1, N, E) float32, the input projection of the descriptors, or, when
    ``self_done``, the output of layer 0's self-attention block (which sees only this view);
    enc: (2, 1, 1, N, Dh) float32 rotary encoding (cos, sin) of the normalised keypoints.
    """

    desc: NDArray[np.float32]
    enc: NDArray[np.float32]
    self_done: bool

    @property
    def nbytes(self) -> int:
        return int(self.desc.nbytes + self.enc.nbytes)


class _ViewCache:
    """Per-view matcher states, keyed by the identity of the Features object.

    An entry lives while its Features object does (a weak reference drops it when the
    object is collected, so a recycled ``id`` never hits a stale entry) and while the
    cache's byte budget allows (least recently used first out). The keypoint and descriptor
    arrays' identities are part of the key, so replacing them on the object misses.
    Thread-safe: Dask workers may run several matches at once on the process's matcher.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[int, tuple[weakref.ref[Features], tuple[int, ...], _ViewState]]
        self._items = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        # Weak-reference callbacks run inside garbage collection, possibly while this
        # thread holds the lock mid-update: they queue the key, purged under the lock.
        self._dead: list[tuple[int, weakref.ref[Features]]] = []
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _signature(f: Features) -> tuple[int, ...]:
        return (id(f.keypoints), id(f.descriptors), *f.image_size, len(f))

    def _died(self, key: int, ref: weakref.ref[Features]) -> None:
        self._dead.append((key, ref))
        # Free the state now unless the lock is taken (then the next call purges it).
        if self._lock.acquire(blocking=False):
            try:
                self._purge()
            finally:
                self._lock.release()

    def _purge(self) -> None:
        while self._dead:
            key, ref = self._dead.pop()
            item = self._items.get(key)
            if item is not None and item[0] is ref:
                self._bytes -= item[2].nbytes
                del self._items[key]

    def get(self, f: Features) -> _ViewState | None:
        """The state cached for this very object, or None."""
        with self._lock:
            self._purge()
            item = self._items.get(id(f))
            if item is None or item[0]() is not f or item[1] != self._signature(f):
                self.misses += 1
                return None
            self._items.move_to_end(id(f))
            self.hits += 1
            return item[2]

    def put(self, f: Features, state: _ViewState) -> None:
        """Keep ``state`` for ``f`` (not at all if it alone exceeds the budget)."""
        if state.nbytes > self.max_bytes:
            return
        key = id(f)
        ref = weakref.ref(f, lambda r: self._died(key, r))
        with self._lock:
            self._purge()
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old[2].nbytes
            self._items[key] = (ref, self._signature(f), state)
            self._bytes += state.nbytes
            while self._bytes > self.max_bytes and self._items:
                _, (_, _, evicted) = self._items.popitem(last=False)
                self._bytes -= evicted.nbytes

    @property
    def nbytes(self) -> int:
        return self._bytes

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._dead.clear()
            self._bytes = 0

    def __len__(self) -> int:
        with self._lock:
            self._purge()
            return len(self._items)


# A standard site's 96 views at 2048 keypoints take about 290 MB (ALIKED's LightGlue) or
# 220 MB (LighterGlue); the budget holds them all with room for a second site's pairs.
VIEW_CACHE_BYTES = 512 * 2**20


class _OnnxMatcher:
    """LightGlue-family matcher over ONNX graphs.

    ``FeatureConfig.matcher_mode == "adaptive"`` (default) repeats LightGlue's own adaptive
    inference: after each layer it stops when enough points are confident (depth) and drops
    points that are confidently unmatchable (width), with the packages' settings unless
    ``FeatureConfig.depth_confidence``/``width_confidence`` say otherwise, so easy or
    non-overlapping pairs cost a fraction of the full depth. It computes what depends on one
    view alone (descriptor projection, positional encoding and, where the split-layer
    graphs are built, layer 0's self-attention) once per view and reuses it in every pair
    of that view (:class:`_ViewCache`). ``"full"`` runs every layer on every point, one
    graph: the reference.
    """

    name: str = ""
    model_set: ClassVar[str] = ""
    descriptor_dim: ClassVar[int] = 0
    n_layers: ClassVar[int] = 0
    default_depth_confidence: ClassVar[float] = -1.0  # early stop; <= 0 disables
    default_width_confidence: ClassVar[float] = -1.0  # point pruning; <= 0 disables

    def __init__(
        self,
        cfg: FeatureConfig | None = None,
        adaptive: bool | None = None,
        *,
        split_layers: bool | None = None,
        view_cache_bytes: int = VIEW_CACHE_BYTES,
        settings: OrtSettings | None = None,
    ) -> None:
        """``adaptive`` overrides ``cfg.matcher_mode`` (None: the config decides);
        ``split_layers`` forces (True) or forbids (False) the self/cross graphs (None: use
        them when built); ``view_cache_bytes`` 0 turns the per-view reuse off;
        ``settings`` chooses onnxruntime settings (benchmarks; default the run time's)."""
        self.cfg = cfg if cfg is not None else FeatureConfig(name=self.model_set)  # type: ignore[arg-type]
        if not 0.0 <= self.cfg.match_threshold < 1.0:
            raise ValueError(
                f"FeatureConfig.match_threshold={self.cfg.match_threshold} must be in [0, 1)"
            )
        self.adaptive = self.cfg.matcher_mode == "adaptive" if adaptive is None else adaptive
        if self.cfg.matcher_mode not in ("adaptive", "full"):
            raise ValueError(
                f"FeatureConfig.matcher_mode={self.cfg.matcher_mode!r}: choose adaptive or full"
            )
        self.depth_confidence = self._confidence("depth", self.cfg.depth_confidence)
        self.width_confidence = self._confidence("width", self.cfg.width_confidence)
        files = MODEL_SETS[self.model_set]
        self.split = False
        self.views = _ViewCache(view_cache_bytes)
        if self.adaptive:
            self.enc = get_session(files[2], settings=settings)
            self.assign = get_session(files[4], settings=settings)
            available = split_layers_available(self.model_set)
            if split_layers and not available:
                raise ModelsNotBuiltError(
                    f"{self.name}: the split-layer graphs {SPLIT_LAYER_MODELS[self.model_set]} "
                    "are not built: run `planetcal models build`"
                )
            self.split = available if split_layers is None else split_layers
            if self.split:
                self_file, cross_file = SPLIT_LAYER_MODELS[self.model_set]
                self.self_block = get_session(self_file, settings=settings)
                self.cross_block = get_session(cross_file, settings=settings)
            else:
                self.layer = get_session(files[3], settings=settings)
                if split_layers is None:
                    log.info(
                        "%s: no split-layer graphs in the models cache (built before they "
                        "existed): layer 0 runs per pair; `planetcal models build` adds them",
                        self.name,
                    )
        else:
            self.session = get_session(files[1], settings=settings)
        # LightGlue's per-layer confidence thresholds (float32, as its buffer).
        idx = np.arange(self.n_layers, dtype=np.float64)
        self.thresholds = np.clip(0.8 + 0.1 * np.exp(-4.0 * idx / self.n_layers), 0, 1).astype(
            np.float32
        )

    def _confidence(self, which: str, value: float | None) -> float:
        if value is None:
            return float(getattr(self, f"default_{which}_confidence"))
        if value >= 1.0:
            raise ValueError(
                f"FeatureConfig.{which}_confidence={value} must be below 1 (<= 0 disables)"
            )
        return float(value)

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

    def _full(self, f0: Features, f1: Features) -> tuple[NDArray[np.int64], MatchStats]:
        m0, ms0 = self.session.run(None, self._pair_feeds(f0, f1))
        valid = ms0[0] > self.cfg.match_threshold
        matches = np.stack([np.flatnonzero(valid), m0[0][valid]], axis=1).astype(np.int64)
        return matches, MatchStats(self.n_layers, len(f0), len(f1))

    def _view_state(self, f: Features) -> tuple[_ViewState, bool]:
        """The view's pair-independent state, from the cache or computed now; (state, hit)."""
        state = self.views.get(f)
        if state is not None:
            return state, True
        # The encoder graph takes a pair; its outputs for image 0 depend on image 0 alone,
        # so a one-point stand-in for image 1 gets this view's projection and encoding.
        feeds = self._pair_feeds(f, f)
        feeds["kpts1"], feeds["desc1"] = feeds["kpts1"][:, :1], feeds["desc1"][:, :1]
        desc, _, enc, _ = self.enc.run(None, feeds)
        self_done = False
        if self.split:
            (desc,) = self.self_block.run(
                None, {"desc": desc, "enc": enc, "layer": np.array([0], np.int64)}
            )
            self_done = True
        state = _ViewState(desc, enc, self_done)
        self.views.put(f, state)
        return state, False

    def prepare_view(self, f: Features) -> bool:
        """Compute and keep the view's pair-independent state now (True if it was cached).

        ``match`` does this on first use; benchmarks call it to time the per-view part
        apart from the per-pair part. A no-op (False) in full mode.
        """
        if not self.adaptive or len(f) == 0:
            return False
        self._check(f, f)
        return self._view_state(f)[1]

    def _layer(
        self,
        d0: NDArray[np.float32],
        d1: NDArray[np.float32],
        e0: NDArray[np.float32],
        e1: NDArray[np.float32],
        i: int,
        self_done: tuple[bool, bool],
    ) -> list[NDArray[Any]]:
        """Layer ``i`` on the current points: (desc0, desc1, token0, token1, match0, match1)."""
        layer = np.array([i], np.int64)
        if not self.split:
            feeds = {"desc0": d0, "desc1": d1, "enc0": e0, "enc1": e1, "layer": layer}
            return list(self.layer.run(None, feeds))
        if not self_done[0]:
            (d0,) = self.self_block.run(None, {"desc": d0, "enc": e0, "layer": layer})
        if not self_done[1]:
            (d1,) = self.self_block.run(None, {"desc": d1, "enc": e1, "layer": layer})
        return list(self.cross_block.run(None, {"desc0": d0, "desc1": d1, "layer": layer}))

    def _adaptive(self, f0: Features, f1: Features) -> tuple[NDArray[np.int64], MatchStats]:
        m, n = len(f0), len(f1)
        s0, hit0 = self._view_state(f0)
        s1, hit1 = self._view_state(f1)
        d0, d1, e0, e1 = s0.desc, s1.desc, s0.enc, s1.enc
        ind0 = np.arange(m)
        ind1 = np.arange(n)
        early = self.depth_confidence > 0
        prune = self.width_confidence > 0
        i = 0
        for i in range(self.n_layers):
            if d0.shape[1] == 0 or d1.shape[1] == 0:
                return np.zeros((0, 2), np.int64), MatchStats(i, 0, 0, hit0, hit1)
            # Layer 0's self blocks may come from the view cache; never a pruned view's.
            done = (s0.self_done, s1.self_done) if i == 0 else (False, False)
            d0, d1, t0, t1, z0, z1 = self._layer(d0, d1, e0, e1, i, done)
            if i == self.n_layers - 1:
                break  # no early stop or pruning after the last layer
            thr = self.thresholds[i]
            if early:
                # Pruned points count as confident (LightGlue divides by the initial m + n).
                conf = np.concatenate([t0[0], t1[0]])
                ratio_confident = 1.0 - np.float32((conf < thr).sum()) / np.float32(m + n)
                if ratio_confident > self.depth_confidence:
                    break
            if prune:
                keep0 = z0[0] > 1 - self.width_confidence
                keep1 = z1[0] > 1 - self.width_confidence
                if early:  # low-confidence points are never pruned
                    keep0 |= t0[0] <= thr
                    keep1 |= t1[0] <= thr
                if not keep0.all():
                    ind0, d0, e0 = ind0[keep0], d0[:, keep0], e0[:, :, :, keep0]
                if not keep1.all():
                    ind1, d1, e1 = ind1[keep1], d1[:, keep1], e1[:, :, :, keep1]
        stats = MatchStats(i + 1, int(d0.shape[1]), int(d1.shape[1]), hit0, hit1)
        if d0.shape[1] == 0 or d1.shape[1] == 0:
            return np.zeros((0, 2), np.int64), stats
        m0, ms0 = self.assign.run(
            None,
            {
                "desc0": np.ascontiguousarray(d0),
                "desc1": np.ascontiguousarray(d1),
                "layer": np.array([i], np.int64),
            },
        )
        valid = ms0[0] > self.cfg.match_threshold
        return np.stack([ind0[valid], ind1[m0[0][valid]]], axis=1).astype(np.int64), stats

    def match_with_stats(self, f0: Features, f1: Features) -> tuple[NDArray[np.int64], MatchStats]:
        """:meth:`match` and how it went (layers run, points kept, view-cache hits)."""
        self._check(f0, f1)
        if len(f0) == 0 or len(f1) == 0:
            return np.zeros((0, 2), np.int64), MatchStats(0, len(f0), len(f1))
        return self._adaptive(f0, f1) if self.adaptive else self._full(f0, f1)

    def match(self, f0: Features, f1: Features) -> NDArray[np.int64]:
        """Index pairs (M, 2) int64 of mutually matched keypoints with score > threshold.

        Keypoints are normalised by each image's ``image_size`` (width, height). The same
        Features objects matched again in other pairs reuse their per-view state.
        """
        return self.match_with_stats(f0, f1)[0]


class LightGlueMatcher(_OnnxMatcher):
    """LightGlue trained for ALIKED: 9 layers, depth confidence 0.95, width 0.99."""

    name = "lightglue"
    model_set = "aliked"
    descriptor_dim = 128
    n_layers = 9
    default_depth_confidence = 0.95
    default_width_confidence = 0.99


class LighterGlueMatcher(_OnnxMatcher):
    """LighterGlue for XFeat: 6 layers, no early stop, width confidence 0.95 (its defaults)."""

    name = "lighterglue"
    model_set = "xfeat"
    descriptor_dim = 64
    n_layers = 6
    default_depth_confidence = -1.0
    default_width_confidence = 0.95
