"""Local features and matchers: ALIKED+LightGlue, XFeat+LighterGlue (ONNX) and SIFT.

:func:`get_extractor` and :func:`get_matcher` dispatch on ``FeatureConfig.name`` and keep
one instance per config per process. The learned models (``planetcal.tasks.sfm.features.learned``) are
used only when they are built; otherwise SIFT is used, with a warning that says so.
"""

from __future__ import annotations

import dataclasses
import importlib
import threading
from functools import cache
from typing import Any

from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import Extractor, FeatureConfig, Features, Matcher

log = get_logger(__name__)

__all__ = [
    "Extractor",
    "FeatureConfig",
    "Features",
    "Matcher",
    "get_extractor",
    "get_matcher",
    "resolve_feature_config",
]

_LEARNED = {
    "aliked": ("AlikedExtractor", "LightGlueMatcher"),
    "xfeat": ("XFeatExtractor", "LighterGlueMatcher"),
}
_lock = threading.Lock()


def _learned_available(name: str) -> tuple[bool, str]:
    try:
        models = importlib.import_module("planetcal.tasks.sfm.features.models")
        importlib.import_module("planetcal.tasks.sfm.features.learned")
    except ImportError as exc:
        return False, f"learned features are not installed ({exc})"
    try:
        ok = bool(models.models_available(name))
    except Exception as exc:  # a broken cache must not stop a run: fall back
        return False, f"model check failed: {exc}"
    return ok, "" if ok else "models are not built"


@cache
def resolve_feature_config(cfg: FeatureConfig) -> FeatureConfig:
    """The config actually used: ``cfg`` itself, or SIFT when its learned models are missing."""
    if cfg.name == "sift":
        return cfg
    if cfg.name not in _LEARNED:
        raise ValueError(f"unknown features {cfg.name!r}; choose aliked, xfeat or sift")
    ok, why = _learned_available(cfg.name)
    if ok:
        return cfg
    log.warning(
        "features %r unavailable (%s): using SIFT instead; build the models with "
        "`planetcal models build`",
        cfg.name,
        why,
    )
    return dataclasses.replace(cfg, name="sift")


def _make(cfg: FeatureConfig, which: int) -> Any:
    used = resolve_feature_config(cfg)
    if used.name == "sift":
        from planetcal.tasks.sfm.features.sift import MutualNNMatcher, SiftExtractor

        return SiftExtractor(used) if which == 0 else MutualNNMatcher(used)
    learned = importlib.import_module("planetcal.tasks.sfm.features.learned")
    return getattr(learned, _LEARNED[used.name][which])(used)


@cache
def _cached(cfg: FeatureConfig, which: int) -> Any:
    with _lock:
        return _make(cfg, which)


def get_extractor(cfg: FeatureConfig) -> Extractor:
    """The extractor for ``cfg`` (one per config per process); SIFT when models are missing."""
    ex: Extractor = _cached(cfg, 0)
    log.debug("extractor for %s: %s", cfg, ex.name)
    return ex


def get_matcher(cfg: FeatureConfig) -> Matcher:
    """The matcher paired with :func:`get_extractor`'s features for ``cfg``."""
    m: Matcher = _cached(cfg, 1)
    return m
