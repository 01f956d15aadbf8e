"""Scoring traffic measurements against a synthetic clip's ground truth
(:mod:`planetcal.tasks.simulate.traffic`, docs/formats.md "Synthetic traffic").

The clip's ``clip.json`` alone gives the true calibration (intrinsics of the video's size,
``cam_from_enu``, road plane, ENU origin), so a clip can be measured without the world it
came from. Measured crossings are matched to the true vehicles by position (the vehicle
whose footprint holds the track's ground point) and to the true crossings by (trap,
vehicle): a second reading of one vehicle is a double, a reading of no moving vehicle (or
of one that never crossed that trap) is false.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from numpy.typing import NDArray

from planetcal.tasks.geo import EnuFrame, heading_tilt_roll_from_world_from_cam
from planetcal.tasks.record import CalibrationRecord, quat_wxyz_from_matrix
from planetcal.tasks.traffic.lift import GroundTrack
from planetcal.tasks.traffic.traps import Crossing

FloatArray = NDArray[np.float64]


def truth_record_of_clip(clip_dir: Path | str) -> CalibrationRecord:
    """The clip's true calibration as an accepted record (run id ``ground-truth``)."""
    clip = json.loads((Path(clip_dir) / "clip.json").read_text())
    intr = clip["intrinsics"]
    origin = clip["origin"]
    frame = EnuFrame(origin["lat"], origin["lon"], origin["alt"])
    R_cam_from_enu = np.asarray(clip["cam_from_enu"]["R"], dtype=np.float64)
    t_cam_from_enu = np.asarray(clip["cam_from_enu"]["t"], dtype=np.float64)
    R, t = frame.cam_from_ecef(R_cam_from_enu, t_cam_from_enu)
    q = quat_wxyz_from_matrix(R)
    centre_enu = -R_cam_from_enu.T @ t_cam_from_enu
    plane = clip["road_plane_enu"]
    normal = np.asarray(plane["normal"], dtype=np.float64)
    lla = frame.wgs84_from_enu(centre_enu[None])[0]
    heading, tilt, roll = heading_tilt_roll_from_world_from_cam(R_cam_from_enu.T)
    return CalibrationRecord(
        camera_id=str(clip["camera_id"]), run_id="ground-truth", status="accepted",
        site_id=clip.get("site_id"), width=int(intr["width"]), height=int(intr["height"]),
        fx=intr["fx"], fy=intr["fy"], cx=intr["cx"], cy=intr["cy"],
        k1=intr.get("k1", 0.0), k2=intr.get("k2", 0.0),
        p1=intr.get("p1", 0.0), p2=intr.get("p2", 0.0),
        qw=q[0], qx=q[1], qy=q[2], qz=q[3],
        tx=float(t[0]), ty=float(t[1]), tz=float(t[2]),
        lat=float(lla[0]), lon=float(lla[1]), alt=float(lla[2]),
        heading_deg=float(heading), tilt_deg=float(tilt), roll_deg=float(roll),
        plane_nx=float(normal[0]), plane_ny=float(normal[1]), plane_nz=float(normal[2]),
        plane_d=float(plane["d"]),
        enu_origin_lat=origin["lat"], enu_origin_lon=origin["lon"], enu_origin_alt=origin["alt"],
        camera_height_m=float(normal @ centre_enu + float(plane["d"])),
    )  # fmt: skip


def truth_trap_specs(clip_dir: Path | str) -> list[str]:
    """``--trap`` specs (``ID=enu:...``) of the clip's true trap lines."""
    traps = json.loads((Path(clip_dir) / "traps.json").read_text())
    return [f"{t['trap_id']}=enu:{t['a_enu'][0]},{t['a_enu'][1]};{t['b_enu'][0]},{t['b_enu'][1]}"
            for t in traps]  # fmt: skip


@dataclass
class CrossingScore:
    """Measured crossings against the truth, matched by vehicle: ``rel_error`` (M,)
    |measured - true| / true speed of each matched crossing, the true speed being the
    vehicle's at the measured instant (a rigid vehicle's points share one speed, while the
    truth's crossing time is its front's and the measured one its contact point's);
    ``true_crossings`` those of the clip, ``doubles`` a vehicle's second measured crossing
    of one trap, ``false`` a crossing of no moving vehicle or of one that never crossed that
    trap, ``parked`` those of a parked vehicle (also counted false); ``dt_s`` (M,) measured
    minus true crossing time."""

    true_crossings: int
    measured: int
    rel_error: FloatArray
    dt_s: FloatArray
    doubles: int
    false: int
    parked: int
    pairs: list[tuple[Crossing, dict[str, Any], float]] = field(default_factory=list)

    @property
    def matched(self) -> int:
        return len(self.rel_error)

    @property
    def missed(self) -> int:
        return self.true_crossings - self.matched

    @property
    def measured_share(self) -> float:
        """Share of the true crossings that were measured (1.0 when there are none)."""
        return self.matched / self.true_crossings if self.true_crossings else 1.0

    def to_dict(self) -> dict[str, Any]:
        e = self.rel_error
        bias = [m.speed_mps / v - 1.0 for m, _, v in self.pairs]
        return {
            "true_crossings": self.true_crossings, "measured": self.measured,
            "matched": self.matched, "missed": self.missed, "doubles": self.doubles,
            "false": self.false, "parked": self.parked, "measured_share": self.measured_share,
            "speed_error_median": float(np.median(e)) if len(e) else None,
            "speed_error_p95": float(np.percentile(e, 95)) if len(e) else None,
            "speed_bias_median": float(np.median(bias)) if bias else None,
        }  # fmt: skip


