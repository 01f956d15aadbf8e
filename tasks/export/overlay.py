"""Pictures of what a calibration means on its camera's frame (``planetcal inspect``).

For one calibration record and its still frame this draws:

- the frame with a metre grid on the road plane (1 m and 5 m lines, the 5 m ones
  labelled in metres east/north of the camera's foot point rounded to 5 m), the horizon
  of the road plane, a north arrow standing on the road, and, when a ground-truth camera
  is given (synthetic worlds), the truth's 5 m grid in a second colour, and the
  localization's inliers coloured by their reprojection error, with the colour scale
  (or a line saying the run did not keep them);
- a bird's-eye view, north up, of the road within a range of the camera's foot point,
  resampled from the frame through the calibration, with a scale bar;
- a text summary: intrinsics with their uncertainty, pose, quality figures, gates and
  reasons.

Every pixel <-> road computation goes through :mod:`planetcal.tasks.ground.measure`.
Pixels follow :mod:`planetcal.tasks.geo` (centres at +0.5); OpenCV's drawing and
remapping put centres on integers, hence the ``- 0.5`` where pixels meet OpenCV.

The module runs past 600 lines (about 630) because the overlay, the bird's-eye view and
the inlier scale share its drawing helpers (outlined text, sub-pixel polylines, runs of
visible samples), which would otherwise be imported across modules for one picture.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.ground.measure import RoadView, horizon_line, road_height, road_view
from planetcal.tasks.localization.result import InlierSet
from planetcal.tasks.log import get_logger
from planetcal.tasks.record import CalibrationRecord

log = get_logger(__name__)

FloatArray = NDArray[np.float64]
ImageBGR = NDArray[np.uint8]

# BGR colours.
MINOR_COLOUR = (160, 230, 255)
MAJOR_COLOUR = (0, 170, 255)
TRUTH_COLOUR = (255, 0, 220)
HORIZON_COLOUR = (255, 255, 0)
NORTH_COLOUR = (40, 40, 255)
TEXT_COLOUR = (255, 255, 255)
NO_ERROR_COLOUR = (128, 128, 128)  # an inlier whose error is not known (NaN)
INLIERS_NOT_KEPT = "inliers not kept by this run"
# Low errors blue, high red; the scale's top is a round figure near the 95th percentile,
# no lower than half a pixel, so that a sub-pixel camera is not painted all red.
INLIER_COLOURMAP = cv2.COLORMAP_TURBO
# The part of the colour map used: its two ends are near-black purple and dark red,
# which a dark frame would hide and which hardly differ from each other.
_MAP_LOW, _MAP_HIGH = 30, 235
_MIN_SCALE_PX = 0.5
_SHIFT = 4  # fixed-point bits for OpenCV's sub-pixel drawing
_SAMPLE_M = 0.25  # spacing of the samples along a grid line


@dataclass(frozen=True)
class InspectConfig:
    """What ``planetcal inspect`` draws. Lengths in metres, sizes in pixels."""

    range_m: float = 30.0  # half-width of the grid and of the bird's-eye square
    minor_step_m: float = 1.0
    major_step_m: float = 5.0
    # A 1 m line is drawn only where 1 m of it spans this many pixels: farther away the
    # minor lines merge into a solid wash.
    minor_min_px_per_m: float = 6.0
    birdseye_size_px: int = 800

    def __post_init__(self) -> None:
        if not (self.range_m > 0 and self.minor_step_m > 0 and self.major_step_m > 0):
            raise ValueError("range and grid steps must be positive metres")
        if self.birdseye_size_px < 64:
            raise ValueError("the bird's-eye view needs at least 64 pixels")


@dataclass(frozen=True)
class InspectOutputs:
    """Files written for one camera (``overlay``/``birdseye`` None when not drawable)."""

    camera_id: str
    overlay: Path
    birdseye: Path | None
    summary_txt: Path
    summary_json: Path
    drawable: bool
    note: str = ""


def truth_record(gt_camera: dict[str, Any], gt_site: dict[str, Any]) -> CalibrationRecord:
    """A ground-truth camera of ``ground_truth.json`` (its ``cameras`` entry and its site's
    entry) as a calibration record, so the ground module draws the truth like an estimate."""
    intr = gt_camera["intrinsics"]
    q = gt_camera["cam_from_ecef"]["qvec_wxyz"]
    t = gt_camera["cam_from_ecef"]["t"]
    plane = gt_site["road_plane_enu"]
    origin = gt_site["origin"]
    return CalibrationRecord(
        camera_id=str(gt_camera["camera_id"]), run_id="ground-truth", status="accepted",
        width=int(intr["width"]), height=int(intr["height"]),
        fx=intr["fx"], fy=intr["fy"], cx=intr["cx"], cy=intr["cy"],
        k1=intr.get("k1", 0.0), k2=intr.get("k2", 0.0),
        p1=intr.get("p1", 0.0), p2=intr.get("p2", 0.0),
        qw=q[0], qx=q[1], qy=q[2], qz=q[3], tx=t[0], ty=t[1], tz=t[2],
        plane_nx=plane["normal"][0], plane_ny=plane["normal"][1],
        plane_nz=plane["normal"][2], plane_d=plane["d"],
        enu_origin_lat=origin["lat"], enu_origin_lon=origin["lon"], enu_origin_alt=origin["alt"],
        lat=gt_camera.get("lat"), lon=gt_camera.get("lon"), alt=gt_camera.get("alt"),
        heading_deg=gt_camera.get("heading_deg"), tilt_deg=gt_camera.get("tilt_deg"),
        roll_deg=gt_camera.get("roll_deg"), camera_height_m=gt_camera.get("height_above_road_m"),
    )  # fmt: skip


def truth_from_ground_truth(gt: dict[str, Any], camera_id: str) -> CalibrationRecord | None:
    """The truth record of ``camera_id`` in a loaded ``ground_truth.json``, or None."""
    sites = {s["site_id"]: s for s in gt.get("sites", [])}
    for cam in gt.get("cameras", []):
        if cam.get("camera_id") == camera_id and cam.get("site_id") in sites:
            return truth_record(cam, sites[cam["site_id"]])
    return None


# --- geometry ---------------------------------------------------------------------------


def foot_point(view: RoadView) -> FloatArray:
    """The road point (3,) under the camera centre, ENU metres."""
    c = view.centre_in_enu
    return np.asarray(c - (view.normal @ c + view.d) * view.normal)


def _on_road(view: RoadView, en: FloatArray) -> FloatArray:
    """East/north points (N, 2) lifted onto the road plane: (N, 3) ENU metres."""
    return np.column_stack([en, road_height(view, en)])


def grid_polylines(
    view: RoadView, centre_en: FloatArray, range_m: float, step_m: float
) -> list[tuple[str, FloatArray, FloatArray]]:
    """Grid lines every ``step_m`` metres (multiples of it from ``centre_en`` (2,)) within
    ``range_m`` of it, east-west and north-south, each sampled every 0.25 m.

    Returns (label, ENU points (M, 3), distorted pixels (M, 2) with NaN rows where the
    point is behind the camera or a fold-over ghost); labels like ``E+10`` give the line's
    offset in metres from ``centre_en``.
    """
    ks = np.arange(-math.floor(range_m / step_m), math.floor(range_m / step_m) + 1)
    s = np.arange(-range_m, range_m + 1e-9, _SAMPLE_M)
    lines: list[tuple[str, FloatArray, FloatArray]] = []
    for k in ks:
        off = float(k * step_m)
        for axis, name in ((0, "E"), (1, "N")):
            en = np.empty((len(s), 2))
            en[:, axis] = centre_en[axis] + off
            en[:, 1 - axis] = centre_en[1 - axis] + s
            pts = _on_road(view, en)
            lines.append((f"{name}{off:+.0f}", pts, view.pixels_of(pts)))
    return lines


def _visible(view: RoadView, uv: FloatArray) -> NDArray[np.bool_]:
    w, h = view.intrinsics.width, view.intrinsics.height
    ok = np.isfinite(uv).all(axis=1)
    with np.errstate(invalid="ignore"):
        ok &= (uv[:, 0] >= -2) & (uv[:, 0] <= w + 2) & (uv[:, 1] >= -2) & (uv[:, 1] <= h + 2)
    return np.asarray(ok)


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in ``mask``."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _draw_polyline(img: ImageBGR, uv: FloatArray, colour: tuple[int, int, int], width: int) -> None:
    pts = np.round((uv - 0.5) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], False, colour, width, cv2.LINE_AA, _SHIFT)


def _put_text(
    img: ImageBGR, text: str, org: tuple[int, int], colour: tuple[int, int, int], scale: float
) -> None:
    """Text with a dark outline, readable on any background."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    thick = max(1, round(scale * 2))
    cv2.putText(img, text, org, font, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, font, scale, colour, thick, cv2.LINE_AA)


