"""The reconstructed site in metres: geo-registration to ENU, the capture height as a second
scale cue, and the road plane (orchestrating :mod:`planetcal.tasks.sfm.georegister` and
:mod:`planetcal.tasks.sfm.ground_plane` over a pycolmap model)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from planetcal.tasks.geo import EnuFrame, FloatArray
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.config import ReconstructionConfig
from planetcal.tasks.sfm.georegister import RegistrationResult, Sim3, register_to_enu, rescale_about
from planetcal.tasks.sfm.ground_plane import (
    PlaneFit,
    TrackRoad,
    blended_scale_factor,
    fit_ground_plane,
    height_agrees_with_gps,
    road_level,
    road_levels_under_track,
    road_plane_from_track,
)
from planetcal.tasks.sfm.inputs import _Image, _iso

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


def _plane_from_track_road(road: TrackRoad, pano_centres: FloatArray, fit: PlaneFit) -> PlaneFit:
    """The level road plane (ENU up) ``road.height`` below the panorama centres (M, 3)."""
    z_road = float(np.median(pano_centres[:, 2])) - road.height
    n = np.array([0.0, 0.0, 1.0])
    heights = [float(z - z_road) for z in pano_centres[:, 2]]
    return PlaneFit(
        True,
        "",
        n,
        -z_road,
        road.spread,
        road.support,
        max(fit.candidates, road.candidates),
        heights,
    )


def georegister_and_fit_plane(
    rec: Any,
    images: dict[str, _Image],
    group_of: dict[str, str],
    frame: EnuFrame,
    cfg: ReconstructionConfig,
    single_run_model: FloatArray | None = None,
) -> tuple[RegistrationResult, PlaneFit, dict[str, Any]]:
    """Register ``rec`` to ENU in place (transform applied), then fit the road plane and use
    the capture height as a second scale cue (panorama sites): measured on the road under
    the capture track when it has points there; the road plane is then level (the levelled
    panoramas' up) at that road height, else the RANSAC plane.

    ``single_run_model`` (K, 3), model frame: points the consistency filter removed because
    one capture run alone saw them. Where the consistent points hold no road level, they
    join them for the road level under the track (and for nothing else): where the runs
    cross a junction on different arms, the road right under each run's track is seen by
    that run alone, and a moving object stands above the road, never in it, so it cannot
    pass for the deepest level."""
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
    extra: dict[str, Any] = {}
    if is_pano.any():
        up_model = -np.mean(down_model[is_pano], axis=0)
        up_source = "levelled panoramas"
    else:
        up_model = -np.mean(down_model, axis=0) if len(down_model) else np.array([0.0, -1.0, 0.0])
        up_source = "upright photos (mean image-down axis)"
    up_model = up_model / max(np.linalg.norm(up_model), 1e-12)
    run_names = sorted({images[g].date for g in groups})
    runs = np.array([run_names.index(images[g].date) for g in groups], np.int64)
    # Phone GPS (photos) is metres worse than a capture vehicle's fused GPS and would only
    # pull the fit: with two or more registered panoramas they alone fix the transform and
    # the photos are placed by SfM (their GPS residuals are reported).
    fit = is_pano if int(is_pano.sum()) >= 2 else np.ones(len(groups), bool)
    extra["registration_positions"] = "panoramas" if not fit.all() else "all images"
    reg = register_to_enu(
        c_model[fit], gps[fit], up_model, cfg.georegistration, up_source, runs[fit]
    )
    if not reg.ok:
        return reg, PlaneFit(False, "not registered"), extra
    sim = reg.enu_from_model
    pts_model = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    pts = sim.apply(pts_model) if len(pts_model) else pts_model
    centres = sim.apply(c_model)
    pano_centres = centres[is_pano] if is_pano.any() else centres
    gcfg = (
        cfg.ground
        if not is_pano.any()
        else dataclasses.replace(cfg.ground, camera_height_m=cfg.camera_height_m)
    )
    plane = fit_ground_plane(pts, pano_centres, gcfg)
    extra["scale_gps"] = sim.scale
    # The capture track: consecutive panoramas of one run (by capture time).
    pano_groups = [g for g, p in zip(groups, is_pano, strict=True) if p]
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
    # The points the road level is measured on, in the model frame and in ENU (kept in
    # step with ``sim``).
    road_pts_model, road_pts = pts_model, pts
    levels = (
        road_levels_under_track(pts, pano_centres, segments, gcfg)
        if is_pano.any() and cfg.use_height_scale
        else []
    )
    road = road_level(levels, cfg.camera_height_m, sig_gps, gcfg.road_yield_ratio)
    if (
        road is None
        and is_pano.any()
        and cfg.use_height_scale
        and single_run_model is not None
        and len(single_run_model)
    ):
        # Only then: beside the consistent points, single-run points can smear a weak road
        # peak into spurious levels a decimetre deeper, and a pavement plane then wins.
        road_pts_model = np.concatenate([pts_model, np.asarray(single_run_model, float)])
        road_pts = sim.apply(road_pts_model)
        levels = road_levels_under_track(road_pts, pano_centres, segments, gcfg)
        road = road_level(levels, cfg.camera_height_m, sig_gps, gcfg.road_yield_ratio)
        if road is not None:
            extra["road_level_points"] = "with single-run points"
    run_of_pano = np.array([runs[groups.index(g)] for g in pano_groups], np.int64)
    sloped = (
        road_plane_from_track(pano_centres, run_of_pano, road, gcfg, road_pts, segments)
        if road is not None
        else None
    )
    if levels:
        extra["road_levels"] = [
            {"height": lv.height, "support": lv.support, "strength": lv.strength} for lv in levels
        ]
    plane_disagrees = False
    if (plane.ok or road is not None) and is_pano.any() and cfg.use_height_scale:
        # Second scale cue: the capture camera's known height above the road, measured on
        # the road right under the capture track when it has points there (the car drives
        # on it: no pavement), else on the fitted plane. Combine with the GPS scale by
        # inverse variance (relative sigmas).
        if road is not None:
            # The level's depth is vertical; the capture height stands along the normal.
            tilt_cos = float(sloped.normal[2]) if sloped is not None else 1.0
            h, sig_h = road.height * tilt_cos, road.sigma / road.height
            sig_agree = sig_h
        else:
            h = plane.camera_height_m
            sig_h = cfg.camera_height_sigma_m / cfg.camera_height_m
            # The fitted plane must pass the test a level under the track passes (the
            # capture height known to centimetres): the loose test let a pavement plane
            # 14 cm above the road pass, 6 % off a GPS scale good to 0.8 %, which put every
            # ground distance of its site off by that much.
            sig_agree = cfg.ground.road_systematic_m / max(h, 1e-6)
        factor_h = cfg.camera_height_m / h
        factor = blended_scale_factor(h, cfg.camera_height_m, sig_gps, sig_h)
        if not height_agrees_with_gps(h, cfg.camera_height_m, sig_gps, sig_agree):
            # The two cues disagree beyond their errors: the plane is likely not the road
            # (a pavement or car tops): keep the GPS scale.
            log.warning(
                "camera-height scale cue %.3f disagrees with GPS (sigma %.3f): not used",
                factor_h,
                sig_gps,
            )
            factor = 1.0
            plane_disagrees = road is None
        pivot = pano_centres.mean(axis=0)
        sim = rescale_about(sim, factor, pivot)
        extra.update(
            {
                "scale_height_factor": factor_h,
                "scale_height_source": "road under track" if road is not None else "plane",
                "scale_sigma_gps": sig_gps,
                "scale_sigma_height": sig_h,
                "scale_factor_applied": factor,
            }
        )
        reg.enu_from_model = sim
        pts = sim.apply(pts_model)
        road_pts = sim.apply(road_pts_model)
        centres = sim.apply(c_model)
        pano_centres = centres[is_pano]
        plane = fit_ground_plane(pts, pano_centres, gcfg)
        if road is not None:
            # The same level, measured again in the rescaled frame.
            again = road_levels_under_track(road_pts, pano_centres, segments, gcfg)
            want = road.height * factor
            near = [lv for lv in again if abs(lv.height - want) <= gcfg.road_window_m]
            road = min(near, key=lambda lv: abs(lv.height - want)) if near else None
            sloped = None
        if road is not None:
            sloped = road_plane_from_track(
                pano_centres, run_of_pano, road, gcfg, road_pts, segments
            )
            # Unless the capture track shows a significant slope, the levelled panoramas'
            # up is far better than a plane through a few dozen noisy road points
            # (hundredths of a degree against tenths): the road plane is level, at the
            # road's height under the track.
            plane = sloped or _plane_from_track_road(road, pano_centres, plane)
    if (
        is_pano.any()
        and cfg.use_height_scale
        and road is None
        and (plane_disagrees or not plane.ok)
    ):
        # Neither the track's road nor the fitted plane agrees with the GPS scale (the
        # fit found car roofs or paving, up to a metre above the road): the road is
        # where the capture camera's nominal height puts it, level. Its error is the GPS
        # scale's times that height plus the height's own uncertainty -- centimetres,
        # against the decimetres of a wrong surface.
        assumed = TrackRoad(cfg.camera_height_m, cfg.camera_height_sigma_m, 0, 0, 0.0)
        plane = _plane_from_track_road(assumed, pano_centres, plane)
        extra["plane_source"] = "nominal capture height (no surface agreed with the GPS scale)"
        log.warning("road plane from the nominal %.2f m capture height: %s",
                    cfg.camera_height_m, extra["plane_source"])  # fmt: skip
    elif road is not None:
        extra["plane_source"] = "road under the capture track" + (
            " (sloped)" if sloped is not None else ""
        )
    else:
        extra["plane_source"] = "plane fit"
    rec.transform(_sim3_to_pycolmap(sim))
    extra["centre_error_vs_gps_m"] = {
        g: float(np.linalg.norm(centres[i] - gps[i])) for i, g in enumerate(groups)
    }
    if (~is_pano).any():
        d_photo = np.linalg.norm((centres[~is_pano] - gps[~is_pano])[:, :2], axis=1)
        extra["photo_gps_rmse_horizontal_m"] = float(np.sqrt(np.mean(d_photo**2)))
    return reg, plane, extra
