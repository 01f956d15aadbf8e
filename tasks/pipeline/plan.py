"""What a run would do, before it does it: sites, cameras, imagery searches, compute time.

:func:`plan_run` groups a catalog's enabled cameras into sites exactly as a run does
(:func:`planetcal.tasks.pipeline.sites.group_sites`), counts the imagery searches per provider (one per site and
provider, as :mod:`planetcal.tasks.pipeline.site_job` searches), the frames to fetch by kind, and estimates the
compute from per-site benchmark figures:

    seconds(site) = imagery_s_per_site + reconstruct_s_per_site + overhead_s_per_site
                    + cameras(site) * (frame_s_per_camera + localize_s_per_camera)

Figures come from the per-site results of an earlier run or from benchmark JSON files
when ``benchmarks_dir`` points at them (the JSON keys read are listed in
:data:`BENCHMARK_KEYS`; the median over all values is used); else from the figures shipped
with the package (``cost_figures.json``, measured by ``benchmarks.site_speed``); else from
:data:`DEFAULT_FIGURES`, which are stated guesses for a 1-CPU Dask worker. The wall time on N workers is the makespan of scheduling the sites
longest-first on N workers, each running one site at a time (a site is one task chain).
"""

from __future__ import annotations

import heapq
import json
import statistics
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlsplit

from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.sites import (
    DEFAULT_MAX_GAP_M,
    DEFAULT_MAX_SPAN_M,
    HasPosition,
    SitePlan,
    cameras_per_site,
    group_sites,
)

log = get_logger(__name__)

# Measured per-site figures shipped as package data (see the file's "source").
COST_FIGURES_FILE = "cost_figures.json"

DEFAULT_FIGURES: dict[str, float] = {
    # Searching and downloading ~10 panoramas around a site from a public provider.
    "imagery_s_per_site": 30.0,
    # Cutting, features, matching and rig SfM of ~10 panoramas x 12 views on one CPU core.
    "reconstruct_s_per_site": 600.0,
    # Fetching and judging one camera frame (HTTP snapshot or one HLS frame).
    "frame_s_per_camera": 3.0,
    # Retrieval, matching, RANSAC with unknown focal and refinement of one frame.
    "localize_s_per_camera": 20.0,
    # Scheduling, store I/O and the child processes a site job starts.
    "overhead_s_per_site": 5.0,
}
"""Per-site figures used when no benchmark result provides them (seconds, one worker)."""

BENCHMARK_KEYS: dict[str, tuple[str, ...]] = {
    "imagery_s_per_site": ("imagery_s_per_site", "imagery_seconds_per_site", "search_fetch_s"),
    "reconstruct_s_per_site": (
        "reconstruct_s_per_site",
        "reconstruction_s_per_site",
        "reconstruct_seconds_per_site",
        "seconds_per_site",
    ),
    "frame_s_per_camera": ("frame_s_per_camera", "frame_fetch_s"),
    "localize_s_per_camera": (
        "localize_s_per_camera",
        "localization_s_per_camera",
        "seconds_per_camera",
    ),
    "overhead_s_per_site": ("overhead_s_per_site",),
}
"""For each figure, the JSON keys (at any depth in a results file) that provide it."""


class PlannedCamera(HasPosition, Protocol):
    """What the planner reads of a camera (``planetcal.catalog.cameras.CameraRow`` has it all)."""

    @property
    def image_uri(self) -> str: ...

    @property
    def providers(self) -> tuple[str, ...]: ...

    @property
    def enabled(self) -> bool: ...

    @property
    def imagery_uri(self) -> str | None: ...