def draw_grid(
    img: ImageBGR,
    view: RoadView,
    centre_en: FloatArray,
    cfg: InspectConfig,
    colour: tuple[int, int, int],
    minor_colour: tuple[int, int, int] | None,
    labels: bool,
) -> int:
    """Draw the road grid of ``view`` on ``img`` (the frame, BGR); returns how many line
    segments were drawn. ``minor_colour`` None draws only the 5 m lines."""
    n = 0
    scale = max(0.4, img.shape[1] / 1800)
    if minor_colour is not None:
        for label, _pts, uv in grid_polylines(view, centre_en, cfg.range_m, cfg.minor_step_m):
            if _is_major(label, cfg):
                continue
            step_px = np.linalg.norm(np.diff(uv, axis=0), axis=1) / _SAMPLE_M
            dense = np.concatenate([step_px >= cfg.minor_min_px_per_m, [False]])
            for a, b in _runs(_visible(view, uv) & dense):
                if b - a >= 2:
                    _draw_polyline(img, uv[a:b], minor_colour, 1)
                    n += 1
    for label, _pts, uv in grid_polylines(view, centre_en, cfg.range_m, cfg.major_step_m):
        vis = _visible(view, uv)
        for a, b in _runs(vis):
            if b - a >= 2:
                _draw_polyline(img, uv[a:b], colour, 2)
                n += 1
        if labels and vis.any():
            # At the visible sample nearest the bottom of the frame: nearest the camera,
            # where the grid is widest apart.
            i = int(np.flatnonzero(vis)[np.argmax(uv[vis, 1])])
            u = int(np.clip(uv[i, 0] + 3, 2, img.shape[1] - 60 * scale))
            v = int(np.clip(uv[i, 1] - 4, 14 * scale, img.shape[0] - 4))
            _put_text(img, label, (u, v), colour, scale)
    return n


