"""The feature interface every extractor and matcher implements."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal, Protocol, get_args

import numpy as np
from numpy.typing import NDArray

FeatureName = Literal["aliked", "xfeat", "sift"]
MatcherMode = Literal["adaptive", "full"]


def check_feature_names(names: Iterable[str], where: str) -> None:
    """Raise a ValueError naming ``where`` (a config field) if any of ``names`` is not a
    feature name."""
    unknown = set(names) - set(get_args(FeatureName))
    if unknown:
        raise ValueError(
            f"{where}: {sorted(unknown)} are not features; "
            f"choose from {list(get_args(FeatureName))}"
        )


@dataclass(frozen=True)
class FeatureConfig:
    """Which features to use and how many; ``max_keypoints`` per image."""

    name: FeatureName = "aliked"
    max_keypoints: int = 2048
    # Longest image side the extractor sees; keypoints are scaled back to full size.
    resize_max: int = 1024
    # Matcher confidence threshold (learned) or Lowe ratio (SIFT).
    match_threshold: float = 0.1
    ratio: float = 0.8
    # Learned matchers only. "adaptive": LightGlue's adaptive inference, which stops after
    # the layer where enough points are confident (depth) and drops points that are
    # confidently unmatchable (width), so easy and non-overlapping pairs cost a fraction of
    # the full depth; "full": every layer on every point, the reference that the
    # ONNX-vs-torch agreement test checks.
    matcher_mode: MatcherMode = "adaptive"
    # Adaptive thresholds in (0, 1); None keeps the model's own (LightGlue for ALIKED:
    # depth 0.95, width 0.99; LighterGlue: no early stop, width 0.95); <= 0 disables one.
    depth_confidence: float | None = None
    width_confidence: float | None = None


@dataclass
class Features:
    """Keypoints of one image.

    keypoints: (N, 2) float32 pixels, centres at +0.5 (planetcal.tasks.geo); descriptors: (N, D)
    float32; scores: (N,) float32; image_size: (width, height) in pixels.
    """

    keypoints: NDArray[np.float32]
    descriptors: NDArray[np.float32]
    scores: NDArray[np.float32]
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


class Extractor(Protocol):
    name: str

    def extract(self, image: NDArray[np.uint8], mask: NDArray[np.bool_] | None = None) -> Features:
        """image: (H, W, 3) uint8 RGB; mask: (H, W) True where features are allowed."""
        ...


class Matcher(Protocol):
    name: str

    def match(self, f0: Features, f1: Features) -> NDArray[np.int64]:
        """Index pairs (M, 2) of mutually matched keypoints of f0 and f1."""
        ...
