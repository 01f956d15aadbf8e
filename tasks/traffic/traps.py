"""Virtual speed traps: segments on the road (site ENU east/north, metres) and the times,
directions and speeds at which ground tracks cross them.

A trap is given by two WGS84 points, two ENU points or two pixels of the frame, or placed
``auto``matically across the carriageway where the frame resolves the road best. The
speed's uncertainty is the relative sigma of the distance a vehicle covers around the
crossing (:func:`planetcal.tasks.ground.uncertainty.distance_estimates`, from the
record's own sigmas) times the speed.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.ground.measure import ground_to_pixel, pixel_to_ground, road_view
from planetcal.tasks.ground.uncertainty import distance_estimates
from planetcal.tasks.traffic.lift import GroundTrack

FloatArray = NDArray[np.float64]

TRAP_HELP = (
    'A speed trap: "auto", or [ID=]KIND:X1,Y1;X2,Y2 with KIND wgs84 (lat,lon), enu (east,'
    'north metres of the site) or px (u,v of the frame), e.g. "t1=px:300,420;700,430".'
)
_SPEC_RE = re.compile(
    r"^(?:(?P<id>[A-Za-z0-9_.-]{1,64})=)?(?P<kind>wgs84|enu|px):"
    r"(?P<a>[-+0-9.eE]+,[-+0-9.eE]+);(?P<b>[-+0-9.eE]+,[-+0-9.eE]+)$"
)


@dataclass(frozen=True)
class Trap:
    """A segment ``a_en`` -> ``b_en`` (2,) ENU east/north metres; ``source`` says how it
    was given (``wgs84``, ``enu``, ``px`` or ``auto``)."""

    trap_id: str
    a_en: FloatArray
    b_en: FloatArray
    source: str

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.b_en - self.a_en))

    def to_dict(self, rec: Any) -> dict[str, Any]:
        """JSON-ready: ENU and WGS84 ends and the ends' pixels in the frame."""
        view = road_view(rec)
        ends = np.array([[*self.a_en, 0.0], [*self.b_en, 0.0]])
        ends[:, 2] = -(ends[:, :2] @ view.normal[:2] + view.d) / view.normal[2]
        lla = view.frame.wgs84_from_enu(ends)
        px = ground_to_pixel(rec, ends)
        return {
            "trap_id": self.trap_id, "source": self.source, "length_m": self.length_m,
            "a_enu": ends[0].tolist(), "b_enu": ends[1].tolist(),
            "a_wgs84": lla[0].tolist(), "b_wgs84": lla[1].tolist(),
            "a_px": px[0].tolist(), "b_px": px[1].tolist(),
        }  # fmt: skip


def parse_trap(spec: str, rec: Any, index: int = 1) -> Trap | None:
    """The trap of ``spec`` (:data:`TRAP_HELP`); None for ``auto`` (placed from the tracks
    by :func:`auto_trap`). ValueError naming the spec and the fix."""
    s = spec.strip()
    if s.lower() == "auto":
        return None
    m = _SPEC_RE.match(s.replace(" ", ""))
    if m is None:
        raise ValueError(f"--trap {spec!r} is not a trap; {TRAP_HELP}")
    trap_id = m.group("id") or f"trap{index}"
    pts = np.array([[float(x) for x in m.group(g).split(",")] for g in ("a", "b")])
    kind = m.group("kind")
    if kind == "enu":
        en = pts
    elif kind == "px":
        en = pixel_to_ground(rec, pts)[:, :2]
    else:
        view = road_view(rec)
        en = view.frame.enu_from_wgs84(pts[:, 0], pts[:, 1], np.full(2, view.frame.alt_m))[:, :2]
    trap = Trap(trap_id, en[0], en[1], kind)
    if trap.length_m < 0.5:
        raise ValueError(f"--trap {spec!r} is {trap.length_m:.2f} m long on the road; make it "
                         "span the carriageway")  # fmt: skip
    return trap


def _metres_per_pixel(rec: Any, en: FloatArray, direction: FloatArray) -> float:
    """Metres of road along ``direction`` (2,) unit per frame pixel at ``en`` (2,)."""
    view = road_view(rec)
    p = np.array([[*en, 0.0], [*(en + 0.5 * direction), 0.0]])
    p[:, 2] = -(p[:, :2] @ view.normal[:2] + view.d) / view.normal[2]
    uv = ground_to_pixel(rec, p)
    px = float(np.linalg.norm(uv[1] - uv[0]))
    return 0.5 / px if np.isfinite(px) and px > 0 else math.inf


