"""Coverage of the reported uncertainties, and what the camera gates of issue 34 cost.

Reads benchmark work folders, each with ``records/<camera>.json`` (calibration records,
with their sigmas) and ``eval.json`` (the evaluate module's per-camera errors against the
truth), and the ``site.json`` files found under the folder's parent (the site models the
records came from, matched by ENU origin). For each quantity it writes the coverage, the
fraction of accepted cameras whose |error| lies within 2 sigma, for the recorded sigma
times each inflation of a grid, and the smallest inflation that reaches 90 %. For the
position it also recomputes the sigma the way the localization now does (the in-site
sigma inflated, the site's GPS placement and scale error added). And it applies each
record-level gate to the accepted cameras: right cameras kept, wrong ones accepted (wrong:
a ground distance off by more than 5 % or the focal by more than 5 %).

    python -m benchmarks.uncertainty_coverage FOLDER [FOLDER ...] --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import bench_command, markdown_table, write_result
from planetcal.tasks.localization.config import LocalizationConfig
from planetcal.tasks.localization.gates import GateConfig
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

INFLATIONS: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 10.0, 15.0, 20.0, 30.0)
WANTED_COVERAGE = 0.90


def _sites_by_origin(folder: Path) -> dict[tuple[float, float], dict[str, Any]]:
    out: dict[tuple[float, float], dict[str, Any]] = {}
    for path in folder.parent.rglob("site.json"):
        doc = json.loads(path.read_text())
        origin = doc.get("origin") or {}
        if "lat" in origin and "lon" in origin:
            out[(round(origin["lat"], 7), round(origin["lon"], 7))] = doc
    return out


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and v is not None else float("nan")


def load_cameras(folder: Path) -> list[dict[str, Any]]:
    """One row per camera of ``folder``: its record, its errors and its site's figures."""
    ev = json.loads((folder / "eval.json").read_text())
    sites = _sites_by_origin(folder)
    rows = []
    for cam in ev["cameras"]:
        path = folder / "records" / f"{cam['camera_id']}.json"
        if not path.exists():
            continue
        rec = json.loads(path.read_text())
        dists = cam.get("distances") or []
        site = sites.get((round(_num(rec.get("enu_origin_lat")), 7),
                          round(_num(rec.get("enu_origin_lon")), 7)), {})  # fmt: skip
        reg = (site.get("stats") or {}).get("registration") or {}
        rows.append(
            {
                "folder": folder.name
                if folder.name not in ("sift", "aliked", "xfeat")
                else f"{folder.parent.name}/{folder.name}",
                "camera_id": cam["camera_id"],
                "record": rec,
                "fx_error_px": _num((cam.get("abs_error") or {}).get("fx")),
                "fx_error_pct": _num((cam.get("pct_error") or {}).get("fx")),
                "cx_error_px": _num((cam.get("abs_error") or {}).get("cx")),
                "cy_error_px": _num((cam.get("abs_error") or {}).get("cy")),
                "rotation_error_deg": _num(cam.get("rotation_error_deg")),
                "position_error_m": _num(cam.get("position_error_m")),
                "position_error_in_site_m": _num(cam.get("position_error_in_site_m")),
                "distance_max_pct": max(
                    (100.0 * abs(a - b) / b for a, b in dists if b), default=float("nan")
                ),
                "placement_sigma_m": _num(
                    reg.get("placement_sigma_m", reg.get("rmse_horizontal_m"))
                ),
                "scale_rel_sigma": _num(reg.get("scale_rel_sigma")),
            }
        )
    return rows