def _is_major(label: str, cfg: InspectConfig) -> bool:
    off = float(label[1:])
    return abs(off / cfg.major_step_m - round(off / cfg.major_step_m)) < 1e-6


def draw_horizon(img: ImageBGR, rec: CalibrationRecord, view: RoadView) -> bool:
    """Draw the road plane's horizon (distorted into the frame); whether any of it shows."""
    a, b, c = horizon_line(rec)
    if abs(a) < 1e-12 and abs(b) < 1e-12:
        return False  # looking straight down: no horizon
    intr = view.intrinsics
    w, h = intr.width, intr.height
    # Points of the line in undistorted pixels, across and beyond the frame.
    if abs(b) >= abs(a):
        u = np.linspace(-w, 2 * w, 600)
        und = np.column_stack([u, -(a * u + c) / b])
    else:
        v = np.linspace(-h, 2 * h, 600)
        und = np.column_stack([-(b * v + c) / a, v])
    xy = np.column_stack([(und[:, 0] - intr.cx) / intr.fx, (und[:, 1] - intr.cy) / intr.fy])
    # As camera-frame points on z = 1: project() refuses those beyond the distortion's
    # monotonic range, where the polynomial folds back.
    uv, valid = intr.project(np.column_stack([xy, np.ones(len(xy))]))
    uv[~valid] = np.nan
    vis = _visible(view, uv)
    for s, e in _runs(vis):
        if e - s >= 2:
            _draw_polyline(img, uv[s:e], HORIZON_COLOUR, 2)
    if vis.any():
        i = int(np.flatnonzero(vis)[0])
        scale = max(0.4, w / 1800)
        _put_text(img, "horizon", (int(max(uv[i, 0], 4)), int(max(uv[i, 1] - 6, 14))),
                  HORIZON_COLOUR, scale)  # fmt: skip
    return bool(vis.any())