def auto_trap(
    rec: Any, tracks: list[GroundTrack], rows: tuple[float, float] = (0.45, 0.92),
    trap_id: str = "auto", edge_frames: int = 0,
) -> Trap | None:  # fmt: skip
    """A trap across the carriageway where the tracks run and one metre of road spans the
    most pixels along the direction of travel, within the frame's rows ``rows`` (fractions
    of its height from the top) and where at least 80 % of the busiest place's tracks pass
    at least ``edge_frames`` from their ends (where crossings are read, see
    :func:`track_crossings`). None when there are no moving tracks."""
    moving = [t for t in tracks if len(t.t_s) >= 2 * edge_frames + 2]
    if not moving:
        return None
    vel = np.vstack([t.vel_en for t in moving])
    vel = vel[np.linalg.norm(vel, axis=1) > 0.5]
    if len(vel) < 2:
        return None
    # Travel axis without its sign (both directions count): the principal axis of velocity.
    _, _, vt = np.linalg.svd(vel / np.linalg.norm(vel, axis=1, keepdims=True), full_matrices=False)
    axis = vt[0] / np.linalg.norm(vt[0])
    across = np.array([-axis[1], axis[0]])
    pts = np.vstack([t.enu[:, :2] for t in moving])
    s_all = pts @ axis
    h = float(rec.height)
    cands = np.linspace(np.percentile(s_all, 2), np.percentile(s_all, 98), 60)
    inner = [t.enu[edge_frames : len(t.t_s) - edge_frames, :2] @ axis for t in moving]
    spans = [(float(s.min()), float(s.max())) for s in inner]
    counts = np.array([sum(lo <= s <= hi for lo, hi in spans) for s in cands])
    best: tuple[float, float, FloatArray, FloatArray] | None = None
    for s, c in zip(cands, counts, strict=True):
        if c < 0.8 * counts.max():
            continue
        near = np.abs(s_all - s) < 2.0
        if near.sum() < 2:
            continue
        o = pts[near] @ across
        lo_o, hi_o = float(o.min()) - 1.0, float(o.max()) + 1.0
        mid = s * axis + (lo_o + hi_o) / 2.0 * across
        ends = np.array([s * axis + lo_o * across, s * axis + hi_o * across])
        p3 = np.c_[np.vstack([mid, ends]), np.zeros(3)]
        uv = ground_to_pixel(rec, p3)
        if not np.isfinite(uv).all() or not (rows[0] * h <= uv[0, 1] <= rows[1] * h):
            continue
        mpp = _metres_per_pixel(rec, mid, axis)
        if best is None or mpp < best[0]:
            best = (mpp, s, ends[0], ends[1])
    if best is None:
        return None
    return Trap(trap_id, best[2], best[3], "auto")


@dataclass(frozen=True)
class Crossing:
    """One track crossing one trap: ``t_s`` interpolated between frames, ``direction``
    +1 when the vehicle crosses from the right of a -> b to its left, -1 the other way;
    ``heading_deg`` compass heading of travel; ``offset_m`` along the trap from ``a``;
    ``speed_sigma_mps`` None where the record has no sigmas."""

    trap_id: str
    track_id: int
    t_s: float
    speed_mps: float
    speed_sigma_mps: float | None
    direction: int
    heading_deg: float
    offset_m: float
    lane: int | None = None


def _cross(a: FloatArray, b: FloatArray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def track_crossings(
    rec: Any, trap: Trap, track: GroundTrack, min_speed_mps: float, samples: int = 64,
    edge_frames: int = 0,
) -> list[Crossing]:  # fmt: skip
    """The first crossing (if any) of ``track`` over ``trap``: a vehicle crosses a line
    once, and jitter of a slow one around it is not a second crossing. A crossing within
    ``edge_frames`` of the track's ends is not read: the smoother has no data on one side
    there (a vehicle just entering the frame measured 44 % slow in a test clip)."""
    d = trap.b_en - trap.a_en
    p = track.enu[:, :2]
    side = np.array([_cross(d, q - trap.a_en) for q in p])
    flips = np.flatnonzero(np.sign(side[:-1]) * np.sign(side[1:]) < 0)
    for i in flips:
        if i < edge_frames or i + 1 > len(p) - 1 - edge_frames:
            continue
        f = side[i] / (side[i] - side[i + 1])
        at = p[i] + f * (p[i + 1] - p[i])
        along = float((at - trap.a_en) @ d / (d @ d))
        if not 0.0 <= along <= 1.0:
            continue
        v = track.vel_en[i] + f * (track.vel_en[i + 1] - track.vel_en[i])
        speed = float(np.linalg.norm(v))
        if speed < min_speed_mps:
            continue
        t = float(track.t_s[i] + f * (track.t_s[i + 1] - track.t_s[i]))
        return [Crossing(
            trap.trap_id, track.track_id, t, speed, _speed_sigma(rec, track, int(i), speed, samples),
            1 if side[i] < 0 else -1, float(math.degrees(math.atan2(v[0], v[1])) % 360.0),
            along * trap.length_m,
        )]  # fmt: skip
    return []


def _speed_sigma(rec: Any, track: GroundTrack, i: int, speed: float, samples: int) -> float | None:
    """Speed sigma from the distance between the contact pixels about 0.5 s either side."""
    half = max(1, int(round(0.5 / max(float(np.median(np.diff(track.t_s))), 1e-6))))
    j0, j1 = max(0, i - half), min(len(track.t_s) - 1, i + 1 + half)
    if j1 <= j0:
        return None
    try:
        (est,) = distance_estimates(rec, track.uv[[j0, j1]], samples=samples)
    except ValueError:
        return None
    if est.sigma_m is None or est.distance_m <= 0:
        return None
    return float(speed * est.sigma_m / est.distance_m)
