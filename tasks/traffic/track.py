"""Multi-object tracking of detector boxes with ByteTrack (``supervision``).

supervision keeps ByteTrack up to 0.30 (later releases moved it to the ``trackers``
package, which requires ``opencv-python`` and would clash with the headless OpenCV this
project installs); its deprecation warning is silenced here for that reason.
"""

from __future__ import annotations

import warnings

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.traffic.config import TrackerConfig
from planetcal.tasks.traffic.detect import Boxes

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)
    import supervision as sv


class Tracker:
    """Frame-by-frame tracker: :meth:`update` takes one frame's boxes, returns the tracked
    ones with their track ids (ids start at 1 and are never reused)."""

    def __init__(self, cfg: TrackerConfig = TrackerConfig(), fps: float = 25.0) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            self._bt = sv.ByteTrack(
                track_activation_threshold=cfg.activation_threshold,
                lost_track_buffer=cfg.lost_track_buffer,
                minimum_matching_threshold=cfg.matching_threshold,
                frame_rate=fps,
            )

    def update(self, boxes: Boxes) -> tuple[NDArray[np.int64], Boxes]:
        """(track ids (M,), their boxes) for this frame's ``boxes`` (N >= M)."""
        det = sv.Detections(
            xyxy=boxes.xyxy.astype(np.float32).reshape(-1, 4),
            confidence=boxes.scores.astype(np.float32),
            class_id=np.zeros(len(boxes), dtype=int),
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            out = self._bt.update_with_detections(det)
        if out.tracker_id is None or len(out) == 0:
            return np.zeros(0, dtype=np.int64), Boxes.empty()
        conf = out.confidence if out.confidence is not None else np.ones(len(out))
        return (
            np.asarray(out.tracker_id, dtype=np.int64),
            Boxes(np.asarray(out.xyxy, dtype=np.float64), np.asarray(conf, dtype=np.float64)),
        )
