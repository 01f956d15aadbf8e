"""How a frame is localized: :class:`LocalizationConfig`, every threshold and switch of
the solve, the guided matching, the fallbacks, the refinements and the uncertainty.

The comments beside the fields give the reason for each default. "synthcutc", "the
held-out world", "hard" and "the demo" are the synthetic benchmark worlds
(:mod:`planetcal.tasks.simulate`), "the speed site" the site of the speed benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass

from planetcal.tasks.sfm.features.base import FeatureName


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
    # LightGlue's cost and memory, which grow with the frame's points. Empty by default:
    # ALIKED's 1,920 px frame with 2,048 keypoints left one synthcutc camera's focal 3.8 %
    # off and its largest distance error at 6.4 % (0.9 % with 4,096).
    frame_max_keypoints_by_feature: tuple[tuple[FeatureName, int], ...] = ()
    # (features, depth, width): the adaptive thresholds of the frame's learned matcher for
    # these features (FeatureConfig.depth_confidence / width_confidence; the model's own
    # for the rest). ALIKED's LightGlue then stops a layer sooner and drops more points
    # than at its own 0.95 / 0.99: on the speed site the localization takes 123 CPU-s
    # instead of 212 with the same inliers and distances, and the synthcutc and held-out
    # figures move no more than one camera moves them either way.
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
    # measured (synthcutc's largest distance error with SIFT / XFeat / ALIKED: 1.3 / 7.5 /
    # 1.8 % at 1,024 px, 1.0 / 3.7 / 1.0 % at 1,920). ALIKED then finds twice the
    # keypoints; the arenas given back after each extraction
    # (planetcal.tasks.sfm.features.models.arena_released_after_runs) and
    # ``frame_matcher_confidence`` keep its time and memory about those at 1,024 px.
    frame_resize_max: int | None = 1920
    frame_resize_features: tuple[FeatureName, ...] = ("aliked", "sift", "xfeat")
    # Fallbacks when the first attempt has no plausible camera with this many inliers:
    # match every view of a site with at most ``fallback_all_views_up_to`` views, then add
    # ``fallback_tilts``. A camera high above a street, looking steeply down, can be lost
    # either way: retrieval may leave out the views that see what it sees, and SIFT may
    # match the road only with the tilts. 100, not the gates' minimum of 40: retrieved
    # views can give a wrong camera of about 60 inliers (fx 28 % off) that passes every
    # gate, where every view gives 300 inliers and the right one.
    retry_below_inliers: int = 100
    # ... or with fewer matched views than this (the gates' minimum): a wrong camera of 61
    # inliers from 2 retrieved views, which the gates reject, gives way to the right one
    # when every view is matched.
    retry_below_views: int = 3
    # ... or keeping fewer of its correspondences than this: right cameras keep 0.46-0.89
    # of them with SIFT, and a wrong one of 134 inliers (0.36, fx 16 % off) passed every
    # gate. ALIKED's right cameras may keep 0.34; there the retry costs time, not
    # accuracy, as the attempt with the most inliers wins.
    retry_below_inlier_ratio: float = 0.4
    retry_above_rms_px: float = 1.6  # the gates' reprojection limit, at 1000 px width
    fallback_all_views_up_to: int = 200
    # Run the fallbacks also when the retrieved views gave no camera at all (fewer
    # correspondences or RANSAC inliers than ``min_correspondences``). Off: the views most
    # like the frame do not see what it sees, and the rest see it less. Over 48 such
    # localizations on the synthcutc, held-out and hard worlds the fallbacks found no
    # right camera (46 rejected, 2 false accepts), and on the speed site the camera that
    # finds nothing spent 61 of XFeat's 81 s of localization in them.
    fallback_without_camera: bool = False
    # With features in ``fallback_prescreen_features`` the all-views fallback first ranks the
    # views retrieval left out by the frame's mutual nearest neighbours (ratio
    # ``fallback_prescreen_ratio``) among the 3D points each view observes, a few
    # milliseconds a view, and matches only the best ``fallback_prescreen_views`` of them
    # with the features' matcher; 0 matches every view. LightGlue takes about 0.75 s a view
    # for ALIKED's 4,096-keypoint frame on two cores: matching the 113 views retrieval
    # leaves out of the speed site took 85 s. On synthcutc the ALIKED cameras that reach
    # the fallback keep their outcome with the prescreen.
    fallback_prescreen_views: int = 24
    fallback_prescreen_ratio: float = 0.95
    # Not XFeat: ranked this way, a budget of 24 views rejected a camera that every view
    # accepts and put another's cx 6.2 % off (2.3 % from every view). Not SIFT: its
    # matcher is the nearest neighbours, so the ranking would cost what matching costs.
    fallback_prescreen_features: tuple[FeatureName, ...] = ("aliked",)
    fallback_tilts: tuple[float, ...] = (1.0, 2.0, 3.0)
    # The tilts make up for SIFT's limited affine invariance (a synthcutc camera had 40
    # inliers without them, 437 with them); the learned matchers are trained across such
    # changes of view. With learned features the tilts rescued no camera and passed every
    # view through the matcher twice more (XFeat's speed site: 346 s with them, 189 s
    # without).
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
    # can settle in a wrong basin that the gates accept: on synthcutc one seed gave a
    # camera fx 9 % off (434 inliers, 2.3 px RMS) where the others gave 0.1 % (522
    # inliers, 1.2 px), its distances 7-15 % off.
    ransac_restarts: int = 3
    # Compare the seeds' cameras after the guided rounds over the retrieved views, not at
    # the solve: the camera with the most inliers at the solve is not always the one that
    # the guided matching grows most (a synthcutc seed that led at the solve ended with 230
    # inliers and fx 6.9 % off, accepted; another ended with 257 and fx 0.8 %). Seeds
    # that keep one inlier set are guided once.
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
    # empty = off. Each round refines from the current camera (no fresh RANSAC). On
    # synthcutc (SIFT) they add 40 % inliers and bring the fx error from 0.63 to 0.45 %
    # and the rotation error from 0.94 to 0.63 deg, for 15 % more localization time.
    guided_radii_px: tuple[float, ...] = (40.0, 15.0)
    # After the guided rounds, one more at the last radius over every view of the site,
    # not only the matched ones: points the retrieved views do not see can fill the parts
    # of the frame they miss (the largest distance error without it / with it: synthcutc
    # 3.34 / 2.95 %, hard 2.69 / 2.46 %, the held-out world 3.15 / 2.03 %; about 1 s a
    # camera). The fallbacks and the jackknife go by what the matched views gave before
    # it: a wrong camera gains points this way too, and with those points counted as
    # evidence a wrong 59-inlier camera (fx 28 % off) passed the fallbacks and the gates.
    guided_all_views: bool = True
    robust_loss: str = "huber"  # scipy least_squares loss
    # Whether the priors pass through the robust loss too (True) or stay quadratic (Huber
    # only). Quadratic priors centre synthcutc's principal points a little better, but
    # on the demo's world they held a camera 10 % off in focal that the gates accepted: a
    # prior that cannot yield holds a wrong basin as firmly as a right one.
    robust_priors: bool = True
    loss_scale_px: float = 1.0
    # Gaussian prior on the principal point around the frame centre, sigma as a fraction of
    # the width, weighed like one pixel residual. The residuals' own evidence is
    # overconfident: a traffic camera sees mostly road, where the principal point and the
    # rotation trade off, and the site's 3D points carry correlated errors (at 25 % the
    # Lund photos' principal points drifted 76-90 px and their rotations 2-8 deg with
    # them). 1 %, not tighter: at 0.5 % the pinned principal point steadied the view
    # jackknife, and a demo camera 4.3 % off in focal claimed a focal sigma of 0.7 % and
    # was accepted (9 % at 1 %, rejected). Well-observed principal points still move
    # (tests).
    principal_point_prior_frac: float | None = 0.01
    # Weak Gaussian priors where the data can be degenerate: tangential distortion near
    # zero and square pixels (fy/fx near 1); None = off. Without them two synthcutc
    # cameras whose inliers bunched in part of the frame were accepted with p2 of -0.02
    # and -0.03, cx 110 px off and fx 18 % off. Tangential terms trade off with the
    # principal point, which the data barely fix; real lenses keep |p| near 1e-3 (the
    # synthetic world draws them uniform in +-0.002). Against sigma 0.003, 0.001 gives
    # synthcutc cx / cy errors of 0.96 / 0.84 % instead of 1.48 / 1.27 % and accepts the
    # hard world's three cameras instead of two.
    tangential_prior_sigma: float | None = 0.001
    aspect_prior_sigma: float | None = 0.01
    # A principal point this far from the centre (fraction of the width / height) or
    # tangential terms this large are the fit bending to a wrong or one-sided inlier set,
    # not a lens: refit with the principal point centred and p1 = p2 = 0. Without the
    # refit a synthcutc camera was accepted with cx 215 px (17 %) off, p1 = -0.011,
    # k2 = 0.90 and a 10 deg tilt error.
    max_principal_offset_frac: float = 0.10
    max_tangential: float = 0.008
    max_iterations: int = 200
    # Last, refine the frame's camera with its inlier points freed, the site's views held
    # (planetcal.tasks.localization.joint_refinement; the paper's last step), 0.1-0.8 s a
    # camera: the site points' errors otherwise pass into the intrinsics (on synthcutc
    # the k1 error falls from 17.6 to 9.8 %, fx from 0.40 to 0.35 %). Each point is held
    # by ~14 views and moves a few mm, yet the weakly observed principal point moves by
    # pixels with it.
    joint_refinement: bool = True
    # Vertical lines (poles, building edges) in the frame join the joint refinement: their
    # images pass through the vanishing point of up, a cue to tilt, roll and principal
    # point that the road's points barely give (planetcal.tasks.localization.
    # vertical_lines). Segments at least this share of the width long; taken for vertical
    # within these angles of the current camera's vanishing point (one refinement per
    # angle, narrowing); each segment's residual weighs this many times a frame pixel (LSD
    # end points are good to about 0.2 px, a point's reprojection to about 1 px). 0 turns
    # them off.
    vertical_line_min_length_frac: float = 0.04
    vertical_line_select_deg: tuple[float, ...] = (1.0, 0.5)
    vertical_line_weight: float = 5.0
    # The reported sigmas are calibrated against the truth of the benchmark worlds
    # (benchmarks/uncertainty_coverage.py: the fraction of accepted cameras whose error
    # lies within 2 sigma, >= 90 % wanted). The focal sigma (already the larger of the
    # covariance's and the view jackknife's) covers 93 % of synthcutc's, the held-out
    # world's and ALIKED's 42 accepted cameras as it is and 98 % at 1.5x: 1.5. The
    # covariance's own sigmas assume the site's 3D points exact; the camera's position
    # within the site needed 15x to cover 93 % (7 % at 1x; median error / sigma 8.4), and
    # the rotation and principal point come from the same covariance: 15x for all three
    # until the records carry their own sigmas to calibrate on.
    focal_sigma_inflation: float = 1.5
    covariance_sigma_inflation: float = 15.0
    # An attempt whose inliers the site's views saw from more than this (median of the
    # smallest angle between the camera's ray to a point and its observers' rays, deg)
    # loses to one whose views agree, whatever its inlier count: descriptors do not match
    # across such a change of viewpoint, so the matches are repeated structure (the
    # gates' GateConfig.max_viewpoint_change_deg).
    max_viewpoint_change_deg: float = 90.0
    # Attempts whose leave-one-view-out focal spread exceeds this share of the focal rank
    # below those whose views agree (the gates' GateConfig.max_focal_sigma_frac).
    max_jackknife_focal_frac: float = 0.05
