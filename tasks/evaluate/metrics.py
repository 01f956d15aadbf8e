"""The paper's evaluation of calibrated cameras against ground truth.

Metrics (per camera, then over all cameras):

* **Intrinsics**: error in % of fx, fy, cx, cy, k1, k2, p1, p2, each relative to the true
  value, ``100 |est - true| / |true|`` -- the paper's definition. For distortion
  coefficients near zero this percentage is unstable (a true p1 of 1e-4 makes any small
  absolute error a huge percentage), so the absolute errors are reported too, and a
  percentage is left out (None) when ``|true| < 1e-6``.
* **Distortion as displacement**: what the lens does to the frame, in pixels, where the
  coefficients' percentages say little (a p1 of 1e-4 off by 99 % moves no pixel): the RMS
  and max over the frame of the difference between the estimated and the true distortion
  maps (:func:`distortion_displacement_px`), per camera; the summary gives their mean and
  max over cameras.
* **Ground distances**: each marker pair's pixels (distorted frame) are undistorted with
  the ESTIMATED intrinsics, cast as rays from the ESTIMATED pose and intersected with the
  ESTIMATED road plane; the distance d_hat between the two hits is compared with the true
  distance d. Error ``|d_hat - d| / d_hat`` (the paper's, relative to the estimate) with
  max, median and RMSE over all pairs of all evaluated cameras; ``|d_hat - d| / d`` too.
* **Pose**: rotation error (degrees, angle of R_est R_true^T in ECEF), position error
  (metres between camera centres in ECEF).
* **Coverage**: fraction of cameras localized (a record with a pose) and accepted.

Only accepted records enter the accuracy figures unless ``include_rejected=True``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.export.opencv import intrinsics_from_record
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.ground.measure import pixel_to_ground
from planetcal.tasks.log import get_logger
from planetcal.tasks.record import CalibrationRecord, pose_from_record

log = get_logger(__name__)

FloatArray = NDArray[np.float64]
INTRINSIC_NAMES: tuple[str, ...] = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
NEAR_ZERO = 1e-6
# Cells along each side of the frame for the distortion maps: against 400 cells, over 79
# lens pairs (|k1| <= 0.4, coefficients 0.03 apart) 64 gave the RMS within 0.9 % and the
# max within 0.003 %, in 40 ms a camera.
DISTORTION_GRID = 64


@dataclass
class CameraEval:
    camera_id: str
    site_id: str | None
    status: str
    reason: str = ""
    localized: bool = False
    pct_error: dict[str, float | None] = field(default_factory=dict)
    abs_error: dict[str, float] = field(default_factory=dict)
    # Estimated against true distortion map over the frame, pixels (RMS, max).
    distortion_rms_px: float | None = None
    distortion_max_px: float | None = None
    rotation_error_deg: float | None = None
    position_error_m: float | None = None
    # The position error split in the camera's local ENU (the vertical carries the GPS
    # altitude noise of the panoramas, about 3x the horizontal's), and the error of the
    # camera's height above the estimated road plane (what measurement depends on).
    horizontal_error_m: float | None = None
    vertical_error_m: float | None = None
    height_above_road_error_m: float | None = None
    # The position error once the site model's own translation error (its GPS bias) is
    # removed: how well the camera is placed in the model.
    position_error_in_site_m: float | None = None
    # Per marker pair: (true distance m, estimated distance m).
    distances: list[tuple[float, float]] = field(default_factory=list)


@dataclass
class EvalReport:
    cameras: list[CameraEval]
    summary: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"summary": self.summary, "cameras": [asdict(c) for c in self.cameras]}

    def write_json(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2, default=_json_default))
        return path

    def to_markdown(self, title: str = "Calibration accuracy") -> str:
        return markdown_table({title: self.summary})


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --- geometry -----------------------------------------------------------------------


def rotation_error_deg(R_a: FloatArray, R_b: FloatArray) -> float:
    """Angle (degrees) of the rotation R_a R_b^T."""
    c = (np.trace(R_a @ R_b.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# --- evaluation -----------------------------------------------------------------------


def distortion_displacement_px(
    est: CameraIntrinsics, true: CameraIntrinsics, samples: int = DISTORTION_GRID
) -> tuple[float | None, float | None]:
    """(RMS, max) in pixels of the difference between two cameras' distortion maps over
    the frame of ``est``.

    A camera's distortion map takes each pixel of its frame (distorted, centres at +0.5)
    to the pixel of the same ray without distortion, ``m(u) = undistort(u) - u`` (2,)
    pixels, each through the camera's own intrinsics; they are compared as
    ``|m_est(u) - m_true(u)|``. The RMS is over the centres of a ``samples`` x ``samples``
    tiling of ``[0, W] x [0, H]`` (an area mean), the max over its cells' corners (the
    frame's corners included, where a radial map moves most). Pixels that either camera
    cannot undistort (beyond its fold-over radius) are left out; (None, None) when none
    is left."""

    def gap(uv: FloatArray) -> FloatArray:
        diff = (est.undistort_pixels(uv) - uv) - (true.undistort_pixels(uv) - uv)
        norm = np.linalg.norm(diff, axis=1)
        return np.asarray(norm[np.isfinite(norm)])

    def grid(n: int, centres: bool) -> FloatArray:
        t = (np.arange(n) + 0.5) / n if centres else np.linspace(0.0, 1.0, n + 1)
        u, v = np.meshgrid(t * float(est.width), t * float(est.height))
        return np.stack([u.ravel(), v.ravel()], axis=1)

    inner, edges = gap(grid(samples, True)), gap(grid(samples, False))
    if inner.size == 0 or edges.size == 0:
        return None, None
    return float(np.sqrt(np.mean(inner * inner))), float(max(edges.max(), inner.max()))


def _true_intrinsics(true_int: dict[str, Any], est: CameraIntrinsics) -> CameraIntrinsics:
    """The ground truth's camera; the frame size of ``est`` where the truth gives none."""
    vals = {k: float(true_int.get(k, 0.0)) for k in INTRINSIC_NAMES}
    w = int(true_int.get("width") or est.width)
    h = int(true_int.get("height") or est.height)
    return CameraIntrinsics(w, h, **vals)