@dataclass(frozen=True)
class PlanConfig:
    """How to plan. Distances in metres, money in US dollars per worker-hour."""

    max_gap_m: float = DEFAULT_MAX_GAP_M
    max_span_m: float = DEFAULT_MAX_SPAN_M
    # The run's providers for cameras that name none (planetcal.tasks.pipeline.site_task.SiteJobConfig's).
    default_providers: tuple[str, ...] = ("mapillary", "panoramax")
    benchmarks_dir: Path | None = None  # None: the packaged cost_figures.json
    workers: tuple[int, ...] = (2, 100, 1000)
    usd_per_worker_hour: float = 0.05  # about one on-demand vCPU with 4 GB
    overrides: tuple[tuple[str, float], ...] = ()  # figure name -> seconds, beats both


@dataclass(frozen=True)
class Figures:
    """Per-site timing figures in seconds, and where each came from."""

    values: dict[str, float]
    sources: dict[str, str]

    def site_seconds(self, n_cameras: int) -> float:
        v = self.values
        per_site = v["imagery_s_per_site"] + v["reconstruct_s_per_site"] + v["overhead_s_per_site"]
        return per_site + n_cameras * (v["frame_s_per_camera"] + v["localize_s_per_camera"])


@dataclass(frozen=True)
class WorkerEstimate:
    workers: int
    wall_s: float
    worker_hours: float
    cost_usd: float


@dataclass
class RunPlan:
    """A dry run's answer. Seconds are compute seconds on one worker unless named wall."""

    n_cameras: int
    n_disabled: int
    sites: list[SitePlan]
    site_sizes: dict[int, int]
    searches: dict[str, int]
    frames: dict[str, int]
    figures: Figures
    total_worker_s: float
    longest_site_s: float
    estimates: list[WorkerEstimate]
    usd_per_worker_hour: float
    notes: list[str] = field(default_factory=list)