def _site_position_sigma(row: dict[str, Any], cfg: LocalizationConfig) -> float:
    """The position sigma as the localization now reports it, from an older record."""
    rec = row["record"]
    local = _num(rec.get("position_sigma_local_m"))
    if not math.isfinite(local):
        local = cfg.covariance_sigma_inflation * _num(rec.get("position_sigma_m"))
    origin = np.array([_num(rec.get(k)) for k in ("enu_origin_lat", "enu_origin_lon")])
    if not np.all(np.isfinite(origin)):
        return float("nan")
    from planetcal.tasks.geo import EnuFrame

    frame = EnuFrame(origin[0], origin[1], _num(rec.get("enu_origin_alt")))
    centre = frame.enu_from_wgs84(_num(rec.get("lat")), _num(rec.get("lon")), _num(rec.get("alt")))
    distance = float(np.linalg.norm(centre))
    return math.sqrt(local**2 + row["placement_sigma_m"] ** 2
                     + (row["scale_rel_sigma"] * distance) ** 2)  # fmt: skip


def quantities(cfg: LocalizationConfig) -> dict[str, tuple[str, Callable[[dict[str, Any]], float]]]:
    """name -> (error key of the row, sigma of the row)."""
    rec = lambda name: lambda row: _num(row["record"].get(name))  # noqa: E731
    return {
        "focal (recorded)": ("fx_error_px", rec("focal_sigma_px")),
        "position (recorded)": ("position_error_m", rec("position_sigma_m")),
        "position (site placement and scale added)": (
            "position_error_m",
            lambda row: _site_position_sigma(row, cfg),
        ),
        "position in site (recorded local)": (
            "position_error_in_site_m",
            lambda row: _num(
                row["record"].get("position_sigma_local_m", row["record"].get("position_sigma_m"))
            ),  # fmt: skip
        ),
        "rotation (recorded)": ("rotation_error_deg", rec("rotation_sigma_deg")),
        "principal point (recorded)": ("pp_error_px", rec("principal_point_sigma_px")),
    }


def coverage_table(rows: list[dict[str, Any]], cfg: LocalizationConfig) -> list[dict[str, Any]]:
    """Per quantity: cameras with a sigma, coverage per inflation, the smallest inflation
    reaching :data:`WANTED_COVERAGE` (None: none of the grid, or no sigma)."""
    out = []
    for row in rows:
        row["pp_error_px"] = math.hypot(row["cx_error_px"], row["cy_error_px"]) / math.sqrt(2.0)
    accepted = [r for r in rows if r["record"].get("status") == "accepted"]
    for name, (err_key, sigma_of) in quantities(cfg).items():
        pairs = [(r[err_key], sigma_of(r)) for r in accepted]
        pairs = [(e, s) for e, s in pairs if math.isfinite(e) and math.isfinite(s)]
        cov = {k: (float(np.mean([abs(e) <= 2 * k * s for e, s in pairs])) if pairs else None)
               for k in INFLATIONS}  # fmt: skip
        needed = next((k for k in INFLATIONS if (cov[k] or 0) >= WANTED_COVERAGE), None)
        out.append({"quantity": name, "cameras": len(pairs), "coverage": cov,
                    "inflation_for_90pct": needed if pairs else None})  # fmt: skip
    return out


def _wrong(row: dict[str, Any]) -> bool:
    return bool(row["distance_max_pct"] > 5.0 or abs(row["fx_error_pct"]) > 5.0)


