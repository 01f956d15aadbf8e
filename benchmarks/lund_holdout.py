"""Lund hold-out: localize real photos, intrinsics stripped, in a model built without them.

    .venv/bin/python -m benchmarks.lund_holdout [--n 5] [--features sift[,aliked]]
        [--learned-holdouts 1] [--work build/lund-holdout] [--out benchmarks/results]

The Lund street (OpenSfM's ``lund`` data set, ``--data``, by default
``../shared/data/opensfm-lund`` beside the checkout; 29 phone photos 1024x768 with EXIF GPS
and focal) is reconstructed once with all 29 photos (the reference) by the project's own
:func:`planetcal.tasks.sfm.reconstruct.reconstruct_site`, with the configuration of the Lund test in
``tests/test_reconstruct_e2e.py`` (the ``default`` preset with SIFT, 4096 keypoints at
1024 px, Lowe ratio 0.85). Five photos spread along the street (centres of five equal
bins of the registered photos in capture order, i.e. file-name order: the photos carry no
capture time) are then held out in turn: the site is rebuilt from the other 28 and the
held-out photo is localized with :func:`planetcal.tasks.localization.localize.localize_frame` from
its pixels alone (a decoded RGB array: no EXIF, so focal, principal point and distortion
are all unknown) and gated with :func:`planetcal.tasks.localization.gates.apply_gates`, as
``tasks/pipeline/calibrate.py`` does,
with its EXIF GPS as the catalog location (the position gate's prior; it does not enter
the estimate).

Every model uses the same ENU origin (the mean EXIF position of the 29 photos, the rule of
``planetcal.tasks.sfm.inputs.default_origin`` for a photo-only site), so figures compare directly:

* focal error (%) of the mean of fx and fy against the EXIF focal, 995.6 px: EXIF
  ``FocalLengthIn35mmFilm`` 35 mm on the 36 mm film width, 35 / 36 x 1024 (the rule of
  ``planetcal.tasks.imagery.providers.local``; ``FocalLength`` 4.3 mm has no ``FocalPlaneXResolution`` to
  give the sensor width, so the 35 mm figure is the only route to pixels); and against the
  photo's focal as the full model's bundle adjustment refined it;
* position error (m, horizontal and vertical, ENU) against the photo's EXIF GPS (a phone
  fix, DOP 5-10, good to a few metres) and against the photo's centre in the full model,
  the fairer reference;
* rotation error (deg) against the photo's rotation in the full model;
* the gates' verdict and reasons, inliers, reprojection error, sigmas.

Each hold-out is also localized with two diagnostic settings that fix the weakly
observed intrinsics (see :func:`localization_variants`). Site models are written under
``--work/sites/<features>-<all|without-NN>`` and reused when their cache key (imagery ids,
config, origin, features) is unchanged; their build time is kept beside them. Learned
features are measured on ``--learned-holdouts`` photos (the middle ones), against a full
model built with the same features. Writes ``lund_holdout.json`` and ``lund_holdout.md``
into ``--out``. One module over 600 lines because the hold-out loop, the model alignment
and the report share one result document.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import numpy as np

from benchmarks.colmap_peer import _umeyama
from benchmarks.common import (
    REPO,
    RESULTS_DIR,
    bench_command,
    code_version,
    fmt,
    load_note,
    machine_info,
    markdown_table,
    write_json,
    write_result,
)
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

LUND = REPO.parent / "shared" / "data" / "opensfm-lund"
WORK = REPO / "build" / "lund-holdout"
FILM_WIDTH_MM = 36.0
FILM_DIAGONAL_MM = float(np.hypot(36.0, 24.0))
T = TypeVar("T")


# --- inputs -------------------------------------------------------------------------


def exif_focal(path: Path, width: int, height: int) -> dict[str, Any]:
    """The photo's EXIF focal in pixels.

    ``focal_px``: ``FocalLengthIn35mmFilm`` (mm) / 36 mm x the longer image side (px), the
    film-width rule ``planetcal.tasks.imagery.providers.local`` uses; ``focal_px_diagonal``: the same figure
    on the 43.3 mm film diagonal x the image diagonal (px), the other common reading;
    ``sensor_width_mm``: the width implied by ``FocalLength`` and the 35 mm figure.
    """
    import exifread

    with path.open("rb") as fp:
        tags = exifread.process_file(fp, details=False)

    def ratio(key: str) -> float | None:
        t = tags.get(key)
        if t is None or not t.values:
            return None
        v = t.values[0]
        return float(v.num) / float(v.den) if hasattr(v, "num") else float(v)

    f35, f_mm = ratio("EXIF FocalLengthIn35mmFilm"), ratio("EXIF FocalLength")
    out: dict[str, Any] = {"focal_35mm_mm": f35, "focal_mm": f_mm, "focal_px": None}
    if f35:
        long_side = max(width, height)
        out["focal_px"] = f35 / FILM_WIDTH_MM * long_side
        out["focal_px_diagonal"] = f35 / FILM_DIAGONAL_MM * float(np.hypot(width, height))
        out["source"] = "EXIF FocalLengthIn35mmFilm / 36 mm x image width"
        if f_mm:
            out["sensor_width_mm"] = f_mm * FILM_WIDTH_MM / f35
    return out


def choose_holdouts(names_in_order: list[str], registered: set[str], n: int) -> list[str]:
    """``n`` photos spread along the capture order: the centre of each of ``n`` equal bins
    of the registered photos (all photos when fewer than ``n`` registered). Deterministic."""
    pool = [x for x in names_in_order if x in registered]
    if len(pool) < n:
        pool = list(names_in_order)
    if n <= 0 or not pool:
        return []
    idx = sorted({min(len(pool) - 1, int((k + 0.5) * len(pool) / n)) for k in range(n)})
    return [pool[i] for i in idx]


def common_origin(records: list[Any]) -> Any:
    """ENU origin of every model: mean EXIF lat/lon/alt of the photos (metres, WGS84),
    as ``planetcal.tasks.sfm.inputs.default_origin`` places a photo-only site."""
    from planetcal.tasks.geo import EnuFrame

    alts = [r.alt for r in records if r.alt is not None]
    return EnuFrame(
        float(np.mean([r.lat for r in records])),
        float(np.mean([r.lon for r in records])),
        float(np.mean(alts)) if alts else 0.0,
    )


def recon_config(features: str) -> Any:
    """The reconstruction config: the Lund test's for SIFT, the default preset otherwise."""
    from planetcal.tasks.sfm.config import PRESETS
    from planetcal.tasks.sfm.features.base import FeatureConfig

    base = PRESETS["default"]
    if features == "sift":
        return base.with_(
            features=FeatureConfig(name="sift", max_keypoints=4096, resize_max=1024, ratio=0.85)
        )
    return base.with_(features=dataclasses.replace(base.features, name=cast(Any, features)))


