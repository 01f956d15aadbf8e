"""View checks on synthetic PTZ cameras (issue 32): recall of moves, false alarms under
confounders, derived-pose error, preset recognition and CPU cost per check at 1280x720.

Each camera of each world is rendered once as a panorama from its centre
(:func:`planetcal.tasks.simulate.view_sequence.camera_panoramas`); every frame is then
resampled from it at 1280x720 (the camera's intrinsics scaled to that size) with sensor
noise and its own JPEG encoding, so no two frames share their bytes. Per camera:

- moves: rotations of 0.1 to 30 deg about random axes (``--axes`` per size) and zooms
  of 1.01 to 2x, against the unmoved reference frame; a move counts as found when the
  outcome is ``moved``; recall is over rotations >= 0.3 deg or zooms >= 2 %;
- confounders: the unmoved camera under each confounder alone (``--trials`` each); an
  outcome ``moved`` is a false alarm, ``unknown`` (night, too little texture) is not;
- derived pose: for each found pure rotation with figures, the angle between the derived
  orientation (the measured rotation applied to the truth calibration) and the truth,
  which is the angle of ``R_est R_true^T``;
- presets: three calibrated views (the reference, a pan/tilt, a pan with zoom); a return
  to each under every daytime confounder must match that preset
  (:func:`planetcal.tasks.watch.presets.match_preset`), a view 0.5 to 30 deg away from
  all of them must match none; night returns are counted apart;
- CPU-s: process CPU seconds of one whole check (both frames' features, match, fit), as
  :func:`planetcal.tasks.watch.check_camera.check_camera` does it for each camera.

Every check is run under each config variant (``--variants``): ``default`` is
:class:`WatchConfig` as shipped (analysis at 640 px, 1,000 features), ``fine`` the dearer
analysis it was chosen against (960 px, 2,500 features).

    .venv/bin/python -m benchmarks.view_watch [--worlds tiny:2,crossroads:1] [--axes 3]
        [--trials 3] [--pano-width 4096] [--variants default,fine] [--out benchmarks/results]

Writes ``view_watch.json`` and ``.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from benchmarks.common import RESULTS_DIR, bench_command, code_version, markdown_table, write_result
from planetcal.tasks.log import get_logger
from planetcal.tasks.record import CalibrationRecord
from planetcal.tasks.simulate import preset_config
from planetcal.tasks.simulate.view_sequence import (
    CONFOUNDERS,
    CameraPanoramas,
    camera_panoramas,
    make_view,
)
from planetcal.tasks.watch.config import WatchConfig
from planetcal.tasks.watch.presets import match_preset
from planetcal.tasks.watch.view_check import ViewFeatures, check_view, view_features

log = get_logger("benchmarks.view_watch")

ROTATIONS_DEG = (0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0)
ZOOMS = (1.01, 1.02, 1.05, 1.2, 1.5, 2.0)
SIZE = (1280, 720)
NOISE_SIGMA = 2.0  # sensor noise of every frame, 0-255 levels
VARIANTS: dict[str, WatchConfig] = {
    "default": WatchConfig(),
    "fine": WatchConfig(analysis_px=960, max_features=2500),
}
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Case:
    """One frame to check against the camera's reference: its truth move, confounder."""

    kind: str  # "move", "zoom", "still"
    image: NDArray[np.uint8]
    R_true: F64
    zoom: float
    confounder: str = ""

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(Rotation.from_matrix(self.R_true).magnitude()))

    @property
    def must_detect(self) -> bool:
        return self.rotation_deg >= 0.3 - 1e-9 or self.zoom >= 1.02 - 1e-9


def at_size(pans: CameraPanoramas, size: tuple[int, int]) -> CameraPanoramas:
    """The camera with its intrinsics scaled to ``size`` (W, H) px."""
    i = pans.camera.intrinsics
    sx, sy = size[0] / i.width, size[1] / i.height
    intr = i.with_(width=size[0], height=size[1], fx=i.fx * sx, fy=i.fy * sy, cx=i.cx * sx,
                   cy=i.cy * sy)  # fmt: skip
    return replace(pans, camera=replace(pans.camera, intrinsics=intr))


