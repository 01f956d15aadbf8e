"""The reconstruction's configuration: :class:`ReconstructionConfig` and its named presets.

Everything that shapes a site model is a field here, so its hash (part of the site's cache
key) changes exactly when the model could.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal, get_args

from planetcal.tasks.imagery.panorama import PRESETS as CUT_PRESETS
from planetcal.tasks.imagery.panorama import PanoramaCutConfig
from planetcal.tasks.sfm.features import FeatureConfig
from planetcal.tasks.sfm.features.base import FeatureName
from planetcal.tasks.sfm.georegister import GeoRegistrationConfig
from planetcal.tasks.sfm.ground_plane import GroundPlaneConfig
from planetcal.tasks.sfm.masks import MaskConfig
from planetcal.tasks.sfm.retrieval import RetrievalConfig

PairMatcher = Literal["auto", "features", "mnn"]
PAIR_MATCHERS: tuple[PairMatcher, ...] = get_args(PairMatcher)


@dataclass(frozen=True)
class ReconstructionConfig:
    """Everything that shapes a site model; its hash is part of the cache key."""

    cut: PanoramaCutConfig = CUT_PRESETS["default"]
    features: FeatureConfig = FeatureConfig()
    retrieval: RetrievalConfig = RetrievalConfig()
    masks: MaskConfig = MaskConfig()
    georegistration: GeoRegistrationConfig = GeoRegistrationConfig()
    ground: GroundPlaneConfig = GroundPlaneConfig()
    use_rig: bool = True
    min_panoramas: int = 2
    min_images: int = 2
    min_registered_fraction: float = 0.5
    # Of the panoramas' views: every one registered on 46 of the 48 synthetic sites built
    # for the benchmarks; a symmetric-crossroads site that registered half of them (6 of
    # 12 panoramas) was 9 % off in scale with every scale cue agreeing, and its camera was
    # accepted with ground distances 6.6 % off. A fragment's scale rests on too little.
    min_registered_panorama_fraction: float = 0.75
    # The capture camera's height above the road, the second scale cue, per capture run:
    # from the provider's metadata (ImageryRecord.extra["capture_height_m"], with
    # ["capture_height_sigma_m"] or capture_height_sigma_m); else camera_height_m when the
    # user sets it ("every capture camera is this high", camera_height_sigma_m); else
    # unknown: estimated per run from the GPS-scaled model and reported, not a scale cue.
    # No default height: a phone behind a windscreen is ~1.3 m up, a mapping car's mast
    # ~2.5 m, and one fixed 2.5 m put a site's distances 5 % short.
    camera_height_m: float | None = None
    camera_height_sigma_m: float = 0.15
    capture_height_sigma_m: float = 0.1
    # Where the road is looked for when no height is known (metres below the track:
    # phones to masts), and the nominal height that places the ENU origin at road level.
    unknown_height_band_m: tuple[float, float] = (1.0, 3.5)
    nominal_camera_height_m: float = 2.5
    use_height_scale: bool = True
    consistency_filter: bool = True
    min_matches: int = 15
    # How the site's view pairs are matched: "features", the features' own matcher
    # (LightGlue for ALIKED, LighterGlue for XFeat, mutual nearest neighbours for SIFT);
    # "mnn", mutual nearest neighbours with Lowe's ratio ``pair_mnn_ratio`` for learned
    # features too; "auto", "mnn" for ALIKED and "features" for the rest. Neighbouring
    # street-level views differ little in viewpoint, so nearest neighbours of ALIKED's
    # descriptors find most of what LightGlue finds at a fiftieth of its cost (a site in
    # 2.5x less time, with the benchmark worlds' figures as good on one and mixed on the
    # other); the frame, seen from a pole, is matched by LightGlue either way. The ratio:
    # at 0.95 the pairs keep so many outliers (77 % inliers) that their verification costs
    # twice what it costs at 0.9, for the same cameras accepted.
    pair_matcher: PairMatcher = "auto"
    pair_mnn_ratio: float = 0.9
    # (features, depth, width): the adaptive thresholds of the pairs' learned matcher for
    # these features (FeatureConfig.depth_confidence / width_confidence; the model's own
    # for the rest, and for the frame, which LocalizationConfig.frame_matcher_confidence
    # sets). A lever on LighterGlue, which has no early stop of its own.
    pair_matcher_confidence: tuple[tuple[FeatureName, float, float], ...] = ()
    # RANSAC trials of the two-view verification (COLMAP's default). Pairs that do not
    # overlap run them all, so fewer trials would save time, but 2,000 (half the
    # verification's CPU) lost a few verified pairs, enough to send a benchmark camera's
    # localization astray.
    verification_max_trials: int = 10_000
    # The fewest trials (COLMAP's 100). RANSAC could stop sooner at a site's typical
    # inlier ratio (89 %: about 26 trials for the 5-point model), and 20 saves a sixth of
    # the verification's CPU with the same verified pairs and SIFT's accuracy; COLMAP's
    # value stays until the learned features have been measured with 20.
    verification_min_trials: int = 100
    num_threads: int = 2
    # Threads of COLMAP's incremental mapping: one, because with two the mapping is not
    # bit-reproducible (camera centres of two runs on one database differ in the fourth
    # decimal, and point counts with them), so one set of imagery would not give one
    # model; one thread costs 10-20 % more mapping time.
    mapping_threads: int = 1
    seed: int = 0
    max_mapping_seconds: float = 1800.0
    # Iterations of each local bundle adjustment while mapping (COLMAP's default: 100). A
    # site of a few dozen rig frames gets a global adjustment after nearly every frame,
    # which the local one only warms up: fewer iterations cut the mapping's CPU (by 40 %
    # at 3) with frame-centre distances unchanged within run-to-run noise (0.003 %).
    local_ba_max_iterations: int = 5
    # Refinement rounds of each local and each global adjustment (a round re-triangulates
    # and filters, then adjusts again), and how much the model must grow (frames or
    # points) between global adjustments: COLMAP's 2, 5 and 1.1 (a global adjustment after
    # nearly every rig frame of a site of 8). Fewer (1 / 1 / 2.0) cut the mapping's CPU by
    # 30 % with the same views registered and the same reprojection error, but beside
    # fewer verification trials they lost accuracy on both benchmark worlds (a camera
    # accepted 10 % off in ground distance): COLMAP's values stay, these are levers.
    ba_local_max_refinements: int = 2
    ba_global_max_refinements: int = 5
    ba_global_growth_ratio: float = 1.1
    write_views: bool = True

    def with_(self, **changes: Any) -> ReconstructionConfig:
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, ReconstructionConfig] = {
    "default": ReconstructionConfig(),
    "paper": ReconstructionConfig(cut=CUT_PRESETS["paper"]),
    "fast": ReconstructionConfig(features=FeatureConfig(name="xfeat")),
    # Views matched to a 2048x1024 panorama's resolution, SIFT: tests and small sites.
    "small": ReconstructionConfig(
        cut=CUT_PRESETS["small"],
        features=FeatureConfig(name="sift", max_keypoints=2048, resize_max=640),
    ),
}