def localization_variants() -> dict[str, Any]:
    """Localization settings measured: ``default`` (LocalizationConfig(), the result) and
    diagnostics: ``centred`` imposes
    the usual phone camera (principal point at the centre, fx = fy, p1 = p2 = 0; k1, k2
    free), ``focal_only`` also drops distortion (pose and one focal: P4Pf refined), and
    ``fixed_points`` leaves out the joint refinement (the site's points held)."""
    from planetcal.tasks.localization.config import LocalizationConfig

    return {
        "default": LocalizationConfig(),
        "centred": dataclasses.replace(
            LocalizationConfig(),
            refine_principal_point=False,
            refine_tangential=False,
            refine_aspect=False,
        ),
        "focal_only": dataclasses.replace(
            LocalizationConfig(),
            refine_principal_point=False,
            refine_tangential=False,
            refine_aspect=False,
            refine_distortion=False,
        ),
        "fixed_points": dataclasses.replace(LocalizationConfig(), joint_refinement=False),
    }


# --- timing ---------------------------------------------------------------------------


def timed(fn: Callable[[], T]) -> tuple[T, float, float]:
    """(result, wall seconds, process CPU seconds, all threads) of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (GiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1 << 20)


# --- models ---------------------------------------------------------------------------


def build_site(images: list[tuple[Any, Path]], site_dir: Path, cfg: Any, origin: Any) -> Any:
    """Reconstruct (or reuse, by cache key) the site in ``site_dir``; returns a summary
    dict with the SiteModel under ``"model"`` (wall/CPU seconds, 0 work when cached)."""
    from planetcal.tasks.sfm.reconstruct import reconstruct_site
    from planetcal.tasks.sfm.site_model import SiteModel

    res, wall, cpu = timed(lambda: reconstruct_site(images, site_dir, cfg, origin=origin))
    st = res.stats
    # The build's own cost, kept beside the model so a run that reuses it still reports it.
    sidecar = site_dir.with_name(site_dir.name + ".build-time.json")
    build = {"wall_s": wall, "cpu_s": cpu, "load_avg_1_5_15": list(os.getloadavg())}
    if not res.cached:
        write_json(sidecar, build)
    elif sidecar.is_file():
        build = json.loads(sidecar.read_text())
    reg = st.get("registration") or {}
    plane = st.get("plane") or {}
    log.info(
        "site %s: %s, %s of %d images registered, %s points (%s, %.0f s)",
        site_dir.name, res.status, st.get("images_registered"), len(images), st.get("points"),
        "cached" if res.cached else "built", wall,
    )  # fmt: skip
    return {
        "site_dir": str(site_dir),
        "status": res.status,
        "reason": res.reason,
        "cached": res.cached,
        "images": len(images),
        "images_registered": st.get("images_registered"),
        "points": st.get("points"),
        "pairs": (st.get("pairs") or {}).get("pairs"),
        "registration_rmse_horizontal_m": reg.get("rmse_horizontal_m"),
        "registration_rmse_vertical_m": reg.get("rmse_vertical_m"),
        "plane_ok": plane.get("ok", bool(plane)),
        "camera_height_m": plane.get("camera_height_m"),
        "build_timings_s": st.get("timings", {}),
        "wall_s": build.get("wall_s"),
        "cpu_s": build.get("cpu_s"),
        "build_load_avg_1_5_15": build.get("load_avg_1_5_15"),
        "this_run_wall_s": wall,
        "model": SiteModel.load(site_dir),
    }


def photo_poses(site: Any) -> dict[str, dict[str, Any]]:
    """image id -> {R (3, 3) cam_from_enu, C (3,) ENU metres, f px} of registered photos."""
    if site.status != "ok":
        return {}
    rec = site.reconstruction
    out: dict[str, dict[str, Any]] = {}
    for name, v in site.doc.get("views", {}).items():
        img = rec.find_image_with_name(name)
        if img is None or not img.has_pose:
            continue
        cam = rec.cameras[img.camera_id]
        out[str(v["image_id"])] = {
            "R": np.asarray(img.cam_from_world().rotation.matrix(), dtype=np.float64),
            "C": np.asarray(img.projection_center(), dtype=np.float64).ravel(),
            "f": float(cam.params[0]),
            "camera_model": cam.model_name,
        }
    return out


def model_agreement(
    poses: dict[str, dict[str, Any]], ref: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """How far a hold-out model's photos sit from the same photos in the reference model
    (metres, horizontal median and max): the share of a position error owed to the model's
    own registration, not to the localization."""
    common = sorted(set(poses) & set(ref))
    if not common:
        return {"photos": 0}
    d = np.array([poses[k]["C"] - ref[k]["C"] for k in common])
    dh = np.linalg.norm(d[:, :2], axis=1)
    return {
        "photos": len(common),
        "median_horizontal_m": float(np.median(dh)),
        "max_horizontal_m": float(np.max(dh)),
        "median_vertical_m": float(np.median(np.abs(d[:, 2]))),
    }


Sim3 = tuple[float, np.ndarray, np.ndarray]


def align_models(
    poses: dict[str, dict[str, Any]], ref: dict[str, dict[str, Any]]
) -> tuple[Sim3 | None, dict[str, Any]]:
    """Similarity x_ref = s R x + t (scale, R (3, 3), t (3,) m) taking the hold-out model onto
    the reference, from the photos both registered: R the chordal mean of the per-photo
    rotations R_ref_i^T R_i (the photo centres of a street are nearly collinear, which
    leaves a centre-only fit free to turn about the street), then s and t by least squares
    on the centres. Applied to a localized camera it removes the difference between the
    two models' GPS registrations, leaving the localization's own error. Also returns the
    fit's residuals (m, deg)."""
    common = sorted(set(poses) & set(ref))
    if len(common) < 3:
        return None, {"photos": len(common)}
    rel = [ref[k]["R"].T @ poses[k]["R"] for k in common]  # ref_from_holdout per photo
    u, _, vt = np.linalg.svd(np.sum(rel, axis=0))
    R = u @ np.diag([1.0, 1.0, float(np.linalg.det(u @ vt))]) @ vt
    src = np.array([poses[k]["C"] for k in common])
    dst = np.array([ref[k]["C"] for k in common])
    a, b = src - src.mean(0), dst - dst.mean(0)
    scale = float(np.sum(b * (a @ R.T)) / max(float(np.sum(a * a)), 1e-12))
    t = dst.mean(0) - scale * R @ src.mean(0)
    resid = np.linalg.norm(scale * src @ R.T + t - dst, axis=1)
    rot_resid = [rotation_angle_deg(poses[k]["R"] @ R.T, ref[k]["R"]) for k in common]
    mu = src.mean(axis=0)
    return (scale, R, t), {
        "photos": len(common),
        "scale": scale,
        "rotation_deg": rotation_angle_deg(R, np.eye(3)),
        "shift_at_centroid_m": float(np.linalg.norm(scale * R @ mu + t - mu)),
        "residual_median_m": float(np.median(resid)),
        "residual_max_m": float(np.max(resid)),
        "rotation_residual_median_deg": float(np.median(rot_resid)),
        "rotation_residual_max_deg": float(np.max(rot_resid)),
        # For comparison: the centre-only (Umeyama) fit's rotation, degenerate along a line.
        "centre_only_rotation_deg": rotation_angle_deg(_umeyama(src, dst)[1], np.eye(3)),
    }


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (deg) of the rotation taking ``R_b`` to ``R_a`` (both cam_from_enu)."""
    c = (float(np.trace(R_a @ R_b.T)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# --- one hold-out ---------------------------------------------------------------------


def localize_holdout(
    record: Any,
    site: Any,
    origin: Any,
    exif_f_px: float | None,
    ref_pose: dict[str, Any] | None,
    align: Sim3 | None = None,
    loc_cfg: Any = None,
) -> dict[str, Any]:
    """Localize one photo (pixels only) in ``site``, gate it and compare with EXIF, GPS and
    the reference model (directly, and after ``align`` maps the hold-out model onto the
    reference). Lengths in metres (ENU), angles in degrees, focal in pixels."""
    from planetcal.tasks.localization.config import LocalizationConfig
    from planetcal.tasks.localization.frame import read_frame
    from planetcal.tasks.localization.gates import (
        GateConfig,
        apply_gates,
        camera_height_above_plane,
    )
    from planetcal.tasks.localization.localize import localize_frame

    image = read_frame(Path(record.uri))  # decoded RGB: EXIF (focal, GPS) is gone
    prior = (float(record.lat), float(record.lon))
    loc_cfg, gate_cfg = loc_cfg or LocalizationConfig(), GateConfig()
    res, wall, cpu = timed(lambda: localize_frame(image, site, loc_cfg, prior_latlon=prior))
    status, reasons = apply_gates(res, site, gate_cfg)
    out: dict[str, Any] = {
        "ok": res.ok,
        "reason": res.reason,
        "status": status,
        "gate_reasons": reasons,
        "num_keypoints": res.num_keypoints,
        "num_correspondences": res.num_correspondences,
        "num_inliers": res.num_inliers,
        "inlier_ratio": res.inlier_ratio,
        "reprojection_error_px": res.reprojection_error_px,
        "matched_views": res.matched_views,
        "retrieved_views": res.retrieved_views,
        # Retrieved views without a pose in the model (no 3D points to lift matches to).
        "retrieved_unregistered": [
            v for v in res.retrieved_views if not site.doc["views"].get(v, {}).get("registered")
        ],
        "view_inliers": res.view_inliers,
        "focal_sigma_px": res.focal_sigma_px,
        "position_sigma_m": res.position_sigma_m,
        "timings_s": res.timings_s,
        "wall_s": wall,
        "cpu_s": cpu,
    }
    gps = origin.enu_from_wgs84(record.lat, record.lon, record.alt or origin.alt_m)[0]
    out["gps_enu_m"] = gps
    if ref_pose is not None:
        d = ref_pose["C"] - gps
        out["reference_vs_gps_horizontal_m"] = float(np.hypot(d[0], d[1]))
        out["reference_vs_gps_vertical_m"] = float(d[2])
        out["reference_focal_px"] = ref_pose["f"]
    cam = res.intrinsics
    centre = res.center_in_enu
    if not res.ok or cam is None or centre is None or res.R_cam_from_enu is None:
        return out
    f = 0.5 * (cam.fx + cam.fy)
    out["intrinsics"] = cam.to_dict()
    out["focal_px"] = f
    out["hfov_deg"] = cam.hfov_deg
    out["centre_enu_m"] = centre
    out["height_above_road_m"] = camera_height_above_plane(res, site)
    if exif_f_px:
        out["focal_error_vs_exif_pct"] = 100.0 * (f - exif_f_px) / exif_f_px
    d = centre - gps
    out["position_error_vs_gps_horizontal_m"] = float(np.hypot(d[0], d[1]))
    out["position_error_vs_gps_vertical_m"] = float(d[2])
    if ref_pose is not None:
        d = centre - ref_pose["C"]
        out["position_error_vs_reference_horizontal_m"] = float(np.hypot(d[0], d[1]))
        out["position_error_vs_reference_vertical_m"] = float(d[2])
        out["rotation_error_vs_reference_deg"] = rotation_angle_deg(
            res.R_cam_from_enu, ref_pose["R"]
        )
        out["focal_error_vs_reference_pct"] = 100.0 * (f - ref_pose["f"]) / ref_pose["f"]
        if align is not None:
            scale, R_align, t_align = align
            d = scale * R_align @ centre + t_align - ref_pose["C"]
            out["position_error_vs_reference_aligned_horizontal_m"] = float(np.hypot(d[0], d[1]))
            out["position_error_vs_reference_aligned_vertical_m"] = float(d[2])
            out["rotation_error_vs_reference_aligned_deg"] = rotation_angle_deg(
                res.R_cam_from_enu @ R_align.T, ref_pose["R"]
            )
    return out


# --- report ---------------------------------------------------------------------------


# The packages measured: a module moved or split within them keeps its package's hash key.
PROVENANCE_PACKAGES = ("tasks/localization", "tasks/sfm")


def _package_digest(folder: Path) -> str:
    """sha256 (16 hex) over the names and bytes of the ``.py`` files under ``folder``."""
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*.py")):
        h.update(f.relative_to(folder).as_posix().encode())
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()[:16]


def _provenance() -> dict[str, Any]:
    """Git commit, the modified tracked files, and sha256 (16 hex) of the packages measured."""
    out: dict[str, Any] = {}
    try:
        out["git_commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO, capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        out["git_modified"] = [ln[3:] for ln in dirty.splitlines()]
    except (OSError, subprocess.CalledProcessError):
        out["git_commit"] = None
    out["sha256"] = {m: _package_digest(REPO / m) for m in PROVENANCE_PACKAGES}
    return out


def _median(rows: list[dict[str, Any]], key: str) -> float | None:
    v = [abs(r[key]) for r in rows if isinstance(r.get(key), int | float)]
    return float(np.median(v)) if v else None


SUMMARY_KEYS = (
    "focal_error_vs_exif_pct",
    "focal_error_vs_reference_pct",
    "position_error_vs_gps_horizontal_m",
    "position_error_vs_reference_horizontal_m",
    "position_error_vs_reference_aligned_horizontal_m",
    "position_error_vs_reference_aligned_vertical_m",
    "rotation_error_vs_reference_deg",
    "rotation_error_vs_reference_aligned_deg",
    "reference_vs_gps_horizontal_m",
)


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per features and localization variant: hold-outs localized and accepted, and the
    medians of the absolute errors (%, m, deg)."""
    out: dict[str, Any] = {}
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(f"{row['features']}, default", []).append(row["result"])
        for v, r in row.get("variants", {}).items():
            groups.setdefault(f"{row['features']}, {v}", []).append(r)
    for name, sel in groups.items():
        out[name] = {
            "holdouts": len(sel),
            "localized": sum(1 for r in sel if r["ok"]),
            "accepted": sum(1 for r in sel if r["status"] == "accepted"),
            **{f"median_abs_{k}": _median(sel, k) for k in SUMMARY_KEYS},
        }
    return out