def draw_north_arrow(img: ImageBGR, view: RoadView) -> bool:
    """An arrow on the road pointing north (the image of a 1 m step north, drawn about a
    twelfth of the frame width long), standing on the road at the first of a few pixels
    near the bottom centre from which it stays inside the frame; whether one was drawn."""
    w, h = view.intrinsics.width, view.intrinsics.height
    length = w / 12
    for fu, fv in ((0.5, 0.8), (0.5, 0.6), (0.3, 0.75), (0.7, 0.75), (0.5, 0.45)):
        base = view.ground_points(np.array([[fu * w, fv * h]]))
        if not np.isfinite(base).all():
            continue
        uv = view.pixels_of(_on_road(view, np.array([base[0, :2], base[0, :2] + [0.0, 1.0]])))
        d = uv[1] - uv[0]
        if not np.isfinite(d).all() or np.linalg.norm(d) < 1e-6:
            continue
        tip = uv[0] + d / np.linalg.norm(d) * length
        m = 0.04 * w
        if m <= tip[0] <= w - m and m <= tip[1] <= h - m:
            break
    else:
        return False
    p0 = tuple(int(x) for x in np.round(uv[0] - 0.5))
    p1 = tuple(int(x) for x in np.round(tip - 0.5))
    cv2.arrowedLine(img, p0, p1, (0, 0, 0), 6, cv2.LINE_AA, 0, 0.25)
    cv2.arrowedLine(img, p0, p1, NORTH_COLOUR, 3, cv2.LINE_AA, 0, 0.25)
    scale = max(0.5, img.shape[1] / 1400)
    _put_text(img, "N", (p1[0] + 6, p1[1] + 6), NORTH_COLOUR, scale)
    return True


def error_scale_px(error_px: FloatArray) -> float:
    """The top of the colour scale (px) for reprojection errors ``error_px`` (N,): the 95th
    percentile of the finite ones rounded up to a half pixel, at least half a pixel."""
    err = error_px[np.isfinite(error_px)]
    if len(err) == 0:
        return _MIN_SCALE_PX
    return max(_MIN_SCALE_PX, math.ceil(float(np.percentile(err, 95)) * 2.0) / 2.0)


def error_colours(error_px: FloatArray, scale_px: float) -> NDArray[np.uint8]:
    """BGR colours (N, 3) of errors ``error_px`` (N,) px on the scale 0 .. ``scale_px``
    (clipped at its top; NaN grey)."""
    finite = np.isfinite(error_px)
    level = np.zeros(len(error_px), np.uint8)
    frac = np.clip(error_px[finite] / scale_px, 0.0, 1.0)
    level[finite] = np.round(_MAP_LOW + frac * (_MAP_HIGH - _MAP_LOW)).astype(np.uint8)
    out = np.asarray(cv2.applyColorMap(level.reshape(-1, 1), INLIER_COLOURMAP), np.uint8)
    out = out.reshape(-1, 3)
    out[~finite] = NO_ERROR_COLOUR
    return out


