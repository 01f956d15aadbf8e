"""Localize an uncalibrated camera's still frame in a metric site model.

The paper's second half: retrieve the site's views most like the frame, match the frame
to each, lift the matches to 2D-3D correspondences through the views' tracks, estimate
the pose and focal length with RANSAC (pycolmap's P4Pf inside LO-RANSAC), then refine
every OpenCV intrinsic (fx, fy, cx, cy, k1, k2, p1, p2) and the pose by robust least
squares with the 3D points held constant -- a one-image bundle adjustment. Pose refinement
alone cannot move the principal point; this adjustment can, because the points are fixed
in metric ENU coordinates and span depth. Last, the camera is refined once more with its
inlier points freed and held by the site's views (:mod:`tasks.joint_refinement`).

Everything is in the site's ENU frame (metres); pixels follow :mod:`tasks.geo` (centres at
+0.5). ``R_cam_from_enu``/``t_cam_from_enu`` map ENU points into the camera frame.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.localization.vertical_lines import detect_segments, select_vertical
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.features.base import (
    FeatureConfig,
    FeatureName,
    Features,
    check_feature_names,
)

log = get_logger(__name__)

FloatArray = NDArray[np.float64]

# Order of the refined parameter vector.
PARAM_NAMES: tuple[str, ...] = (
    "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "rx", "ry", "rz", "tx", "ty", "tz",
)  # fmt: skip
_I = {n: i for i, n in enumerate(PARAM_NAMES)}


@dataclass(frozen=True)
class LocalizationConfig:
    """How a frame is localized. Pixel thresholds are for a 1000 px wide frame and scale
    with the frame's width (a 1920 px frame gets twice the threshold)."""

    top_k: int = 15  # views retrieved by global descriptor
    # Views of the site looking further down than this (degrees, up +) are not matched;
    # None matches every view.
    min_view_pitch_deg: float | None = None
    # Sites with at most this many views are matched against every view. On the tiny world
    # the views richest in 3D matches for a pole camera were not in VLAD's top 15 (which
    # held ~150 of the 1400 matches with 3D points), but matching all 72 views also let
    # RANSAC settle on wrong cameras (the gates rejected them): off until measured better.
    match_all_views_up_to: int = 0
    # The frame's features: more keypoints than a view's (one frame against many views),
    # and a looser Lowe ratio for SIFT (RANSAC removes the extra outliers; the strict
    # ratio kept only a few dozen matches across the height and focal change between a
    # pole-mounted camera and street-level views). None keeps the site's value.
    frame_max_keypoints: int | None = 4096
    # The frame's budget for these features instead of ``frame_max_keypoints``: a lever on
    # LightGlue's cost and memory, which grow with the frame's points. Not used by
    # default: ALIKED's frame at 1,920 px with 2,048 keypoints (re-localized in session
    # 12's synthcutc sites) took s02-toronto-cam00 to fx 3.8 %, distance max 6.39 % (0.90
    # with 4,096), the others as with 4,096 (`synthcutc_aliked_frame_budget2048_s15/`).
    frame_max_keypoints_by_feature: tuple[tuple[FeatureName, int], ...] = ()
    # (features, depth, width): the adaptive thresholds of the frame's learned matcher for
    # these features (FeatureConfig.depth_confidence / width_confidence; the model's own
    # for the rest). ALIKED's LightGlue stops a layer sooner and drops more points than at
    # its own 0.95 / 0.99: on the speed site the localization took 123 CPU-s against 212
    # with the same inliers (700 and 390) and distances. Re-localized in the same sites
    # (session 15, `synthcutc_aliked_frame_matcher_s15/`), both 18/20 and 17/20:
    # synthcutc fx / fy / cx / cy 0.23 / 0.18 / 0.37 / 0.71 -> 0.26 / 0.22 / 0.35 / 0.75 %,
    # distances 0.36 / 0.44 / 1.01 -> 0.44 / 0.46 / 1.01 %; held-out 0.24 / 0.18 / 0.56 /
    # 0.57 -> 0.17 / 0.13 / 0.58 / 0.63 %, distances 0.60 / 0.71 / 1.96 -> 0.60 / 0.71 /
    # 1.84 %: within what one camera moves either way.
    frame_matcher_confidence: tuple[tuple[FeatureName, float, float], ...] = (
        ("aliked", 0.9, 0.95),
    )
    match_ratio: float | None = 0.9
    # Extract the frame at these scales and pool the keypoints (measured on the tiny world:
    # pooling 1.0 and 0.5 halved the inliers with SIFT, as the ratio test then meets the same
    # point twice; kept for learned matchers). A pole camera's frame has
    # finer detail than the views see, and a detector's budget goes to the fine scales.
    frame_scales: tuple[float, ...] = (1.0,)
    # Simulated tilts (ASIFT's idea): the frame is also squashed vertically by these
    # factors before extraction, each squash matched to the views on its own. A pole camera
    # sees the road 2-3x less foreshortened than a view from 2.5 m does; squashing the frame
    # brings the road's markings back to the views' appearance, where SIFT's invariance ends.
    frame_tilts: tuple[float, ...] = (1.0,)
    # Longest side of the frame the extractor sees for the features in
    # ``frame_resize_features`` (None, or other features: the site's resize_max). The
    # frame's own pixels up to 1080p: at the views' 1,024 a 1920-px frame is halved and
    # its keypoints' errors double in the frame's pixels, where its intrinsics are
    # measured. Re-localized in the same sites at 1920 against 1024, distances median /
    # RMSE / max %: synthcutc SIFT 0.26 / 0.40 / 1.26 -> 0.24 / 0.37 / 0.99, XFeat 0.65 /
    # 1.83 / 7.52 -> 0.46 / 0.93 / 3.70, ALIKED 0.41 / 0.54 / 1.83 -> 0.36 / 0.44 / 1.01;
    # the held-out world's max SIFT 1.69 -> 1.29, XFeat 5.78 -> 4.30, ALIKED 4.80 -> 1.96.
    # SIFT's synthcutc cy went 0.46 -> 0.75 % (two cameras); every figure is in
    # `synthcutc_frame1920_s14/README.md`. ALIKED finds 4,096 keypoints in a 1920-px
    # frame where it found about 2,000: on the speed site its peak memory went 3.4 -> 5.2
    # GiB until the arenas were given back (the views' after the views, the frame's after
    # its extraction; tasks.features.models.arena_released_after_runs), 2.6 GiB; one run
    # each way on a quiet box, the site took 243.5 s (448 CPU-s) against 200.2 (365) at
    # 1,024 px, the localization 94.5 s against 59.3. With ``frame_matcher_confidence``
    # (above) the site takes 194.4 s (357 CPU-s), 2.5 GiB, the localization 58.4 s.
    frame_resize_max: int | None = 1920
    frame_resize_features: tuple[FeatureName, ...] = ("aliked", "sift", "xfeat")
    # Fallbacks when the first attempt has no plausible camera with this many inliers:
    # match every view of a site with at most
    # ``fallback_all_views_up_to`` views, then add ``fallback_tilts``. Measured on the two
    # synthcutc cameras SIFT lost (11 m up, 33 deg down at a street): retrieval had missed
    # the views of one (all views: 165 inliers, fx 0.3 %), the other needed the tilts
    # (278 inliers, fx 0.7 %).
    # 100, not the gates' minimum of 40: on synthcutc s03-berlin-cam02's retrieved views
    # gave a wrong camera of 59 inliers from 4 views (fx 28 % off) that passed every gate;
    # every view gave 300 inliers and the right one. Two more cameras of 20 ran the
    # fallbacks.
    retry_below_inliers: int = 100
    # ... or with fewer matched views than this (the gates' minimum): on synthcutc with
    # the tilted ring, s01-melbourne-cam01's retrieved views gave a wrong camera of 61
    # inliers from 2 views, which the gates reject; every view gave the right one.
    retry_below_views: int = 3
    # ... or keeping fewer of its correspondences than this: on the held-out synthcutc
    # (seed 2025) with tangential_prior_sigma 0.0005, s01-pittsburgh-cam00's retrieved
    # views gave a wrong camera of 134 inliers (0.36 of 374, 6 views, fx 16 % off) that
    # passed every gate; right cameras keep 0.46-0.89 with SIFT (0.34 with ALIKED, where
    # the retry costs time, not accuracy: the attempt with the most inliers wins).
    retry_below_inlier_ratio: float = 0.4
    retry_above_rms_px: float = 2.5  # the gates' reprojection limit, at 1000 px width
    fallback_all_views_up_to: int = 200
    # Run the fallbacks also when the retrieved views gave no camera at all (fewer
    # correspondences or RANSAC inliers than ``min_correspondences``). Off: the views most
    # like the frame do not see what it sees, and the rest see it less. In the logs of
    # every stored synthcutc, held-out and hard run (session 16: 48 localizations of 7
    # cameras, all three features) the fallbacks turned none into a right camera: 46
    # ended rejected after matching every view, two were false accepts (held-out
    # s02-mumbai-cam03 with SIFT, distance max 24 %; s05-tokyo-cam01 with XFeat, cy 6.3 %).
    # On the speed site the one camera that finds nothing spent 61 of XFeat's 81 s of
    # localization there.
    fallback_without_camera: bool = False
    # With features in ``fallback_prescreen_features`` the all-views fallback first ranks the
    # views retrieval left out by the frame's mutual nearest neighbours (ratio
    # ``fallback_prescreen_ratio``) among the 3D points each view observes, a few
    # milliseconds a view, and matches only the best ``fallback_prescreen_views`` of them
    # with the features' matcher; 0 matches every view. LightGlue takes about 0.75 s a view
    # for ALIKED's 4,096-keypoint frame on the 2-core box: the speed site's hopeless camera
    # spent 85 s of 375 matching the 113 views retrieval had left out (36 s in all now).
    # On synthcutc the five ALIKED cameras that reach the fallback keep their outcome (three
    # rescued, two rejected; `synthcutc_aliked_mnn_s12/`).
    fallback_prescreen_views: int = 24
    fallback_prescreen_ratio: float = 0.95
    # Not XFeat: a budget of 24 views ranked this way (without the ratio) lost it two
    # cameras on the standard site in session 8 (one fell from 338 inliers over 39 views
    # to 58, distance RMSE 0.37 -> 3.40 %; `xfeat_fallback_budget/`), and with the ratio, on
    # three synthcutc cameras, it rejected one that every view accepts and took another's
    # cx from 2.3 to 6.2 % (`synthcutc_xfeat_mnn_every_view_s13/`). Not SIFT: its matcher
    # is the nearest neighbours, so the ranking would cost what matching costs.
    fallback_prescreen_features: tuple[FeatureName, ...] = ("aliked",)
    fallback_tilts: tuple[float, ...] = (1.0, 2.0, 3.0)
    # The tilts make up for SIFT's limited affine invariance; the learned matchers are
    # trained across such changes of view. Measured with the tilted ring: the tilts ran for
    # two ALIKED cameras on synthcutc (s03-berlin) and one XFeat camera on the speed site
    # and rescued none, while they cost 2 x every view through the matcher (without them
    # XFeat's speed site took 189 s, was 346). With SIFT they rescued s01-melbourne-cam01
    # (40 -> 437 inliers).
    fallback_tilts_learned: bool = False
    # Cameras tried when one is implausible (see localize_frame's ``plausible``).
    max_hypotheses: int = 3
    min_view_correspondences: int = 8  # a view counts as "matched" with this many inliers
    jackknife_focal: bool = True  # leave-one-view-out focal sigma (one refit per view)
    min_correspondences: int = 12  # below this, don't even try RANSAC
    ransac_max_error_px: float = 12.0  # generous: distortion is unknown during RANSAC
    ransac_min_inlier_ratio: float = 0.02
    ransac_confidence: float = 0.99999
    ransac_max_trials: int = 20000
    ransac_seed: int = 0
    # RANSAC runs from this many seeds (ransac_seed, +1, ...) and each camera is refined;
    # the refined camera with the most inliers (then the lowest RMS) is kept. One seed
    # can settle in the wrong basin: on a rebuilt synthcutc site, seed 0 gave
    # s02-toronto-cam03 fx 9 % off (434 inliers, 2.3 px RMS) where seeds 1-3 gave 0.1 %
    # (522 inliers, 1.2 px), and s05-tokyo-cam02 8 % off (226 inliers) against 0.25 %
    # from seed 2 (243 inliers); both were accepted, with distances 7-15 % off.
    ransac_restarts: int = 3
    # Compare the seeds' cameras after the guided rounds over the retrieved views, not at
    # the solve: the camera with the most inliers at the solve is not always the one that
    # the guided matching grows most. On a synthcutc rebuild, s05-tokyo-cam02's seed 0
    # led at the solve and ended with 230 inliers and fx 6.9 % off (accepted; distances up
    # to 7.3 % off), seed 1 with 257 and fx 0.8 %. Seeds that keep one inlier set are
    # guided once.
    seeds_through_guided: bool = True
    initial_hfov_deg: float = 60.0  # only seeds the focal solver
    # Inlier thresholds for the successive refinement rounds (px at 1000 px width).
    refine_thresholds_px: tuple[float, ...] = (10.0, 6.0, 4.0, 4.0)
    refine_distortion: bool = True  # k1, k2
    refine_tangential: bool = True  # p1, p2
    refine_principal_point: bool = True
    refine_aspect: bool = True  # fx and fy separately
    min_inliers_full_model: int = 80  # below: principal point centred, p1 = p2 = 0
    # Guided matching rounds after the first camera (search radius, px at 1000 px width);
    # empty = off. Each round refines from the current camera (no fresh RANSAC). Measured on
    # 11 synthcutc cameras (SIFT): inliers +40 %, fx error 0.63 -> 0.45 %, cx 3.8 -> 2.8 %,
    # rotation 0.94 -> 0.63 deg, ground distances unchanged, localization time +15 %.
    guided_radii_px: tuple[float, ...] = (40.0, 15.0)
    # After the guided rounds, one more at the last radius over every view of the site,
    # not only the matched ones: points the retrieved views do not see can fill the parts
    # of the frame they miss. The fallbacks and the jackknife go by what the matched views
    # gave before it (a wrong camera gains points this way too: applied to both guided
    # rounds and to the evidence, it lifted s03-berlin-cam02's wrong 59-inlier camera past
    # the fallbacks and the gates, fx 28 % off). Measured in cached sites (SIFT), distance
    # median / RMSE / max %: synthcutc 0.31 / 0.58 / 3.34 -> 0.38 / 0.58 / 2.95 (cx 0.99 ->
    # 1.48, fy 0.35 -> 0.52), hard 1.26 / 1.69 / 2.69 -> 1.13 / 1.51 / 2.46 (fx 0.49 ->
    # 0.16), a held-out world (synthcutc seed 2025) 0.55 / 0.83 / 3.15 -> 0.44 / 0.79 /
    # 2.03 (fx 0.25 -> 0.17, cy 0.90 -> 0.48); about 1 s a camera.
    guided_all_views: bool = True
    robust_loss: str = "huber"  # scipy least_squares loss
    # Whether the priors pass through the robust loss too (True) or stay quadratic (Huber
    # only). Quadratic, in the same cached sites: synthcutc cx / cy 0.96 / 0.84 -> 0.70 /
    # 0.78 %, distances 0.36 / 0.59 / 3.16 -> 0.40 / 0.61 / 3.24 %, the held-out world
    # the same, but the demo's world accepted a camera 10 % off in focal (distances up to
    # 30 % off): a prior that cannot yield holds a wrong basin as firmly as a right one.
    robust_priors: bool = True
    loss_scale_px: float = 1.0
    # Gaussian prior on the principal point around the frame centre, sigma as a fraction of
    # the width, weighed like one pixel residual. At 25 % the Lund photos' principal points
    # drifted 76-90 px and their rotations 2-8 deg with them. The residuals' own evidence
    # is overconfident: a traffic camera sees mostly road, where the principal point and
    # the rotation trade off, and the site's 3D points carry correlated errors. On
    # synthcutc (SIFT, 18 cameras, true offsets up to 3 % of each side) sigma 3 % gave cx /
    # cy errors of 1.15 / 2.04 % and distances 0.35 / 0.64 / 3.63 % (median / RMSE / max),
    # 1 %: 1.17 / 1.29 % and 0.33 / 0.59 / 3.41 %, 0.5 %: 0.80 / 1.35 % and 0.34 / 0.43 /
    # 1.31 %. But at 0.5 % the pinned principal point steadied the view jackknife: a demo
    # camera 4.3 % off in focal showed a focal sigma of 0.7 % and was accepted (distances
    # up to 9.7 % off); at 1 % and 3 % its sigma was 9 % and it was rejected. Well-observed
    # principal points still move (tests).
    principal_point_prior_frac: float | None = 0.01
    # Weak Gaussian priors where the data can be degenerate: tangential distortion near
    # zero and square pixels (fy/fx near 1). Measured on synthcutc (SIFT): two cameras
    # whose inliers bunched in part of the frame were accepted with p2 = -0.018 and
    # -0.031, cx 110 px off and fx 18 % off; None = off. Tangential terms trade off with
    # the principal point, which the data barely fix; real lenses keep |p| near 1e-3 (the
    # synthetic world draws them uniform in +-0.002, sigma 0.0012). sigma 0.003 -> 0.001,
    # in the same cached sites: synthcutc cx / cy 1.48 / 1.27 -> 0.96 / 0.84 %, rotation
    # median 0.78 -> 0.47 deg, distances 0.38 / 0.58 / 2.95 -> 0.36 / 0.59 / 3.16 %; the
    # held-out world cx / cy 0.53 / 0.48 -> 0.37 / 0.63 %, rotation 0.34 -> 0.23 deg,
    # distances 0.44 / 0.54 / 1.54 -> 0.48 / 0.56 / 1.60 %; hard 2/3 -> 3/3 accepted,
    # distances 1.13 / 1.51 / 2.46 -> 0.62 / 1.08 / 2.22 %. At 0.0005 the held-out world
    # had a false accept (134 inliers, fx 16 % off) until the inlier-ratio retry.
    tangential_prior_sigma: float | None = 0.001
    aspect_prior_sigma: float | None = 0.01
    # A principal point this far from the centre (fraction of the width / height) or
    # tangential terms this large are the fit bending to a wrong or one-sided inlier set,
    # not a lens: refit with the principal point centred and p1 = p2 = 0. On synthcutc
    # (SIFT) one camera was accepted with cx 215 px (17 %) off, p1 = -0.011, k2 = 0.90
    # and a 10 deg tilt error.
    max_principal_offset_frac: float = 0.10
    max_tangential: float = 0.008
    max_iterations: int = 200
    # Last, refine the frame's camera with its inlier points freed, the site's views held
    # (tasks.joint_refinement; the paper's last step), 0.1-0.8 s a camera. Measured in the
    # same cached synthcutc sites (SIFT, 18 cameras): fx 0.40 -> 0.35 %, fy 0.42 -> 0.35,
    # cx 1.17 -> 0.99, cy 1.29 -> 1.28, k1 17.6 -> 9.8, distances 0.33 / 0.59 / 3.41 ->
    # 0.31 / 0.58 / 3.34 % (median / RMSE / max); hard world fx 0.67 -> 0.49, cx 2.58 ->
    # 2.45. Worse on the demo's three accepted cameras (fx 0.39 -> 0.48 %, cy 1.31 -> 1.94),
    # distances the same. Each synthcutc point is held by ~14 views and moves a few mm:
    # the principal point is weakly observed, and that much moves it by pixels.
    joint_refinement: bool = True
    # Vertical lines (poles, building edges) in the frame join the joint refinement: their
    # images pass through the vanishing point of up, a cue to tilt, roll and principal
    # point that the road's points barely give (tasks.vertical_lines). Segments at least
    # this share of the width long; taken for vertical within these angles of the
    # current camera's vanishing point (one refinement per angle, narrowing); each
    # segment's residual weighs this many times a frame pixel (LSD end points are good to
    # about 0.2 px, a point's reprojection to about 1 px). 0 turns them off.
    vertical_line_min_length_frac: float = 0.04
    vertical_line_select_deg: tuple[float, ...] = (1.0, 0.5)
    vertical_line_weight: float = 5.0