def _pair(r: dict[str, Any], a: str, b: str, digits: int = 1) -> str:
    return f"{fmt(r.get(a), digits)} / {fmt(r.get(b), digits)}"


def _verdict(r: dict[str, Any]) -> str:
    gates = "; ".join(x.split(":")[0] for x in r.get("gate_reasons", []))
    return r["status"] + (f" ({gates})" if gates else "")


def holdout_table(rows: list[tuple[str, str, dict[str, Any]]]) -> str:
    """One line per (photo, features, result)."""
    headers = [
        "photo", "features", "inliers / corr.", "rms px", "f px", "f err % vs EXIF",
        "f err % vs full", "pos err vs GPS h / v m", "pos err vs full h / v m",
        "pos err vs full, aligned h / v m", "rot err vs full ° (aligned)", "cx, cy px",
        "k1", "σf px / σpos m", "gates",
    ]  # fmt: skip
    table = []
    for photo, feats, r in rows:
        intr = r.get("intrinsics") or {}
        rot = (
            f"{fmt(r.get('rotation_error_vs_reference_deg'), 1)} "
            f"({fmt(r.get('rotation_error_vs_reference_aligned_deg'), 1)})"
        )
        table.append(
            [
                photo, feats, f"{r['num_inliers']} / {r['num_correspondences']}",
                r.get("reprojection_error_px"), r.get("focal_px"),
                r.get("focal_error_vs_exif_pct"), r.get("focal_error_vs_reference_pct"),
                _pair(r, "position_error_vs_gps_horizontal_m", "position_error_vs_gps_vertical_m"),
                _pair(r, "position_error_vs_reference_horizontal_m",
                      "position_error_vs_reference_vertical_m"),
                _pair(r, "position_error_vs_reference_aligned_horizontal_m",
                      "position_error_vs_reference_aligned_vertical_m"),
                rot,
                f"{fmt(intr.get('cx'), 0)}, {fmt(intr.get('cy'), 0)}" if intr else "–",
                fmt(intr.get("k1"), 3) if intr else "–",
                f"{fmt(r.get('focal_sigma_px'), 1)} / {fmt(r.get('position_sigma_m'), 2)}",
                _verdict(r),
            ]
        )  # fmt: skip
    return markdown_table(headers, table, digits=1)