def draw_inliers(img: ImageBGR, inliers: InlierSet) -> float:
    """Draw each inlier at its pixel as a dot coloured by its reprojection error, the
    largest errors on top, and the colour scale in the bottom-right corner; returns the
    scale's top (px)."""
    h, w = img.shape[:2]
    scale_px = error_scale_px(inliers.error_px)
    colours = error_colours(inliers.error_px, scale_px)
    radius = max(2, round(w / 400))
    order = np.argsort(np.nan_to_num(inliers.error_px, nan=-1.0), kind="stable")
    for i in order:
        u, v = inliers.uv[i]
        if not (np.isfinite(u) and np.isfinite(v) and 0 <= u < w and 0 <= v < h):
            continue
        c = (int(round(u - 0.5)), int(round(v - 0.5)))
        cv2.circle(img, c, radius + 1, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(img, c, radius, tuple(int(x) for x in colours[i]), -1, cv2.LINE_AA)
    _draw_error_legend(img, scale_px, len(inliers.error_px))
    return scale_px


def _draw_error_legend(img: ImageBGR, scale_px: float, n: int) -> None:
    """A horizontal colour bar 0 .. ``scale_px`` px, labelled, in the bottom-right corner."""
    h, w = img.shape[:2]
    s = max(0.4, w / 1800)
    bar_w, bar_h = int(0.25 * w), max(8, int(14 * s / 0.6))
    x1, y1 = w - int(12 * s / 0.6), h - int(26 * s / 0.6)
    x0, y0 = x1 - bar_w, y1 - bar_h
    pad = int(8 * s / 0.6)
    cv2.rectangle(img, (x0 - pad, y0 - int(34 * s / 0.6)), (x1 + pad, h - 2), (0, 0, 0), -1)
    ramp = np.linspace(0.0, scale_px, bar_w)
    bar = np.broadcast_to(error_colours(ramp, scale_px)[None, :, :], (bar_h, bar_w, 3))
    img[y0:y1, x0:x1] = bar
    _put_text(img, f"{n} inliers: reprojection error", (x0, y0 - int(10 * s / 0.6)),
              TEXT_COLOUR, s)  # fmt: skip
    _put_text(img, "0", (x0, h - int(6 * s / 0.6)), TEXT_COLOUR, s)
    top = f">={scale_px:g} px"
    (tw, _), _ = cv2.getTextSize(top, cv2.FONT_HERSHEY_SIMPLEX, s, max(1, round(s * 2)))
    _put_text(img, top, (x1 - tw, h - int(6 * s / 0.6)), TEXT_COLOUR, s)


def _banner(img: ImageBGR, lines: list[str], colour: tuple[int, int, int]) -> None:
    scale = max(0.45, img.shape[1] / 1700)
    step = int(26 * scale / 0.6)
    h = step * len(lines) + 10
    cv2.rectangle(img, (0, 0), (img.shape[1], h), (0, 0, 0), -1)
    for i, line in enumerate(lines):
        _put_text(img, line, (8, step * (i + 1)), colour, scale)


def draw_overlay(
    frame: ImageBGR,
    rec: CalibrationRecord,
    cfg: InspectConfig = InspectConfig(),
    truth: CalibrationRecord | None = None,
    inliers: InlierSet | None = None,
    inliers_note: str = "",
) -> ImageBGR:
    """The frame (H, W, 3) BGR with the record's road grid, horizon and north arrow (and
    the truth's 5 m grid, the localization's inliers coloured by reprojection error, when
    given; else ``inliers_note``, e.g. :data:`INLIERS_NOT_KEPT`, in the banner); a frame
    with a banner naming why when the record cannot be drawn (no intrinsics, pose or road
    plane)."""
    img = frame.copy()
    try:
        view = road_view(rec)
    except ValueError as e:
        _banner(img, [f"{rec.camera_id}: {rec.status}", _short(rec.reason or str(e))], (0, 80, 255))
        return img
    fh, fw = frame.shape[:2]
    if (fw, fh) != (view.intrinsics.width, view.intrinsics.height):
        raise ValueError(
            f"frame is {fw}x{fh} but the calibration of {rec.camera_id!r} is for "
            f"{view.intrinsics.width}x{view.intrinsics.height}: give the frame it was made from"
        )
    centre = np.round(foot_point(view)[:2] / cfg.major_step_m) * cfg.major_step_m
    if truth is not None:
        tview = road_view(truth)
        draw_grid(img, tview, centre, cfg, TRUTH_COLOUR, None, labels=False)
    draw_grid(img, view, centre, cfg, MAJOR_COLOUR, MINOR_COLOUR, labels=True)
    if inliers is not None:
        draw_inliers(img, inliers)
    seen = draw_horizon(img, rec, view)
    draw_north_arrow(img, view)
    legend = [f"{rec.camera_id}: {rec.status}  grid 1 m / 5 m (orange)"]
    if truth is not None:
        legend[0] += ", ground truth 5 m (magenta)"
    if not seen:
        legend[0] += "; horizon outside the frame"
    if inliers is None and inliers_note:
        legend.append(inliers_note)
    if rec.reason:
        legend.append(_short(rec.reason))
    _banner(img, legend, TEXT_COLOUR if rec.status == "accepted" else (0, 80, 255))
    return img


def _short(text: str, n: int = 110) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[: n - 3] + "..."


def draw_birdseye(
    frame: ImageBGR, rec: CalibrationRecord, cfg: InspectConfig = InspectConfig()
) -> ImageBGR:
    """North-up view (S, S, 3) BGR of the road within ``cfg.range_m`` of the camera's foot
    point (the square of :func:`birdseye_window`), S = ``cfg.birdseye_size_px``: each
    output pixel is a road point looked up in the frame through the calibration (black
    where the camera does not see it or beyond the range). Carries a 5 m
    grid, the camera's foot point and heading, a north arrow and a scale bar.

    Raises ValueError (naming the camera) when the record cannot measure on the road."""
    view = road_view(rec)
    size = cfg.birdseye_size_px
    r = cfg.range_m
    foot = foot_point(view)[:2]
    centre, half = birdseye_window(view, r)
    ppm = size / (2.0 * half)  # pixels per metre
    cols = (np.arange(size) + 0.5) / ppm - half
    e, n = np.meshgrid(centre[0] + cols, centre[1] - cols)  # row 0 is the north edge
    en = np.column_stack([e.ravel(), n.ravel()])
    uv = view.pixels_of(_on_road(view, en))
    vis = _visible(view, uv) & (np.linalg.norm(en - foot, axis=1) <= r)
    uv[~vis] = -1e6  # outside the frame: remap's constant border
    maps = (uv - 0.5).astype(np.float32).reshape(size, size, 2)
    out: ImageBGR = np.asarray(
        cv2.remap(frame, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0)),
        dtype=np.uint8,
    )  # fmt: skip

    def px(p_en: FloatArray) -> tuple[int, int]:
        x, y = birdseye_pixel(p_en, centre, half, size)
        return int(round(x)), int(round(y))

    step = cfg.major_step_m
    for k in np.arange(
        math.ceil((centre[0] - half) / step), math.floor((centre[0] + half) / step) + 1
    ):
        x = px(np.array([k * step, centre[1]]))[0]
        cv2.line(out, (x, 0), (x, size), (90, 90, 90), 1, cv2.LINE_AA)
    for k in np.arange(
        math.ceil((centre[1] - half) / step), math.floor((centre[1] + half) / step) + 1
    ):
        y = px(np.array([centre[0], k * step]))[1]
        cv2.line(out, (0, y), (size, y), (90, 90, 90), 1, cv2.LINE_AA)
    # The camera: its foot point and where it looks (compass heading, clockwise from north).
    c = px(foot)
    cv2.circle(out, c, 7, (0, 0, 0), -1, cv2.LINE_AA)
    cv2.circle(out, c, 5, (0, 220, 255), -1, cv2.LINE_AA)
    if rec.heading_deg is not None:
        hd = math.radians(float(rec.heading_deg))
        tip = (int(c[0] + 0.12 * size * math.sin(hd)), int(c[1] - 0.12 * size * math.cos(hd)))
        cv2.arrowedLine(out, c, tip, (0, 220, 255), 2, cv2.LINE_AA, 0, 0.2)
    scale = size / 1000
    # North arrow, top right.
    nx, ny = size - int(40 * scale) - 10, int(90 * scale) + 10
    cv2.arrowedLine(out, (nx, ny), (nx, ny - int(70 * scale)), NORTH_COLOUR, 3, cv2.LINE_AA, 0, 0.3)
    _put_text(out, "N", (nx - int(9 * scale), ny + int(28 * scale)), NORTH_COLOUR, 0.8 * scale)
    # Scale bar, bottom left: a round length near a fifth of the width.
    bar_m = _nice_length(0.2 * 2 * half)
    x0, y0 = int(20 * scale) + 10, size - int(30 * scale) - 10
    x1 = x0 + int(round(bar_m * ppm))
    cv2.rectangle(out, (x0 - 4, y0 - int(34 * scale) - 4), (x1 + 4, y0 + 10), (0, 0, 0), -1)
    cv2.line(out, (x0, y0), (x1, y0), TEXT_COLOUR, 3)
    for x in (x0, x1):
        cv2.line(out, (x, y0 - 8), (x, y0 + 6), TEXT_COLOUR, 2)
    _put_text(out, f"{bar_m:g} m", (x0, y0 - int(12 * scale)), TEXT_COLOUR, 0.7 * scale)
    _put_text(out, f"{rec.camera_id}: road within {r:g} m, grid {step:g} m",
              (int(10 * scale), int(30 * scale)), TEXT_COLOUR, 0.7 * scale)  # fmt: skip
    return out


