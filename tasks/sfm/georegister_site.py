"""The reconstructed site in metres: geo-registration to ENU checked as a whole, the capture
height as a second scale cue per capture run, and the road plane (orchestrating
:mod:`planetcal.tasks.sfm.georegister`, :mod:`planetcal.tasks.sfm.site_checks` and
:mod:`planetcal.tasks.sfm.ground_plane` over a pycolmap model).

A panorama that the whole-site check finds misplaced (GPS, track or heading) is removed
from the model with its 3D points and the site registered again without it; the site is
rejected when the panoramas left are not a majority. The scale: each run whose capture
height is known (metadata or the user's setting) gives a cue from the road level under
its own track; the cues and the GPS scale are combined by inverse variance only when they
agree within their errors, else the registration fails with a reason starting ``scale:``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import chi2

from planetcal.tasks.geo import EnuFrame, FloatArray
from planetcal.tasks.imagery.panorama import split_view_name
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.config import ReconstructionConfig
from planetcal.tasks.sfm.georegister import RegistrationResult, Sim3, register_to_enu, rescale_about
from planetcal.tasks.sfm.ground_plane import (
    PlaneFit,
    TrackRoad,
    fit_ground_plane,
    height_agrees_with_gps,
    road_level,
    road_levels_under_track,
    road_plane_from_track,
)
from planetcal.tasks.sfm.inputs import _Image, _iso
from planetcal.tasks.sfm.site_checks import check_site, heading_offsets_deg, remove_groups

log = get_logger(__name__)


def _group_centres(rec: Any, group_of: dict[str, str]) -> tuple[list[str], FloatArray, FloatArray]:
    """Per registered group (panorama or photo): its centre (G, 3) and down direction (G, 3)
    in the model, averaged over its registered views (a rig's views share the centre)."""
    acc: dict[str, list[FloatArray]] = {}
    down: dict[str, list[FloatArray]] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        g = group_of[img.name]
        cfw = img.cam_from_world()
        R = np.asarray(cfw.rotation.matrix())
        acc.setdefault(g, []).append(np.asarray(img.projection_center()).ravel())
        down.setdefault(g, []).append(R.T @ np.array([0.0, 1.0, 0.0]))
    groups = sorted(acc)
    c = np.array([np.mean(acc[g], axis=0) for g in groups]) if groups else np.zeros((0, 3))
    d = np.array([np.mean(down[g], axis=0) for g in groups]) if groups else np.zeros((0, 3))
    return groups, c, d


def _sim3_to_pycolmap(sim: Sim3) -> Any:
    import pycolmap

    return pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t)


def _plane_from_depths(
    depths: FloatArray, pano_centres: FloatArray, fit: PlaneFit, like: TrackRoad
) -> PlaneFit:
    """The level road plane (ENU up) each centre's own depth (M,) below the panorama
    centres (M, 3); the figures of ``like`` (a road level) describe it."""
    z_road = float(np.median(pano_centres[:, 2] - depths))
    heights = [float(z - z_road) for z in pano_centres[:, 2]]
    return PlaneFit(
        True,
        "",
        np.array([0.0, 0.0, 1.0]),
        -z_road,
        like.spread,
        like.support,
        max(fit.candidates, like.candidates),
        heights,
    )


@dataclass
class _Positions:
    """The registered groups: names (G), model centres (G, 3), GPS in ENU (G, 3), whether
    each is a panorama (G,) and its capture run (G,), indices into ``run_names``."""

    groups: list[str]
    c_model: FloatArray
    gps: FloatArray
    is_pano: np.ndarray
    runs: np.ndarray
    run_names: list[str]


def _positions(
    rec: Any, images: dict[str, _Image], group_of: dict[str, str], frame: EnuFrame
) -> tuple[_Positions, FloatArray, str]:
    groups, c_model, down_model = _group_centres(rec, group_of)
    gps = np.array(
        [
            frame.enu_from_wgs84(
                images[g].record.lat, images[g].record.lon, images[g].record.alt or frame.alt_m
            )[0]
            for g in groups
        ]
    ).reshape(-1, 3)
    is_pano = np.array([images[g].kind == "panorama" for g in groups], bool)
    if is_pano.any():
        up_model = -np.mean(down_model[is_pano], axis=0)
        up_source = "levelled panoramas"
    else:
        up_model = -np.mean(down_model, axis=0) if len(down_model) else np.array([0.0, -1.0, 0.0])
        up_source = "upright photos (mean image-down axis)"
    up_model = up_model / max(np.linalg.norm(up_model), 1e-12)
    run_names = sorted({images[g].date for g in groups})
    runs = np.array([run_names.index(images[g].date) for g in groups], np.int64)
    return _Positions(groups, c_model, gps, is_pano, runs, run_names), up_model, up_source


