"""Frozen configs of the traffic stage (detector, tracker, ground tracks, traps, heatmap)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class DetectorConfig:
    """Background subtraction (OpenCV MOG2 or KNN), suited to fixed cameras.

    ``shadow_tau`` is MOG2's/KNN's shadow threshold: a pixel darker than the background by
    a factor in [tau, 1] with the same chromaticity is a shadow and is dropped.
    ``warmup_frames`` are fed to the model before any box is reported (the background is
    unknown until then). Pixel sizes (``open_px``, ``close_px``, ``min_area_px``,
    ``border_px``) are of the frame shrunk by ``downscale``.
    """

    method: Literal["mog2", "knn"] = "mog2"
    history: int = 300
    var_threshold: float = 24.0
    shadow_tau: float = 0.5
    warmup_frames: int = 10
    open_px: int = 3
    close_px: int = 5
    min_area_px: int = 40
    # A box this near the frame's edge is cut by it: its bottom is not the vehicle's.
    border_px: int = 2
    # The model runs on the frame shrunk by this factor: 2 makes a 960x540 frame four times
    # cheaper (MOG2 took 18 ms at full size) for 2 px of box precision, which smoothing absorbs.
    downscale: int = 2


@dataclass(frozen=True)
class TrackerConfig:
    """supervision's ByteTrack; ``min_frames`` drops tracks seen in fewer frames."""

    activation_threshold: float = 0.25
    lost_track_buffer: int = 12
    matching_threshold: float = 0.8
    min_frames: int = 8


@dataclass(frozen=True)
class TrafficConfig:
    """The traffic stage.

        ``smooth_window_s`` seconds of Savitzky-Golay smoothing (order ``smooth_order``) on each
        ground track; ``min_travel_m`` metres a track must move to count as a moving vehicle
        (a parked one never does); ``min_crossing_speed_mps`` below which a crossing is jitter;
        ``grid_m`` the heatmap's cell; ``fps`` the frame rate of a frames folder (a video's
        own is used otherwise); ``max_frames`` and ``duration_s`` (seconds of video) stop early
    (None: the whole source; a live stream has no end, so a run over streams sets one).
    """

    detector: DetectorConfig = field(default_factory=DetectorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    smooth_window_s: float = 0.8
    smooth_order: int = 2
    min_travel_m: float = 3.0
    max_speed_mps: float = 70.0
    min_crossing_speed_mps: float = 0.5
    grid_m: float = 0.5
    fps: float | None = None
    max_frames: int | None = None
    duration_s: float | None = None
    uncertainty_samples: int = 64
    # The auto trap's search: rows of the lower part of the frame only (fraction of height
    # from the top), where vehicles are whole and the road is resolved best.
    auto_trap_rows: tuple[float, float] = (0.45, 0.85)