def _pct(est: float, true: float) -> float | None:
    if abs(true) < NEAR_ZERO:
        return None
    return 100.0 * abs(est - true) / abs(true)


def evaluate_camera(rec: CalibrationRecord, gt: dict[str, Any]) -> CameraEval:
    """Compare one record with one ground-truth camera (ground_truth.json's entry)."""
    ev = CameraEval(camera_id=rec.camera_id, site_id=gt.get("site_id"), status=rec.status,
                    reason=rec.reason)  # fmt: skip
    try:
        cam = intrinsics_from_record(rec)
        R_est, t_est = pose_from_record(rec)
    except ValueError:
        return ev
    ev.localized = True
    true_int = gt["intrinsics"]
    for k in INTRINSIC_NAMES:
        e, t = float(getattr(cam, k)), float(true_int.get(k, 0.0))
        ev.abs_error[k] = abs(e - t)
        ev.pct_error[k] = _pct(e, t)
    ev.distortion_rms_px, ev.distortion_max_px = distortion_displacement_px(
        cam, _true_intrinsics(true_int, cam)
    )
    q = gt["cam_from_ecef"]["qvec_wxyz"]
    R_true = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    t_true = np.asarray(gt["cam_from_ecef"]["t"], dtype=np.float64)
    ev.rotation_error_deg = rotation_error_deg(R_est, R_true)
    c_est = -R_est.T @ t_est
    c_true = -R_true.T @ t_true
    ev.position_error_m = float(np.linalg.norm(c_est - c_true))
    if gt.get("lat") is not None and gt.get("lon") is not None:
        local = EnuFrame(float(gt["lat"]), float(gt["lon"]), float(gt.get("alt") or 0.0))
        d_enu = local.enu_from_ecef(c_est.reshape(1, 3))[0]
        ev.horizontal_error_m = float(np.hypot(d_enu[0], d_enu[1]))
        ev.vertical_error_m = float(abs(d_enu[2]))
    if rec.camera_height_m is not None and gt.get("height_above_road_m") is not None:
        ev.height_above_road_error_m = abs(
            float(rec.camera_height_m) - float(gt["height_above_road_m"])
        )
    plane = [rec.plane_nx, rec.plane_ny, rec.plane_nz, rec.plane_d]
    origin = [rec.enu_origin_lat, rec.enu_origin_lon]
    if any(v is None for v in plane + origin):
        return ev
    pairs = gt.get("marker_pairs", [])
    if not pairs:
        return ev
    # All pairs in one call; a pair whose pixel misses the estimated road counts as missed
    # (its distance NaN), not as an error.
    uv = np.array([px for mp in pairs for px in (mp["a_px"], mp["b_px"])], dtype=np.float64)
    pts = pixel_to_ground(rec, uv, allow_misses=True).reshape(-1, 2, 3)
    d_hat = np.linalg.norm(pts[:, 0] - pts[:, 1], axis=1)
    ev.distances = [
        (float(mp["distance_m"]), float(dh)) for mp, dh in zip(pairs, d_hat, strict=True)
    ]
    return ev


