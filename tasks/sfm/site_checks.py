"""Whole-site checks after geo-registration: every panorama against its GPS, its heading
and its capture run's track, under the GPS error model (DESIGN.md, "Error budget").

GPS error is a bias shared by one capture run plus jitter between its positions
(:class:`planetcal.tasks.sfm.georegister.GeoRegistrationConfig`). So a panorama's residual
(its registered centre minus its GPS, horizontal) is tested after removing its run's bias as
the *other* panoramas of the run estimate it (their median residual, robust to one more
outlier), against jitter, the SfM's own placement noise and the bias estimate's own error;
a panorama alone in its run carries the full bias. Under the independent-error model
(chosen by the registration when the residuals favour it) every position carries the full
sigma. The test is chi-square with 2 degrees of freedom at ``cfg.check_false_alarm``.

Mirror and flip failures: a panorama placed on the opposite leg of a symmetric crossroads
is tens of metres from its GPS (the residual test) and out of step with its run's track
(consecutive captures of a run, in capture-time order, must step as their GPS steps; the
run's bias cancels in a step); a flipped rig sits where its GPS says but turned ~180 deg:
its reconstructed yaw is compared with its metadata heading, about the site's median
offset (a common offset is the registration's yaw or a provider convention, not a flip).

Everything is in the site's ENU metres; angles in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from planetcal.tasks.geo import FloatArray
from planetcal.tasks.log import get_logger
from planetcal.tasks.sfm.georegister import GeoRegistrationConfig, Sim3

log = get_logger(__name__)


@dataclass
class PanoramaCheck:
    """The checks of one panorama; residuals in metres, angles in degrees.

    ``normalised``: the residual after the run's bias over its sigma (a Mahalanobis
    distance, 2 degrees of freedom); ``limit``: the normalised value the test allows.
    """

    group: str
    run: int
    residual_m: float
    normalised: float
    limit: float
    heading_offset_deg: float = float("nan")
    heading_normalised: float = float("nan")
    heading_limit: float = float("nan")
    track_normalised: float = float("nan")
    failure: str = ""
    # How far past its test the worst failing check is (statistic over its limit).
    excess: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "run": self.run,
            "residual_m": self.residual_m,
            "normalised_residual": self.normalised,
            "limit": self.limit,
            "heading_offset_deg": self.heading_offset_deg,
            "heading_normalised": self.heading_normalised,
            "track_normalised": self.track_normalised,
            "failure": self.failure,
        }


@dataclass
class SiteCheck:
    """The checks of a registered site: per panorama, in the order given."""

    panoramas: list[PanoramaCheck] = field(default_factory=list)
    heading_median_offset_deg: float = float("nan")
    # Set when the site as a whole fails (its registered yaw against the headings).
    site_failure: str = ""

    @property
    def failing(self) -> list[PanoramaCheck]:
        return [p for p in self.panoramas if p.failure]

    def worst(self, outside_fit: set[str]) -> PanoramaCheck | None:
        """The failing panorama to remove first: one the registration's fit left out,
        then the one furthest past its test, then the largest raw residual (two panoramas
        of a run of two fail each other's test by the same amount)."""
        bad = self.failing
        if not bad:
            return None
        return max(bad, key=lambda p: (p.group in outside_fit, p.excess, p.residual_m))


def chi2_limit(dof: int, false_alarm: float) -> float:
    """The normalised distance (square root of the chi-square quantile) a test with
    ``dof`` degrees of freedom allows at the false-alarm rate ``false_alarm``."""
    return float(np.sqrt(chi2.isf(false_alarm, dof)))


def _wrap_deg(a: NDArray[np.floating[Any]] | float) -> Any:
    return (np.asarray(a, float) + 180.0) % 360.0 - 180.0


def circular_median_deg(angles: FloatArray) -> float:
    """The angle (degrees) among ``angles`` (N,) minimising the summed circular distance."""
    a = np.asarray(angles, float)
    if len(a) == 0:
        return float("nan")
    cost = np.abs(_wrap_deg(a[:, None] - a[None, :])).sum(axis=1)
    return float(a[int(np.argmin(cost))])


def gps_residuals(
    pred_xy: FloatArray,
    gps_xy: FloatArray,
    runs: NDArray[np.int64],
    per_run_bias: bool,
    cfg: GeoRegistrationConfig,
) -> tuple[FloatArray, FloatArray]:
    """Raw horizontal residuals (N,) in metres and normalised residuals (N,) of registered
    centres ``pred_xy`` (N, 2) against GPS ``gps_xy`` (N, 2), capture runs ``runs`` (N,)."""
    r = np.asarray(pred_xy, float) - np.asarray(gps_xy, float)
    runs = np.asarray(runs, np.int64)
    local = cfg.jitter_sigma_m**2 + cfg.sfm_sigma_m**2
    full = cfg.run_bias_sigma_m**2 + local
    norm = np.empty(len(r))
    for i in range(len(r)):
        others = np.flatnonzero((runs == runs[i]) & (np.arange(len(r)) != i))
        if per_run_bias and len(others):
            bias = np.median(r[others], axis=0)
            # A median's variance is pi/2 of a mean's beyond two values.
            eff = 1.0 if len(others) <= 2 else np.pi / 2.0
            var = local * (1.0 + eff / len(others))
        else:
            bias, var = np.zeros(2), full
        norm[i] = float(np.linalg.norm(r[i] - bias) / np.sqrt(var))
    return np.linalg.norm(r, axis=1), norm


def track_steps(
    pred_xy: FloatArray,
    gps_xy: FloatArray,
    runs: NDArray[np.int64],
    order: list[int],
    per_run_bias: bool,
    cfg: GeoRegistrationConfig,
) -> list[tuple[int, int, float, float]]:
    """Consecutive captures of each run (``order``: indices in capture-time order): per
    step ``(a, b, normalised, spacing ratio)``, where ``normalised`` is the difference of
    the reconstructed step and the GPS step over its sigma (2 degrees of freedom; the run's
    bias cancels) and the spacing ratio is reconstructed over GPS step length (negative
    when the reconstructed step runs against the GPS order)."""
    p = np.asarray(pred_xy, float)
    g = np.asarray(gps_xy, float)
    runs = np.asarray(runs, np.int64)
    var = 2.0 * (cfg.jitter_sigma_m**2 + cfg.sfm_sigma_m**2)
    if not per_run_bias:
        var += 2.0 * cfg.run_bias_sigma_m**2
    out = []
    for a, b in zip(order, order[1:], strict=False):
        if runs[a] != runs[b]:
            continue
        d_rec, d_gps = p[b] - p[a], g[b] - g[a]
        n = float(np.linalg.norm(d_rec - d_gps) / np.sqrt(var))
        length = float(np.linalg.norm(d_gps))
        ratio = float(d_rec @ d_gps / length**2) if length > 1e-6 else float("nan")
        out.append((a, b, n, ratio))
    return out


def heading_offsets_deg(
    rec: Any,
    group_of: dict[str, str],
    groups: list[str],
    enu_from_model: Sim3,
    azimuth_of_view: dict[str, float],
) -> FloatArray:
    """Per group (G,): the circular mean over its registered views of (reconstructed
    compass azimuth of the view's optical axis in ENU) minus (the azimuth it was cut at
    from the metadata heading, ``azimuth_of_view`` by view name; views not in it are
    skipped), degrees in [-180, 180); NaN for a group with no such view."""
    sums: dict[str, complex] = {}
    for img in rec.images.values():
        if not img.has_pose or img.name not in azimuth_of_view:
            continue
        axis_model = np.asarray(img.cam_from_world().rotation.matrix())[2]
        axis = enu_from_model.R @ axis_model
        if np.hypot(axis[0], axis[1]) < 1e-3:
            continue
        az = float(np.degrees(np.arctan2(axis[0], axis[1])))
        d = np.radians(az - azimuth_of_view[img.name])
        g = group_of[img.name]
        sums[g] = sums.get(g, 0j) + complex(np.exp(1j * d))
    return np.array(
        [float(_wrap_deg(np.degrees(np.angle(sums[g])))) if g in sums else np.nan for g in groups]
    )


def check_site(
    groups: list[str],
    pred: FloatArray,
    gps: FloatArray,
    runs: NDArray[np.int64],
    order: list[int],
    heading_offset_deg: FloatArray,
    per_run_bias: bool,
    cfg: GeoRegistrationConfig,
    yaw_sigma_deg: float = 0.0,
) -> SiteCheck:
    """Check panoramas ``groups`` (N) with registered centres ``pred`` (N, 3) and GPS
    ``gps`` (N, 3) in ENU, capture runs ``runs`` (N,), capture-time ``order`` (indices) and
    heading offsets (N,) degrees (NaN: no heading); see the module docstring.
    ``yaw_sigma_deg``: the registration's own yaw sigma, for the site-level heading test
    (a majority placed point-mirrored across a crossing is a consistent similarity, turned
    180 deg: only the headings tell)."""
    pred_xy, gps_xy = np.asarray(pred, float)[:, :2], np.asarray(gps, float)[:, :2]
    raw, norm = gps_residuals(pred_xy, gps_xy, runs, per_run_bias, cfg)
    lim2 = chi2_limit(2, cfg.check_false_alarm)
    lim1 = chi2_limit(1, cfg.check_false_alarm)
    out = SiteCheck(
        [
            PanoramaCheck(g, int(runs[i]), float(raw[i]), float(norm[i]), lim2)
            for i, g in enumerate(groups)
        ]
    )
    for i, pc in enumerate(out.panoramas):
        if norm[i] > lim2:
            pc.failure = (
                f"gps: {raw[i]:.1f} m from its GPS, {norm[i]:.1f} sigma under the GPS error "
                f"model (limit {lim2:.1f})"
            )
            pc.excess = float(norm[i] / lim2)
    # The track: a panorama is out of step when every step to its neighbours fails and
    # the failure is its own (an end of a run whose neighbour steps well on the other side).
    steps = track_steps(pred_xy, gps_xy, runs, order, per_run_bias, cfg)
    by_pano: dict[int, list[tuple[float, float]]] = {}
    for a, b, n, ratio in steps:
        by_pano.setdefault(a, []).append((n, ratio))
        by_pano.setdefault(b, []).append((n, ratio))
    for i, mine in by_pano.items():
        out.panoramas[i].track_normalised = max(n for n, _ in mine)
        if not all(n > lim2 for n, _ in mine):
            continue
        if len(mine) == 1:
            nb = next(b if a == i else a for a, b, _, _ in steps if i in (a, b))
            if not any(n <= lim2 for n, _ in by_pano.get(nb, [])):
                continue
        pc = out.panoramas[i]
        worst = min(mine, key=lambda s: s[0])
        excess = float(worst[0] / lim2)
        if excess > pc.excess:
            pc.excess = excess
            order_word = "against the GPS order" if worst[1] < 0 else "out of step"
            pc.failure = (
                f"track: {order_word} with its run's neighbours (step {worst[0]:.1f} sigma "
                f"off the GPS step, limit {lim2:.1f}; spacing ratio {worst[1]:.2f})"
            )
    known = np.isfinite(heading_offset_deg)
    if known.sum() >= 2:
        centre = circular_median_deg(heading_offset_deg[known])
        out.heading_median_offset_deg = centre
        sigma = float(np.hypot(cfg.heading_sigma_deg, cfg.sfm_yaw_sigma_deg))
        # A median's sigma is about 1.25 / sqrt(n) of one value's.
        site_sigma = float(
            np.linalg.norm(
                [1.25 * sigma / np.sqrt(known.sum()), yaw_sigma_deg, cfg.heading_common_sigma_deg]
            )
        )
        if abs(centre) > lim1 * site_sigma:
            out.site_failure = (
                f"heading: the registered site is turned {centre:+.1f} deg from its "
                f"panoramas' metadata headings (median of {int(known.sum())}; limit "
                f"{lim1 * site_sigma:.1f} deg): mirrored, or the headings are wrong"
            )
        for i in (int(k) for k in np.flatnonzero(known)):
            pc = out.panoramas[i]
            off = float(_wrap_deg(heading_offset_deg[i] - centre))
            pc.heading_offset_deg = off
            pc.heading_normalised = abs(off) / sigma
            pc.heading_limit = lim1
            excess = pc.heading_normalised / lim1
            if excess > 1.0 and excess > pc.excess:
                pc.excess = excess
                pc.failure = (
                    f"heading: reconstructed {off:+.1f} deg off its metadata heading against "
                    f"the site's median (limit {lim1 * sigma:.1f} deg)"
                    + (": a flipped rig" if abs(off) > 135.0 else "")
                )
    return out


def remove_groups(rec: Any, remove: set[str], group_of: dict[str, str]) -> tuple[int, int]:
    """Deregister every frame of the groups ``remove`` from ``rec`` (pycolmap
    Reconstruction, in place) and delete the 3D points their images observed (their
    triangulations: placed wrongly, so are the points). Returns (images, points) removed."""
    points: set[int] = set()
    frames: set[int] = set()
    n_images = 0
    for img in rec.images.values():
        if not img.has_pose or group_of.get(img.name) not in remove:
            continue
        n_images += 1
        frames.add(int(img.frame_id))
        for p2d in img.points2D:
            if p2d.has_point3D():
                points.add(int(p2d.point3D_id))
    for pid in points:
        if rec.exists_point3D(pid):
            rec.delete_point3D(pid)
    for fid in frames:
        rec.deregister_frame(fid)
    log.info("removed %d image(s) of %s and %d 3D points they observed",
             n_images, sorted(remove), len(points))  # fmt: skip
    return n_images, len(points)