@dataclass
class LocalizationResult:
    """Outcome of localizing one frame.

    ``R_cam_from_enu`` (3, 3), ``t_cam_from_enu`` (3,) metres; ``intrinsics`` the refined
    OpenCV camera; sigmas are 1-sigma from the adjustment's covariance, except
    ``focal_sigma_px``: the larger of that and the leave-one-view-out jackknife
    (``focal_sigma_jackknife_px``), which sees the errors of the site's 3D points.
    """

    ok: bool
    reason: str = ""
    width: int = 0
    height: int = 0
    intrinsics: CameraIntrinsics | None = None
    R_cam_from_enu: FloatArray | None = None
    t_cam_from_enu: FloatArray | None = None
    num_keypoints: int = 0
    num_correspondences: int = 0
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    reprojection_error_px: float = float("nan")  # RMS over inliers
    matched_views: int = 0
    retrieved_views: list[str] = field(default_factory=list)
    view_inliers: dict[str, int] = field(default_factory=dict)
    focal_sigma_px: float = float("nan")
    # Leave-one-view-out spread of the focal (px; see view_jackknife_focal_sigma).
    focal_sigma_jackknife_px: float = float("nan")
    position_sigma_m: float = float("nan")
    param_sigmas: dict[str, float] = field(default_factory=dict)
    prior_latlon: tuple[float, float] | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    plausible: bool = True  # the plausibility check passed (or none ran)
    # Inliers and matched views before guided matching over every view (the evidence the
    # fallbacks go by; -1: not localized).
    base_inliers: int = -1
    base_matched_views: int = -1
    attempts: list[str] = field(default_factory=list)  # "retrieval", then fallbacks tried

    @property
    def center_in_enu(self) -> FloatArray | None:
        """Camera centre in ENU metres (3,)."""
        if self.R_cam_from_enu is None or self.t_cam_from_enu is None:
            return None
        return np.asarray(-self.R_cam_from_enu.T @ self.t_cam_from_enu, dtype=np.float64)

    def summary(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "ok": self.ok,
            "reason": self.reason,
            "num_keypoints": self.num_keypoints,
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "inlier_ratio": self.inlier_ratio,
            "reprojection_error_px": self.reprojection_error_px,
            "matched_views": self.matched_views,
            "focal_sigma_px": self.focal_sigma_px,
            "position_sigma_m": self.position_sigma_m,
        }
        if self.intrinsics is not None:
            d["intrinsics"] = self.intrinsics.to_dict()
        return d


