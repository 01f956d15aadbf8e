"""The view check's thresholds (:class:`WatchConfig`).

Figures from ``benchmarks/view_watch.py`` (3 synthetic cameras, frames at 1280x720): an
unmoved camera under each confounder alone (dawn, dusk, night, glare, rain, traffic, a
parked lorry, JPEG 15-40) showed at most 0.018 deg of apparent rotation and under 0.05 %
of apparent zoom, while the issue asks that 0.3 deg and 2 % be caught; the limits sit
between, nearer the noise, so that a real 0.3 deg move is several noise widths above
them. The analysis size and feature count are the cheaper of the two measured: 640 px
and 1,000 features cost 0.25 CPU-s per check against 0.77 for 960 px and 2,500, with the
same recall, false alarms and preset recognition and a derived-pose error of at most
0.022 deg instead of 0.014.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from planetcal.tasks.imagery.frame_checks import FrameConfig

# CPU seconds of one check at 1280x720 with the defaults (benchmarks/view_watch.py, mean
# over 174 checks): the figure ``planetcal watch --dry-run`` plans with.
CPU_S_PER_CHECK = 0.25


@dataclass(frozen=True)
class WatchConfig:
    """How a current frame is compared with its reference frame.

    Pixels are of the frame shrunk so that its long side is ``analysis_px``; angles in
    degrees; ``zoom_limit`` is a fraction (0.01 = 1 %).
    """

    analysis_px: int = 640
    max_features: int = 1000
    ratio_test: float = 0.8  # Lowe's ratio on SIFT descriptor distances
    ransac_px: float = 2.0
    min_features: int = 60  # fewer keypoints in either frame: too little texture
    min_inliers: int = 25  # fewer rotation/zoom inliers: no reliable fit
    min_inlier_ratio: float = 0.15
    rotation_limit_deg: float = 0.12
    zoom_limit: float = 0.008
    night_grey_mean: float = 28.0  # grey mean (0-255) below which a frame counts as night
    preset_rotation_deg: float = 0.12  # an earlier view within this is the same preset
    frame: FrameConfig = field(default_factory=FrameConfig)