def random_axis_rotation(rng: np.random.Generator, deg: float) -> F64:
    """``R_cur_from_ref`` (3, 3) of ``deg`` degrees about a uniformly random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return np.asarray(Rotation.from_rotvec(np.radians(deg) * axis).as_matrix())


def view(pans: CameraPanoramas, R: F64, zoom: float, rng: np.random.Generator,
         confounder: str = "") -> NDArray[np.uint8]:  # fmt: skip
    return make_view(pans, R, zoom, rng, confounder, quality=int(rng.integers(70, 93)),
                     noise_sigma=NOISE_SIGMA).image  # fmt: skip


def cases_of(pans: CameraPanoramas, rng: np.random.Generator, axes: int, trials: int) -> list[Case]:
    """The moves, zooms and confounded still frames of one camera."""
    out = [Case("move", view(pans, R, 1.0, rng), R, 1.0)
           for deg in ROTATIONS_DEG for R in (random_axis_rotation(rng, deg) for _ in range(axes))]  # fmt: skip
    out += [Case("zoom", view(pans, np.eye(3), z, rng), np.eye(3), z)
            for z in ZOOMS for _ in range(max(1, axes - 1))]  # fmt: skip
    out += [Case("still", view(pans, np.eye(3), 1.0, rng, c), np.eye(3), 1.0, c or "none")
            for c in ("",) + CONFOUNDERS for _ in range(trials)]  # fmt: skip
    return out


def _record(pans: CameraPanoramas, run_id: str, zoom: float) -> CalibrationRecord:
    i = pans.camera.intrinsics
    return CalibrationRecord(
        pans.camera.camera_id, run_id, "accepted", width=i.width, height=i.height,
        fx=i.fx * zoom, fy=i.fy * zoom, cx=i.cx, cy=i.cy, k1=i.k1, k2=i.k2, p1=i.p1,
        p2=i.p2, frame_sha256=run_id,
    )  # fmt: skip


def preset_trials(pans: CameraPanoramas, rng: np.random.Generator, cfgs: dict[str, WatchConfig],
                  n_other: int) -> dict[str, list[dict[str, Any]]]:  # fmt: skip
    """Per variant, one row per preset return (and per view that is no preset)."""
    presets = [("p0", np.eye(3), 1.0),
               ("p1", random_axis_rotation(rng, float(rng.uniform(5.0, 30.0))), 1.0),
               ("p2", random_axis_rotation(rng, float(rng.uniform(2.0, 20.0))),
                float(rng.uniform(1.2, 2.0)))]  # fmt: skip
    refs = {pid: view(pans, R, z, rng) for pid, R, z in presets}
    recs = [_record(pans, pid, z) for pid, _, z in presets]
    currents: list[tuple[str, str, NDArray[np.uint8]]] = []
    for pid, R, z in presets:
        for c in ("",) + CONFOUNDERS:
            currents.append((pid, c or "none", view(pans, R, z, rng, c)))
    for _ in range(n_other):
        currents.append(("", "none", view(pans, random_axis_rotation(rng, float(np.exp(
            rng.uniform(np.log(0.5), np.log(30.0))))), 1.0, rng)))  # fmt: skip
    out: dict[str, list[dict[str, Any]]] = {}
    intr = pans.camera.intrinsics
    for name, cfg in cfgs.items():
        from planetcal.tasks.watch.presets import intrinsics_of

        feats = {r.run_id: view_features(refs[r.run_id], intrinsics_of(r), cfg) for r in recs}

        def ref_features(
            rec: CalibrationRecord, feats: dict[str, ViewFeatures] = feats
        ) -> ViewFeatures:
            return feats[rec.run_id]

        rows = []
        for target, conf, img in currents:
            t0 = time.process_time()
            m = match_preset(view_features(img, intr, cfg), recs, ref_features, cfg)
            rows.append({"camera_id": pans.camera.camera_id, "target": target, "confounder": conf,
                         "matched": m.record.run_id if m else "", "cpu_s": time.process_time() - t0})  # fmt: skip
        out[name] = rows
    return out


def check_rows(pans: CameraPanoramas, cases: list[Case], cfg: WatchConfig) -> list[dict[str, Any]]:
    """One row per case: truth, outcome, measured figures, derived-pose error, CPU-s."""
    ref = view(pans, np.eye(3), 1.0, np.random.default_rng(12345))
    rows = []
    for c in cases:
        t0 = time.process_time()
        chk = check_view(ref, c.image, pans.camera.intrinsics, cfg)
        cpu = time.process_time() - t0
        R = chk.rotation_matrix()
        err = None
        if c.kind == "move" and chk.outcome == "moved" and R is not None:
            err = float(np.degrees(Rotation.from_matrix(R @ c.R_true.T).magnitude()))
        rows.append({
            "camera_id": pans.camera.camera_id, "kind": c.kind, "confounder": c.confounder,
            "rotation_deg": c.rotation_deg, "zoom": c.zoom, "must_detect": c.must_detect,
            "outcome": chk.outcome, "measured_rotation_deg": chk.rotation_deg,
            "measured_zoom": chk.zoom_ratio, "derived_error_deg": err, "cpu_s": cpu,
            "reason": chk.reason,
        })  # fmt: skip
    return rows


def _q(vals: list[float], q: float) -> float | None:
    return float(np.quantile(vals, q)) if vals else None


def summarise(rows: list[dict[str, Any]], presets: list[dict[str, Any]]) -> dict[str, Any]:
    """The headline figures of one variant."""
    must = [r for r in rows if r["must_detect"]]
    still = [r for r in rows if r["kind"] == "still"]
    errs = [r["derived_error_deg"] for r in rows if r["derived_error_deg"] is not None
            and r["rotation_deg"] >= 0.3 - 1e-9]  # fmt: skip
    day = [p for p in presets if p["target"] and p["confounder"] != "night"]
    night = [p for p in presets if p["target"] and p["confounder"] == "night"]
    other = [p for p in presets if not p["target"]]
    cpu = [r["cpu_s"] for r in rows]
    return {
        "recall": sum(r["outcome"] == "moved" for r in must) / max(1, len(must)),
        "moves_to_detect": len(must),
        "moves_missed": [{k: r[k] for k in ("camera_id", "rotation_deg", "zoom", "outcome",
                                             "reason")} for r in must if r["outcome"] != "moved"],  # fmt: skip
        "false_alarm_rate": sum(r["outcome"] == "moved" for r in still) / max(1, len(still)),
        "still_frames": len(still),
        "unknown_rate_still": sum(r["outcome"] == "unknown" for r in still) / max(1, len(still)),
        "derived_error_deg": {"n": len(errs), "median": _q(errs, 0.5), "p95": _q(errs, 0.95),
                              "max": max(errs) if errs else None,
                              "share_within_0.1": sum(e <= 0.1 for e in errs) / max(1, len(errs))},  # fmt: skip
        "preset_recognised": sum(p["matched"] == p["target"] for p in day) / max(1, len(day)),
        "preset_returns": len(day),
        "preset_recognised_night": sum(p["matched"] == p["target"] for p in night) / max(1, len(night)),
        "preset_false_matches": sum(bool(p["matched"]) for p in other),
        "preset_other_views": len(other),
        "cpu_s_per_check": {"mean": float(np.mean(cpu)), "median": _q(cpu, 0.5), "p95": _q(cpu, 0.95)},
    }  # fmt: skip


def tables(name: str, rows: list[dict[str, Any]], s: dict[str, Any]) -> str:
    """The Markdown of one variant: moves by size, confounders one by one."""
    md = [f"### Variant `{name}`\n"]
    by_size = []
    for kind, key, sizes in (("move", "rotation_deg", ROTATIONS_DEG), ("zoom", "zoom", ZOOMS)):
        for v in sizes:
            rs = [r for r in rows if r["kind"] == kind and abs(r[key] - v) < 1e-6]
            errs = [r["derived_error_deg"] for r in rs if r["derived_error_deg"] is not None]
            zerr = [
                abs(r["measured_zoom"] - r["zoom"]) for r in rs if r["measured_zoom"] is not None
            ]
            by_size.append([f"rotation {v:g} deg" if kind == "move" else f"zoom x{v:g}", len(rs),
                            sum(r["outcome"] == "moved" for r in rs),
                            sum(r["outcome"] == "unknown" for r in rs),
                            max(errs) if errs else None, max(zerr) if zerr else None])  # fmt: skip
    md.append(markdown_table(["move", "frames", "moved", "unknown", "max derived error (deg)",
                              "max zoom error"], by_size, 3))  # fmt: skip
    conf = []
    for c in ("none",) + CONFOUNDERS:
        rs = [r for r in rows if r["kind"] == "still" and r["confounder"] == c]
        rot = [r["measured_rotation_deg"] for r in rs if r["measured_rotation_deg"] is not None]
        zm = [abs(r["measured_zoom"] - 1) for r in rs if r["measured_zoom"] is not None]
        conf.append([c, len(rs), sum(r["outcome"] == "moved" for r in rs),
                     sum(r["outcome"] == "unknown" for r in rs), max(rot) if rot else None,
                     max(zm) if zm else None])  # fmt: skip
    md.append("\n" + markdown_table(["confounder (camera unmoved)", "frames", "false alarms",
                                     "unknown", "max apparent rotation (deg)",
                                     "max apparent zoom"], conf, 3))  # fmt: skip
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", default="tiny:2,crossroads:1",
                    help="PRESET:CAMERAS[,...] synthetic worlds (seed 0) and cameras of each")  # fmt: skip
    ap.add_argument("--axes", type=int, default=3, help="random axes per rotation size")
    ap.add_argument("--trials", type=int, default=3, help="frames per confounder")
    ap.add_argument("--other-views", type=int, default=4, help="non-preset views per camera")
    ap.add_argument("--pano-width", type=int, default=4096)
    ap.add_argument("--variants", default="default,fine", help=f"of {', '.join(VARIANTS)}")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    code_version()
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    if bad := [n for n in names if n not in VARIANTS]:
        ap.error(f"--variants: unknown {bad}; use {', '.join(VARIANTS)}")
    cfgs = {n: VARIANTS[n] for n in names}
    t_start = time.perf_counter()
    rows: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    presets: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    cameras = []
    for k, spec in enumerate(args.worlds.split(",")):
        preset, _, n = spec.partition(":")
        t0 = time.perf_counter()
        pans_all = camera_panoramas(preset_config(preset, seed=0), int(n or 1), args.pano_width)
        log.info(
            "world %s: %d panoramas in %.0f s", preset, len(pans_all), time.perf_counter() - t0
        )
        for j, pans0 in enumerate(pans_all):
            pans = at_size(pans0, SIZE)
            rng = np.random.default_rng([k, j, 32])
            cases = cases_of(pans, rng, args.axes, args.trials)
            cameras.append({"world": preset, "camera_id": pans.camera.camera_id,
                            "native_size": [pans0.camera.intrinsics.width,
                                            pans0.camera.intrinsics.height],
                            "hfov_deg": pans.camera.intrinsics.hfov_deg})  # fmt: skip
            for name, cfg in cfgs.items():
                rows[name] += check_rows(pans, cases, cfg)
            for name, pr in preset_trials(pans, rng, cfgs, args.other_views).items():
                presets[name] += pr
            log.info(
                "camera %s done at %.0f s", pans.camera.camera_id, time.perf_counter() - t_start
            )
    summary = {n: summarise(rows[n], presets[n]) for n in names}
    data = {
        "size": list(SIZE), "noise_sigma": NOISE_SIGMA, "rotations_deg": list(ROTATIONS_DEG),
        "zooms": list(ZOOMS), "confounders": list(CONFOUNDERS), "cameras": cameras,
        "variants": {n: {"config": {"analysis_px": c.analysis_px, "max_features": c.max_features}}
                     for n, c in cfgs.items()},
        "summary": summary, "wall_s": time.perf_counter() - t_start,
        "cpu_count": os.cpu_count(), "checks": rows, "presets": presets,
    }  # fmt: skip
    head = [[n, f"{s['recall']:.1%} of {s['moves_to_detect']}",
             f"{s['false_alarm_rate']:.1%} of {s['still_frames']}",
             s["derived_error_deg"]["median"], s["derived_error_deg"]["max"],
             f"{s['preset_recognised']:.1%} of {s['preset_returns']}",
             f"{s['preset_false_matches']} of {s['preset_other_views']}",
             s["cpu_s_per_check"]["mean"]] for n, s in summary.items()]  # fmt: skip
    md = [
        "# View checks on synthetic PTZ cameras (issue 32)\n",
        f"{len(cameras)} cameras ({args.worlds}), frames resampled at {SIZE[0]}x{SIZE[1]} "
        f"from {args.pano_width}-px panoramas, sensor noise sigma {NOISE_SIGMA}, JPEG 70-92. "
        "Recall is over rotations >= 0.3 deg and zooms >= 2 %; false alarms are `moved` on "
        "the unmoved camera under one confounder at a time; derived error is the angle "
        "between derived and true orientation; presets: returns under the daytime "
        "confounders (night apart), and other views that must match none. CPU-s is one "
        f"whole check (both frames' features). Wall {data['wall_s']:.0f} s.\n",
        markdown_table(
            [
                "variant",
                "recall",
                "false alarms",
                "derived err median (deg)",
                "derived err max (deg)",
                "presets recognised",
                "false preset matches",
                "CPU-s per check",
            ],
            head,
            3,
        ),  # fmt: skip
    ]
    for n in names:
        md.append(tables(n, rows[n], summary[n]))
        s = summary[n]
        md.append(f"\nNight returns to a preset recognised: {s['preset_recognised_night']:.0%}; "
                  f"unknown among still frames: {s['unknown_rate_still']:.1%}.\n")  # fmt: skip
    write_result(args.out, "view_watch", data, "\n".join(md), config=cfgs,
                 command=bench_command("view_watch", argv))  # fmt: skip
    log.info("view_watch: %s", {n: {k: summary[n][k] for k in ("recall", "false_alarm_rate",
                                                              "preset_recognised")} for n in names})  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