class SiteLike(Protocol):
    """What localization needs of a site model (``tasks.site_model.SiteModel``)."""

    @property
    def reconstruction(self) -> Any: ...  # pycolmap.Reconstruction in ENU metres

    @property
    def feature_config(self) -> FeatureConfig: ...

    def features(self, image_name: str) -> Features: ...

    def retrieve(
        self, features: Features, k: int, exclude: frozenset[str] = frozenset()
    ) -> list[str]: ...


# --- projection ---------------------------------------------------------------------


def project_params(params: FloatArray, p_in_enu: FloatArray) -> FloatArray:
    """Project ENU points (N, 3) with a full parameter vector (14,) (see PARAM_NAMES) to
    distorted pixels (N, 2); the OpenCV model exactly as :class:`CameraIntrinsics`."""
    fx, fy, cx, cy, k1, k2, p1, p2 = params[:8]
    R = Rotation.from_rotvec(params[8:11]).as_matrix()
    pc = p_in_enu @ R.T + params[11:14]
    z = np.where(np.abs(pc[:, 2]) < 1e-9, 1e-9, pc[:, 2])
    x, y = pc[:, 0] / z, pc[:, 1] / z
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([fx * xd + cx, fy * yd + cy], axis=-1)


def params_from_camera(cam: CameraIntrinsics, R: FloatArray, t: FloatArray) -> FloatArray:
    """The 14-vector of :data:`PARAM_NAMES` of a camera and its pose R (3, 3), t (3,)."""
    rv = Rotation.from_matrix(R).as_rotvec()
    return np.array([*cam.colmap_params, *rv, *np.asarray(t, dtype=np.float64).ravel()])


def camera_from_params(
    params: FloatArray, width: int, height: int
) -> tuple[CameraIntrinsics, FloatArray, FloatArray]:
    """The camera and pose (R (3, 3), t (3,)) of a 14-vector; ValueError if invalid."""
    cam = CameraIntrinsics.from_colmap_params(width, height, params[:8])
    R = Rotation.from_rotvec(params[8:11]).as_matrix()
    return cam, R, params[11:14].copy()


# --- pose and intrinsics from 2D-3D correspondences ------------------------------------


@dataclass
class PoseSolution:
    """Refined camera from correspondences; ``inliers`` (N,) bool over the inputs."""

    intrinsics: CameraIntrinsics
    R_cam_from_enu: FloatArray
    t_cam_from_enu: FloatArray
    inliers: NDArray[np.bool_]
    rms_px: float
    covariance: FloatArray  # (14, 14), zero rows/cols for parameters held fixed
    free: NDArray[np.bool_]  # (14,)

    def sigma(self, name: str) -> float:
        i = _I[name]
        return float(np.sqrt(max(self.covariance[i, i], 0.0))) if self.free[i] else 0.0


class LocalizationError(RuntimeError):
    """The correspondences do not determine a camera; the message says why."""


def _ransac_pose_focal(
    uv: FloatArray, xyz: FloatArray, width: int, height: int, cfg: LocalizationConfig
) -> tuple[CameraIntrinsics, FloatArray, FloatArray, NDArray[np.bool_]]:
    import pycolmap

    scale = width / 1000.0
    f0 = 0.5 * width / np.tan(np.radians(cfg.initial_hfov_deg) / 2.0)
    cam = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=width, height=height, params=[f0, width / 2.0, height / 2.0]
    )
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.max_error = cfg.ransac_max_error_px * scale
    est.ransac.min_inlier_ratio = cfg.ransac_min_inlier_ratio
    est.ransac.confidence = cfg.ransac_confidence
    est.ransac.max_num_trials = cfg.ransac_max_trials
    est.ransac.random_seed = cfg.ransac_seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    ref.refine_extra_params = False
    ans = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(uv, dtype=np.float64),
        np.ascontiguousarray(xyz, dtype=np.float64),
        cam,
        est,
        ref,
    )
    if ans is None:
        raise LocalizationError(
            f"RANSAC found no pose with unknown focal from {len(uv)} 2D-3D correspondences"
        )
    f = float(cam.params[0])
    if not np.isfinite(f) or f <= 0:
        raise LocalizationError(f"RANSAC returned an invalid focal length {f}")
    pose = ans["cam_from_world"]
    R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
    t = np.asarray(pose.translation, dtype=np.float64)
    intr = CameraIntrinsics(width, height, f, f, width / 2.0, height / 2.0)
    return intr, R, t, np.asarray(ans["inlier_mask"], dtype=bool)