def _stats(values: list[float]) -> dict[str, float | None]:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return {"mean": None, "median": None, "max": None, "rmse": None, "n": 0}
    return {
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "max": float(a.max()),
        "rmse": float(np.sqrt(np.mean(a * a))),
        "n": int(a.size),
    }


def summarize(
    cams: list[CameraEval], n_truth: int, include_rejected: bool = False
) -> dict[str, Any]:
    """The summary figures over cameras (see the module docstring)."""
    used = [c for c in cams if c.localized and (include_rejected or c.status == "accepted")]
    s: dict[str, Any] = {
        "num_cameras": n_truth,
        "num_records": len(cams),
        "num_localized": sum(c.localized for c in cams),
        "num_accepted": sum(c.status == "accepted" for c in cams),
        "num_evaluated": len(used),
        "fraction_localized": sum(c.localized for c in cams) / n_truth if n_truth else 0.0,
        "fraction_accepted": sum(c.status == "accepted" for c in cams) / n_truth
        if n_truth
        else 0.0,
    }
    pct: dict[str, float | None] = {}
    absd: dict[str, float | None] = {}
    for k in INTRINSIC_NAMES:
        pv = [v for c in used if (v := c.pct_error.get(k)) is not None]
        pct[k] = float(np.mean(pv)) if pv else None
        av = [c.abs_error[k] for c in used if k in c.abs_error]
        absd[k] = float(np.mean(av)) if av else None
    s["intrinsics_mean_pct_error"] = pct
    s["intrinsics_mean_abs_error"] = absd
    for key in ("distortion_rms_px", "distortion_max_px"):
        s[key] = _stats([v for c in used if (v := getattr(c, key)) is not None])
    pairs = [d for c in used for d in c.distances]
    err_hat = [100.0 * abs(dh - d) / dh for d, dh in pairs if math.isfinite(dh) and dh > 0]
    err_true = [100.0 * abs(dh - d) / d for d, dh in pairs if math.isfinite(dh) and d > 0]
    s["distance_pct_error"] = _stats(err_hat)  # |d_hat - d| / d_hat, the paper's
    s["distance_pct_error_vs_true"] = _stats(err_true)  # |d_hat - d| / d
    s["num_marker_pairs"] = len(pairs)
    s["num_marker_pairs_missed"] = sum(1 for _, dh in pairs if not math.isfinite(dh))
    s["rotation_error_deg"] = _stats(
        [c.rotation_error_deg for c in used if c.rotation_error_deg is not None]
    )
    for key in ("position_error_m", "horizontal_error_m", "vertical_error_m",
                "height_above_road_error_m", "position_error_in_site_m"):  # fmt: skip
        s[key] = _stats([v for c in used if (v := getattr(c, key)) is not None])
    return s


def load_ground_truth(path: Path) -> dict[str, Any]:
    path = Path(path)
    try:
        gt = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read ground truth {path}: {e}") from e
    if not isinstance(gt, dict) or "cameras" not in gt:
        raise ValueError(f"ground truth {path} has no 'cameras' list (ground_truth.json format)")
    return gt


