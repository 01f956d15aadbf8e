"""Vehicle detectors: a small interface (frame -> boxes with scores) and the default that
needs no model weights, OpenCV background subtraction with shadow suppression.

Boxes are in planetcal's continuous pixel coordinates (:mod:`planetcal.tasks.geo`): a
box covering pixel columns ``x .. x + w - 1`` spans ``[x, x + w]``, so its bottom edge
``y1`` is the lower boundary of its lowest pixel row.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.traffic.config import DetectorConfig

ImageBGR = NDArray[np.uint8]
FloatArray = NDArray[np.float64]

# MOG2 and KNN mark shadow pixels 127 and foreground 255 in their masks.
_FOREGROUND = 200


@dataclass(frozen=True)
class Boxes:
    """``xyxy`` (N, 4) pixels (x0, y0, x1, y1) and ``scores`` (N,) in [0, 1]."""

    xyxy: FloatArray
    scores: FloatArray

    def __post_init__(self) -> None:
        if self.xyxy.shape != (len(self.scores), 4):
            raise ValueError(f"boxes must be (N, 4) with N scores, got {self.xyxy.shape}")

    def __len__(self) -> int:
        return len(self.scores)

    @classmethod
    def empty(cls) -> Boxes:
        return cls(np.zeros((0, 4)), np.zeros(0))


class Detector(Protocol):
    """Anything that turns a frame (H, W, 3) BGR uint8 into vehicle boxes; it is called
    once per frame, in order, so it may keep state (a background model)."""

    def __call__(self, frame: ImageBGR) -> Boxes: ...


class BackgroundSubtractionDetector:
    """Moving-object boxes from a background model (MOG2 or KNN): foreground mask without
    shadows, opened (noise) and closed (holes), external contours of at least
    ``min_area_px``. A box touching the frame's border (within ``border_px``) is dropped:
    the edge cuts it, and its bottom is not the vehicle's. The score is the box's fill
    (foreground pixels over its area), so solid blobs rank above loose ones."""

    def __init__(self, cfg: DetectorConfig = DetectorConfig()) -> None:
        self.cfg = cfg
        sub: cv2.BackgroundSubtractorMOG2 | cv2.BackgroundSubtractorKNN
        if cfg.method == "mog2":
            sub = cv2.createBackgroundSubtractorMOG2(
                history=cfg.history, varThreshold=cfg.var_threshold, detectShadows=True
            )
        elif cfg.method == "knn":
            sub = cv2.createBackgroundSubtractorKNN(history=cfg.history, detectShadows=True)
        else:
            raise ValueError(f"detector method {cfg.method!r}: use 'mog2' or 'knn'")
        sub.setShadowThreshold(cfg.shadow_tau)
        self._sub = sub
        self._open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.open_px, cfg.open_px))
        self._close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.close_px, cfg.close_px))
        self.frames_seen = 0

    def foreground(self, frame: ImageBGR) -> NDArray[np.uint8]:
        """Update the model with ``frame``; the cleaned foreground mask (H / k, W / k),
        0 or 255, with k = ``downscale``."""
        k = self.cfg.downscale
        small = frame
        if k > 1:
            small = np.asarray(cv2.resize(frame, (frame.shape[1] // k, frame.shape[0] // k),
                               interpolation=cv2.INTER_AREA), dtype=np.uint8)  # fmt: skip
        raw = self._sub.apply(small)
        self.frames_seen += 1
        fg = np.where(raw >= _FOREGROUND, 255, 0).astype(np.uint8)
        opened = cv2.morphologyEx(fg, cv2.MORPH_OPEN, self._open)
        return np.asarray(cv2.morphologyEx(opened, cv2.MORPH_CLOSE, self._close), dtype=np.uint8)

    def background(self) -> ImageBGR | None:
        """The model's current empty-road image (H, W, 3), None before any frame."""
        if self.frames_seen == 0:
            return None
        return np.asarray(self._sub.getBackgroundImage(), dtype=np.uint8)

    def __call__(self, frame: ImageBGR) -> Boxes:
        mask = self.foreground(frame)
        if self.frames_seen <= self.cfg.warmup_frames:
            return Boxes.empty()
        h, w = mask.shape
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        b = self.cfg.border_px
        boxes: list[tuple[float, float, float, float]] = []
        scores: list[float] = []
        for x, y, bw, bh, area in stats[1:n]:
            if area < self.cfg.min_area_px:
                continue
            if x <= b or y <= b or x + bw >= w - b or y + bh >= h - b:
                continue
            k = float(self.cfg.downscale)
            boxes.append((k * x, k * y, k * (x + bw), k * (y + bh)))
            scores.append(float(area) / float(bw * bh))
        if not boxes:
            return Boxes.empty()
        return Boxes(np.asarray(boxes, dtype=np.float64), np.asarray(scores, dtype=np.float64))


def make_detector(cfg: DetectorConfig = DetectorConfig()) -> Detector:
    """The configured detector (background subtraction; a learned one plugs in here)."""
    return BackgroundSubtractionDetector(cfg)