def _find_numbers(obj: Any, keys: frozenset[str]) -> Iterable[tuple[str, float]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k in keys and isinstance(v, int | float) and not isinstance(v, bool) and v >= 0:
                yield k, float(v)
            else:
                yield from _find_numbers(v, keys)
    elif isinstance(obj, list):
        for v in obj:
            yield from _find_numbers(v, keys)


def _site_job_figures(obj: Any) -> Iterable[tuple[str, float]]:
    """Figures from site-job results (``planetcal.tasks.pipeline.site_task.SiteJobResult`` as JSON: the per-site
    markers of a run folder), found at any depth: ``timings_s`` with the stage times."""
    if isinstance(obj, list):
        for v in obj:
            yield from _site_job_figures(v)
        return
    if not isinstance(obj, dict):
        return
    timings, cams = obj.get("timings_s"), obj.get("cameras")
    if isinstance(timings, dict) and isinstance(cams, list) and not obj.get("reused"):
        t = {k: float(v) for k, v in timings.items() if isinstance(v, int | float)}
        n = len(cams)
        if "search" in t or "fetch" in t:
            yield "imagery_s_per_site", t.get("search", 0.0) + t.get("fetch", 0.0)
        # Only a model that was built counts: one taken from the cache took no time, and a
        # reconstruction that failed part-way says little about one that succeeds.
        if "reconstruct" in t and obj.get("site_model_key") and not obj.get("model_cached"):
            yield "reconstruct_s_per_site", t["reconstruct"]
        if n and "frames" in t:
            yield "frame_s_per_camera", t["frames"] / n
        if n and "localize" in t:
            yield "localize_s_per_camera", t["localize"] / n
        return
    for v in obj.values():
        yield from _site_job_figures(v)


def packaged_figures() -> tuple[dict[str, float], str]:
    """The measured figures shipped with planetcal (seconds) and where they were measured."""
    try:
        data = json.loads((resources.files(__package__) / COST_FIGURES_FILE).read_text())
    except (OSError, json.JSONDecodeError) as exc:  # a broken installation: defaults apply
        log.warning("cannot read the packaged cost figures: %s", exc)
        return {}, ""
    figures = {k: float(v) for k, v in data.get("figures", {}).items() if k in DEFAULT_FIGURES}
    return figures, str(data.get("source", COST_FIGURES_FILE))


def load_figures(
    benchmarks_dir: Path | None = None, overrides: Iterable[tuple[str, float]] = ()
) -> Figures:
    """Per-site figures: overrides, else the median of measured values, else defaults.

    Measured values are read from every ``*.json`` under ``benchmarks_dir`` (at any depth):
    numbers under the keys of :data:`BENCHMARK_KEYS`, and site-job results (a run folder's
    ``sites/<site_id>.json`` markers: pass a run folder to plan from a real run's timings).
    """
    found: dict[str, list[float]] = {k: [] for k in DEFAULT_FIGURES}
    files: dict[str, set[str]] = {k: set() for k in DEFAULT_FIGURES}
    folder = benchmarks_dir
    for path in sorted(folder.rglob("*.json")) if folder is not None and folder.is_dir() else []:
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            log.warning("skipping benchmark result %s: %s", path, exc)
            continue
        assert folder is not None
        label = path.relative_to(folder).as_posix()
        if path.parent.name == "sites":
            label = f"{path.parent.relative_to(folder).as_posix()}/*.json"
        for name, keys in BENCHMARK_KEYS.items():
            for _key, value in _find_numbers(data, frozenset(keys)):
                found[name].append(value)
                files[name].add(label)
        for name, value in _site_job_figures(data):
            found[name].append(value)
            files[name].add(label)
    values: dict[str, float] = {}
    sources: dict[str, str] = {}
    over = dict(overrides)
    unknown = set(over) - set(DEFAULT_FIGURES)
    if unknown:
        raise ValueError(
            f"unknown timing figure(s) {sorted(unknown)}; known: {sorted(DEFAULT_FIGURES)}"
        )
    packaged, packaged_source = packaged_figures()
    for name, default in DEFAULT_FIGURES.items():
        if name in over:
            values[name], sources[name] = float(over[name]), "given"
        elif found[name]:
            values[name] = float(statistics.median(found[name]))
            sources[name] = "measured: " + ", ".join(sorted(files[name]))
        elif name in packaged:
            values[name], sources[name] = packaged[name], f"packaged: {packaged_source}"
        else:
            values[name], sources[name] = default, "default (not measured)"
    return Figures(values, sources)


def makespan_s(durations: Sequence[float], workers: int) -> float:
    """Wall time (s) to run independent jobs on ``workers`` workers, longest first (LPT)."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if not durations:
        return 0.0
    if workers >= len(durations):
        return float(max(durations))
    loads = [0.0] * workers
    heapq.heapify(loads)
    for d in sorted(durations, reverse=True):
        heapq.heappush(loads, heapq.heappop(loads) + d)
    return max(loads)


def _frame_kind(uri: str) -> str:
    parts = urlsplit(uri.strip())
    scheme = parts.scheme.lower()
    hls = parts.path.lower().endswith(".m3u8")
    if scheme in ("http", "https"):
        return "hls stream" if hls else "http still"
    return "local hls" if hls else "local file"


def plan_run(catalog_rows: Sequence[PlannedCamera], cfg: PlanConfig | None = None) -> RunPlan:
    """Plan a run over ``catalog_rows`` (camera catalog rows); nothing is fetched."""
    cfg = cfg or PlanConfig()
    enabled = [c for c in catalog_rows if c.enabled]
    sites = group_sites(enabled, max_gap_m=cfg.max_gap_m, max_span_m=cfg.max_span_m)
    by_id = {c.camera_id: c for c in enabled}

    searches: Counter[str] = Counter()
    for site in sites:
        # One search per (provider, imagery folder) per site, as the site job does.
        sources: set[tuple[str, str | None]] = set()
        for cid in site.camera_ids:
            cam = by_id[cid]
            names = cam.providers or (("local",) if cam.imagery_uri else cfg.default_providers)
            sources.update((n, cam.imagery_uri) for n in names)
        searches.update(name for name, _ in sources)
    frames = Counter(_frame_kind(c.image_uri) for c in enabled)

    figures = load_figures(cfg.benchmarks_dir, cfg.overrides)
    durations = [figures.site_seconds(s.n_cameras) for s in sites]
    total = float(sum(durations))
    estimates = []
    for n in cfg.workers:
        wall = makespan_s(durations, n)
        estimates.append(
            WorkerEstimate(
                workers=n,
                wall_s=wall,
                worker_hours=n * wall / 3600.0,
                cost_usd=n * wall / 3600.0 * cfg.usd_per_worker_hour,
            )
        )
    notes = []
    if any(src.startswith("default") for src in figures.sources.values()):
        notes.append(
            "some figures are defaults, not measurements: plan from a run's own timings "
            "with --benchmarks STORE/runs/RUN_ID"
        )
    plan = RunPlan(
        n_cameras=len(enabled),
        n_disabled=len(catalog_rows) - len(enabled),
        sites=sites,
        site_sizes=cameras_per_site(sites),
        searches=dict(sorted(searches.items())),
        frames=dict(sorted(frames.items())),
        figures=figures,
        total_worker_s=total,
        longest_site_s=max(durations, default=0.0),
        estimates=estimates,
        usd_per_worker_hour=cfg.usd_per_worker_hour,
        notes=notes,
    )
    log.debug(
        "planned %d cameras in %d sites: %.0f worker-seconds", len(enabled), len(sites), total
    )
    return plan


def format_duration(seconds: float) -> str:
    """``4 d 3 h``, ``2 h 05 min``, ``12 min``, ``40 s``."""
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    minutes, _ = divmod(s, 60)
    hours, minutes = divmod(minutes, 60)
    if hours == 0:
        return f"{minutes} min"
    days, hours = divmod(hours, 24)
    if days == 0:
        return f"{hours} h {minutes:02d} min"
    return f"{days} d {hours} h"


def cost_table(plan: RunPlan) -> str:
    """The Markdown table of wall time, worker-hours and cost per worker count."""
    lines = [
        "| workers | wall time | worker-hours | cost (USD) |",
        "|--------:|----------:|-------------:|-----------:|",
    ]
    for e in plan.estimates:
        lines.append(
            f"| {e.workers:,} | {format_duration(e.wall_s)} | {e.worker_hours:,.1f} | "
            f"{e.cost_usd:,.2f} |"
        )
    return "\n".join(lines)


def render_plan(plan: RunPlan) -> str:
    """The plan as Markdown: what runs, the figures used and the cost table."""
    out = [
        "## Run plan",
        "",
        f"- cameras: {plan.n_cameras:,} enabled"
        + (f" ({plan.n_disabled:,} disabled, skipped)" if plan.n_disabled else ""),
        f"- sites: {len(plan.sites):,} (cameras within the grouping gap share one site model)",
        "- imagery searches: "
        + (", ".join(f"{k} {v:,}" for k, v in plan.searches.items()) or "none"),
        "- frames to fetch: " + (", ".join(f"{k} {v:,}" for k, v in plan.frames.items()) or "none"),
        "",
        "| cameras per site | sites |",
        "|-----------------:|------:|",
    ]
    out += [f"| {k} | {v:,} |" for k, v in plan.site_sizes.items()]
    out += ["", "Per-site figures (seconds on one worker):", ""]
    out += ["| figure | seconds | source |", "|:--|--:|:--|"]
    for name, value in plan.figures.values.items():
        out.append(f"| {name} | {value:g} | {plan.figures.sources[name]} |")
    out += [
        "",
        f"Estimated compute: {plan.total_worker_s / 3600:,.1f} worker-hours; the longest site "
        f"takes {format_duration(plan.longest_site_s)}. Cost at "
        f"${plan.usd_per_worker_hour:g} per worker-hour:",
        "",
        cost_table(plan),
    ]
    for note in plan.notes:
        out += ["", f"Note: {note}."]
    return "\n".join(out) + "\n"