def _free_mask(cfg: LocalizationConfig, stage: int, n_inliers: int = 10**9) -> NDArray[np.bool_]:
    """Stage 0: shared focal, k1, pose. Stage 1: + k2 and aspect. Stage 2: everything.

    With fewer than ``cfg.min_inliers_full_model`` inliers the principal point stays at the
    frame centre and p1, p2 at zero: they are not observable from a few dozen points
    (on the tiny world, 24 inliers let cx wander by 50-130 px while fx stayed within 1 %).
    """
    free = np.zeros(len(PARAM_NAMES), dtype=bool)
    free[_I["fx"]] = True
    free[8:14] = True
    if cfg.refine_distortion:
        free[_I["k1"]] = True
        if stage >= 1:
            free[_I["k2"]] = True
    if stage >= 1 and cfg.refine_aspect:
        free[_I["fy"]] = True
    if stage >= 2 and n_inliers >= cfg.min_inliers_full_model:
        if cfg.refine_principal_point:
            free[_I["cx"]] = free[_I["cy"]] = True
        if cfg.refine_tangential:
            free[_I["p1"]] = free[_I["p2"]] = True
    return free


def prior_residuals(
    p: FloatArray, free: NDArray[np.bool_], width: int, height: int, cfg: LocalizationConfig
) -> FloatArray:
    """The weak priors' residuals for the free parameters of ``p`` (14,), each weighing
    like one pixel residual at 1 sigma: tangential terms near zero, fy / fx near 1, the
    principal point near the frame centre (see :class:`LocalizationConfig`)."""
    priors: list[float] = []
    if cfg.tangential_prior_sigma and free[_I["p1"]]:
        priors += [p[_I["p1"]] / cfg.tangential_prior_sigma,
                   p[_I["p2"]] / cfg.tangential_prior_sigma]  # fmt: skip
    if cfg.aspect_prior_sigma and free[_I["fy"]]:
        priors.append((p[_I["fy"]] / p[_I["fx"]] - 1.0) / cfg.aspect_prior_sigma)
    if cfg.principal_point_prior_frac and free[_I["cx"]]:
        sigma = cfg.principal_point_prior_frac * width
        priors += [(p[_I["cx"]] - width / 2.0) / sigma, (p[_I["cy"]] - height / 2.0) / sigma]
    return np.asarray(priors, dtype=np.float64)


def huber_on_first(n: int) -> Callable[[FloatArray], FloatArray]:
    """A least_squares loss: Huber on the first ``n`` residuals, squared on the rest."""

    def loss(z: FloatArray) -> FloatArray:
        out = np.empty((3, z.size))
        out[0], out[1], out[2] = z, 1.0, 0.0
        d = z[:n]
        big = d > 1.0
        sq = np.sqrt(d[big])
        out[0, :n][big] = 2.0 * sq - 1.0
        out[1, :n][big] = 1.0 / sq
        out[2, :n][big] = -0.5 / (sq * d[big])
        return out

    return loss


def _adjust(
    params0: FloatArray,
    uv: FloatArray,
    xyz: FloatArray,
    free: NDArray[np.bool_],
    width: int,
    height: int,
    cfg: LocalizationConfig,
) -> tuple[FloatArray, FloatArray]:
    """One-image bundle adjustment with constant 3D points. Returns (params, covariance)."""
    tie_fy = not free[_I["fy"]]
    scale = width / 1000.0

    def full(x: FloatArray) -> FloatArray:
        p = params0.copy()
        p[free] = x
        if tie_fy:
            p[_I["fy"]] = p[_I["fx"]]
        return p

    def residuals(x: FloatArray) -> FloatArray:
        p = full(x)
        r = (project_params(p, xyz) - uv).ravel()
        return np.concatenate([r, prior_residuals(p, free, width, height, cfg)])

    x0 = params0[free]
    n_data = 2 * len(uv)
    sol = least_squares(
        residuals,
        x0,
        loss=huber_on_first(n_data)
        if cfg.robust_loss == "huber" and not cfg.robust_priors
        else cfg.robust_loss,
        f_scale=cfg.loss_scale_px * scale,
        x_scale="jac",
        max_nfev=cfg.max_iterations * 4,
        method="trf",
    )
    p = full(sol.x)
    # Covariance of the free parameters: s^2 (J^T J)^-1 with J the loss-weighted Jacobian.
    J = sol.jac
    m, n = J.shape
    dof = max(m - n, 1)
    s2 = float(2.0 * sol.cost / dof)
    cov_free = s2 * np.linalg.pinv(J.T @ J)
    cov = np.zeros((len(PARAM_NAMES), len(PARAM_NAMES)))
    idx = np.flatnonzero(free)
    cov[np.ix_(idx, idx)] = cov_free
    if tie_fy:
        cov[_I["fy"], :] = cov[_I["fx"], :]
        cov[:, _I["fy"]] = cov[:, _I["fx"]]
    return p, cov