def birdseye_window(view: RoadView, range_m: float) -> tuple[FloatArray, float]:
    """(centre east/north (2,), half-width) in metres of the north-up square the bird's-eye
    view shows: the smallest square around the camera's foot point and the road the frame
    sees within ``range_m`` of it (from a 48 x 27 sample of the frame's pixels)."""
    w, h = view.intrinsics.width, view.intrinsics.height
    u, v = np.meshgrid(np.linspace(0.5, w - 0.5, 48), np.linspace(0.5, h - 0.5, 27))
    pts = view.ground_points(np.column_stack([u.ravel(), v.ravel()]))[:, :2]
    foot = foot_point(view)[:2]
    pts = pts[np.isfinite(pts).all(axis=1)]
    pts = pts[np.linalg.norm(pts - foot, axis=1) <= range_m]
    if len(pts) == 0:
        return foot, float(range_m)
    pts = np.vstack([pts, foot])
    # Points of the range's edge the frame sees between the samples: pad by a few metres.
    lo = np.maximum(pts.min(axis=0) - 3.0, foot - range_m)
    hi = np.minimum(pts.max(axis=0) + 3.0, foot + range_m)
    return (lo + hi) / 2.0, float(max(hi - lo) / 2.0)


def birdseye_pixel(
    p_en: FloatArray, centre: FloatArray, half: float, size: int
) -> tuple[float, float]:
    """Column and row (OpenCV, centres on integers) of east/north ``p_en`` (2,) in a
    bird's-eye view of ``size`` pixels around ``centre`` (2,) with half-width ``half`` m."""
    ppm = size / (2.0 * half)
    return (p_en[0] - centre[0] + half) * ppm - 0.5, (centre[1] + half - p_en[1]) * ppm - 0.5