def _register_checked(
    rec: Any,
    images: dict[str, _Image],
    group_of: dict[str, str],
    frame: EnuFrame,
    cfg: ReconstructionConfig,
) -> tuple[RegistrationResult, _Positions, dict[str, Any]]:
    """Register, check every panorama (:func:`planetcal.tasks.sfm.site_checks.check_site`),
    remove the worst failing one from ``rec`` and register again, until all pass or the
    panoramas left are no longer a strict majority (``min_inlier_fraction``) of those
    registered at first (then ``ok=False``)."""
    gcfg = cfg.georegistration
    removed: dict[str, dict[str, Any]] = {}
    checks: dict[str, dict[str, Any]] = {}
    n_checked = 0
    heading_median = float("nan")
    while True:
        pos, up_model, up_source = _positions(rec, images, group_of, frame)
        # Phone GPS (photos) is metres worse than a capture vehicle's fused GPS and would
        # only pull the fit: with two or more registered panoramas they alone fix the
        # transform and the photos are placed by SfM (their GPS residuals are reported).
        fit = pos.is_pano if int(pos.is_pano.sum()) >= 2 else np.ones(len(pos.groups), bool)
        reg = register_to_enu(
            pos.c_model[fit], pos.gps[fit], up_model, gcfg, up_source, pos.runs[fit]
        )
        if not reg.ok or int(pos.is_pano.sum()) < 2:
            break
        fi = np.flatnonzero(fit)
        n_checked = n_checked or len(fi)
        names = [pos.groups[i] for i in fi]
        order = sorted(
            range(len(fi)),
            key=lambda k: (images[names[k]].date, _iso(images[names[k]].record) or ""),
        )
        # The cut applied the metadata heading: view j should look at its ring azimuth.
        azimuth_of_view: dict[str, float] = {}
        for img in rec.images.values():
            j, _ = split_view_name(img.name)
            g = group_of.get(img.name)
            if j is not None and g in images and images[g].record.heading_deg is not None:
                azimuth_of_view[img.name] = cfg.cut.view_azimuth_deg(j)
        headings = heading_offsets_deg(rec, group_of, names, reg.enu_from_model, azimuth_of_view)
        check = check_site(
            names,
            reg.enu_from_model.apply(pos.c_model[fi]),
            pos.gps[fi],
            pos.runs[fi],
            order,
            headings,
            reg.per_run_bias,
            gcfg,
            float(np.degrees(reg.scale_rel_sigma)) if np.isfinite(reg.scale_rel_sigma) else 0.0,
        )
        heading_median = check.heading_median_offset_deg
        if check.site_failure:
            reg.ok, reg.reason = False, check.site_failure
            checks = {p.group: p.to_dict() for p in check.panoramas}
            break
        checks = {p.group: p.to_dict() for p in check.panoramas}
        inliers = set(reg.inliers)
        worst = check.worst({names[k] for k in range(len(fi)) if k not in inliers})
        if worst is None:
            break
        log.warning("panorama %s removed from the model: %s", worst.group, worst.failure)
        removed[worst.group] = dict(worst.to_dict(), removed=True)
        remove_groups(rec, {worst.group}, group_of)
        kept = n_checked - len(removed)
        if kept <= gcfg.min_inlier_fraction * n_checked:
            reg.ok = False
            reg.reason = (
                f"only {kept} of {n_checked} panoramas agree with their GPS under the GPS "
                f"error model (need more than {gcfg.min_inlier_fraction:.0%}); failing: "
                + "; ".join(f"{g}: {d['failure']}" for g, d in removed.items())
            )
            checks.pop(worst.group, None)
            break
    fraction = (
        (n_checked - len(removed)) / n_checked
        if n_checked
        else len(reg.inliers) / max(1, int(fit.sum()))
    )
    doc: dict[str, Any] = {
        "registration_positions": "panoramas" if not fit.all() else "all images",
        "gps_inlier_fraction": fraction,
        "panoramas_checked": n_checked,
        "panorama_checks": dict(checks, **removed),
        "removed_panoramas": {g: d["failure"] for g, d in removed.items()},
        "heading_median_offset_deg": heading_median,
    }
    return reg, pos, doc


