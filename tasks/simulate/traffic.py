"""Synthetic road traffic for a site of the synthetic world: vehicles driving its lanes in
both directions, with car following, braking, lane changes and parked vehicles, and the
ground truth the traffic measurement is scored against.

The contract with the measurement side (docs/formats.md, "Synthetic traffic"):
``planetcal.tasks.simulate.traffic_video.render_traffic(world_dir, camera_id, out_dir, cfg:
TrafficConfig) -> TrafficClip`` writes into ``out_dir``:

- ``video.mp4``: H.264 (ffmpeg), or the frames as ``frames/000000.jpg``... when
  ``cfg.container == "frames"``; the camera's own size (or ``cfg.width`` wide, intrinsics
  scaled) and distortion, ``cfg.fps`` frames per second for ``cfg.duration_s`` seconds.
- ``trajectories.parquet``: one row per vehicle per frame: ``frame`` (int), ``t_s``,
  ``vehicle_id``, ``kind`` (motorbike/car/van/bus/lorry), ``length_m``, ``width_m``,
  ``height_m``, ``e_m``, ``n_m``, ``u_m`` (site ENU of the vehicle's ground contact centre,
  the middle of its footprint on the road), ``lat``, ``lon``, ``heading_deg`` (compass
  azimuth of its front), ``speed_mps``, ``lane`` (index into clip.json's ``lanes``),
  ``parked`` (bool), ``visible_fraction`` (0-1: share of its camera-facing surface seen,
  in the frame and unoccluded).
- ``traps.json``: a list of trap lines across the carriageway in the camera's view, each
  ``trap_id``, ``a_enu``/``b_enu`` (ENU metres, the two kerbs), ``a_wgs84``/``b_wgs84``
  ([lat, lon, alt]) and ``forward_enu`` (unit vector: direction +1 moves along it).
- ``crossings.parquet``: per vehicle and trap: ``trap_id``, ``vehicle_id``, ``t_s`` (time
  its FRONT crosses the line, interpolated between simulation steps), ``speed_mps`` at that
  instant, ``direction`` (+1/-1 along ``forward_enu``), ``lane``.
- ``clip.json``: ``fps``, ``duration_s``, ``n_frames``, ``width``, ``height``,
  ``camera_id``, ``site_id``, ``origin`` (the ENU frame's WGS84 anchor), ``intrinsics``
  (OpenCV, of the video's size), ``cam_from_enu``, ``road_plane_enu``, ``lanes``.

This module is the traffic itself (no pixels): moving vehicles on the road that runs the
whole site (the main road; a junction's cross arms hold parked vehicles only, so no
vehicle has to turn or cross another's path), following the Intelligent Driver Model
(Treiber et al. 2000) for headways, braking and acceleration, and changing lane where a
slower leader and a free gap make it worth it. Parked vehicles are the world's own (part
of its static scene), read from its meshes. Everything is drawn from one seeded stream.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.simulate.roads import Road
from planetcal.tasks.simulate.scene import Site

F64 = NDArray[np.float64]

KINDS = ("motorbike", "car", "van", "bus", "lorry")
# Share of each kind in the moving traffic, and their sizes (length, width, height ranges
# in metres), roughly a European urban mix.
_KIND_WEIGHTS = (0.08, 0.68, 0.12, 0.05, 0.07)
_SIZES = {
    "motorbike": ((1.9, 2.3), (0.7, 0.9), (1.3, 1.5)),
    "car": ((3.9, 4.8), (1.7, 1.9), (1.4, 1.6)),
    "van": ((4.8, 5.9), (1.9, 2.1), (2.0, 2.6)),
    "bus": ((10.5, 12.5), (2.5, 2.55), (3.0, 3.3)),
    "lorry": ((7.5, 12.0), (2.4, 2.55), (3.0, 3.8)),
}
# Heavy vehicles keep below this (m/s, 90 km/h).
_HEAVY_MAX_MPS = 25.0
# A lane next to parked vehicles is driven only if this much width stays free (a bus,
# 2.55 m, with a hand's breadth either side); the driving line is its middle.
_MIN_FREE_LANE_M = 2.8
_PARKED_CLEARANCE_M = 0.3
_LANE_CHANGE_S = 3.0


@dataclass(frozen=True)
class TrafficConfig:
    """Traffic and clip settings. Speeds in m/s, times in seconds, flows per lane."""

    seed: int = 0
    fps: float = 25.0
    duration_s: float = 30.0
    container: str = "mp4"  # "mp4" (H.264) or "frames" (JPEGs)
    width: int = 0  # video width; 0: the camera's own (intrinsics scaled otherwise)
    flow_veh_per_h: float = 700.0  # arrivals per lane and hour (Poisson)
    speed_range_mps: tuple[float, float] = (1.5, 36.1)  # walking pace to 130 km/h
    slow_fraction: float = 0.05  # vehicles wanting walking to cycling pace
    fast_fraction: float = 0.12  # vehicles wanting motorway speeds
    brake_fraction: float = 0.2  # vehicles that brake hard once, then speed up again
    lane_changes: bool = True
    n_traps: int = 2
    warmup_s: float = 40.0  # simulated before the clip starts, so lanes are filled
    substeps: int = 4  # simulation steps per frame
    noise_sigma: float = 2.0  # sensor noise, 8-bit units
    jpeg_quality: int = 92
    crf: int = 18  # H.264 quality

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"traffic config {name!r} {why}")

        if not (1.0 <= self.fps <= 120.0):
            raise bad("fps", f"must lie in [1, 120], got {self.fps}")
        if not (0.0 < self.duration_s <= 3600.0):
            raise bad("duration_s", f"must lie in (0, 3600], got {self.duration_s}")
        if self.container not in ("mp4", "frames"):
            raise bad("container", f"must be 'mp4' or 'frames', got {self.container!r}")
        if self.width != 0 and self.width < 32:
            raise bad("width", f"must be 0 (the camera's own) or >= 32, got {self.width}")
        lo, hi = self.speed_range_mps
        if not (0.5 <= lo < hi <= 70.0):
            raise bad("speed_range_mps", f"must be 0.5 <= low < high <= 70, got {lo, hi}")
        if self.flow_veh_per_h < 0 or self.substeps < 1 or self.n_traps < 0:
            raise bad("flow_veh_per_h/substeps/n_traps", "must be non-negative (substeps >= 1)")


@dataclass(frozen=True)
class Lane:
    """A lane of a road in the site frame: its road, lateral centre ``offset`` (metres,
    +y of an x road, +x of a y road), ``direction`` (+1 along the road's axis, -1 against),
    ``width``; ``driving_line`` (lateral offset vehicles follow), ``max_vehicle_width``
    and ``driven`` (moving traffic uses it)."""

    index: int
    road: Road
    offset: float
    direction: int
    width: float
    driving_line: float
    max_vehicle_width: float
    driven: bool


@dataclass
class Vehicle:
    """A vehicle's fixed properties and, for a moving one, its IDM parameters."""

    vehicle_id: int
    kind: str
    length: float
    width: float
    height: float
    rgb: tuple[float, float, float]  # body albedo, linear RGB 0-1
    parked: bool
    road: Road
    direction: int
    lane: int
    # Parked: the centre in the site frame and the yaw (radians from +x).
    centre_site: F64 = field(default_factory=lambda: np.zeros(2))
    yaw: float = 0.0
    v0: float = 0.0
    headway_s: float = 1.5
    a_max: float = 1.5
    b_comf: float = 2.0
    brake_at_s: float = np.inf
    brake_for_s: float = 0.0
    brake_factor: float = 1.0


@dataclass
class TrafficHistory:
    """The simulated traffic: vehicles, lanes, and per simulation step (dt seconds, step 0
    at t = 0, the clip's first frame) each moving vehicle's state while on the road.

    ``states[vid]``: (S, 4) float64 rows (along-road position of the centre in metres,
    speed m/s, lateral offset metres, lane index) for steps ``first_step[vid]`` onward."""

    vehicles: dict[int, Vehicle]
    lanes: list[Lane]
    dt: float
    n_steps: int
    first_step: dict[int, int]
    states: dict[int, F64]


def site_lanes(site: Site, parked: list[Vehicle]) -> list[Lane]:
    """Every lane of the site's roads, the main road's driven where there is room beside
    the parked vehicles (each direction keeps at least its widest lane)."""
    lanes: list[Lane] = []
    main = main_road(site)
    for road, off, direction in site.lanes:
        n = sum(1 for r, _, _ in site.lanes if r is road)
        lane_w = (road.width - 1.0) / n
        lo, hi = off - lane_w / 2, off + lane_w / 2
        for p in parked:
            if p.road is not road:
                continue
            lat = p.centre_site[1] if road.axis == "x" else p.centre_site[0]
            q0, q1 = lat - p.width / 2, lat + p.width / 2
            if q1 <= lo or q0 >= hi:
                continue
            if abs(lat) > abs(off):  # parked on the kerb side of this lane
                if off > 0:
                    hi = min(hi, q0 - _PARKED_CLEARANCE_M)
                else:
                    lo = max(lo, q1 + _PARKED_CLEARANCE_M)
        free = hi - lo
        lanes.append(
            Lane(
                len(lanes),
                road,
                float(off),
                int(direction),
                float(lane_w),
                float((lo + hi) / 2),
                float(free - 2 * 0.15),
                bool(road is main and free >= _MIN_FREE_LANE_M),
            )
        )
    # A direction of the main road with no lane wide enough drives its widest one, with
    # vehicles narrow enough for it.
    for d in (-1, 1):
        mine = [ln for ln in lanes if ln.road is main and ln.direction == d]
        if mine and not any(ln.driven for ln in mine):
            best = max(mine, key=lambda ln: ln.max_vehicle_width)
            if best.max_vehicle_width >= 1.0:
                lanes[best.index] = Lane(**{**best.__dict__, "driven": True})
    return lanes


def main_road(site: Site) -> Road:
    """The road that runs through the whole site (the first, along x)."""
    return site.roads[0]


def parked_vehicles(site: Site, first_id: int = 0) -> list[Vehicle]:
    """The world's parked cars (static 'car' meshes: a body box, then its cabin box) as
    vehicles in the site frame: the centre of the footprint, yaw 0 or pi/2 from +x."""
    cars = [m for m in site.meshes if m.kind == "car" and not m.dynamic]
    out: list[Vehicle] = []
    for k in range(0, len(cars) - 1, 2):
        body = cars[k].vertices @ site.enu_from_site  # rows: site = enu_from_site.T @ enu
        cabin = cars[k + 1].vertices @ site.enu_from_site
        lo, hi = body.min(axis=0), body.max(axis=0)
        ext = hi - lo
        along_x = ext[0] >= ext[1]
        centre = (lo[:2] + hi[:2]) / 2
        road = _road_at(site, centre)
        if road is None:
            continue
        out.append(
            Vehicle(
                first_id + len(out),
                "car",
                float(max(ext[0], ext[1])),
                float(min(ext[0], ext[1])),
                float(cabin[:, 2].max()),
                (0.5, 0.5, 0.5),
                True,
                road,
                0,
                -1,
                centre_site=centre,
                yaw=0.0 if along_x else np.pi / 2,
            )
        )
    return out


def _road_at(site: Site, xy: F64) -> Road | None:
    for r in site.roads:
        a, lat = (xy[0], xy[1]) if r.axis == "x" else (xy[1], xy[0])
        if r.a0 <= a <= r.a1 and abs(lat) <= r.width / 2:
            return r
    return None


def lane_of(lanes: list[Lane], road: Road, lateral: float) -> int:
    """Index of the lane of ``road`` whose strip holds lateral offset ``lateral`` (the
    nearest one where none does)."""
    mine = [ln for ln in lanes if ln.road is road]
    return min(mine, key=lambda ln: abs(ln.offset - lateral)).index


def _draw_vehicle(
    vid: int, lane: Lane, cfg: TrafficConfig, rng: np.random.Generator, t_enter: float
) -> Vehicle:
    kind = KINDS[int(rng.choice(len(KINDS), p=_KIND_WEIGHTS))]
    if _SIZES[kind][1][1] > lane.max_vehicle_width:
        kind = "car" if _SIZES["car"][1][1] <= lane.max_vehicle_width else "motorbike"
    (l0, l1), (w0, w1), (h0, h1) = _SIZES[kind]
    length, width, height = (float(rng.uniform(a, b)) for a, b in ((l0, l1), (w0, w1), (h0, h1)))
    lo, hi = cfg.speed_range_mps
    u = rng.random()
    if u < cfg.fast_fraction:
        v0 = float(rng.uniform(max(lo, 0.7 * hi), hi))
    else:
        v0 = float(np.clip(rng.normal(13.0, 3.5), lo, hi))
    heavy = kind in ("bus", "lorry")
    if heavy:
        v0 = min(v0, max(lo, _HEAVY_MAX_MPS))
    rgb = tuple(float(c) for c in rng.uniform(0.03, 0.75, 3) ** 1.3)
    veh = Vehicle(
        vid,
        kind,
        length,
        width,
        height,
        (rgb[0], rgb[1], rgb[2]),
        False,
        lane.road,
        lane.direction,
        lane.index,
        v0=v0,
        headway_s=float(rng.uniform(1.6, 2.2) if heavy else rng.uniform(0.9, 1.6)),
        a_max=float(rng.uniform(0.7, 1.1) if heavy else rng.uniform(1.4, 2.6)),
        b_comf=float(rng.uniform(1.5, 2.5)),
    )
    if u > 1.0 - cfg.slow_fraction:
        # Crawls at walking to cycling pace for a while (looking for an address, a
        # delivery), then drives on: a vehicle that crawled all the way would hold a
        # one-lane road for a minute.
        crawl = float(rng.uniform(lo, min(hi, max(lo * 2.0, 3.0))))
        veh.brake_at_s = t_enter + float(rng.uniform(0.0, 4.0))
        veh.brake_for_s = float(rng.uniform(6.0, 12.0))
        veh.brake_factor = crawl / veh.v0
    elif rng.random() < cfg.brake_fraction:
        veh.brake_at_s = t_enter + float(rng.uniform(1.0, 8.0))
        veh.brake_for_s = float(rng.uniform(2.0, 5.0))
        veh.brake_factor = float(rng.uniform(0.15, 0.5))
    return veh


_S0_M = 2.0  # IDM jam distance


def _idm_accel(veh: Vehicle, v: float, t: float, gap: float, dv: float) -> float:
    """IDM acceleration (m/s^2) at speed ``v`` with a leader ``gap`` metres ahead (bumper
    to bumper, inf for none) closing at ``dv`` m/s; braking capped at 9 m/s^2."""
    v0 = veh.v0
    if veh.brake_at_s <= t < veh.brake_at_s + veh.brake_for_s:
        v0 *= veh.brake_factor
    free = 1.0 - (v / max(v0, 0.1)) ** 4
    if np.isfinite(gap):
        s_star = _S0_M + max(
            0.0, v * veh.headway_s + v * dv / (2 * np.sqrt(veh.a_max * veh.b_comf))
        )
        free -= (s_star / max(gap, 0.1)) ** 2
    return float(np.clip(veh.a_max * free, -9.0, veh.a_max))


@dataclass
class _Live:
    veh: Vehicle
    a: float  # along-road centre position (metres, site axis coordinate)
    v: float
    lane: int
    lat_from: float
    lat_to: float
    change_t0: float = -np.inf
    rows: list[tuple[float, float, float, float]] = field(default_factory=list)

    def s(self) -> float:
        """Position in the travel direction (metres)."""
        return self.a * self.veh.direction

    def lateral(self, t: float) -> float:
        x = (t - self.change_t0) / _LANE_CHANGE_S
        if x >= 1.0:
            return self.lat_to
        w = 0.5 - 0.5 * np.cos(np.pi * max(x, 0.0))
        return self.lat_from + (self.lat_to - self.lat_from) * float(w)


def simulate_traffic(site: Site, cfg: TrafficConfig, margin_m: float = 40.0) -> TrafficHistory:
    """Simulate the site's traffic from ``-cfg.warmup_s`` to ``cfg.duration_s``.

    Vehicles enter the main road's driven lanes ``margin_m`` beyond the site's edge (Poisson
    arrivals, held back while the entry is occupied) and leave as far beyond the other
    edge. Steps of ``1 / (fps * substeps)`` seconds; step 0 is the clip's first frame."""
    rng = np.random.default_rng([cfg.seed, 31])
    parked = parked_vehicles(site)
    lanes = site_lanes(site, parked)
    road = main_road(site)
    a_lo, a_hi = road.a0 - margin_m, road.a1 + margin_m
    dt = 1.0 / (cfg.fps * cfg.substeps)
    n_steps = int(round(cfg.duration_s * cfg.fps)) * cfg.substeps
    n_warm = int(round(cfg.warmup_s / dt))
    for p in parked:
        p.lane = lane_of(lanes, p.road, float(p.centre_site[1 if p.road.axis == "x" else 0]))
    vehicles: dict[int, Vehicle] = {p.vehicle_id: p for p in parked}
    next_id = len(parked)
    driven = [ln for ln in lanes if ln.driven]
    rate = cfg.flow_veh_per_h / 3600.0
    next_arrival = {
        ln.index: -cfg.warmup_s + float(rng.exponential(1.0 / rate)) if rate > 0 else np.inf
        for ln in driven
    }
    live: list[_Live] = []
    first_step: dict[int, int] = {}
    states: dict[int, F64] = {}
    for step in range(-n_warm, n_steps):
        t = step * dt
        # Arrivals: a vehicle enters when its time has come and the entry is clear.
        for ln in driven:
            if t < next_arrival[ln.index]:
                continue
            entry = a_lo if ln.direction > 0 else a_hi
            veh = _draw_vehicle(next_id, ln, cfg, rng, t)
            a = entry + ln.direction * veh.length / 2
            behind = [o for o in live if o.lane == ln.index]
            lead = min(behind, key=lambda o: o.s(), default=None)
            v = veh.v0
            if lead is not None:
                gap = lead.s() - lead.veh.length / 2 - (a * ln.direction + veh.length / 2)
                if gap < _S0_M + lead.v * veh.headway_s * 0.6:
                    continue  # wait: the arrival stays due
                v = min(v, lead.v + 0.5 * np.sqrt(max(gap - _S0_M, 0.0)))
            vehicles[next_id] = veh
            live.append(_Live(veh, a, v, ln.index, ln.driving_line, ln.driving_line))
            next_id += 1
            next_arrival[ln.index] = t + float(rng.exponential(1.0 / rate))
        # Leaders per lane, front to back in the travel direction.
        by_lane: dict[int, list[_Live]] = {}
        for o in live:
            by_lane.setdefault(o.lane, []).append(o)
        for group in by_lane.values():
            group.sort(key=lambda o: -o.s())
        if cfg.lane_changes and step % int(round(1.0 / dt)) == 0:
            _lane_changes(live, by_lane, lanes, t)
        acc = []
        for group in by_lane.values():
            for i, o in enumerate(group):
                if i == 0:
                    acc.append((o, _idm_accel(o.veh, o.v, t, np.inf, 0.0)))
                    continue
                ld = group[i - 1]
                gap = ld.s() - ld.veh.length / 2 - (o.s() + o.veh.length / 2)
                acc.append((o, _idm_accel(o.veh, o.v, t, gap, o.v - ld.v)))
        for o, a_ in acc:
            if step >= 0:
                o.rows.append((o.a, o.v, o.lateral(t), float(o.lane)))
            v_new = max(0.0, o.v + a_ * dt)
            o.a += o.veh.direction * 0.5 * (o.v + v_new) * dt
            o.v = v_new
            if step >= 0 and o.veh.vehicle_id not in first_step:
                first_step[o.veh.vehicle_id] = step
        gone = [
            o for o in live if (o.a - a_hi if o.veh.direction > 0 else a_lo - o.a) > o.veh.length
        ]
        for o in gone:
            live.remove(o)
            _finish(o, first_step, states)
    for o in live:
        _finish(o, first_step, states)
    return TrafficHistory(vehicles, lanes, dt, n_steps, first_step, states)


def _finish(o: _Live, first_step: dict[int, int], states: dict[int, F64]) -> None:
    if o.rows:
        states[o.veh.vehicle_id] = np.asarray(o.rows, np.float64)


def _lane_changes(
    live: list[_Live], by_lane: dict[int, list[_Live]], lanes: list[Lane], t: float
) -> None:
    """Move vehicles held up by a slower leader into a neighbouring lane of their direction
    where that pays (a simplified MOBIL: an acceleration gain of 0.5 m/s^2, and the new
    follower never has to brake harder than 2.5 m/s^2)."""
    for o in live:
        if t - o.change_t0 < 2 * _LANE_CHANGE_S:
            continue
        cur = lanes[o.lane]
        neighbours = [
            ln
            for ln in lanes
            if ln.driven
            and ln.road is cur.road
            and ln.direction == cur.direction
            and abs(ln.offset - cur.offset) < 1.5 * cur.width
            and ln.index != cur.index
            and o.veh.width <= ln.max_vehicle_width
        ]
        if not neighbours:
            continue
        a_here = _accel_in(o, by_lane.get(o.lane, []), t)
        for ln in neighbours:
            group = by_lane.get(ln.index, [])
            ahead = [g for g in group if g.s() > o.s()]
            behind = [g for g in group if g.s() <= o.s()]
            lead = ahead[-1] if ahead else None
            foll = behind[0] if behind else None
            if (
                lead is not None
                and lead.s() - lead.veh.length / 2 - (o.s() + o.veh.length / 2) < _S0_M + 1
            ):
                continue
            if foll is not None:
                gap_f = o.s() - o.veh.length / 2 - (foll.s() + foll.veh.length / 2)
                if gap_f < _S0_M + 1 or _idm_accel(foll.veh, foll.v, t, gap_f, foll.v - o.v) < -2.5:
                    continue
            a_there = _accel_in(o, group, t)
            if a_there - a_here > 0.5:
                o.lat_from, o.lat_to, o.change_t0 = o.lateral(t), ln.driving_line, t
                by_lane[o.lane].remove(o)
                o.lane = ln.index
                group.append(o)
                group.sort(key=lambda g: -g.s())
                by_lane[ln.index] = group
                break


def _accel_in(o: _Live, group: list[_Live], t: float) -> float:
    ahead = [g for g in group if g.s() > o.s() and g is not o]
    if not ahead:
        return _idm_accel(o.veh, o.v, t, np.inf, 0.0)
    ld = min(ahead, key=lambda g: g.s())
    gap = ld.s() - ld.veh.length / 2 - (o.s() + o.veh.length / 2)
    return _idm_accel(o.veh, o.v, t, gap, o.v - ld.v)


@dataclass(frozen=True)
class VehicleState:
    """One vehicle at one instant in the site frame: footprint centre (x, y) metres, yaw
    (radians from +x), speed m/s, lane index."""

    vehicle: Vehicle
    xy: F64
    yaw: float
    speed: float
    lane: int


def states_at(history: TrafficHistory, step: int) -> list[VehicleState]:
    """Every vehicle on the road at simulation ``step`` (parked ones included)."""
    out: list[VehicleState] = []
    for vid, veh in history.vehicles.items():
        if veh.parked:
            out.append(VehicleState(veh, veh.centre_site, veh.yaw, 0.0, veh.lane))
            continue
        rows = history.states.get(vid)
        k = step - history.first_step.get(vid, 0)
        if rows is None or not (0 <= k < len(rows)):
            continue
        a, v, lat, lane = rows[k]
        # Lateral speed from the neighbouring steps: the yaw of a lane change.
        k1 = min(k + 1, len(rows) - 1)
        k0 = max(k - 1, 0)
        dlat = (rows[k1, 2] - rows[k0, 2]) / max((k1 - k0) * history.dt, 1e-9)
        along = veh.direction * max(v, 1e-6)
        if veh.road.axis == "x":
            xy, yaw = np.array([a, lat]), float(np.arctan2(dlat, along))
        else:
            xy, yaw = np.array([lat, a]), float(np.arctan2(along, dlat))
        out.append(VehicleState(veh, xy, yaw, float(v), int(lane)))
    return out


def trap_crossings(
    history: TrafficHistory, traps_along_m: list[float]
) -> list[tuple[int, int, float, float, int, int]]:
    """Crossings (trap index, vehicle id, t_s, speed m/s, direction, lane) of the moving
    vehicles' fronts over trap lines across the main road at along-road positions
    ``traps_along_m`` (site metres), interpolated linearly between simulation steps."""
    out = []
    for vid, rows in history.states.items():
        veh = history.vehicles[vid]
        front = rows[:, 0] * veh.direction + veh.length / 2  # in the travel direction
        t0 = history.first_step[vid] * history.dt
        for ti, a_trap in enumerate(traps_along_m):
            s_trap = a_trap * veh.direction
            hit = np.flatnonzero((front[:-1] < s_trap) & (front[1:] >= s_trap))
            for k in hit:
                w = (s_trap - front[k]) / (front[k + 1] - front[k])
                t = t0 + (k + w) * history.dt
                v = rows[k, 1] + w * (rows[k + 1, 1] - rows[k, 1])
                out.append((ti, vid, float(t), float(v), veh.direction, int(rows[k, 3])))
    out.sort(key=lambda c: (c[2], c[0], c[1]))
    return out