def _nice_length(x: float) -> float:
    """The largest 1, 2 or 5 times a power of ten not above ``x`` (x > 0)."""
    p = 10.0 ** math.floor(math.log10(x))
    return max(m * p for m in (1.0, 2.0, 5.0) if m * p <= x)


# --- summary ----------------------------------------------------------------------------


def summary_lines(rec: CalibrationRecord) -> list[str]:
    """The record in a few lines for people: status and reasons, intrinsics with their
    uncertainty, pose, quality figures."""

    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(float(v), fmt)

    out = [f"camera {rec.camera_id}  run {rec.run_id}  status {rec.status}"]
    reasons = [r.strip() for r in (rec.reason or "").split(";") if r.strip()]
    out += [f"  reason: {r}" for r in reasons] or ["  gates: all passed"]
    if rec.fx is not None:
        sig = f" ± {rec.focal_sigma_px:.1f}" if rec.focal_sigma_px is not None else ""
        out += [
            f"image {rec.width}x{rec.height} px",
            f"focal fx {f(rec.fx, '.1f')} fy {f(rec.fy, '.1f')}{sig} px  "
            f"principal point cx {f(rec.cx, '.1f')} cy {f(rec.cy, '.1f')} px",
            f"distortion k1 {f(rec.k1, '.4f')} k2 {f(rec.k2, '.4f')} "
            f"p1 {f(rec.p1, '.5f')} p2 {f(rec.p2, '.5f')}",
        ]
    if rec.lat is not None:
        pos_sig = f" ± {rec.position_sigma_m:.2f} m" if rec.position_sigma_m is not None else ""
        out += [
            f"position lat {f(rec.lat, '.7f')} lon {f(rec.lon, '.7f')} alt {f(rec.alt, '.2f')} m"
            f"{pos_sig}",
            f"heading {f(rec.heading_deg, '.1f')}°  tilt {f(rec.tilt_deg, '.1f')}°  "
            f"roll {f(rec.roll_deg, '.1f')}°  height above road {f(rec.camera_height_m, '.2f')} m",
        ]
    if rec.num_inliers is not None:
        out.append(
            f"inliers {rec.num_inliers} (ratio {f(rec.inlier_ratio, '.2f')})  reprojection "
            f"{f(rec.reprojection_error_px, '.2f')} px  matched views {rec.matched_views}  "
            f"GPS residual {f(rec.gps_residual_m, '.2f')} m"
        )
    return out