def evaluate(
    ground_truth_json: Path | dict[str, Any],
    records: list[CalibrationRecord],
    include_rejected: bool = False,
    site_offsets_ecef: dict[str, FloatArray] | None = None,
) -> EvalReport:
    """Evaluate records against a synthetic world's ground_truth.json (path or dict).

    Cameras of the ground truth without a record count as not localized; records of
    unknown cameras are ignored with a warning. The latest record per camera is used
    (the last one in ``records``). ``site_offsets_ecef`` (site id -> (3,) metres, from
    :func:`site_offset_ecef`): each site model's translation error, removed to give the
    position error within the site (``position_error_in_site_m``).
    """
    gt = (
        ground_truth_json
        if isinstance(ground_truth_json, dict)
        else load_ground_truth(Path(ground_truth_json))
    )
    by_id = {c["camera_id"]: c for c in gt["cameras"]}
    latest: dict[str, CalibrationRecord] = {}
    for r in records:
        if r.camera_id not in by_id:
            log.warning("record for camera %s, which the ground truth lacks; ignored", r.camera_id)
            continue
        latest[r.camera_id] = r
    cams: list[CameraEval] = []
    for cid, g in by_id.items():
        if cid in latest:
            ev = evaluate_camera(latest[cid], g)
            off = (site_offsets_ecef or {}).get(str(g.get("site_id")))
            if off is not None and ev.localized:
                ev.position_error_in_site_m = _position_error(latest[cid], g, off)
            cams.append(ev)
        else:
            cams.append(CameraEval(cid, g.get("site_id"), "missing", "no record"))
    return EvalReport(cams, summarize(cams, len(by_id), include_rejected))


# --- loading records ------------------------------------------------------------------


def records_from_dir(folder: Path) -> list[CalibrationRecord]:
    """Every ``*.json`` calibration record under ``folder`` (recursively)."""
    out: list[CalibrationRecord] = []
    for p in sorted(Path(folder).rglob("*.json")):
        try:
            row = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            log.warning("skipping %s: %s", p, e)
            continue
        if isinstance(row, dict) and "camera_id" in row and "status" in row and "run_id" in row:
            out.append(CalibrationRecord.from_row(row))
    return out


# One record per camera: its latest accepted one (as the latest_calibrations view), else
# its latest record of any status, so that a rejected or failed camera is evaluated as
# such (with its reasons) and not taken for one without a record.
_LATEST_PER_CAMERA_SQL = """
WITH ranked AS (
    SELECT c.*, row_number() OVER (
        PARTITION BY c.camera_id
        ORDER BY (c.status = 'accepted') DESC, c.created_at DESC NULLS LAST,
                 r.started_at DESC NULLS LAST, c.run_id DESC
    ) AS latest_rank
    FROM calibrations AS c
    LEFT JOIN runs AS r ON r.run_id = c.run_id
)
SELECT * EXCLUDE (latest_rank) FROM ranked WHERE latest_rank = 1
"""


def records_from_db(db_path: Path, run_id: str | None = None) -> list[CalibrationRecord]:
    """Records of one run, or one per camera (its latest accepted record, else its latest
    record of any status), from the DuckDB catalog, read-only."""
    import duckdb

    db_path = Path(db_path)
    if not db_path.exists():
        raise ValueError(f"catalog database {db_path} does not exist")
    con = duckdb.connect(str(db_path), read_only=True)
    try:
        if run_id is not None:
            cur = con.execute("SELECT * FROM calibrations WHERE run_id = ?", [run_id])
        else:
            cur = con.execute(_LATEST_PER_CAMERA_SQL)
        cols = [d[0] for d in cur.description]
        rows = [dict(zip(cols, r, strict=True)) for r in cur.fetchall()]
    finally:
        con.close()
    return [CalibrationRecord.from_row(r) for r in rows]


