"""The view check: has a camera turned or zoomed since its reference frame was taken?

A camera that only rotates about its centre and zooms maps a reference pixel to the
current one by ``x' = K' R K^-1 x``. Here the points are undistorted with the
calibration's intrinsics first (:meth:`CameraIntrinsics.ray_from_pixel`), so in
normalised coordinates the map is ``x' ~ Z R x`` with ``Z = diag(z, z, 1)``: four
parameters, the rotation ``R_cur_from_ref`` and the zoom ratio ``z``. SIFT keypoints of
both frames are matched (ratio test), a homography is fit by RANSAC (moving traffic and
pedestrians fall out as outliers), decomposed into ``(R, z)`` and refined by least squares
on the inliers. Lighting changes do not move keypoints, so they leave ``R`` and ``z`` near
identity; contrast is equalised (CLAHE) before detection so that dusk, glare and rain
still give features.

Outcomes (:data:`Outcome`): ``unchanged``; ``moved`` (with the rotation in degrees and the
zoom ratio); ``offline`` / ``placeholder`` / ``frozen`` from the frame checks
(:func:`planetcal.tasks.imagery.frame_checks.judge_frame`); ``unknown`` with the reason
(too little texture, night, too few consistent matches).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.imagery.frame_checks import FrameError, judge_frame
from planetcal.tasks.watch.config import WatchConfig

Outcome = Literal["unchanged", "moved", "offline", "placeholder", "frozen", "unknown"]
OUTCOMES: tuple[str, ...] = ("unchanged", "moved", "offline", "placeholder", "frozen", "unknown")

F64 = NDArray[np.float64]

# Frame check reasons that say "there is a frame, but it is a card": the rest (no answer,
# black frame, bad bytes) mean the camera is not delivering a view at all.
_FRAME_OUTCOMES: dict[str, Outcome] = {"placeholder": "placeholder", "frozen": "frozen"}


@dataclass(frozen=True)
class ViewFeatures:
    """SIFT features of one frame: ``points`` (N, 2) undistorted normalised coordinates
    (x/z, y/z of the camera ray), ``descriptors`` (N, 128) float32, ``grey_mean`` 0-255 of
    the frame, ``focal_px`` the focal length at the analysis size (pixels per normalised
    unit, for thresholds in pixels). Keypoints whose pixel has no ray are dropped."""

    points: F64
    descriptors: NDArray[np.float32]
    grey_mean: float
    focal_px: float
    pixels: F64  # (N, 2) the keypoints in pixels of ``intr`` (centres at +0.5)
    intr: CameraIntrinsics  # the camera model scaled to the frame's size


@dataclass(frozen=True)
class ViewCheck:
    """One check's result. ``rotation_deg`` is the angle of ``R_cur_from_ref`` (row-major
    (9,)), ``zoom_ratio`` current focal / reference focal; counts are of keypoints in the
    current frame, ratio-test matches and inliers of the fit; ``residual_px`` the inliers'
    RMS residual at the analysis size."""

    outcome: Outcome
    reason: str = ""
    rotation_deg: float | None = None
    zoom_ratio: float | None = None
    R_cur_from_ref: tuple[float, ...] | None = None
    n_features: int = 0
    n_matches: int = 0
    n_inliers: int = 0
    residual_px: float | None = None

    def rotation_matrix(self) -> F64 | None:
        """``R_cur_from_ref`` (3, 3), or None when the check did not fit one."""
        if self.R_cur_from_ref is None:
            return None
        return np.asarray(self.R_cur_from_ref, np.float64).reshape(3, 3)

    def to_row(self) -> dict[str, Any]:
        d = asdict(self)
        d["R_cur_from_ref"] = list(self.R_cur_from_ref) if self.R_cur_from_ref else None
        return d


def grey(img: NDArray[Any]) -> NDArray[np.uint8]:
    """A uint8 (H, W) grey image of a grey or BGR (H, W, 3) frame."""
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    return np.ascontiguousarray(g, dtype=np.uint8)


def median_background(frames: list[NDArray[Any]]) -> NDArray[np.uint8]:
    """The per-pixel median of several frames (H, W[, 3]) of one camera taken seconds
    apart: moving vehicles, seen at a pixel in fewer than half of them, vanish."""
    if not frames:
        raise ValueError("median_background needs at least one frame")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"frames of one camera must share a size, got {sorted(shapes)}")
    if len(frames) == 1:
        return np.asarray(frames[0], np.uint8)
    return np.median(np.stack(frames), axis=0).astype(np.uint8)


def view_features(img: NDArray[Any], intr: CameraIntrinsics, cfg: WatchConfig) -> ViewFeatures:
    """SIFT features of a frame (H, W[, 3]) uint8 taken with ``intr`` (scaled to the
    frame's size when it differs), detected at ``cfg.analysis_px`` on the long side."""
    g = grey(img)
    h, w = g.shape
    if (w, h) != (intr.width, intr.height):
        sx, sy = w / intr.width, h / intr.height
        intr = intr.with_(width=w, height=h, fx=intr.fx * sx, fy=intr.fy * sy,
                          cx=intr.cx * sx, cy=intr.cy * sy)  # fmt: skip
    scale = min(1.0, cfg.analysis_px / max(h, w))
    small = g
    if scale < 1.0:
        small = np.asarray(
            cv2.resize(g, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA),
            np.uint8,
        )
    grey_mean = float(small.mean())
    eq = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(small)
    sift = cv2.SIFT.create(nfeatures=cfg.max_features, contrastThreshold=0.02)
    kps, desc = sift.detectAndCompute(eq, None)
    if desc is None or not kps:
        return ViewFeatures(np.zeros((0, 2)), np.zeros((0, 128), np.float32), grey_mean,
                            intr.fx * scale, np.zeros((0, 2)), intr)  # fmt: skip
    # OpenCV puts pixel centres on integers, our convention at +0.5 (tasks.geo).
    uv_small = np.array([k.pt for k in kps], np.float64) + 0.5
    uv = np.stack([uv_small[:, 0] * (w / small.shape[1]), uv_small[:, 1] * (h / small.shape[0])], 1)
    rays = intr.ray_from_pixel(uv)
    ok = np.isfinite(rays).all(axis=1) & (rays[:, 2] > 1e-6)
    pts = rays[ok, :2] / rays[ok, 2:3]
    return ViewFeatures(pts, np.asarray(desc, np.float32)[ok], grey_mean, intr.fx * scale,
                        uv[ok], intr)  # fmt: skip


def with_intrinsics(feat: ViewFeatures, intr: CameraIntrinsics) -> ViewFeatures:
    """The same keypoints and descriptors read with other intrinsics ``intr`` (of the
    full frame; scaled to the frame's size when it differs): to ask whether a frame is the
    view of another calibration, its pixels must be undistorted with that one's model."""
    w, h = feat.intr.width, feat.intr.height
    if (w, h) != (intr.width, intr.height):
        sx, sy = w / intr.width, h / intr.height
        intr = intr.with_(width=w, height=h, fx=intr.fx * sx, fy=intr.fy * sy,
                          cx=intr.cx * sx, cy=intr.cy * sy)  # fmt: skip
    rays = intr.ray_from_pixel(feat.pixels)
    ok = np.isfinite(rays).all(axis=1) & (rays[:, 2] > 1e-6)
    scale = feat.focal_px / feat.intr.fx
    return ViewFeatures(rays[ok, :2] / rays[ok, 2:3], feat.descriptors[ok], feat.grey_mean,
                        intr.fx * scale, feat.pixels[ok], intr)  # fmt: skip


def match_features(ref: ViewFeatures, cur: ViewFeatures, ratio: float) -> NDArray[np.int64]:
    """Mutual nearest-neighbour matches passing the ratio test: (M, 2) indices into
    ``ref.points`` and ``cur.points``."""
    if len(ref.points) < 2 or len(cur.points) < 2:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(ref.descriptors, cur.descriptors, k=2)
    back = {
        m[0].queryIdx: m[0].trainIdx
        for m in bf.knnMatch(cur.descriptors, ref.descriptors, k=1)
        if m
    }
    pairs = [
        (m[0].queryIdx, m[0].trainIdx)
        for m in fwd
        if len(m) == 2
        and m[0].distance < ratio * m[1].distance
        and back.get(m[0].trainIdx) == m[0].queryIdx
    ]
    return np.array(pairs, np.int64).reshape(-1, 2)


def apply_rotation_zoom(R: F64, zoom: float, xy: F64) -> F64:
    """Normalised points (N, 2) of the reference view -> the current view's, ``x' ~ Z R x``."""
    h = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return zoom * h[:, :2] / h[:, 2:3]


def rotation_zoom_from_homography(H: F64) -> tuple[F64, float]:
    """(R (3, 3), zoom) closest to a homography ``H ~ diag(z, z, 1) R`` of normalised
    coordinates: z from the row norms, R the nearest rotation (SVD) of ``Z^-1 H``."""
    Hn = H / np.cbrt(np.linalg.det(H))
    rows = np.linalg.norm(Hn, axis=1)
    zoom = float((rows[0] + rows[1]) / (2.0 * rows[2]))
    M = np.diag([1.0 / zoom, 1.0 / zoom, 1.0]) @ Hn
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return R, zoom


def fit_rotation_zoom(
    p_ref: F64, p_cur: F64, focal_px: float, cfg: WatchConfig
) -> tuple[F64, float, NDArray[np.bool_], float] | None:
    """Robust ``(R_cur_from_ref, zoom, inlier mask (M,), RMS residual px)`` from matched
    normalised points (M, 2), or None when no homography fits."""
    if len(p_ref) < 8:
        return None
    thr = cfg.ransac_px / focal_px
    H, mask = cv2.findHomography(p_ref, p_cur, cv2.RANSAC, thr, maxIters=3000, confidence=0.999)
    if H is None or mask is None or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-12:
        return None
    R, zoom = rotation_zoom_from_homography(np.asarray(H, np.float64))
    inl = mask.ravel().astype(bool)
    x0 = np.concatenate([Rotation.from_matrix(R).as_rotvec(), [np.log(zoom)]])
    for _ in range(2):  # refine, then take the inliers of the 4-parameter model and again
        a, b = p_ref[inl], p_cur[inl]
        if len(a) < 4:
            return None

        def resid(x: F64, a: F64 = a, b: F64 = b) -> F64:
            pred = apply_rotation_zoom(Rotation.from_rotvec(x[:3]).as_matrix(), np.exp(x[3]), a)
            return ((pred - b) * focal_px).ravel()

        x0 = least_squares(resid, x0, loss="soft_l1", f_scale=cfg.ransac_px).x
        Rr = Rotation.from_rotvec(x0[:3]).as_matrix()
        err = np.linalg.norm(apply_rotation_zoom(Rr, float(np.exp(x0[3])), p_ref) - p_cur, axis=1)
        inl = np.nan_to_num(err * focal_px, nan=np.inf) < cfg.ransac_px
    rms = float(np.sqrt(np.mean((err[inl] * focal_px) ** 2))) if inl.any() else float("inf")
    return Rr, float(np.exp(x0[3])), inl, rms


def zoomed_points(cur: ViewFeatures, zoom: float) -> F64:
    """The current keypoints (N, 2) undistorted as seen by the camera zoomed by ``zoom``
    (its focal scaled, its distortion kept), in the reference's normalised units: a zoom
    changes which distortion each pixel has, so a large zoom must be undone before the
    rotation and zoom fit."""
    zi = cur.intr.with_(fx=cur.intr.fx * zoom, fy=cur.intr.fy * zoom)
    rays = zi.ray_from_pixel(cur.pixels)
    with np.errstate(divide="ignore", invalid="ignore"):
        return zoom * rays[:, :2] / rays[:, 2:3]


def pixel_zoom(ref: ViewFeatures, cur: ViewFeatures, idx: NDArray[np.int64]) -> float | None:
    """A rough zoom ratio from a homography of the raw (distorted) pixels, or None."""
    if len(idx) < 8:
        return None
    H, _ = cv2.findHomography(ref.pixels[idx[:, 0]], cur.pixels[idx[:, 1]], cv2.RANSAC, 8.0)
    if H is None or not np.isfinite(H).all():
        return None
    A = H[:2, :2] / H[2, 2]
    z = float(np.sqrt(abs(np.linalg.det(A))))
    return z if 0.2 < z < 5.0 else None


def compare_views(ref: ViewFeatures, cur: ViewFeatures, cfg: WatchConfig) -> ViewCheck:
    """The outcome of one comparison of features: ``unchanged``, ``moved`` or ``unknown``.

    A frame with texture enough whose matches fit no rotation and zoom at all is
    ``moved`` without figures (the view is not the reference view; too little of it is
    shared, or it changed beyond a rotation); a dark or featureless one is ``unknown``."""
    n = len(cur.points)
    night = cur.grey_mean < cfg.night_grey_mean
    if min(n, len(ref.points)) < cfg.min_features:
        why = f"night (grey mean {cur.grey_mean:.0f})" if night else "too little texture"
        return ViewCheck("unknown", f"{why}: {n} keypoints (reference {len(ref.points)}, "
                         f"need {cfg.min_features})", n_features=n)  # fmt: skip
    idx = match_features(ref, cur, cfg.ratio_test)
    p_ref = ref.points[idx[:, 0]]
    fit = fit_rotation_zoom(p_ref, cur.points[idx[:, 1]], cur.focal_px, cfg)
    zoom0 = fit[1] if fit is not None else pixel_zoom(ref, cur, idx)
    if zoom0 is not None and abs(zoom0 - 1.0) >= cfg.zoom_limit:
        refit = fit_rotation_zoom(p_ref, zoomed_points(cur, zoom0)[idx[:, 1]], cur.focal_px, cfg)
        if refit is not None and (fit is None or refit[2].sum() >= fit[2].sum()):
            fit = refit
    n_in = int(fit[2].sum()) if fit else 0
    if fit is None or n_in < cfg.min_inliers or n_in < cfg.min_inlier_ratio * len(idx):
        fits = f"{n_in} of {len(idx)} matches fit a rotation and zoom (need {cfg.min_inliers})"
        if night:
            outcome: Outcome = "unknown"
            why = f"night (grey mean {cur.grey_mean:.0f}): {fits}"
        else:
            outcome, why = "moved", f"not the reference view: {fits}"
        return ViewCheck(outcome, why, n_features=n, n_matches=len(idx), n_inliers=n_in)
    R, zoom, _, rms = fit
    angle = float(np.degrees(Rotation.from_matrix(R).magnitude()))
    moved = angle >= cfg.rotation_limit_deg or abs(zoom - 1.0) >= cfg.zoom_limit
    reason = f"rotated {angle:.2f} deg, zoom x{zoom:.3f}" if moved else ""
    return ViewCheck("moved" if moved else "unchanged", reason, angle, zoom,
                     tuple(float(v) for v in R.ravel()), n, len(idx), n_in, rms)  # fmt: skip


def frame_check_outcome(err: FrameError) -> ViewCheck:
    """The view check outcome of a frame that failed its fetch or frame checks."""
    outcome = _FRAME_OUTCOMES.get(err.reason, "offline")
    return ViewCheck(outcome, f"{err.reason}: {err.detail}")


def check_view(
    reference: NDArray[Any] | ViewFeatures,
    current: NDArray[Any] | list[NDArray[Any]],
    intr: CameraIntrinsics,
    cfg: WatchConfig | None = None,
    sha256: str = "",
    previous_sha256: str | None = None,
) -> ViewCheck:
    """Compare ``current`` (one frame (H, W[, 3]) uint8, or several seconds apart, whose
    median background is used) with the calibration's reference frame (or its
    :func:`view_features`, to reuse them over many checks). ``intr``: the calibration's
    intrinsics; ``sha256`` / ``previous_sha256``: the current and the previous fetch's
    digests (frozen check)."""
    cfg = cfg or WatchConfig()
    frames = current if isinstance(current, list) else [current]
    img = median_background(frames)
    try:
        judge_frame(img, sha256, cfg.frame, previous_sha256)
    except FrameError as err:
        return frame_check_outcome(err)
    ref = reference if isinstance(reference, ViewFeatures) else view_features(reference, intr, cfg)
    return compare_views(ref, view_features(img, intr, cfg), cfg)
