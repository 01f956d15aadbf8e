"""Site grouping: synthetic clusters with known answers, chain splitting, a real catalog."""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from planetcal.tasks.geo import EnuFrame, haversine_m, wgs84_from_ecef
from planetcal.tasks.pipeline.plan import (
    DEFAULT_FIGURES,
    PlanConfig,
    format_duration,
    load_figures,
    makespan_s,
    packaged_figures,
    plan_run,
    render_plan,
)
from planetcal.tasks.pipeline.sites import SitePlan, cameras_per_site, group_sites, site_id_for


@dataclass(frozen=True)
class Cam:
    camera_id: str
    lat: float
    lon: float


def _cams_at(frame: EnuFrame, prefix: str, xy_m: list[tuple[float, float]]) -> list[Cam]:
    """Cameras at ENU offsets (metres) around ``frame``'s anchor."""
    enu = np.array([[x, y, 0.0] for x, y in xy_m])
    p_in_ecef = frame.origin_in_ecef + enu @ frame.ecef_from_enu_rotation.T
    latlon = wgs84_from_ecef(p_in_ecef)
    return [Cam(f"{prefix}{i}", float(a), float(b)) for i, (a, b, _) in enumerate(latlon)]


def test_synthetic_clusters_group_exactly() -> None:
    frame = EnuFrame(40.44, -79.94)
    a = _cams_at(frame, "a", [(0, 0), (30, 0), (30, 40)])  # linked 30 m and 40 m apart
    b = _cams_at(frame, "b", [(500, 0), (540, 10)])
    c = _cams_at(frame, "c", [(0, 1000)])  # alone
    d = _cams_at(frame, "d", [(-100, 0), (-100, 61)])  # 61 m apart, 100 m from a0: not linked
    sites = group_sites(a + b + c + d, max_gap_m=60.0)
    got = sorted(s.camera_ids for s in sites)
    assert got == sorted([("a0", "a1", "a2"), ("b0", "b1"), ("c0",), ("d0",), ("d1",)])
    by_first = {s.camera_ids[0]: s for s in sites}
    assert by_first["c0"].radius_m == 0.0
    assert by_first["c0"].lat == pytest.approx(c[0].lat)
    # The radius covers every member from the centre, and is tight (not an over-estimate).
    for s in sites:
        members = [x for x in a + b + c + d if x.camera_id in s.camera_ids]
        dist = [float(haversine_m(s.lat, s.lon, m.lat, m.lon)) for m in members]
        assert max(dist) <= s.radius_m + 1e-6
        assert max(dist) == pytest.approx(s.radius_m, abs=1e-6)
    assert cameras_per_site(sites) == {1: 3, 2: 1, 3: 1}


def test_site_ids_stable_and_order_independent() -> None:
    frame = EnuFrame(-33.87, 151.21)
    cams = _cams_at(frame, "x", [(0, 0), (20, 0), (300, 0), (320, 5), (900, 900)])
    first = group_sites(cams)
    second = group_sites(list(reversed(cams)))
    assert first == second
    assert all(s.site_id == site_id_for(s.camera_ids) for s in first)
    assert len({s.site_id for s in first}) == len(first)
    assert [s.site_id for s in first] == sorted(s.site_id for s in first)


def test_chain_is_split_by_span() -> None:
    frame = EnuFrame(51.5, -0.12)
    chain = _cams_at(frame, "c", [(50.0 * i, 0.0) for i in range(41)])  # 2 km snake
    unsplit = group_sites(chain, max_gap_m=60.0, max_span_m=5000.0)
    assert len(unsplit) == 1 and unsplit[0].n_cameras == 41
    sites = group_sites(chain, max_gap_m=60.0, max_span_m=150.0)
    # Equal gaps make ties everywhere: the split must not depend on the catalog's order.
    assert group_sites(chain[::-1], max_gap_m=60.0, max_span_m=150.0) == sites
    shuffled = [chain[i] for i in np.random.default_rng(1).permutation(len(chain))]
    assert group_sites(shuffled, max_gap_m=60.0, max_span_m=150.0) == sites
    assert sum(s.n_cameras for s in sites) == 41
    assert sorted(i for s in sites for i in s.camera_ids) == sorted(c.camera_id for c in chain)
    by_id = {c.camera_id: c for c in chain}
    for s in sites:
        pts = [by_id[i] for i in s.camera_ids]
        span = max(float(haversine_m(p.lat, p.lon, q.lat, q.lon)) for p in pts for q in pts)
        assert span <= 150.0 + 1e-6
        assert s.radius_m <= 75.0 + 1e-3
    # A piece holds at most 4 cameras (0, 50, 100, 150 m): at least 11 pieces; complete
    # linkage should not fragment far beyond that.
    assert 11 <= len(sites) <= 16