# --- tables ---------------------------------------------------------------------------


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown_table(summaries: dict[str, dict[str, Any]]) -> str:
    """One row per named summary: coverage, intrinsic % errors, the distortion maps'
    difference in pixels, distance and pose errors."""
    head = (
        "| run | accepted | localized | fx % | fy % | cx % | cy % | k1 % | k2 % | p1 % | p2 % "
        "| lens RMS px | lens max px | dist median % | dist RMSE % | dist max % | rot median ° | pos median m "
        "| horiz median m | vert median m | height error median m | pos in site median m |"
    )
    sep = "|" + "---|" * 22
    lines = [head, sep]
    for name, s in summaries.items():
        pct = s.get("intrinsics_mean_pct_error", {})
        d = s.get("distance_pct_error", {})
        rot = s.get("rotation_error_deg", {})
        pos = s.get("position_error_m", {})
        acc = f"{s.get('num_accepted', 0)}/{s.get('num_cameras', 0)}"
        loc = f"{s.get('num_localized', 0)}/{s.get('num_cameras', 0)}"
        cells = [name, acc, loc] + [_fmt(pct.get(k)) for k in INTRINSIC_NAMES]
        # The distortion maps' difference: mean RMS over cameras, and the largest max.
        cells += [
            _fmt(s.get("distortion_rms_px", {}).get("mean")),
            _fmt(s.get("distortion_max_px", {}).get("max")),
        ]
        cells += [_fmt(d.get("median")), _fmt(d.get("rmse")), _fmt(d.get("max"))]
        cells += [_fmt(rot.get("median"), 3), _fmt(pos.get("median"), 3)]
        cells += [
            _fmt(s.get(k, {}).get("median"), 3)
            for k in (
                "horizontal_error_m",
                "vertical_error_m",
                "height_above_road_error_m",
                "position_error_in_site_m",
            )  # fmt: skip
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --- site models ----------------------------------------------------------------------


def _position_error(rec: CalibrationRecord, gt: dict[str, Any], offset: FloatArray) -> float:
    R_est, t_est = pose_from_record(rec)
    q = gt["cam_from_ecef"]["qvec_wxyz"]
    R_true = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    c_true = -R_true.T @ np.asarray(gt["cam_from_ecef"]["t"], dtype=np.float64)
    return float(np.linalg.norm(-R_est.T @ t_est - np.asarray(offset) - c_true))


def site_offset_ecef(site: Any, gt_site: dict[str, Any]) -> FloatArray | None:
    """The site model's translation error (3,) in ECEF metres: mean registered panorama
    centre minus mean true centre, over the panoramas it registered (None if none)."""
    if site.status != "ok":
        return None
    truth = {p["name"]: p for p in gt_site["panoramas"]}
    est: dict[str, list[FloatArray]] = {}
    for img in site.reconstruction.images.values():
        if img.has_pose and "/" in img.name and img.name.split("/", 1)[1] in truth:
            est.setdefault(img.name.split("/", 1)[1], []).append(
                np.asarray(img.projection_center(), dtype=np.float64).ravel()
            )
    if not est:
        return None
    o = gt_site["origin"]
    gt_frame = EnuFrame(float(o["lat"]), float(o["lon"]), float(o["alt"]))
    names = sorted(est)
    c_est = site.frame.ecef_from_enu(np.array([np.mean(est[n], axis=0) for n in names]))
    c_true = gt_frame.ecef_from_enu(np.array([truth[n]["position_enu"] for n in names]))
    return np.asarray(c_est.mean(axis=0) - c_true.mean(axis=0), dtype=np.float64)


def evaluate_site(site: Any, gt_site: dict[str, Any]) -> dict[str, Any]:
    """Compare a site model (``planetcal.tasks.sfm.site_model.SiteModel``) with its site's ground truth
    (a ``ground_truth.json`` site entry); frames are reconciled through ECEF.

    Returns views registered of total, panorama centre errors (horizontal RMSE, metres)
    beside the error of the GPS the model was registered from (same panoramas), the scale
    error (%, median ratio of pairwise centre distances, estimated over true), the road
    plane's normal error (degrees) and offset error (metres, the estimated plane's height
    under the true panorama positions, median), and the capture cameras' height error.
    """
    out: dict[str, Any] = {"status": site.status, "reason": site.reason}
    st = site.stats
    out["views_registered"] = st.get("views_registered", 0)
    out["views_total"] = st.get("views_total", 0)
    if site.status != "ok":
        return out
    o = gt_site["origin"]
    gt_frame = EnuFrame(float(o["lat"]), float(o["lon"]), float(o["alt"]))
    truth = {p["name"]: p for p in gt_site["panoramas"]}
    est: dict[str, list[FloatArray]] = {}
    for img in site.reconstruction.images.values():
        if img.has_pose and "/" in img.name:
            est.setdefault(img.name.split("/", 1)[1], []).append(
                np.asarray(img.projection_center(), dtype=np.float64).ravel()
            )
    names = sorted(n for n in est if n in truth)
    out["panoramas_registered"] = len(names)
    out["panoramas_total"] = len(truth)
    if not names:
        return out
    c_site = np.array([np.mean(est[n], axis=0) for n in names])
    c_gt = gt_frame.enu_from_ecef(site.frame.ecef_from_enu(c_site))
    t_gt = np.array([truth[n]["position_enu"] for n in names], dtype=np.float64)
    gps = np.array(
        [
            gt_frame.enu_from_wgs84(
                truth[n]["reported"]["lat"],
                truth[n]["reported"]["lon"],
                truth[n]["reported"]["alt"],
            )[0]
            for n in names
        ]
    )
    out["centre_rmse_horizontal_m"] = float(np.sqrt(np.mean(np.sum((c_gt - t_gt)[:, :2] ** 2, 1))))
    out["centre_rmse_vertical_m"] = float(np.sqrt(np.mean((c_gt - t_gt)[:, 2] ** 2)))
    out["gps_rmse_horizontal_m"] = float(np.sqrt(np.mean(np.sum((gps - t_gt)[:, :2] ** 2, 1))))
    out["gps_rmse_vertical_m"] = float(np.sqrt(np.mean((gps - t_gt)[:, 2] ** 2)))
    if len(names) >= 2:
        i, j = np.triu_indices(len(names), 1)
        r = np.linalg.norm(c_gt[i] - c_gt[j], axis=1) / np.linalg.norm(t_gt[i] - t_gt[j], axis=1)
        out["scale_error_pct"] = float(100.0 * (np.median(r) - 1.0))
    if site.plane is None:  # a site without a road plane: nothing of the plane to compare
        out["plane_normal_error_deg"] = None
        return out
    n_site, d_site = site.plane
    n_site = np.asarray(n_site, dtype=np.float64)
    # The estimated plane, expressed in the ground truth's ENU frame.
    R = gt_frame.ecef_from_enu_rotation.T @ site.frame.ecef_from_enu_rotation
    n_gt_frame = R @ n_site
    p0_site = -float(d_site) * n_site  # a point on the plane
    p0 = gt_frame.enu_from_ecef(site.frame.ecef_from_enu(p0_site.reshape(1, 3)))[0]
    n_true = np.asarray(gt_site["road_plane_enu"]["normal"], dtype=np.float64)
    d_true = float(gt_site["road_plane_enu"]["d"])
    cosang = abs(float(n_gt_frame @ n_true)) / float(
        np.linalg.norm(n_gt_frame) * np.linalg.norm(n_true)
    )
    out["plane_normal_error_deg"] = float(np.degrees(np.arccos(min(1.0, cosang))))
    # Height of the estimated plane above the true one, under each true panorama position.
    feet = t_gt.copy()
    feet[:, 2] = -(d_true + feet[:, :2] @ n_true[:2]) / n_true[2]
    lift = (p0 - feet) @ n_gt_frame / float(n_gt_frame[2])  # vertical gap to the estimate
    out["plane_offset_error_m"] = float(np.median(np.abs(lift)))
    h_est = c_site @ n_site + float(d_site)
    h_true = t_gt @ n_true + d_true
    out["capture_height_error_m"] = float(np.median(h_est - h_true))
    return out