def solve_camera(
    uv: FloatArray,
    xyz: FloatArray,
    width: int,
    height: int,
    cfg: LocalizationConfig = LocalizationConfig(),
    init: PoseSolution | None = None,
) -> PoseSolution:
    """Pose and full OpenCV intrinsics from 2D-3D correspondences.

    uv: (N, 2) distorted pixels of the frame; xyz: (N, 3) ENU metres; outliers allowed.
    ``init``: start from this camera instead of RANSAC (inliers: the pairs it reprojects
    within the RANSAC threshold), for correspondences found with its help.
    Raises :class:`LocalizationError` when no camera fits.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(uv) != len(xyz):
        raise ValueError(f"{len(uv)} pixels but {len(xyz)} points")
    if len(uv) < cfg.min_correspondences:
        raise LocalizationError(
            f"only {len(uv)} 2D-3D correspondences (need {cfg.min_correspondences})"
        )
    scale = width / 1000.0
    if init is None and cfg.ransac_restarts > 1:
        return _best_of_restarts(uv, xyz, width, height, cfg)
    if init is None:
        cam, R, t, inl = _ransac_pose_focal(uv, xyz, width, height, cfg)
    else:
        cam, R, t = init.intrinsics, init.R_cam_from_enu, init.t_cam_from_enu
        err0 = np.linalg.norm(project_params(params_from_camera(cam, R, t), xyz) - uv, axis=1)
        inl = err0 < cfg.ransac_max_error_px * scale
    if int(inl.sum()) < cfg.min_correspondences:
        raise LocalizationError(
            f"RANSAC kept only {int(inl.sum())} inliers (need {cfg.min_correspondences})"
        )
    inl0 = inl.copy()
    params = params_from_camera(cam, R, t)
    cov = np.zeros((14, 14))
    free = _free_mask(cfg, 0)
    n_rounds = len(cfg.refine_thresholds_px)
    for rnd, thr in enumerate(cfg.refine_thresholds_px):
        stage = min(2, rnd)
        free = _free_mask(cfg, stage, int(inl.sum()))
        params, cov = _adjust(params, uv[inl], xyz[inl], free, width, height, cfg)
        err = np.linalg.norm(project_params(params, xyz) - uv, axis=1)
        in_front = _in_front(params, xyz)
        new_inl = (err < thr * scale) & in_front
        if int(new_inl.sum()) < cfg.min_correspondences:
            # A tighter threshold than the model's accuracy: keep the last inlier set.
            log.debug("refinement round %d/%d kept only %d inliers; stopping", rnd + 1,
                      n_rounds, int(new_inl.sum()))  # fmt: skip
            break
        inl = new_inl
    # Final adjustment on the final inlier set.
    free = _free_mask(cfg, min(2, n_rounds - 1), int(inl.sum()))
    start = params.copy()
    params, cov = _adjust(start, uv[inl], xyz[inl], free, width, height, cfg)
    k1, k2 = params[_I["k1"]], params[_I["k2"]]
    if (
        free[_I["k2"]]
        and k1 < 0.0
        and k2 < _k2_monotonic(k1)
        and not _monotonic(params, width, height)
    ):
        # A barrel lens needs k2 >= 9 k1^2 / 20 to stay monotonic at every radius, and real
        # ones sit near that edge (synthcutc s02-toronto-cam03: k1 -0.216, k2 0.026 against
        # 0.021): a fit just past it is the lens, not a fit gone astray. Hold k2 at the edge.
        # Dropping k2 instead folded the frame more, and the cascade ended with no
        # distortion at 9.7 px RMS and fx 36 % off (a view jackknife refit).
        # k1 grows to make up for the held k2, and may cross the edge again: a few rounds.
        free_k2 = free.copy()
        free_k2[_I["k2"]] = False
        p_edge = params
        for _ in range(4):
            at_edge = start.copy()
            at_edge[_I["k1"]] = p_edge[_I["k1"]]
            at_edge[_I["k2"]] = _k2_monotonic(p_edge[_I["k1"]])
            p_edge, cov_edge = _adjust(at_edge, uv[inl], xyz[inl], free_k2, width, height, cfg)
            if _monotonic(p_edge, width, height):
                log.info("distortion folds over (k1=%.3f, k2=%.3f): k2 held at the "
                         "monotonic edge %.4f", k1, k2, p_edge[_I["k2"]])  # fmt: skip
                params, cov, free = p_edge, cov_edge, free_k2
                break
    for drop in (("k2",), ("k2", "p1", "p2"), ("k1", "k2", "p1", "p2")):
        # Distortion that folds the frame over is the fit bending to points bunched in one
        # part of the frame, not a camera: refit with fewer terms (held at zero).
        if _monotonic(params, width, height):
            break
        log.info("distortion folds over (k1=%.3f, k2=%.3f): refitting without %s",
                 params[_I["k1"]], params[_I["k2"]], "/".join(drop))  # fmt: skip
        free = free.copy()
        start = start.copy()
        for name in drop:
            free[_I[name]] = False
            start[_I[name]] = 0.0
        params, cov = _adjust(start, uv[inl], xyz[inl], free, width, height, cfg)
    if free[_I["cx"]] and not _lens_plausible(params, width, height, cfg):
        log.info("principal point (%.0f, %.0f) px or tangential (%.4f, %.4f) implausible: "
                 "refining again from the first camera with the principal point centred "
                 "and p1 = p2 = 0", params[_I["cx"]], params[_I["cy"]], params[_I["p1"]],
                 params[_I["p2"]])  # fmt: skip
        # From the first camera, through the staged rounds again: started from the bent
        # solution, the fit with the principal point held stayed in its basin (19 px RMS).
        first = PoseSolution(cam, R, t, inl0, float("nan"), np.zeros((14, 14)), free)
        centred = dataclasses.replace(cfg, refine_principal_point=False, refine_tangential=False)
        return solve_camera(uv, xyz, width, height, centred, init=first)
    err = np.linalg.norm(project_params(params, xyz) - uv, axis=1)
    try:
        intr, R, t = camera_from_params(params, width, height)
    except ValueError as e:
        raise LocalizationError(f"refinement produced an invalid camera: {e}") from e
    return PoseSolution(
        intrinsics=intr,
        R_cam_from_enu=R,
        t_cam_from_enu=t,
        inliers=inl,
        rms_px=float(np.sqrt(np.mean(err[inl] ** 2))),
        covariance=cov,
        free=free,
    )


def _best_of_restarts(
    uv: FloatArray, xyz: FloatArray, width: int, height: int, cfg: LocalizationConfig
) -> PoseSolution:
    """:func:`solve_camera` from ``cfg.ransac_restarts`` RANSAC seeds; the refined camera
    with the most inliers, then the lowest RMS. Raises the first seed's error when none
    gives a camera."""
    best: PoseSolution | None = None
    first_error: LocalizationError | None = None
    for k in range(cfg.ransac_restarts):
        one = dataclasses.replace(cfg, ransac_seed=cfg.ransac_seed + k, ransac_restarts=1)
        try:
            sol = solve_camera(uv, xyz, width, height, one)
        except LocalizationError as e:
            first_error = first_error or e
            continue
        if best is None or (int(sol.inliers.sum()), -sol.rms_px) > (
            int(best.inliers.sum()),
            -best.rms_px,
        ):
            best = sol
    if best is None:
        assert first_error is not None
        raise first_error
    return best


def _lens_plausible(params: FloatArray, width: int, height: int, cfg: LocalizationConfig) -> bool:
    off_x = abs(params[_I["cx"]] - width / 2.0) / width
    off_y = abs(params[_I["cy"]] - height / 2.0) / height
    tangential = max(abs(params[_I["p1"]]), abs(params[_I["p2"]]))
    return bool(
        max(off_x, off_y) <= cfg.max_principal_offset_frac and tangential <= cfg.max_tangential
    )


def _k2_monotonic(k1: float, margin: float = 1.05) -> float:
    """The k2 (times ``margin``) above which r (1 + k1 r^2 + k2 r^4) increases at every
    radius, for a barrel k1 < 0: the derivative 1 + 3 k1 r^2 + 5 k2 r^4 has no real root
    when 9 k1^2 < 20 k2."""
    return margin * 9.0 * k1 * k1 / 20.0


def _monotonic(params: FloatArray, width: int, height: int) -> bool:
    try:
        cam, _, _ = camera_from_params(params, width, height)
    except ValueError:
        return False
    return bool(cam.is_monotonic_in_frame())


def _in_front(params: FloatArray, xyz: FloatArray) -> NDArray[np.bool_]:
    R = Rotation.from_rotvec(params[8:11]).as_matrix()
    return np.asarray((xyz @ R.T + params[11:14])[:, 2] > 0.0)


def position_covariance(sol: PoseSolution) -> FloatArray:
    """Covariance (3, 3) of the camera centre C = -R^T t in ENU metres, by propagation."""
    params = params_from_camera(sol.intrinsics, sol.R_cam_from_enu, sol.t_cam_from_enu)

    def centre(p: FloatArray) -> FloatArray:
        R = Rotation.from_rotvec(p[8:11]).as_matrix()
        return np.asarray(-R.T @ p[11:14])

    J = np.zeros((3, 14))
    c0 = centre(params)
    for i in range(8, 14):
        h = 1e-6
        dp = params.copy()
        dp[i] += h
        J[:, i] = (centre(dp) - c0) / h
    return np.asarray(J @ sol.covariance @ J.T)


# --- correspondences from the site model --------------------------------------------


@dataclass
class Correspondences:
    """2D-3D pairs of a frame: uv (N, 2) px, xyz (N, 3) ENU m, point ids (N,), and for
    each pair the views that voted for it."""

    uv: FloatArray
    xyz: FloatArray
    point3D_ids: NDArray[np.int64]
    views: list[list[str]]


def collect_correspondences(
    frame_features: Features | list[Features],
    site: SiteLike,
    view_names: list[str],
    matcher: Any,
    match_memo: dict[tuple[int, str], NDArray[np.int64]] | None = None,
) -> Correspondences:
    """Match the frame to each view and lift the matches through the views' tracks.

    ``match_memo`` keeps each (part, view) match, keyed by the part object's id and the
    view name, for the next call with the same parts (the caller keeps the parts alive).

    ``frame_features`` may be several extractions of the frame (scales, simulated tilts),
    each matched to the views on its own so that a point found twice does not fail the
    ratio test against itself. A frame keypoint matched to several views may reach
    different 3D points; it keeps the one most views agree on (ties: the longer track).
    Then each 3D point keeps one keypoint (most votes; ties: the first part), so no point
    is counted twice by RANSAC.
    """
    parts = frame_features if isinstance(frame_features, list) else [frame_features]
    offsets = np.cumsum([0] + [len(f) for f in parts])
    keypoints = (
        np.concatenate([f.keypoints for f in parts]) if parts else np.zeros((0, 2), np.float32)
    )
    rec = site.reconstruction
    votes: dict[int, dict[int, list[str]]] = defaultdict(lambda: defaultdict(list))
    for name in view_names:
        image = rec.find_image_with_name(name)
        if image is None:
            log.warning("view %s is not in the reconstruction; skipped", name)
            continue
        vf = site.features(name)
        pts2d = image.points2D
        if len(vf) != len(pts2d):
            log.warning(
                "view %s has %d keypoints but %d points2D in the model; skipped",
                name, len(vf), len(pts2d),
            )  # fmt: skip
            continue
        for part, off in zip(parts, offsets[:-1], strict=True):
            memo_key = (id(part), name)
            if match_memo is not None and memo_key in match_memo:
                matches = match_memo[memo_key]
            else:
                matches = np.asarray(matcher.match(part, vf), dtype=np.int64).reshape(-1, 2)
                if match_memo is not None:
                    match_memo[memo_key] = matches
            for qi, vi in matches:
                p2 = pts2d[int(vi)]
                if p2.has_point3D():
                    votes[int(qi) + int(off)][int(p2.point3D_id)].append(name)
    best_of_point: dict[int, tuple[int, int, list[str]]] = {}  # pid -> (votes, -qi, views)
    for qi, cands in votes.items():
        pid, vs = max(cands.items(), key=lambda kv: (len(kv[1]), rec.point3D(kv[0]).track.length()))
        key = (len(set(vs)), -qi)
        if pid not in best_of_point or key > best_of_point[pid][:2]:
            best_of_point[pid] = (key[0], key[1], vs)
    uv, xyz, ids, views = [], [], [], []
    for pid, (_, neg_qi, vs) in sorted(best_of_point.items(), key=lambda kv: -kv[1][1]):
        uv.append(keypoints[-neg_qi].astype(np.float64))
        xyz.append(np.asarray(rec.point3D(pid).xyz, dtype=np.float64))
        ids.append(pid)
        views.append(sorted(set(vs)))
    if not uv:
        return Correspondences(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64), [])
    return Correspondences(np.array(uv), np.array(xyz), np.array(ids, dtype=np.int64), views)


def guided_correspondences(
    feats: Features,
    site: SiteLike,
    view_names: list[str],
    sol: PoseSolution,
    radius_px: float,
    cfg: LocalizationConfig,
) -> Correspondences:
    """2D-3D pairs found by projecting the views' 3D points with ``sol``'s camera and
    matching each point's descriptors (one per observation in the views) to the frame's
    keypoints within ``radius_px`` (at 1000 px width) of its projection. Lowe's ratio
    among the candidates in the window, then one point per keypoint (smallest distance)."""
    from scipy.spatial import cKDTree

    rec = site.reconstruction
    width, height = sol.intrinsics.width, sol.intrinsics.height
    pid_parts: list[NDArray[np.int64]] = []
    desc_parts: list[NDArray[np.float32]] = []
    view_of: list[str] = []
    for name in view_names:
        pids, vdesc = _observed_points(site, name)
        pid_parts.append(pids)
        desc_parts.append(vdesc)
        view_of += [name] * len(pids)
    empty = Correspondences(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64), [])
    if not view_of or len(feats) == 0:
        return empty
    pid_list = np.concatenate(pid_parts)
    uniq, inverse = np.unique(pid_list, return_inverse=True)
    xyz = np.array([rec.point3D(int(pid)).xyz for pid in uniq], dtype=np.float64)[inverse]
    params = params_from_camera(sol.intrinsics, sol.R_cam_from_enu, sol.t_cam_from_enu)
    uv = project_params(params, xyz)
    R = sol.R_cam_from_enu
    depth = (xyz @ R.T + sol.t_cam_from_enu)[:, 2]
    xy = np.zeros((len(xyz), 2))
    xy_ok = depth > 0
    xy[xy_ok] = ((xyz @ R.T + sol.t_cam_from_enu)[xy_ok, :2]) / depth[xy_ok, None]
    valid = xy_ok & sol.intrinsics._radial_increasing(np.sum(xy * xy, axis=1))
    valid &= (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    if not valid.any():
        return empty
    tree = cKDTree(feats.keypoints.astype(np.float64))
    r = radius_px * width / 1000.0
    ratio = cfg.match_ratio if cfg.match_ratio is not None else 0.9
    fdesc = feats.descriptors.astype(np.float32)
    desc = np.concatenate(desc_parts)
    obs_ids = np.flatnonzero(valid)
    # Every (observation, keypoint within r of its projection) candidate, as arrays.
    near = tree.sparse_distance_matrix(cKDTree(uv[obs_ids]), r, output_type="ndarray")
    if len(near) == 0:
        return empty
    cand_kp = near["i"].astype(np.int64)
    cand_obs = obs_ids[near["j"]]
    dist = np.empty(len(cand_kp), dtype=np.float32)
    for a in range(0, len(cand_kp), 1 << 16):  # bounded memory: 64k candidates at a time
        b = a + (1 << 16)
        dist[a:b] = np.linalg.norm(fdesc[cand_kp[a:b]] - desc[cand_obs[a:b]], axis=1)
    # Per observation (candidates are grouped by observation): nearest and second nearest
    # descriptor in its window, then Lowe's ratio among them.
    order = np.lexsort((dist, cand_obs))
    cand_obs, cand_kp, dist = cand_obs[order], cand_kp[order], dist[order]
    first = np.flatnonzero(np.r_[True, cand_obs[1:] != cand_obs[:-1]])
    n_in = np.diff(np.r_[first, len(cand_obs)])
    second = np.where(n_in > 1, dist[np.minimum(first + 1, len(dist) - 1)], np.inf)
    keep = ~(dist[first] > ratio * second)
    win_obs, win_kp, win_d = cand_obs[first][keep], cand_kp[first][keep], dist[first][keep]
    # One observation per keypoint: the smallest distance (ties: the first observation).
    order = np.lexsort((win_obs, win_d, win_kp))
    win_obs, win_kp, win_d = win_obs[order], win_kp[order], win_d[order]
    lead = np.r_[True, win_kp[1:] != win_kp[:-1]]
    kps, obs = win_kp[lead], win_obs[lead]  # keypoints ascending
    if not len(kps):
        return empty
    return Correspondences(
        feats.keypoints[kps].astype(np.float64),
        xyz[obs],
        pid_list[obs],
        [[view_of[o]] for o in obs],
    )


def prescreens(fcfg: FeatureConfig, cfg: LocalizationConfig) -> bool:
    """Whether the frame's features (``fcfg``, as resolved: SIFT stands in for missing
    models) have their all-views fallback prescreened (``cfg.fallback_prescreen_features``)."""
    from planetcal.tasks.sfm.features import resolve_feature_config

    check_feature_names(
        cfg.fallback_prescreen_features, "LocalizationConfig.fallback_prescreen_features"
    )
    return resolve_feature_config(fcfg).name in cfg.fallback_prescreen_features


def prescreened_views(
    feats: Features, site: SiteLike, view_names: list[str], keep: int, ratio: float
) -> list[str]:
    """The ``keep`` of ``view_names`` whose observed 3D points' descriptors have the most
    mutual nearest neighbours (Lowe's ``ratio``) among the frame's keypoints; most first,
    ties in the given order."""
    from planetcal.tasks.sfm.features.sift import MutualNNMatcher

    mnn = MutualNNMatcher(FeatureConfig(name="sift", ratio=ratio))
    counts = []
    for name in view_names:
        _, vdesc = _observed_points(site, name)
        view = Features(np.zeros((len(vdesc), 2), np.float32), vdesc,
                        np.zeros(len(vdesc), np.float32), (1, 1))  # fmt: skip
        counts.append(len(mnn.match(feats, view)))
    order = sorted(range(len(view_names)), key=lambda i: -counts[i])[:keep]
    log.debug("fallback prescreen: %d of %d views, mutual neighbours %s", keep,
              len(view_names), [counts[i] for i in order])  # fmt: skip
    return [view_names[i] for i in order]


def _observed_points(site: SiteLike, name: str) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """3D point ids (K,) a view observes and its descriptors of them (K, D): the site's
    memo where it keeps one (:meth:`tasks.site_model.SiteModel.observed_points`)."""
    from planetcal.tasks.sfm.site_model import observed_points

    memo = getattr(site, "observed_points", None)
    if memo is not None:
        out: tuple[NDArray[np.int64], NDArray[np.float32]] = memo(name)
        return out
    return observed_points(site.reconstruction, name, site.features(name))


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
    # tasks.features.models.arena_released_after_runs).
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


def localize_frame(
    frame: Path | NDArray[np.uint8],
    site: SiteLike,
    cfg: LocalizationConfig = LocalizationConfig(),
    prior_latlon: tuple[float, float] | None = None,
    plausible: Callable[[PoseSolution], str | None] | None = None,
) -> LocalizationResult:
    """Localize a still frame (path or (H, W, 3) RGB array) in ``site``.

    Never raises for the frame's own problems: the result has ``ok=False`` and a reason.
    ``prior_latlon`` (the catalog location) is recorded for the gates, not required.
    ``plausible`` says why a camera cannot be the answer (None: it can), e.g. one below
    the road; an implausible camera's inliers are set aside and RANSAC tries again (up to
    ``cfg.max_hypotheses`` cameras), as a repeated structure can outvote the true one.

    When the first attempt finds no plausible camera with ``cfg.retry_below_inliers``
    inliers from ``cfg.retry_below_views`` matched views, an inlier ratio of
    ``cfg.retry_below_inlier_ratio`` and an RMS within ``cfg.retry_above_rms_px``, the
    fallbacks run in turn (every view of a small site, then simulated tilts too, for
    SIFT: :func:`fallback_tilts_for`) and the plausible result with the most inliers is
    kept; where it found no camera at all, they run only with
    ``cfg.fallback_without_camera``.
    """
    from planetcal.tasks.sfm.features import resolve_feature_config

    t0 = time.perf_counter()
    try:
        image = read_frame(Path(frame)) if not isinstance(frame, np.ndarray) else frame
    except ValueError as e:
        return LocalizationResult(ok=False, reason=str(e), prior_latlon=prior_latlon)
    parts_memo: dict[tuple[float, float], Features] = {}
    # Matches of a frame part to a view, shared by the attempts: the fallbacks match the
    # views retrieval already matched, and the tilts' first part is the untilted frame.
    match_memo: dict[tuple[int, str], NDArray[np.int64]] = {}
    # The frame's line segments, found once for every attempt (they depend on the pixels).
    segments = (
        detect_segments(image, cfg.vertical_line_min_length_frac)
        if cfg.joint_refinement and cfg.vertical_line_weight > 0 and cfg.vertical_line_select_deg
        else None
    )
    res = _localize_once(image, site, cfg, prior_latlon, plausible, parts_memo, match_memo,
                         segments)  # fmt: skip
    res.timings_s["read"] = time.perf_counter() - t0 - sum(res.timings_s.values())
    n_views = len(getattr(site, "view_names", []))
    tilts = fallback_tilts_for(cfg, resolve_feature_config(frame_feature_config(
        site.feature_config, cfg)).name)  # fmt: skip
    attempts: list[tuple[str, LocalizationConfig]] = []
    if 0 < n_views <= cfg.fallback_all_views_up_to:
        attempts.append(("all views", dataclasses.replace(cfg, match_all_views_up_to=n_views)))
        if tilts:
            attempts.append(
                (
                    "all views + tilts",
                    dataclasses.replace(cfg, match_all_views_up_to=n_views, frame_tilts=tilts),
                )
            )
    elif tilts:
        attempts.append(("tilts", dataclasses.replace(cfg, frame_tilts=tilts)))
    if res.base_inliers < 0 and not cfg.fallback_without_camera and attempts:
        log.info("localization: no camera from the retrieved views (%s); no fallback",
                 res.reason)  # fmt: skip
        attempts = []
    best, best_ok = res, _good(res, plausible is not None, cfg.retry_above_rms_px)
    tried = ["retrieval"]
    for label, acfg in attempts:
        if (
            best_ok
            and _support(best)[0] >= cfg.retry_below_inliers
            and _support(best)[1] >= cfg.retry_below_views
            and best.inlier_ratio >= cfg.retry_below_inlier_ratio
        ):
            break
        log.info("localization: %d inliers (%s); retrying with %s",
                 _support(best)[0], best.reason or "weak", label)  # fmt: skip
        alt = _localize_once(image, site, acfg, prior_latlon, plausible, parts_memo, match_memo,
                             segments)  # fmt: skip
        tried.append(label)
        for k, v in alt.timings_s.items():
            best.timings_s[f"{label}: {k}"] = v
        alt_ok = _good(alt, plausible is not None, cfg.retry_above_rms_px)
        if (alt_ok, _support(alt)[0]) > (best_ok, _support(best)[0]):
            alt.timings_s = best.timings_s
            best, best_ok = alt, alt_ok
    best.attempts = tried
    return best


def fallback_tilts_for(cfg: LocalizationConfig, features: str) -> tuple[float, ...]:
    """The simulated tilts the fallbacks add for frames matched with ``features`` (the
    extractor actually used): none where they would repeat the first attempt's, or for
    learned features unless ``cfg.fallback_tilts_learned``."""
    if not cfg.fallback_tilts or cfg.fallback_tilts == cfg.frame_tilts:
        return ()
    if features != "sift" and not cfg.fallback_tilts_learned:
        return ()
    return cfg.fallback_tilts


def _support(res: LocalizationResult) -> tuple[int, int]:
    """Inliers and matched views the retrieved (or matched) views gave, before guided
    matching over every view."""
    if res.base_inliers >= 0:
        return res.base_inliers, res.base_matched_views
    return res.num_inliers, res.matched_views


def _good(res: LocalizationResult, checked: bool, max_rms_px: float) -> bool:
    """A camera was found, reprojecting its inliers within ``max_rms_px`` (at 1000 px
    width), and, where a plausibility check ran, it passed."""
    rms_ok = res.reprojection_error_px <= max_rms_px * max(res.width, 1) / 1000.0
    return res.ok and rms_ok and (not checked or res.plausible)


def _localize_once(
    image: NDArray[np.uint8],
    site: SiteLike,
    cfg: LocalizationConfig,
    prior_latlon: tuple[float, float] | None,
    plausible: Callable[[PoseSolution], str | None] | None,
    parts_memo: dict[tuple[float, float], Features],
    match_memo: dict[tuple[int, str], NDArray[np.int64]] | None = None,
    segments: FloatArray | None = None,
) -> LocalizationResult:
    """One localization attempt of the decoded frame (see :func:`localize_frame`);
    ``segments`` (S, 2, 2) the frame's line segments for the joint refinement."""
    from planetcal.tasks.sfm.features import get_matcher

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    height, width = image.shape[:2]
    res = LocalizationResult(ok=False, width=width, height=height, prior_latlon=prior_latlon)
    fcfg = frame_feature_config(site.feature_config, cfg)
    parts = extract_frame_parts(image, fcfg, cfg.frame_scales, cfg.frame_tilts, parts_memo)
    feats = pooled(parts)
    res.num_keypoints = len(feats)
    timings["extract"] = time.perf_counter() - t0
    if len(feats) < cfg.min_correspondences:
        res.reason = f"only {len(feats)} keypoints in the frame (blank, blurred or featureless)"
        res.timings_s = timings
        return res
    t1 = time.perf_counter()
    skip: frozenset[str] = frozenset()
    if cfg.min_view_pitch_deg is not None and hasattr(site, "views_below_pitch"):
        skip = site.views_below_pitch(cfg.min_view_pitch_deg)
    all_views = [str(v) for v in getattr(site, "view_names", []) if v not in skip]
    if all_views and len(all_views) <= cfg.match_all_views_up_to:
        # Retrieval order first (for the record), then the rest.
        ranked = site.retrieve(feats, cfg.top_k, skip)
        in_ranked = set(ranked)
        rest = [v for v in all_views if v not in in_ranked]
        if 0 < cfg.fallback_prescreen_views < len(rest) and prescreens(fcfg, cfg):
            rest = prescreened_views(feats, site, rest, cfg.fallback_prescreen_views,
                                     cfg.fallback_prescreen_ratio)  # fmt: skip
        views = ranked + rest
    else:
        views = site.retrieve(feats, cfg.top_k, skip)
    res.retrieved_views = list(views)
    corr = collect_correspondences(parts, site, list(views), get_matcher(fcfg), match_memo)
    timings["match"] = time.perf_counter() - t1
    res.num_correspondences = len(corr.uv)
    t2 = time.perf_counter()
    try:
        candidates = _seed_solutions(corr, width, height, cfg, plausible)
    except LocalizationError as e:
        res.reason = str(e)
        res.timings_s = timings
        return res
    timings["solve"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    guided: list[tuple[PoseSolution, Correspondences]] = []
    for sol, corr in candidates:
        for radius in cfg.guided_radii_px:
            # Guided matching: project the retrieved views' 3D points with the current
            # camera and match each only to frame keypoints near its projection. Far more
            # true matches survive than in unguided image-to-image matching across the
            # pole-to-street change of viewpoint.
            sol, corr, grown = _guided_round(feats, site, list(views), sol, corr, radius, cfg,
                                             plausible)  # fmt: skip
            if not grown:
                break
        guided.append((sol, corr))
    # The plausible camera with the most inliers, then the lowest RMS (the order of
    # _best_of_restarts, after the guided rounds).
    sol, corr = max(
        guided,
        key=lambda sc: (
            plausible is None or plausible(sc[0]) is None,
            int(sc[0].inliers.sum()),
            -sc[0].rms_px,
        ),
    )
    if len(guided) > 1:
        log.debug("seeds after guided matching: %s inliers",
                  [int(g[0].inliers.sum()) for g in guided])  # fmt: skip
    # What the matched views support decides the fallbacks and which attempt wins, and the
    # jackknife refits over them: the extension below finds points near any camera's
    # projections, a wrong one's too.
    base_sol, base_corr = sol, corr
    res.base_inliers = int(sol.inliers.sum())
    res.base_matched_views = _matched_views(sol, corr.views, cfg)
    matched = set(views)
    others = [v for v in getattr(site, "view_names", []) if v not in matched]
    if cfg.guided_all_views and cfg.guided_radii_px and others:
        sol, corr, _ = _guided_round(feats, site, list(views) + others, sol, corr,
                                     cfg.guided_radii_px[-1], cfg, plausible)  # fmt: skip
    timings["guided"] = time.perf_counter() - t3
    if cfg.joint_refinement:
        t5 = time.perf_counter()
        sol = _jointly_refined(sol, corr, site, cfg, plausible, segments)
        timings["joint"] = time.perf_counter() - t5
    fill_result(res, sol, corr.views, cfg)
    if cfg.jackknife_focal:
        t4 = time.perf_counter()
        # From the camera the site's points gave as built, before the extension: started
        # from the jointly refined one, the refits of a demo camera 4 % off in focal stayed
        # in its basin (sigma 6 px against 56 px) and the gate let it through.
        res.focal_sigma_jackknife_px = view_jackknife_focal_sigma(
            base_sol, base_corr, cfg, cfg.min_view_correspondences
        )
        if np.isfinite(res.focal_sigma_jackknife_px):
            # The reported sigma (and the gate's) is the larger of the two: on the demo a
            # camera 4 % off in focal claimed 0.5 % from the covariance, 9.2 % here; the
            # right synthcutc cameras stay within 2.5 %.
            res.focal_sigma_px = max(res.focal_sigma_px, res.focal_sigma_jackknife_px)
        timings["jackknife"] = time.perf_counter() - t4
    res.plausible = plausible is None or plausible(sol) is None
    res.timings_s = timings
    log.info(
        "localized frame: %d/%d inliers, %d views, f=%.1f px, rms %.2f px",
        res.num_inliers, res.num_correspondences, res.matched_views,
        sol.intrinsics.fx, res.reprojection_error_px,
    )  # fmt: skip
    return res


def _guided_round(
    feats: Features,
    site: SiteLike,
    view_names: list[str],
    sol: PoseSolution,
    corr: Correspondences,
    radius: float,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
) -> tuple[PoseSolution, Correspondences, bool]:
    """One round of guided matching over ``view_names``: the refined camera and its
    correspondences when it has more inliers and is plausible (True), else the inputs."""
    width, height = sol.intrinsics.width, sol.intrinsics.height
    guided = guided_correspondences(feats, site, view_names, sol, radius, cfg)
    if len(guided.uv) <= int(sol.inliers.sum()):
        return sol, corr, False
    try:
        # From the current camera, not a fresh RANSAC: the guided pairs were chosen near
        # its projections, and a fresh RANSAC over them can settle on another camera that
        # the window's ambiguous matches happen to support.
        sol2 = solve_camera(guided.uv, guided.xyz, width, height, cfg, init=sol)
    except LocalizationError as e:
        log.info("guided matching at %.0f px gave no better camera: %s", radius, e)
        return sol, corr, False
    if int(sol2.inliers.sum()) <= int(sol.inliers.sum()):
        return sol, corr, False
    if plausible is not None and plausible(sol2) is not None:
        return sol, corr, False
    return sol2, guided, True


def _inliers_per_view(inliers: NDArray[np.bool_], views: list[list[str]]) -> dict[str, int]:
    """Inlier correspondences per view (a correspondence counts for each view it came from)."""
    per_view: dict[str, int] = defaultdict(int)
    for ok, vs in zip(inliers, views, strict=False):
        if ok:
            for v in vs:
                per_view[v] += 1
    return dict(per_view)


def _matched_views(sol: PoseSolution, views: list[list[str]], cfg: LocalizationConfig) -> int:
    """Views with at least ``cfg.min_view_correspondences`` of the solution's inliers."""
    per_view = _inliers_per_view(sol.inliers, views)
    return sum(1 for n in per_view.values() if n >= cfg.min_view_correspondences)


def _jointly_refined(
    sol: PoseSolution,
    corr: Correspondences,
    site: SiteLike,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
    segments: FloatArray | None = None,
) -> PoseSolution:
    """``sol`` refined with its points freed (:mod:`tasks.joint_refinement`), or ``sol``
    itself where that fails or gives an implausible camera. ``segments`` (S, 2, 2): the
    frame's line segments, of which those the camera takes for vertical (chosen again at
    each angle of ``cfg.vertical_line_select_deg``) join the refinement."""
    from planetcal.tasks.localization.joint_refinement import refine_with_site_points

    try:
        refined, _ = refine_with_site_points(sol, corr, site.reconstruction, cfg)
        if segments is not None and len(segments):
            for max_angle in cfg.vertical_line_select_deg:
                current = params_from_camera(
                    refined.intrinsics, refined.R_cam_from_enu, refined.t_cam_from_enu
                )
                vertical = select_vertical(current, segments, max_angle)
                # From the camera before the refinement, so that each angle's segments
                # decide the camera from one start.
                refined, _ = refine_with_site_points(
                    sol, corr, site.reconstruction, cfg, vertical_segments=vertical
                )
                log.debug("joint refinement within %.1f deg: %d vertical segments of %d",
                          max_angle, len(vertical), len(segments))  # fmt: skip
    except (LocalizationError, ValueError) as e:
        log.info("joint refinement skipped: %s", e)
        return sol
    if not _lens_plausible(params_from_camera(refined.intrinsics, refined.R_cam_from_enu,
                                        refined.t_cam_from_enu), refined.intrinsics.width,
                           refined.intrinsics.height, cfg):  # fmt: skip
        log.info("joint refinement gave an implausible lens; kept the camera before it")
        return sol
    if plausible is not None and plausible(refined) is not None:
        log.info("joint refinement gave an implausible camera; kept the camera before it")
        return sol
    if not refined.intrinsics.is_monotonic_in_frame() and sol.intrinsics.is_monotonic_in_frame():
        # The one-image fit refits a folding lens (see solve_camera); this refinement has
        # no such cascade. On the Lund hold-out (real photos) it took 17.jpg's k1 from
        # 0.05 to 0.10 with k2 < 0, and the gates rejected a camera they had accepted.
        log.info("joint refinement folded the distortion over; kept the camera before it")
        return sol
    return refined


def view_jackknife_focal_sigma(
    sol: PoseSolution,
    corr: Correspondences,
    cfg: LocalizationConfig,
    min_view_inliers: int,
) -> float:
    """Jackknife sigma (px) of the focal length over the matched views: the camera is
    refined again without each view's correspondences (those no other view voted for),
    from ``sol``, and the spread of the focal estimates is scaled by (n - 1) / n. The
    covariance sigma assumes the 3D points exact; a view whose points are off pulls the
    focal, and only leaving it out shows by how much. NaN with fewer than 3 views."""
    inl_views = _inliers_per_view(sol.inliers, corr.views)
    views = [v for v, n in inl_views.items() if n >= min_view_inliers]
    if len(views) < 3:
        return float("nan")
    w, h = sol.intrinsics.width, sol.intrinsics.height
    focals = []
    for v in views:
        keep = np.array([vs != [v] and bool(vs) for vs in corr.views])
        try:
            alt = solve_camera(corr.uv[keep], corr.xyz[keep], w, h, cfg, init=sol)
        except LocalizationError:
            continue
        focals.append(0.5 * (alt.intrinsics.fx + alt.intrinsics.fy))
    n = len(focals)
    if n < 3:
        return float("nan")
    f = np.asarray(focals)
    return float(np.sqrt((n - 1) / n * np.sum((f - f.mean()) ** 2)))


def _subset(corr: Correspondences, keep: NDArray[np.bool_]) -> Correspondences:
    idx = np.flatnonzero(keep)
    return Correspondences(
        corr.uv[idx], corr.xyz[idx], corr.point3D_ids[idx], [corr.views[i] for i in idx]
    )


def _seed_solutions(
    corr: Correspondences,
    width: int,
    height: int,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
) -> list[tuple[PoseSolution, Correspondences]]:
    """:func:`_plausible_solution` from each RANSAC seed when ``cfg.seeds_through_guided``
    (one per distinct inlier set, in seed order), else from the best of the seeds.
    Raises the first seed's LocalizationError when no seed gives a camera."""
    if not cfg.seeds_through_guided or cfg.ransac_restarts <= 1:
        return [_plausible_solution(corr, width, height, cfg, plausible)]
    out: list[tuple[PoseSolution, Correspondences]] = []
    seen: set[bytes] = set()
    first_error: LocalizationError | None = None
    for k in range(cfg.ransac_restarts):
        one = dataclasses.replace(cfg, ransac_seed=cfg.ransac_seed + k, ransac_restarts=1)
        try:
            sol, sub = _plausible_solution(corr, width, height, one, plausible)
        except LocalizationError as e:
            first_error = first_error or e
            continue
        # The inlier pairs themselves: sequential RANSAC may have solved from a subset.
        key = sub.point3D_ids[sol.inliers].tobytes() + sub.uv[sol.inliers].tobytes()
        if key in seen:
            continue
        seen.add(key)
        out.append((sol, sub))
    if not out:
        assert first_error is not None
        raise first_error
    return out


def _plausible_solution(
    corr: Correspondences,
    width: int,
    height: int,
    cfg: LocalizationConfig,
    plausible: Callable[[PoseSolution], str | None] | None,
) -> tuple[PoseSolution, Correspondences]:
    """Sequential RANSAC: the first plausible camera, each implausible one's inliers set
    aside before the next try; when none is plausible, the first (the gates reject it).
    Returns the solution and the correspondences it was solved from."""
    first: tuple[PoseSolution, Correspondences] | None = None
    remaining = np.ones(len(corr.uv), dtype=bool)
    for attempt in range(max(1, cfg.max_hypotheses)):
        sub = _subset(corr, remaining)
        try:
            sol = solve_camera(sub.uv, sub.xyz, width, height, cfg)
        except LocalizationError:
            if first is None:
                raise
            break
        why = plausible(sol) if plausible is not None else None
        if why is None:
            return sol, sub
        log.info("camera hypothesis %d (%d inliers) is implausible: %s", attempt + 1,
                 int(sol.inliers.sum()), why)  # fmt: skip
        if first is None:
            first = (sol, sub)
        remaining[np.flatnonzero(remaining)[sol.inliers]] = False
    assert first is not None
    return first


def fill_result(
    res: LocalizationResult, sol: PoseSolution, views: list[list[str]], cfg: LocalizationConfig
) -> None:
    """Copy a solution's camera, quality figures and uncertainty into ``res`` (ok=True)."""
    res.ok = True
    res.reason = ""
    res.width, res.height = sol.intrinsics.width, sol.intrinsics.height
    res.intrinsics = sol.intrinsics
    res.R_cam_from_enu = sol.R_cam_from_enu
    res.t_cam_from_enu = sol.t_cam_from_enu
    res.num_correspondences = len(sol.inliers)
    res.num_inliers = int(sol.inliers.sum())
    res.inlier_ratio = res.num_inliers / max(len(sol.inliers), 1)
    res.reprojection_error_px = sol.rms_px
    res.view_inliers = _inliers_per_view(sol.inliers, views)
    res.matched_views = sum(
        1 for n in res.view_inliers.values() if n >= cfg.min_view_correspondences
    )
    res.param_sigmas = {n: sol.sigma(n) for n in PARAM_NAMES}
    res.focal_sigma_px = float(np.hypot(sol.sigma("fx"), sol.sigma("fy")) / np.sqrt(2.0))
    res.position_sigma_m = float(np.sqrt(max(np.trace(position_covariance(sol)), 0.0)))