def markdown(doc: dict[str, Any]) -> str:
    """The report: the hold-out table, the diagnostic variant, the models, the notes."""
    exif = doc["exif_focal"]
    hold = doc["holdouts"]
    lines = [
        "# Lund hold-out: real photos localized with unknown intrinsics\n",
        f"{len(hold)} hold-out(s) of the 29 Lund photos (OpenSfM's `lund` data set); "
        "each localized from its pixels alone (no EXIF) with `localize_frame` defaults in a "
        "model of the other 28 built by `reconstruct_site`, then gated (`GateConfig()` "
        "defaults, its EXIF GPS as the catalog location). "
        f"EXIF focal {exif['focal_px']:.1f} px ({exif['source']}; read on the film "
        f"diagonal it would be {exif['focal_px_diagonal']:.1f} px). 'full' is the photo in "
        "the model of all 29 photos built with the same features and registered to GPS the "
        "same way (its focal as that model's bundle adjustment refined it from the EXIF "
        "prior); 'aligned' first maps "
        "the hold-out model onto the full one by the similarity that fits their common "
        "photos (rotation from their orientations, scale and shift from their centres), "
        "removing the two models' different GPS registrations. All models share "
        "one ENU origin. Errors are localized minus reference; h horizontal, v up. "
        "Reconstruction: " + "; ".join(f"{k}: {v}" for k, v in doc["config"].items()) + ".\n",
        holdout_table([(h["photo"], h["features"], h["result"]) for h in hold]),
    ]
    var = [(h["photo"], f"{h['features']}, {v}", r) for h in hold for v, r in h["variants"].items()]
    if var:
        lines += [
            "## Diagnostics: fewer free intrinsics, and the site's points held\n",
            "The same hold-outs and models. `centred`: `LocalizationConfig("
            "refine_principal_point=False, refine_tangential=False, refine_aspect=False)` "
            "(principal point at the centre, fx = fy, p1 = p2 = 0; k1, k2 refined). "
            "`focal_only`: also `refine_distortion=False` (one focal and the pose). "
            "`fixed_points`: `joint_refinement=False` (the one-image adjustment's camera, "
            "the site's points held).\n",
            holdout_table(var),
        ]
    models = [*doc["references"].values(), *[h["site"] for h in hold]]
    lines += [
        "## Models\n",
        markdown_table(
            [
                "model",
                "status",
                "images reg.",
                "points",
                "GPS RMSE h / v m",
                "same photos vs full, median / max h m",
                "alignment residual median / max m",
                "alignment residual median / max °",
                "alignment rot ° / scale",
                "build s wall / CPU",
            ],
            [
                [
                    Path(m["site_dir"]).name,
                    m["status"],
                    f"{m['images_registered']}/{m['images']}",
                    m["points"],
                    _pair(m, "registration_rmse_horizontal_m", "registration_rmse_vertical_m", 2),
                    _pair(m.get("agreement", {}), "median_horizontal_m", "max_horizontal_m", 2),
                    _pair(m.get("alignment", {}), "residual_median_m", "residual_max_m", 2),
                    _pair(
                        m.get("alignment", {}),
                        "rotation_residual_median_deg",
                        "rotation_residual_max_deg",
                        2,
                    ),
                    f"{fmt(m.get('alignment', {}).get('rotation_deg'), 2)} / "
                    f"{fmt(m.get('alignment', {}).get('scale'), 3)}",
                    f"{fmt(m['wall_s'], 0)} / {fmt(m['cpu_s'], 0)}"
                    + (" (reused)" if m["cached"] else ""),
                ]
                for m in models
            ],
            digits=1,
        ),
        "## Summary (medians of absolute errors)\n",
        markdown_table(
            [
                "run",
                "localized",
                "accepted",
                "f % vs EXIF",
                "f % vs full",
                "pos h m vs GPS",
                "pos h m vs full",
                "pos h / v m vs full, aligned",
                "rot ° vs full (aligned)",
                "full vs GPS h m, same photos",
            ],
            [
                [
                    k,
                    f"{s['localized']}/{s['holdouts']}",
                    f"{s['accepted']}/{s['holdouts']}",
                    s["median_abs_focal_error_vs_exif_pct"],
                    s["median_abs_focal_error_vs_reference_pct"],
                    s["median_abs_position_error_vs_gps_horizontal_m"],
                    s["median_abs_position_error_vs_reference_horizontal_m"],
                    _pair(
                        s,
                        "median_abs_position_error_vs_reference_aligned_horizontal_m",
                        "median_abs_position_error_vs_reference_aligned_vertical_m",
                        2,
                    ),
                    f"{fmt(s['median_abs_rotation_error_vs_reference_deg'], 2)} "
                    f"({fmt(s['median_abs_rotation_error_vs_reference_aligned_deg'], 2)})",
                    s["median_abs_reference_vs_gps_horizontal_m"],
                ]
                for k, s in doc["summary"].items()
            ],
            digits=2,
        ),
        "## Gate reasons\n",
    ]
    for h in hold:
        for v, r in [("default", h["result"]), *h["variants"].items()]:
            why = "; ".join(r["gate_reasons"]) or "none (accepted)"
            unreg = [x.split("/")[-1] for x in r.get("retrieved_unregistered", [])]
            if unreg and v == "default":
                why += (
                    f" [{len(unreg)} of {len(r['retrieved_views'])} retrieved views have no "
                    f"pose in the model: {', '.join(unreg)}]"
                )
            lines.append(f"- {h['photo']} ({h['features']}, {v}): {why}")
    lines.append(
        f"\nRun: {doc['total_wall_s'] / 60:.1f} min wall, {doc['total_cpu_s'] / 60:.1f} min "
        f"CPU (this process; cached models cost nothing); {doc['load_note']}; peak RSS "
        f"{doc['peak_rss_gib']:.1f} GiB.\n"
    )
    return "\n".join(lines) + "\n"


