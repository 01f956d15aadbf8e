"""Localization: a camera's intrinsics and pose from its one frame in a site model.

Owns retrieval of the views a frame sees, 2D-3D matching, the RANSAC solve with
unknown focal, guided matching rounds, the joint refinement of intrinsics,
distortion and pose (with vertical-line constraints), the uncertainty of the
result, and the quality gates that accept or reject a calibration.
"""

from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.localize import localize_frame
from planetcal.tasks.localization.result import LocalizationResult

__all__ = ["LocalizationConfig", "LocalizationResult", "localize_frame"]