def test_big_group_is_bisected_then_capped() -> None:
    # A dense 50 x 50 grid 10 m apart: one linked group of 2500 > the linkage limit.
    frame = EnuFrame(35.0, 139.0)
    grid = _cams_at(frame, "g", [(10.0 * i, 10.0 * j) for i in range(50) for j in range(50)])
    sites = group_sites(grid, max_gap_m=15.0, max_span_m=200.0)
    assert sum(s.n_cameras for s in sites) == 2500
    for s in sites:
        assert s.radius_m <= 200.0


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="duplicate camera ids.*'a'"):
        group_sites([Cam("a", 1.0, 1.0), Cam("a", 1.0, 1.0)])
    with pytest.raises(ValueError, match="invalid lat/lon.*'bad'"):
        group_sites([Cam("ok", 1.0, 1.0), Cam("bad", math.nan, 1.0)])
    with pytest.raises(ValueError, match="max_span_m"):
        group_sites([Cam("ok", 1.0, 1.0)], max_gap_m=60.0, max_span_m=30.0)
    assert group_sites([]) == []


def test_antimeridian_pair_is_one_site() -> None:
    cams = [Cam("w", 0.0, 179.99995), Cam("e", 0.0, -179.99995)]  # ~11 m apart
    (site,) = group_sites(cams)
    assert isinstance(site, SitePlan) and site.n_cameras == 2
    assert abs(site.lon) == pytest.approx(180.0, abs=1e-3)
    assert site.radius_m == pytest.approx(5.56, abs=0.1)


def test_usa_json_groups_fast(shared_data: Path) -> None:
    raw = json.loads((shared_data / "opentrafficcammap" / "USA.json").read_text())
    cams = [
        Cam(f"{state}-{county}-{i}", float(c["latitude"]), float(c["longitude"]))
        for state, counties in raw.items()
        for county, rows in counties.items()
        for i, c in enumerate(rows)
    ]
    assert len(cams) == 7029
    t0 = time.perf_counter()
    sites = group_sites(cams)
    elapsed = time.perf_counter() - t0
    assert sum(s.n_cameras for s in sites) == 7029
    assert 1000 < len(sites) < 7029  # some cameras share sites, most stand alone
    assert all(s.radius_m <= 75.0 + 1e-3 for s in sites)
    # Generous bound for a loaded shared box; the benchmark reports the real figure.
    assert elapsed < 5.0


# --- the dry-run plan (tasks/plan.py) ---------------------------------------------------------


@dataclass(frozen=True)
class Row:
    camera_id: str
    lat: float
    lon: float
    image_uri: str = "https://example.org/cam.jpg"
    providers: tuple[str, ...] = ()
    enabled: bool = True
    imagery_uri: str | None = None


def test_makespan_longest_first() -> None:
    assert makespan_s([], 4) == 0.0
    assert makespan_s([5.0, 3.0, 3.0, 2.0, 2.0, 2.0], 2) == 9.0  # 5+2+2 | 3+3+2: LPT
    assert makespan_s([4.0, 1.0], 10) == 4.0
    assert makespan_s([1.0] * 10, 1) == 10.0
    with pytest.raises(ValueError, match="workers"):
        makespan_s([1.0], 0)


def test_plan_counts_sites_searches_and_frames(tmp_path: Path) -> None:
    frame = EnuFrame(40.0, -80.0)
    a = _cams_at(frame, "a", [(0, 0), (20, 0)])
    b = _cams_at(frame, "b", [(1000, 0)])
    rows = [
        Row(a[0].camera_id, a[0].lat, a[0].lon, "https://x.org/live/playlist.m3u8"),
        Row(a[1].camera_id, a[1].lat, a[1].lon, providers=("mapillary",)),
        Row(b[0].camera_id, b[0].lat, b[0].lon, "cameras/b0.jpg", imagery_uri="imagery"),
        Row("off", 41.0, -80.0, enabled=False),
    ]
    cfg = PlanConfig(benchmarks_dir=tmp_path / "none", workers=(1, 2))
    plan = plan_run(rows, cfg)
    assert plan.n_cameras == 3 and plan.n_disabled == 1
    assert plan.site_sizes == {1: 1, 2: 1}
    # Site a: mapillary+panoramax (default) and mapillary again = one search each; site b: local.
    assert plan.searches == {"local": 1, "mapillary": 1, "panoramax": 1}
    assert plan.frames == {"hls stream": 1, "http still": 1, "local file": 1}
    # Figures measured into the package where it ships them, stated defaults for the rest.
    d = {**DEFAULT_FIGURES, **packaged_figures()[0]}
    assert packaged_figures()[0]["reconstruct_s_per_site"] > 0
    per_site = d["imagery_s_per_site"] + d["reconstruct_s_per_site"] + d["overhead_s_per_site"]
    per_cam = d["frame_s_per_camera"] + d["localize_s_per_camera"]
    assert plan.total_worker_s == pytest.approx(2 * per_site + 3 * per_cam)
    one, two = plan.estimates
    assert one.wall_s == pytest.approx(plan.total_worker_s)
    assert two.wall_s == pytest.approx(per_site + 2 * per_cam)
    assert one.cost_usd == pytest.approx(plan.total_worker_s / 3600 * cfg.usd_per_worker_hour)
    assert plan.notes and "defaults" in plan.notes[0]