# --- main -----------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=LUND, help="the Lund local-provider folder")
    ap.add_argument("--n", type=int, default=5, help="photos to hold out")
    ap.add_argument("--features", default="sift", help="comma list: sift, aliked, xfeat")
    ap.add_argument(
        "--learned-holdouts", type=int, default=1, help="hold-outs measured with learned features"
    )
    ap.add_argument("--only", default="", help="comma list of photo ids to run (default: all)")
    ap.add_argument("--work", type=Path, default=WORK, help="site models (kept, reused)")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)

    from planetcal.tasks.imagery.providers.local import LocalProvider
    from planetcal.tasks.log import configure

    configure()
    code_version()  # the commit measured, fixed now (see benchmarks.common.code_version)
    # Import the measured modules now, so the provenance hashes below are of the code run
    # (others edit the tree; a module imported later could differ from the hash).
    import planetcal.tasks.localization.gates
    import planetcal.tasks.localization.localize
    import planetcal.tasks.sfm.features.learned
    import planetcal.tasks.sfm.reconstruct  # noqa: F401

    info = machine_info()
    before = info.get("load_avg_1_5_15")
    wall0, cpu0 = time.perf_counter(), time.process_time()
    records = sorted(LocalProvider(args.data).records, key=lambda r: r.image_id)
    if len(records) < args.n + 2:
        raise SystemExit(f"{args.data} has {len(records)} usable photos; need {args.n + 2}")
    by_id = {r.image_id: r for r in records}
    images = [(r, Path(str(r.uri))) for r in records]
    origin = common_origin(records)
    w0, h0 = int(records[0].width or 0), int(records[0].height or 0)
    exif = exif_focal(Path(str(records[0].uri)), w0, h0)
    feats_list = [f.strip() for f in args.features.split(",") if f.strip()]
    configs = {f: recon_config(f) for f in dict.fromkeys(["sift", *feats_list])}

    # The full model per feature set: each hold-out is compared with the model of all 29
    # photos built with its own features (SIFT's also decides which photos are held out).
    refs: dict[str, dict[str, Any]] = {}
    ref_poses: dict[str, dict[str, dict[str, Any]]] = {}

    def reference(feats: str) -> dict[str, dict[str, Any]]:
        if feats not in refs:
            ref = build_site(images, args.work / "sites" / f"{feats}-all", configs[feats], origin)
            ref["features"] = feats
            ref_poses[feats] = photo_poses(ref.pop("model"))
            refs[feats] = ref
            if ref["status"] != "ok":
                log.warning("the full %s model was rejected: %s", feats, ref["reason"])
        return ref_poses[feats]

    if not reference("sift"):
        raise SystemExit(f"the full SIFT Lund model was rejected: {refs['sift']['reason']}")
    chosen = choose_holdouts([r.image_id for r in records], set(ref_poses["sift"]), args.n)
    only = {x.strip() for x in args.only.split(",") if x.strip()}
    log.info("hold-outs: %s", ", ".join(chosen))

    doc: dict[str, Any] = {
        "data": str(args.data),
        "machine": info,
        "provenance": _provenance(),
        "origin": {"lat": origin.lat_deg, "lon": origin.lon_deg, "alt": origin.alt_m},
        "exif_focal": exif,
        "config": {
            f: f"default preset, {c.features.name} {c.features.max_keypoints} keypoints at "
            f"{c.features.resize_max} px" + (f", ratio {c.features.ratio}" if f == "sift" else "")
            for f, c in configs.items()
        },
        "localization": "LocalizationConfig() defaults; gates GateConfig()",
        "references": refs,
        "chosen": chosen,
        "holdouts": [],
    }
    plan: list[tuple[str, str]] = [("sift", p) for p in chosen]
    learned = [f for f in feats_list if f != "sift"]
    if learned and args.learned_holdouts > 0:
        mid = len(chosen) // 2
        lo = max(0, mid - args.learned_holdouts // 2)
        for f in learned:
            plan += [(f, p) for p in chosen[lo : lo + args.learned_holdouts]]
    if only:
        plan = [(f, p) for f, p in plan if p in only]

    def finish() -> dict[str, Any]:
        after = [round(x, 2) for x in os.getloadavg()]
        doc["load_after"] = after
        doc["load_note"] = load_note(before, after, info.get("cpu_count"))
        doc["total_wall_s"] = time.perf_counter() - wall0
        doc["total_cpu_s"] = time.process_time() - cpu0
        doc["peak_rss_gib"] = peak_rss_gib()
        doc["summary"] = summarize(doc["holdouts"])
        now = _provenance()["sha256"]
        doc["provenance"]["changed_during_run"] = [
            m for m, h in now.items() if h != doc["provenance"]["sha256"].get(m)
        ]
        write_result(
            args.out, "lund_holdout", doc, markdown(doc), config=configs,
            command=bench_command("lund_holdout", argv),
        )  # fmt: skip
        return doc

    for feats, photo in plan:
        rec = by_id[photo]
        rest = [(r, p) for r, p in images if r.image_id != photo]
        stem = Path(photo).stem
        site = build_site(rest, args.work / "sites" / f"{feats}-without-{stem}", configs[feats],
                          origin)  # fmt: skip
        site["features"] = feats
        model = site.pop("model")
        poses, ref = photo_poses(model), reference(feats)
        site["agreement"] = model_agreement(poses, ref)
        align, site["alignment"] = align_models(poses, ref)
        f_exif = exif_focal(Path(str(rec.uri)), int(rec.width or 0), int(rec.height or 0))
        variants: dict[str, dict[str, Any]] = {}
        for vname, vcfg in localization_variants().items():
            if model.status != "ok":
                break
            variants[vname] = localize_holdout(
                rec, model, origin, f_exif["focal_px"], ref.get(photo), align, vcfg
            )
            variants[vname]["exif_focal_px"] = f_exif["focal_px"]
        result = variants.pop("default", None) or {
            "ok": False, "reason": f"site model {model.status}: {model.reason}",
            "status": "failed", "gate_reasons": [f"site_model: {model.reason}"],
            "num_inliers": 0, "num_correspondences": 0,
        }  # fmt: skip
        log.info(
            "%s (%s): %s, %s inliers of %s, f %s px, pos err vs full %s m, reasons %s",
            photo, feats, result["status"], result["num_inliers"],
            result["num_correspondences"], fmt(result.get("focal_px")),
            fmt(result.get("position_error_vs_reference_horizontal_m"), 2),
            result["gate_reasons"],
        )  # fmt: skip
        doc["holdouts"].append(
            {"photo": photo, "features": feats, "site": site, "result": result,
             "variants": variants}
        )  # fmt: skip
        finish()  # after each hold-out, so a long run leaves its figures behind
    finish()
    sys.stdout.write(markdown(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
