"""The frame's features: its feature config (keypoint budget, ratio, matcher thresholds,
size), its extraction at several scales and simulated tilts, and reading it from a file.

Images are (H, W, 3) uint8 RGB; keypoints in full-size pixels, centres at +0.5.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.sfm.features.base import FeatureConfig, Features, check_feature_names


def frame_feature_config(site_cfg: FeatureConfig, cfg: LocalizationConfig) -> FeatureConfig:
    """The site's feature config with the frame's keypoint budget, match ratio, matcher
    thresholds and size."""
    from planetcal.tasks.sfm.features import resolve_feature_config

    used = resolve_feature_config(site_cfg).name
    budgets = dict(cfg.frame_max_keypoints_by_feature)
    check_feature_names(budgets, "LocalizationConfig.frame_max_keypoints_by_feature")
    changes: dict[str, Any] = {}
    if used in budgets:
        changes["max_keypoints"] = budgets[used]
    elif cfg.frame_max_keypoints is not None:
        changes["max_keypoints"] = cfg.frame_max_keypoints
    if cfg.match_ratio is not None:
        changes["ratio"] = cfg.match_ratio
    confidence = {name: (depth, width) for name, depth, width in cfg.frame_matcher_confidence}
    check_feature_names(confidence, "LocalizationConfig.frame_matcher_confidence")
    if used in confidence:
        changes["depth_confidence"], changes["width_confidence"] = confidence[used]
    check_feature_names(cfg.frame_resize_features, "LocalizationConfig.frame_resize_features")
    in_list = used in cfg.frame_resize_features
    if cfg.frame_resize_max is not None and in_list:
        changes["resize_max"] = cfg.frame_resize_max
    return dataclasses.replace(site_cfg, **changes)


def extract_frame_parts(
    image: NDArray[np.uint8],
    fcfg: FeatureConfig,
    scales: tuple[float, ...] = (1.0,),
    tilts: tuple[float, ...] = (1.0,),
    memo: dict[tuple[float, float], Features] | None = None,
) -> list[Features]:
    """The frame (H, W, 3) extracted at each scale (isotropic, factor of the size) and each
    simulated tilt (vertical squash by the factor, at scale 1): one Features per
    extraction, keypoints in full-size pixels (centres at +0.5), image_size the full size."""
    import cv2

    from planetcal.tasks.sfm.features import get_extractor
    from planetcal.tasks.sfm.features.models import arena_released_after_runs

    ext = get_extractor(fcfg)
    h, w = image.shape[:2]
    shapes = [(s, s) for s in scales] + [(1.0, 1.0 / t) for t in tilts if t != 1.0]
    parts: list[Features] = []
    # Each frame is a new input size: its arena goes back after it (see
    # planetcal.tasks.sfm.features.models.arena_released_after_runs).
    with arena_released_after_runs():
        for sx_f, sy_f in dict.fromkeys(shapes):
            if memo is not None and (sx_f, sy_f) in memo:
                parts.append(memo[(sx_f, sy_f)])
                continue
            if sx_f == 1.0 and sy_f == 1.0:
                parts.append(ext.extract(image))
                if memo is not None:
                    memo[(sx_f, sy_f)] = parts[-1]
                continue
            size = (max(16, round(w * sx_f)), max(16, round(h * sy_f)))
            small = np.asarray(
                cv2.resize(image, size, interpolation=cv2.INTER_AREA), dtype=np.uint8
            )
            f = ext.extract(small)
            sx, sy = w / size[0], h / size[1]
            kp = f.keypoints.astype(np.float64) * [sx, sy]  # +0.5 centres scale with the image
            parts.append(Features(kp.astype(np.float32), f.descriptors, f.scores, (w, h)))
            if memo is not None:
                memo[(sx_f, sy_f)] = parts[-1]
    return parts


def pooled(parts: list[Features]) -> Features:
    """One Features holding every part's keypoints (for retrieval and guided matching)."""
    if len(parts) == 1:
        return parts[0]
    w, h = parts[0].image_size
    return Features(
        np.concatenate([p.keypoints for p in parts]).astype(np.float32),
        np.concatenate([p.descriptors for p in parts]).astype(np.float32),
        np.concatenate([p.scores for p in parts]).astype(np.float32),
        (w, h),
    )


def read_frame(frame: Path) -> NDArray[np.uint8]:
    """The frame as (H, W, 3) uint8 RGB; raises ValueError naming the file if unreadable."""
    import cv2

    img = cv2.imread(str(frame), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ValueError(f"cannot read frame {frame}: not an image file (JPEG/PNG expected)")
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)