def inspect_camera(
    rec: CalibrationRecord,
    frame_path: Path | None,
    out_dir: Path,
    cfg: InspectConfig = InspectConfig(),
    truth: CalibrationRecord | None = None,
    inliers: InlierSet | None = None,
    inliers_note: str = "",
) -> InspectOutputs:
    """Write ``<camera>_overlay.png``, ``<camera>_birdseye.png`` (when the record measures
    on the road), ``<camera>_summary.txt`` and ``<camera>_summary.json`` into ``out_dir``.

    ``frame_path`` None (no frame known) gives a grey canvas of the record's size.
    Raises ValueError when the frame cannot be read or its size is not the record's."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cid = rec.camera_id
    log.info("inspect %s: frame %s, range %g m", cid, frame_path, cfg.range_m)
    frame: ImageBGR
    if frame_path is not None:
        read = cv2.imread(str(frame_path), cv2.IMREAD_COLOR)
        if read is None:
            raise ValueError(f"cannot read the frame {frame_path} of camera {cid!r}")
        frame = np.asarray(read, dtype=np.uint8)
    else:
        w, h = int(rec.width or 640), int(rec.height or 360)
        frame = np.full((h, w, 3), 60, np.uint8)
    overlay = draw_overlay(frame, rec, cfg, truth, inliers, inliers_note)
    paths = {"overlay": out_dir / f"{cid}_overlay.png"}
    _write_png(paths["overlay"], overlay)
    birdseye: Path | None = None
    note = ""
    try:
        birdseye = out_dir / f"{cid}_birdseye.png"
        _write_png(birdseye, draw_birdseye(frame, rec, cfg))
    except ValueError as e:
        birdseye, note = None, str(e)
    lines = summary_lines(rec)
    if inliers is not None:
        err = inliers.error_px[np.isfinite(inliers.error_px)]
        med = f"{float(np.median(err)):.2f}" if len(err) else "-"
        lines.append(f"inliers drawn: {len(inliers.error_px)}, median reprojection error "
                     f"{med} px")  # fmt: skip
    elif inliers_note:
        lines.append(inliers_note)
    if frame_path is None:
        lines.append("frame: not found (drawn on a grey canvas)")
    txt = out_dir / f"{cid}_summary.txt"
    txt.write_text("\n".join(lines) + "\n", encoding="utf-8")
    js = out_dir / f"{cid}_summary.json"
    js.write_text(
        json.dumps({"record": rec.to_row(), "frame": str(frame_path) if frame_path else None,
                    "range_m": cfg.range_m, "truth_drawn": truth is not None},
                   indent=2, default=str),
        encoding="utf-8",
    )  # fmt: skip
    return InspectOutputs(cid, paths["overlay"], birdseye, txt, js, birdseye is not None, note)


def _write_png(path: Path, img: ImageBGR) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