def gate_rules(g: GateConfig) -> dict[str, Callable[[dict[str, Any]], bool]]:
    """The record-level gates of issue 34: name -> passes (a record)."""

    def cam(rec: dict[str, Any]) -> dict[str, float]:
        return {k: _num(rec.get(k)) for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2",
                                              "width", "height", "reprojection_error_px")}  # fmt: skip

    def hfov(c: dict[str, float]) -> bool:
        fov = math.degrees(2 * math.atan(c["width"] / (2 * c["fx"])))
        limit = g.max_hfov_fisheye_deg if c["k1"] <= g.fisheye_k1 else g.max_hfov_deg
        return g.min_hfov_deg <= fov <= limit

    rules: dict[str, Callable[[dict[str, float]], bool]] = {
        f"hfov <= {g.max_hfov_deg:g} deg (fisheye {g.max_hfov_fisheye_deg:g})": hfov,
        f"reprojection <= {g.max_reprojection_error_px:g} px / 1000 px": lambda c: (
            c["reprojection_error_px"] <= g.max_reprojection_error_px * c["width"] / 1000
        ),
        f"fy/fx within {100 * g.max_aspect_deviation:g} %": lambda c: (
            abs(c["fy"] / c["fx"] - 1) <= g.max_aspect_deviation
        ),
        "distortion size": lambda c: (
            abs(c["k1"]) <= g.max_abs_k1
            and abs(c["k2"]) <= g.max_abs_k2
            and max(abs(c["p1"]), abs(c["p2"])) <= g.max_abs_tangential
        ),
        "refined (principal point and tangential moved)": lambda c: (
            not (
                c["cx"] == c["width"] / 2 and c["cy"] == c["height"] / 2 and c["p1"] == c["p2"] == 0
            )
        ),
    }
    return {name: (lambda row, f=f: f(cam(row["record"]))) for name, f in rules.items()}


def tradeoff_table(rows: list[dict[str, Any]], g: GateConfig) -> list[dict[str, Any]]:
    """Per rule (and all together) over the cameras accepted in the records: right ones
    kept and wrong ones still accepted."""
    base = [r for r in rows if r["record"].get("status") == "accepted" and r["record"].get("fx")]
    rules = gate_rules(g)
    out = [{"rule": "as recorded", "right_kept": sum(not _wrong(r) for r in base),
            "wrong_accepted": sum(_wrong(r) for r in base)}]  # fmt: skip
    for name, passes in [
        *rules.items(),
        ("all of them", lambda r: all(p(r) for p in rules.values())),
    ]:
        kept = [r for r in base if passes(r)]
        out.append({"rule": name, "right_kept": sum(not _wrong(r) for r in kept),
                    "wrong_accepted": sum(_wrong(r) for r in kept)})  # fmt: skip
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "folders", nargs="+", type=Path, help="work folders with records/ and eval.json"
    )
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args(argv)
    cfg, gates = LocalizationConfig(), GateConfig()
    rows = [row for folder in args.folders for row in load_cameras(folder)]
    log.info("%d cameras from %d folders", len(rows), len(args.folders))
    cov = coverage_table(rows, cfg)
    trade = tradeoff_table(rows, gates)
    md = ["# Uncertainty coverage and the camera gates (issue 34)", "",
          f"{len(rows)} cameras from {', '.join(sorted({r['folder'] for r in rows}))}. Coverage: "
          "accepted cameras whose error is within 2 x inflation x sigma. The site's placement "
          "sigma is its registration's placement_sigma_m where site.json has one, else its GPS "
          "horizontal residual RMS.", ""]  # fmt: skip
    md.append(markdown_table(
        ["quantity", "cameras", *[f"x{k:g}" for k in INFLATIONS], "inflation for 90 %"],
        [[c["quantity"], c["cameras"], *[None if c["coverage"][k] is None else 100 * c["coverage"][k]
                                         for k in INFLATIONS], c["inflation_for_90pct"]]
         for c in cov],
    ))  # fmt: skip
    md += ["", "Gates on the accepted records (wrong: distance max over 5 % or focal error "
           "over 5 %):", ""]  # fmt: skip
    md.append(markdown_table(["rule", "right kept", "wrong accepted"],
                             [[t["rule"], t["right_kept"], t["wrong_accepted"]] for t in trade]))  # fmt: skip
    data = {
        "cameras": [{k: v for k, v in r.items() if k != "record"} for r in rows],
        "coverage": cov,
        "tradeoff": trade,
        "folders": [str(f) for f in args.folders],
    }
    write_result(args.out, "uncertainty_coverage", data, "\n".join(md),
                 command=bench_command("uncertainty_coverage", argv))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