@dataclass
class RunHeight:
    """One capture run's camera height above the road (metres): the known one and where it
    came from (``metadata``, ``config`` or ``unknown``), and the one measured."""

    known_m: float = float("nan")
    known_sigma_m: float = float("nan")
    source: str = "unknown"
    road: TrackRoad | None = None
    measured_m: float = float("nan")
    measured_sigma_m: float = float("nan")
    agrees: bool | None = None
    panoramas: list[str] = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "known_m": self.known_m,
            "known_sigma_m": self.known_sigma_m,
            "source": self.source,
            "measured_m": self.measured_m,
            "measured_sigma_m": self.measured_sigma_m,
            "agrees": self.agrees,
            "panoramas": self.panoramas,
        }


def _float_or_nan(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return x if np.isfinite(x) and x > 0 else float("nan")


def known_run_heights(
    images: dict[str, _Image], pano_groups: list[str], cfg: ReconstructionConfig
) -> dict[str, RunHeight]:
    """Per capture run (date) of ``pano_groups``: the capture camera's known height from
    the provider's metadata (median of its panoramas'), else ``cfg.camera_height_m`` when
    set, else unknown (see :class:`ReconstructionConfig`)."""
    out: dict[str, RunHeight] = {}
    for run in sorted({images[g].date for g in pano_groups}):
        mine = [images[g].record.extra for g in pano_groups if images[g].date == run]
        hs = [_float_or_nan(e.get("capture_height_m")) for e in mine]
        ss = [_float_or_nan(e.get("capture_height_sigma_m")) for e in mine]
        hs_ok = [h for h in hs if np.isfinite(h)]
        ss_ok = [s for s in ss if np.isfinite(s)]
        if hs_ok:
            sig = float(np.median(ss_ok)) if ss_ok else cfg.capture_height_sigma_m
            out[run] = RunHeight(float(np.median(hs_ok)), sig, "metadata")
        elif cfg.camera_height_m is not None:
            out[run] = RunHeight(cfg.camera_height_m, cfg.camera_height_sigma_m, "config")
        else:
            out[run] = RunHeight()
        out[run].panoramas = [g for g in pano_groups if images[g].date == run]
    return out


def combine_scale_cues(
    cues: list[tuple[float, float]], sig_gps: float, false_alarm: float
) -> tuple[float, float, bool, float]:
    """The GPS scale (factor 1, relative sigma ``sig_gps``) and the height cues (factor,
    relative sigma) combined by inverse variance: (factor, its relative sigma, whether all
    agree, their chi-square about the combined factor). They agree when that chi-square
    (``len(cues)`` degrees of freedom) is within its quantile at ``false_alarm`` and each
    cue is within it of the GPS scale alone."""
    f = np.array([1.0] + [c for c, _ in cues])
    s = np.array([sig_gps] + [sg for _, sg in cues])
    w = 1.0 / s**2
    factor = float(np.sum(w * f) / np.sum(w))
    x2 = float(np.sum(w * (f - factor) ** 2))
    limit = float(chi2.isf(false_alarm, max(1, len(cues))))
    each = all((c - 1.0) ** 2 / (sg**2 + sig_gps**2) <= chi2.isf(false_alarm, 1) for c, sg in cues)
    return factor, float(1.0 / np.sqrt(np.sum(w))), bool(x2 <= limit and each), x2


def run_road(
    pts: FloatArray,
    extra_pts: FloatArray | None,
    centres: FloatArray,
    segs: list[tuple[int, int]],
    rh: RunHeight,
    cfg: ReconstructionConfig,
    sig_gps: float,
) -> tuple[TrackRoad | None, list[TrackRoad]]:
    """The road under one run's track: with a known height, the deepest level that agrees
    with the GPS scale (:func:`road_level`; the single-run points ``extra_pts`` join the
    consistent ``pts`` when those alone give none), and every level found (for the report
    when none agrees); with an unknown one, the deepest level at least half the strongest's
    density in ``cfg.unknown_height_band_m``."""
    known = rh.source != "unknown"
    gcfg = dataclasses.replace(
        cfg.ground, camera_height_m=rh.known_m if known else cfg.nominal_camera_height_m
    )
    band = None if known else cfg.unknown_height_band_m
    tries = (
        [pts]
        if extra_pts is None or not len(extra_pts)
        else [pts, np.concatenate([pts, extra_pts])]
    )
    found: list[TrackRoad] = []
    for p in tries:
        levels = road_levels_under_track(p, centres, segs, gcfg, band)
        found = found or levels
        if not known:
            strong = [lv for lv in levels if lv.strength >= 0.5]
            if strong:
                return strong[0], levels
            continue
        road = road_level(
            levels, rh.known_m, sig_gps, gcfg.road_yield_ratio, rh.known_sigma_m / rh.known_m
        )
        if road is not None:
            return road, levels
    return None, found


def _subset(keep: list[int], segments: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The ``segments`` (index pairs) between members of ``keep``, renumbered into it."""
    local = {k: i for i, k in enumerate(keep)}
    return [(local[a], local[b]) for a, b in segments if a in local and b in local]


def georegister_and_fit_plane(
    rec: Any,
    images: dict[str, _Image],
    group_of: dict[str, str],
    frame: EnuFrame,
    cfg: ReconstructionConfig,
    single_run_model: FloatArray | None = None,
) -> tuple[RegistrationResult, PlaneFit, dict[str, Any]]:
    """Register ``rec`` to ENU in place (transform applied; panoramas the whole-site check
    rejects removed), then fit the road plane and use each run's known capture height as a
    second scale cue (panorama sites): measured on the road under that run's track; the
    road plane is then level (the levelled panoramas' up) or the track's slope at those
    road depths, else the RANSAC plane. ``extra["scale"]`` reports the cues.

    ``single_run_model`` (K, 3), model frame: points the consistency filter removed because
    one capture run alone saw them. Where the consistent points hold no road level, they
    join them for the road level under the track (and for nothing else): where the runs
    cross a junction on different arms, the road right under each run's track is seen by
    that run alone, and a moving object stands above the road, never in it, so it cannot
    pass for the deepest level."""
    reg, pos, extra = _register_checked(rec, images, group_of, frame, cfg)
    if not reg.ok:
        return reg, PlaneFit(False, "not registered"), extra
    groups, c_model, gps, is_pano = pos.groups, pos.c_model, pos.gps, pos.is_pano
    sim = reg.enu_from_model
    pts_model = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    pts = sim.apply(pts_model) if len(pts_model) else pts_model
    centres = sim.apply(c_model)
    pano_centres = centres[is_pano] if is_pano.any() else centres
    pano_groups = [g for g, p in zip(groups, is_pano, strict=True) if p]
    heights = known_run_heights(images, pano_groups, cfg) if is_pano.any() else {}
    known_hs = [rh.known_m for rh in heights.values() if rh.source != "unknown"]
    gcfg = (
        cfg.ground
        if not is_pano.any()
        else dataclasses.replace(
            cfg.ground,
            camera_height_m=float(np.median(known_hs)) if known_hs else cfg.nominal_camera_height_m,
        )
    )
    plane = fit_ground_plane(pts, pano_centres, gcfg)
    extra["scale_gps"] = sim.scale
    # The capture track: consecutive panoramas of one run (by capture time).
    order = sorted(
        range(len(pano_groups)),
        key=lambda k: (images[pano_groups[k]].date, _iso(images[pano_groups[k]].record) or ""),
    )
    segments = [
        (a, b)
        for a, b in zip(order, order[1:], strict=False)
        if images[pano_groups[a]].date == images[pano_groups[b]].date
    ]
    sig_gps = reg.scale_rel_sigma if np.isfinite(reg.scale_rel_sigma) else 0.05
    sig_gps = max(sig_gps, 1e-3)
    single = (
        sim.apply(np.asarray(single_run_model, float))
        if single_run_model is not None and len(single_run_model)
        else None
    )
    run_of_pano = np.array([pos.runs[groups.index(g)] for g in pano_groups], np.int64)
    members = {
        run: [k for k, g in enumerate(pano_groups) if images[g].date == run] for run in heights
    }
    scale: dict[str, Any] = {
        "gps_factor_rel_sigma": sig_gps,
        "applied_factor": 1.0,
        "final_rel_sigma": sig_gps,
        "cues_agree": None,
        "cue_source": "none",
    }
    extra["scale"] = scale
    use_height = bool(is_pano.any() and cfg.use_height_scale)
    disagree: list[str] = []
    for run, rh in heights.items() if use_height else ():
        k = members[run]
        road, levels = run_road(
            pts, single, pano_centres[k], _subset(k, segments), rh, cfg, sig_gps
        )
        rh.road = road
        if road is None and levels and rh.source != "unknown":
            near = min(levels, key=lambda lv: abs(lv.height - rh.known_m))
            rh.measured_m, rh.measured_sigma_m, rh.agrees = near.height, near.sigma, False
            disagree.append(
                f"run {run}: the road under its track puts the capture camera "
                f"{near.height:.2f} m up, a scale factor of {rh.known_m / near.height:.3f} from "
                f"its {rh.source} height {rh.known_m:.2f} +/- {rh.known_sigma_m:.2f} m, where "
                f"the GPS scale is 1 +/- {sig_gps:.3f}"
            )
    with_road = [run for run, rh in heights.items() if rh.road is not None]
    roads = [lv for lv in (heights[run].road for run in with_road) if lv is not None]
    idx_road = [k for run in with_road for k in members[run]]

    def depths_of(idx: list[int], factor: float = 1.0) -> FloatArray:
        d = {run: lv.height * factor for run, lv in zip(with_road, roads, strict=True)}
        return np.array([d[images[pano_groups[k]].date] for k in idx])

    def sloped_plane(factor: float = 1.0) -> PlaneFit | None:
        if not idx_road:
            return None
        like = max(roads, key=lambda lv: lv.support)
        return road_plane_from_track(
            pano_centres[idx_road],
            run_of_pano[idx_road],
            dataclasses.replace(like, height=like.height * factor),
            gcfg,
            pts,
            _subset(idx_road, segments),
            heights=depths_of(idx_road, factor),
        )

    sloped = sloped_plane()
    tilt_cos = float(sloped.normal[2]) if sloped is not None else 1.0
    cues: list[tuple[str, float, float]] = []
    for run in with_road:
        rh, road = heights[run], heights[run].road
        assert road is not None
        # The level's depth is vertical; the capture height stands along the normal.
        h = road.height * tilt_cos
        rh.measured_m = h
        rh.measured_sigma_m = float(np.hypot(road.sigma, h * sig_gps))
        if rh.source != "unknown":
            rh.agrees = True
            sig_r = float(np.hypot(road.sigma / road.height, rh.known_sigma_m / rh.known_m))
            cues.append((run, rh.known_m / h, sig_r))
    plane_cue_failed = False
    if use_height and not cues and not disagree and plane.ok and known_hs:
        # No road level under any track: the fitted plane is the cue, and it must pass the
        # test a level under the track passes (the capture height known to centimetres):
        # the loose test let a pavement plane 14 cm above the road pass, 6 % off a GPS
        # scale good to 0.8 %. A plane that fails is taken for a pavement or car roofs,
        # not the road (no cue, no rejection): the road is put at the known heights.
        for run, rh in heights.items():
            if rh.source == "unknown":
                continue
            h = float(np.median([plane.camera_heights_m[k] for k in members[run]]))
            rh.measured_m = h
            sig_agree = cfg.ground.road_systematic_m / max(h, 1e-6)
            rh.agrees = height_agrees_with_gps(h, rh.known_m, sig_gps, sig_agree)
            if rh.agrees:
                sig_r = float(np.hypot(sig_agree, rh.known_sigma_m / rh.known_m))
                cues.append((run, rh.known_m / h, sig_r))
            else:
                plane_cue_failed = True
        if plane_cue_failed:
            cues = []
            log.warning("the fitted road plane disagrees with the GPS scale: not the road")
        scale["cue_source"] = "plane fit" + (
            " (disagrees: not the road)" if plane_cue_failed else ""
        )
    elif cues or disagree:
        scale["cue_source"] = "road under each run's track"
    scale["runs"] = {run: rh.to_dict() for run, rh in heights.items()}
    if disagree:
        reg.ok = False
        reg.reason = "scale: " + "; ".join(disagree)
        scale["cues_agree"] = False
        return reg, PlaneFit(False, "scale cues disagree"), extra
    factor = 1.0
    if cues:
        factor, final_sig, agree, x2 = combine_scale_cues(
            [(c, s) for _, c, s in cues], sig_gps, cfg.georegistration.check_false_alarm
        )
        scale.update(
            {
                "cues": {run: {"factor": c, "rel_sigma": s} for run, c, s in cues},
                "cues_agree": agree,
                "chi2": x2,
            }
        )
        if not agree:
            reg.ok = False
            reg.reason = (
                "scale: the capture-height cues and the GPS scale disagree: "
                + ", ".join(f"run {run} {c:.3f} +/- {s:.3f}" for run, c, s in cues)
                + f" against GPS 1 +/- {sig_gps:.3f} (chi-square {x2:.1f})"
            )
            return reg, PlaneFit(False, "scale cues disagree"), extra
        scale["applied_factor"], scale["final_rel_sigma"] = factor, final_sig
        pivot = pano_centres.mean(axis=0)
        sim = rescale_about(sim, factor, pivot)
        reg.enu_from_model = sim
        pts = sim.apply(pts_model)
        centres = sim.apply(c_model)
        pano_centres = centres[is_pano]
        plane = fit_ground_plane(pts, pano_centres, gcfg)
    extra["scale_factor_applied"] = factor
    extra["scale_sigma_gps"] = sig_gps
    if cues:
        extra["scale_height_source"] = (
            "plane" if scale["cue_source"].startswith("plane") else "road under track"
        )
    if idx_road and not plane_cue_failed:
        # Scaling about any pivot scales every depth below the track by the factor.
        sloped = sloped_plane(factor)
        like = max(roads, key=lambda lv: lv.support)
        # Unless the capture track shows a significant slope, the levelled panoramas' up
        # is far better than a plane through a few dozen noisy road points (hundredths of
        # a degree against tenths): the road plane is level at each run's road depth.
        plane = sloped or _plane_from_depths(
            depths_of(idx_road, factor), pano_centres[idx_road], plane, like
        )
        extra["plane_source"] = "road under the capture track" + (
            " (sloped)" if sloped is not None else ""
        )
    elif use_height and known_hs and (plane_cue_failed or not plane.ok):
        # The road is where the capture cameras' known heights put it, level: its error is
        # the GPS scale's times that height plus the height's own -- centimetres, against
        # the decimetres of a wrong surface.
        idx = [k for run, rh in heights.items() if rh.source != "unknown" for k in members[run]]
        depth = np.array([heights[images[pano_groups[k]].date].known_m for k in idx])
        sig = float(np.median([heights[images[pano_groups[k]].date].known_sigma_m for k in idx]))
        plane = _plane_from_depths(
            depth, pano_centres[idx], plane, TrackRoad(float(np.median(depth)), sig, 0, 0, 0.0)
        )
        extra["plane_source"] = "known capture height (no surface agreed with the GPS scale)"
        log.warning("road plane from the known capture heights: %s", extra["plane_source"])
    else:
        extra["plane_source"] = "plane fit"
    if plane.ok and use_height:
        # Runs without a known height: their height estimated from the plane (reported).
        for run, rh in heights.items():
            if rh.source == "unknown" and rh.road is None:
                h = float(np.median(pano_centres[members[run]] @ plane.normal + plane.d))
                rh.measured_m = h
                rh.measured_sigma_m = float(np.hypot(plane.rmse_m, h * sig_gps))
        scale["runs"] = {run: rh.to_dict() for run, rh in heights.items()}
    rec.transform(_sim3_to_pycolmap(sim))
    extra["centre_error_vs_gps_m"] = {
        g: float(np.linalg.norm(centres[i] - gps[i])) for i, g in enumerate(groups)
    }
    if (~is_pano).any():
        d_photo = np.linalg.norm((centres[~is_pano] - gps[~is_pano])[:, :2], axis=1)
        extra["photo_gps_rmse_horizontal_m"] = float(np.sqrt(np.mean(d_photo**2)))
    return reg, plane, extra