def test_plan_reads_benchmark_figures(tmp_path: Path) -> None:
    results = tmp_path / "results"
    results.mkdir()
    (results / "reconstruction_speed.json").write_text(
        json.dumps(
            {"sites": [{"reconstruct_s_per_site": 100.0}, {"reconstruct_s_per_site": 300.0}]}
        )
    )
    (results / "synthcutc.json").write_text(json.dumps({"timing": {"localize_s_per_camera": 7.5}}))
    (results / "broken.json").write_text("{oops")
    figs = load_figures(results, overrides=[("frame_s_per_camera", 1.0)])
    assert figs.values["reconstruct_s_per_site"] == 200.0  # median of the two
    assert figs.sources["reconstruct_s_per_site"] == "measured: reconstruction_speed.json"
    assert figs.values["localize_s_per_camera"] == 7.5
    assert (
        figs.values["frame_s_per_camera"] == 1.0 and figs.sources["frame_s_per_camera"] == "given"
    )
    assert figs.sources["imagery_s_per_site"].startswith("default")
    assert load_figures(None).sources["reconstruct_s_per_site"].startswith("packaged")
    with pytest.raises(ValueError, match="unknown timing figure"):
        load_figures(results, overrides=[("nope", 1.0)])


def test_render_plan_has_the_cost_table(tmp_path: Path) -> None:
    frame = EnuFrame(40.0, -80.0)
    cams = _cams_at(frame, "c", [(300.0 * i, 0.0) for i in range(30)])
    plan = plan_run(
        [Row(c.camera_id, c.lat, c.lon) for c in cams], PlanConfig(benchmarks_dir=tmp_path)
    )
    text = render_plan(plan)
    assert "| workers | wall time | worker-hours | cost (USD) |" in text
    for n in ("| 2 |", "| 100 |", "| 1,000 |"):
        assert n in text
    assert "- sites: 30" in text and "| 1 | 30 |" in text
    # 30 equal sites: 2 workers take 15 sites' time, 100 or 1,000 workers one site's.
    two, hundred, thousand = plan.estimates
    assert two.wall_s == pytest.approx(15 * plan.longest_site_s)
    assert hundred.wall_s == thousand.wall_s == pytest.approx(plan.longest_site_s)
    assert format_duration(40) == "40 s" and format_duration(3 * 3600 + 300) == "3 h 05 min"
    assert format_duration(2 * 86400 + 7200) == "2 d 2 h"


def test_plan_reads_an_earlier_runs_site_results(tmp_path: Path) -> None:
    sites = tmp_path / "runs" / "r1" / "sites"
    sites.mkdir(parents=True)
    cams = [{"camera_id": "a", "status": "accepted"}, {"camera_id": "b", "status": "failed"}]
    timings = {"frames": 2.0, "search": 1.0, "fetch": 3.0, "reconstruct": 80.0, "localize": 10.0}
    built = {"cameras": cams, "timings_s": timings, "site_model_key": "sites/abc"}
    (sites / "site-1.json").write_text(json.dumps(built))
    cached = {**built, "cameras": cams[:1], "model_cached": True}
    cached["timings_s"] = {**timings, "reconstruct": 0.1}
    (sites / "site-2.json").write_text(json.dumps(cached))
    failed = {"cameras": cams, "timings_s": {"reconstruct": 5.0}, "site_model_key": None}
    (sites / "site-3.json").write_text(json.dumps(failed))
    figs = load_figures(tmp_path / "runs" / "r1")
    # Neither the cached model nor the failed reconstruction is a figure for building one.
    assert figs.values["reconstruct_s_per_site"] == 80.0
    assert figs.values["imagery_s_per_site"] == 4.0
    assert figs.values["localize_s_per_camera"] == pytest.approx(statistics.median([5.0, 10.0]))
    assert figs.values["frame_s_per_camera"] == pytest.approx(1.5)  # median of 1.0 and 2.0
    assert figs.sources["reconstruct_s_per_site"] == "measured: sites/*.json"
    assert figs.sources["overhead_s_per_site"].startswith("default")
