"""Calibrations as GeoJSON (RFC 7946) for a GIS: a point per camera with its calibration
as properties, and each camera's view footprint on the road plane clipped at a range.

Coordinates are WGS84 ``[longitude, latitude, altitude]`` (degrees, metres above the
ellipsoid; RFC 7946 section 3.1.1); polygon rings are closed and follow the right-hand
rule, exterior rings counter-clockwise (section 3.1.6).

The footprint is the part of the road plane the frame sees, within ``range_m`` metres
(horizontally) of the point on the road under the camera: the frame's border is
undistorted, clipped to the road side of the horizon, mapped to the road through the
image-to-ground homography and intersected with the range's disk.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks.ground.measure import RoadView, road_height, road_view
from planetcal.tasks.log import get_logger
from planetcal.tasks.record import CalibrationRecord

log = get_logger(__name__)

DEFAULT_RANGE_M = 60.0
BORDER_SAMPLES = 64  # per side of the frame: the undistorted border is curved
DISK_SEGMENTS = 32  # per quarter circle of the range's disk

PROPERTY_FIELDS: tuple[str, ...] = (
    "camera_id", "run_id", "status", "reason", "site_id", "width", "height", "fx", "fy",
    "cx", "cy", "k1", "k2", "p1", "p2", "heading_deg", "tilt_deg", "roll_deg", "alt",
    "camera_height_m", "num_inliers", "inlier_ratio", "reprojection_error_px",
    "matched_views", "gps_residual_m", "focal_sigma_px", "position_sigma_m", "created_at",
    "software_version", "config_hash",
)  # fmt: skip


def _frame_border(width: int, height: int, n: int = BORDER_SAMPLES) -> np.ndarray:
    """(4n, 2) distorted pixels around the frame, clockwise in the image (y down)."""
    s = np.linspace(0.0, 1.0, n, endpoint=False)
    w, h = float(width), float(height)
    return np.concatenate([
        np.stack([s * w, np.zeros(n)], 1), np.stack([np.full(n, w), s * h], 1),
        np.stack([w - s * w, np.full(n, h)], 1), np.stack([np.zeros(n), h - s * h], 1),
    ])  # fmt: skip


def footprint_en(view: RoadView, range_m: float = DEFAULT_RANGE_M) -> Any:
    """The view's footprint as a shapely geometry in east/north metres of the site (a
    Polygon, MultiPolygon or an empty geometry when the frame sees no road in range)."""
    from shapely.geometry import Point, Polygon

    if range_m <= 0:
        raise ValueError(f"footprint range must be positive metres, got {range_m}")
    intr = view.intrinsics
    und = intr.undistort_pixels(_frame_border(intr.width, intr.height))
    und = und[np.isfinite(und).all(axis=1)]
    if len(und) < 3:
        return Polygon()
    pix = Polygon(und).buffer(0)  # buffer(0) mends a border the distortion made touch itself
    a, b, c = view.horizon()
    height = view.height_above_road_m
    if height <= 0:
        return Polygon()
    # The pixels on the road side of the line a u + b v + c = eps: with the line scaled to
    # -n_cam . K^-1 [u, v, 1], a pixel's road point is height * |ray| / (that value) away,
    # so eps = height / (2 range) keeps every pixel within twice the range and drops only
    # pixels farther than it.
    K_inv = np.linalg.inv(intr.K)
    raw = -(view.R_cam_from_enu @ view.normal) @ K_inv  # the unscaled horizon line
    scale = float(np.hypot(raw[0], raw[1]))
    eps = height / (2.0 * range_m) / scale if scale > 1e-12 else -np.inf
    big = 10.0 * (intr.width + intr.height)
    lo, hi = -big, intr.width + big
    if scale > 1e-12:
        # A box around the frame, cut by the line a u + b v + c = eps on the road side.
        corners = np.array([[lo, lo], [hi, lo], [hi, hi + intr.height], [lo, hi + intr.height]])
        pix = pix.intersection(_half_plane(np.array([a, b, c - eps]), corners))
    H = view.homography()
    foot = view.centre_in_enu - height * view.normal
    disk = Point(foot[0], foot[1]).buffer(range_m, quad_segs=DISK_SEGMENTS)
    parts = []
    for poly in getattr(pix, "geoms", [pix]):
        if poly.is_empty or poly.geom_type != "Polygon":
            continue
        ring = np.asarray(poly.exterior.coords)[:-1]
        en = (H @ np.c_[ring, np.ones(len(ring))].T).T
        en = en[:, :2] / en[:, 2:]
        ground = Polygon(en).buffer(0)
        if not ground.is_empty:
            parts.append(ground.intersection(disk))
    if not parts:
        return Polygon()
    from shapely.ops import unary_union

    return unary_union(parts)


def _half_plane(line: np.ndarray, corners: np.ndarray) -> Any:
    """The part of the box ``corners`` (4, 2) with line . [u, v, 1] >= 0, as a Polygon."""
    from shapely.geometry import Polygon

    pts: list[np.ndarray] = []
    vals = corners @ line[:2] + line[2]
    for i in range(4):
        j = (i + 1) % 4
        if vals[i] >= 0:
            pts.append(corners[i])
        if (vals[i] >= 0) != (vals[j] >= 0):
            s = vals[i] / (vals[i] - vals[j])
            pts.append(corners[i] + s * (corners[j] - corners[i]))
    return Polygon(pts) if len(pts) >= 3 else Polygon()


def _wgs84_ring(view: RoadView, ring_en: np.ndarray) -> list[list[float]]:
    en = np.asarray(ring_en, dtype=np.float64)[:, :2]
    enu = np.c_[en, road_height(view, en)]
    lla = view.frame.wgs84_from_enu(enu)
    return [[round(float(lon), 9), round(float(lat), 9), round(float(alt), 3)]
            for lat, lon, alt in lla]  # fmt: skip


def _polygon_coords(view: RoadView, poly: Any) -> list[list[list[float]]]:
    from shapely.geometry.polygon import orient

    # Right-hand rule in east/north metres; the local map to lon/lat keeps orientation
    # (both axes grow east and north).
    poly = orient(poly, sign=1.0)
    rings = [_wgs84_ring(view, np.asarray(poly.exterior.coords))]
    rings += [_wgs84_ring(view, np.asarray(r.coords)) for r in poly.interiors]
    return rings


def footprint_geometry(
    rec: CalibrationRecord, range_m: float = DEFAULT_RANGE_M
) -> dict[str, Any] | None:
    """The footprint as a GeoJSON Polygon or MultiPolygon geometry (None when empty)."""
    view = road_view(rec)
    fp = footprint_en(view, range_m)
    polys = [g for g in getattr(fp, "geoms", [fp]) if g.geom_type == "Polygon" and not g.is_empty]
    if not polys:
        return None
    if len(polys) == 1:
        return {"type": "Polygon", "coordinates": _polygon_coords(view, polys[0])}
    return {"type": "MultiPolygon", "coordinates": [_polygon_coords(view, p) for p in polys]}


def _properties(rec: CalibrationRecord) -> dict[str, Any]:
    props = {k: getattr(rec, k, None) for k in PROPERTY_FIELDS}
    rel = getattr(rec, "site_scale_rel_sigma", None)
    if rel is not None:
        props["site_scale_rel_sigma"] = rel
    return {k: _json_value(v) for k, v in props.items()}


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if hasattr(v, "isoformat"):  # the catalog gives timestamps as datetimes
        return v.isoformat()
    return v


def calibration_features(
    records: Sequence[CalibrationRecord], range_m: float = DEFAULT_RANGE_M
) -> dict[str, Any]:
    """A GeoJSON FeatureCollection: per record with a position, a ``camera`` Point with its
    calibration as properties and, where it can measure, a ``footprint`` polygon."""
    features: list[dict[str, Any]] = []
    for rec in records:
        if rec.lat is None or rec.lon is None:
            log.info("camera %s has no calibrated position: not in the GeoJSON", rec.camera_id)
            continue
        props = _properties(rec)
        point = [float(rec.lon), float(rec.lat)] + ([float(rec.alt)] if rec.alt is not None else [])
        features.append({"type": "Feature", "id": f"{rec.camera_id}/camera",
                         "geometry": {"type": "Point", "coordinates": point},
                         "properties": {**props, "feature": "camera"}})  # fmt: skip
        try:
            geom = footprint_geometry(rec, range_m)
        except ValueError as e:
            log.warning("camera %s: no footprint (%s)", rec.camera_id, e)
            continue
        if geom is not None:
            features.append({"type": "Feature", "id": f"{rec.camera_id}/footprint",
                             "geometry": geom,
                             "properties": {"camera_id": rec.camera_id, "run_id": rec.run_id,
                                            "status": rec.status, "feature": "footprint",
                                            "range_m": range_m}})  # fmt: skip
    return {"type": "FeatureCollection", "features": features}


def write_geojson(
    records: Sequence[CalibrationRecord], path: Path, range_m: float = DEFAULT_RANGE_M
) -> Path:
    """Write :func:`calibration_features` to ``path`` (UTF-8 JSON); returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(calibration_features(records, range_m), indent=1))
    return path