def true_crossings(clip_dir: Path | str) -> list[dict[str, Any]]:
    """Rows of the clip's ``crossings.parquet`` (trap_id, vehicle_id, t_s, speed_mps,
    direction, lane)."""
    return list(pq.read_table(Path(clip_dir) / "crossings.parquet").to_pylist())


@dataclass(frozen=True)
class Trajectories:
    """The clip's ``trajectories.parquet`` as arrays (one entry per vehicle and frame)."""

    frame: NDArray[np.int64]
    vehicle_id: NDArray[np.int64]
    en: FloatArray
    heading_rad: FloatArray
    length_m: FloatArray
    width_m: FloatArray
    speed_mps: FloatArray
    parked: NDArray[np.bool_]

    @classmethod
    def read(cls, clip_dir: Path | str) -> Trajectories:
        t = pq.read_table(Path(clip_dir) / "trajectories.parquet")

        def col(name: str) -> NDArray[Any]:
            return np.asarray(t.column(name).to_numpy(zero_copy_only=False))

        return cls(col("frame").astype(np.int64), col("vehicle_id").astype(np.int64),
                   np.column_stack([col("e_m"), col("n_m")]), np.radians(col("heading_deg")),
                   col("length_m"), col("width_m"), col("speed_mps"),
                   col("parked").astype(bool))  # fmt: skip

    def speed_at(self, vehicle_id: int, t_s: float, fps: float) -> float:
        """The vehicle's true speed (m/s) at ``t_s``, interpolated between frames."""
        m = self.vehicle_id == vehicle_id
        return float(np.interp(t_s * fps, self.frame[m], self.speed_mps[m]))

    def vehicle_at(self, frame: int, en: FloatArray, margin_m: float = 0.75) -> int | None:
        """The vehicle whose footprint (grown by ``margin_m``) holds road point ``en``
        (2,) at ``frame``; the nearest centre when several do; None when none does."""
        m = np.flatnonzero(self.frame == frame)
        if not len(m):
            return None
        d = en[None, :] - self.en[m]
        fwd = np.column_stack([np.sin(self.heading_rad[m]), np.cos(self.heading_rad[m])])
        along = np.abs((d * fwd).sum(axis=1))
        across = np.abs(d[:, 0] * fwd[:, 1] - d[:, 1] * fwd[:, 0])
        inside = (along <= self.length_m[m] / 2 + margin_m) & (
            across <= self.width_m[m] / 2 + margin_m
        )
        if not inside.any():
            return None
        k = m[inside][np.argmin(np.hypot(along, across)[inside])]
        return int(self.vehicle_id[k])

    def is_parked(self, vehicle_id: int) -> bool:
        return bool(self.parked[self.vehicle_id == vehicle_id].any())


def vehicle_of_track(track: GroundTrack, truth: Trajectories) -> int | None:
    """The true vehicle a ground track follows: the one holding most of its observed
    points (at least half of them), else None."""
    votes: dict[int, int] = {}
    obs = np.flatnonzero(track.observed)
    for k in obs:
        v = truth.vehicle_at(int(track.frames[k]), track.enu[k, :2])
        if v is not None:
            votes[v] = votes.get(v, 0) + 1
    if not votes:
        return None
    best = max(votes, key=lambda v: votes[v])
    return best if votes[best] >= 0.5 * len(obs) else None


def score_crossings(
    measured: list[Crossing], tracks: list[GroundTrack], clip_dir: Path | str
) -> CrossingScore:
    """Score a measurement of the clip in ``clip_dir`` (its crossings and the ground tracks
    they came from) against the clip's truth, matching each crossing to the vehicle under
    its track at that moment (else the track's vehicle, :func:`vehicle_of_track`) and to
    that vehicle's true crossing of the same trap."""
    clip = json.loads((Path(clip_dir) / "clip.json").read_text())
    fps = float(clip["fps"])
    truth = Trajectories.read(clip_dir)
    true_rows = true_crossings(clip_dir)
    by_key = {(str(r["trap_id"]), int(r["vehicle_id"])): r for r in true_rows}
    by_track = {g.track_id: g for g in tracks}
    vehicle = {g.track_id: vehicle_of_track(g, truth) for g in tracks}

    def vehicle_of(c: Crossing) -> int | None:
        # The vehicle under the track at the crossing: a track that switched vehicles
        # (two blobs merged as they passed) is scored by the one it followed there.
        g = by_track.get(c.track_id)
        if g is None:
            return None
        k = int(np.argmin(np.abs(g.t_s - c.t_s)))
        at = truth.vehicle_at(int(g.frames[k]), g.enu[k, :2])
        return at if at is not None else vehicle.get(c.track_id)

    pairs: list[tuple[Crossing, dict[str, Any], float]] = []
    seen: set[tuple[str, int]] = set()
    doubles = false = parked = 0
    for c in sorted(measured, key=lambda c: c.t_s):
        v = vehicle_of(c)
        if v is not None and truth.is_parked(v):
            parked += 1
        key = (c.trap_id, v) if v is not None else None
        if key is None or key not in by_key or truth.is_parked(key[1]):
            false += 1
        elif key in seen:
            doubles += 1
        else:
            seen.add(key)
            pairs.append((c, by_key[key], truth.speed_at(key[1], c.t_s, fps)))
    rel = np.array([abs(m.speed_mps - v) / v for m, _, v in pairs])
    dt = np.array([m.t_s - r["t_s"] for m, r, _ in pairs])
    return CrossingScore(len(true_rows), len(measured), rel, dt, doubles, false, parked, pairs)
