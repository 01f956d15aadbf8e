"""The HTML report of a run (``planetcal report``): one static page that needs no network.

The page holds the run's summary (cameras by status and by reason, times), a map of the
cameras with their headings (an SVG in a local east/north frame: no tile server),
histograms of focal length, inliers, reprojection error and uncertainty (SVG), and a card
per camera with its inspect pictures, status, reasons and figures. It has no scripts;
its pictures are PNG files in a folder beside it, referenced by relative paths, so the
page and that folder can be moved or served together.
"""

from __future__ import annotations

import html
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.log import get_logger
from planetcal.tasks.record import CalibrationRecord

log = get_logger(__name__)

STATUS_COLOURS = {"accepted": "#1a9850", "rejected": "#f08c00", "failed": "#d7301f"}


@dataclass(frozen=True)
class CameraCard:
    """One camera of the report. Picture paths are relative to the page's folder;
    ``lat``/``lon``/``heading_deg`` place it on the map when the record has no pose
    (from the camera catalog, degrees)."""

    record: CalibrationRecord
    overlay: str | None = None
    birdseye: str | None = None
    summary: list[str] = field(default_factory=list)
    note: str = ""
    lat: float | None = None
    lon: float | None = None
    heading_deg: float | None = None


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def reason_clauses(reason: str) -> list[str]:
    """The clauses of a record's reason (``;``-separated), each cut to its name before
    a colon for counting (``inlier_ratio: 0.27 < 0.3`` counts as ``inlier_ratio``)."""
    out = []
    for part in (reason or "").split(";"):
        part = part.strip()
        if part:
            out.append(part.split(":")[0].strip()[:80])
    return out


def _parse_time(v: Any) -> datetime | None:
    if isinstance(v, datetime):
        return v
    if isinstance(v, str) and v:
        try:
            return datetime.fromisoformat(v)
        except ValueError:
            return None
    return None


# --- parts of the page -------------------------------------------------------------------


def summary_html(run: dict[str, Any] | None, cards: Sequence[CameraCard]) -> str:
    """The run's row and the cameras counted by status and by reason, as HTML."""
    status = Counter(c.record.status for c in cards)
    reasons = Counter(r for c in cards if c.record.status != "accepted"
                      for r in reason_clauses(c.record.reason))  # fmt: skip
    rows = []
    if run:
        start, end = _parse_time(run.get("started_at")), _parse_time(run.get("finished_at"))
        took = f"{(end - start).total_seconds():.0f} s" if start and end else "-"
        for k, v in (("run", run.get("run_id")), ("status", run.get("status")),
                     ("started", start or "-"), ("finished", end or "-"), ("duration", took),
                     ("software", run.get("software_version") or "-"),
                     ("config hash", run.get("config_hash") or "-")):  # fmt: skip
            rows.append(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>")
    counts = "".join(
        f'<span class="pill" style="background:{STATUS_COLOURS[s]}">{_e(s)} {status.get(s, 0)}</span>'
        for s in ("accepted", "rejected", "failed")
    )
    reason_rows = "".join(
        f"<tr><td>{_e(r)}</td><td class='num'>{n}</td></tr>" for r, n in reasons.most_common(20)
    )
    return (
        f'<section id="summary"><h2>Summary</h2><table class="kv">{"".join(rows)}</table>'
        f'<p class="counts">{len(cards)} cameras: {counts}</p>'
        + (
            f'<h3>Reasons (rejected and failed)</h3><table class="reasons"><tr><th>reason</th>'
            f"<th>cameras</th></tr>{reason_rows}</table>"
            if reason_rows
            else ""
        )
        + "</section>"
    )


def _position(c: CameraCard) -> tuple[float, float, float | None] | None:
    r = c.record
    if r.lat is not None and r.lon is not None and r.status != "failed":
        return float(r.lat), float(r.lon), r.heading_deg
    if c.lat is not None and c.lon is not None:
        return float(c.lat), float(c.lon), c.heading_deg
    return None


def map_svg(cards: Sequence[CameraCard], size_px: int = 560) -> str:
    """An SVG map, north up, of the cameras in a local east/north frame around their mean
    position: a dot per camera coloured by status, a line along its heading and a scale
    bar; cameras with no known position are left out (and counted under the map)."""
    placed = [(c, p) for c in cards if (p := _position(c)) is not None]
    if not placed:
        return '<p class="note">No camera has a known position.</p>'
    lat0 = float(np.mean([p[0] for _, p in placed]))
    lon0 = float(np.mean([p[1] for _, p in placed]))
    frame = EnuFrame(lat0, lon0, 0.0)
    en = frame.enu_from_wgs84(
        np.array([p[0] for _, p in placed]), np.array([p[1] for _, p in placed]),
        np.zeros(len(placed)),
    )[:, :2]  # fmt: skip
    half = max(20.0, float(np.abs(en).max()) * 1.15 + 10.0)  # metres from centre to edge
    ppm = size_px / (2 * half)

    def xy(e: float, n: float) -> tuple[float, float]:
        return (e + half) * ppm, (half - n) * ppm

    parts = [
        f'<svg id="map" xmlns="http://www.w3.org/2000/svg" width="{size_px}" height="{size_px}" '
        f'viewBox="0 0 {size_px} {size_px}" role="img" aria-label="camera map">',
        f'<rect width="{size_px}" height="{size_px}" fill="#f4f4f0" stroke="#999"/>',
    ]
    arrow = 0.08 * size_px
    for (c, (_lat, _lon, heading)), (e, n) in zip(placed, en, strict=True):
        x, y = xy(float(e), float(n))
        colour = STATUS_COLOURS.get(c.record.status, "#555")
        if heading is not None and math.isfinite(float(heading)):
            h = math.radians(float(heading))
            parts.append(
                f'<line x1="{x:.1f}" y1="{y:.1f}" x2="{x + arrow * math.sin(h):.1f}" '
                f'y2="{y - arrow * math.cos(h):.1f}" stroke="{colour}" stroke-width="3"/>'
            )
        parts.append(
            f'<circle cx="{x:.1f}" cy="{y:.1f}" r="6" fill="{colour}" stroke="#222">'
            f"<title>{_e(c.record.camera_id)}: {_e(c.record.status)}</title></circle>"
            f'<text x="{x + 8:.1f}" y="{y + 14:.1f}" font-size="11">{_e(c.record.camera_id)}</text>'
        )
    bar = _nice(0.25 * 2 * half)
    x0, y0 = 16.0, size_px - 18.0
    parts.append(
        f'<line x1="{x0}" y1="{y0}" x2="{x0 + bar * ppm:.1f}" y2="{y0}" stroke="#000" '
        f'stroke-width="3"/><text x="{x0}" y="{y0 - 6}" font-size="12">{bar:g} m</text>'
        f'<text x="{size_px - 24}" y="22" font-size="16" font-weight="bold">N</text>'
        f'<line x1="{size_px - 18}" y1="60" x2="{size_px - 18}" y2="28" stroke="#000" '
        'stroke-width="2"/></svg>'
    )
    missing = len(cards) - len(placed)
    note = f'<p class="note">{missing} camera(s) without a known position.</p>' if missing else ""
    return "".join(parts) + note


def _nice(x: float) -> float:
    p = 10.0 ** math.floor(math.log10(x))
    return max(m * p for m in (1.0, 2.0, 5.0) if m * p <= x)


def histogram_svg(title: str, unit: str, values: Sequence[float], bins: int = 12) -> str:
    """A small SVG histogram of ``values`` (finite ones) titled ``title`` in ``unit``."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(float(x))], float)
    w, h, pad = 260, 150, 28
    head = f'<figure class="hist"><figcaption>{_e(title)} ({_e(unit)}), n={len(v)}</figcaption>'
    if len(v) == 0:
        return head + '<p class="note">no values</p></figure>'
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-9:
        # One value: a unit-wide bin around it, not below zero for a non-negative figure.
        lo, hi = (max(lo - 0.5, 0.0) if lo >= 0 else lo - 0.5), hi + 0.5
    counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
    top = max(int(counts.max()), 1)
    bw = (w - 2 * pad) / bins
    bars = []
    for i, n in enumerate(counts):
        bh = (h - 2 * pad) * n / top
        bars.append(
            f'<rect x="{pad + i * bw:.1f}" y="{h - pad - bh:.1f}" width="{bw - 1:.1f}" '
            f'height="{bh:.1f}" fill="#3b6fb6"><title>{edges[i]:.3g} to {edges[i + 1]:.3g}: '
            f"{int(n)}</title></rect>"
        )
    return (
        head
        + f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">'
        + "".join(bars)
        + f'<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="#333"/>'
        + f'<text x="{pad}" y="{h - 10}" font-size="11">{lo:.3g}</text>'
        + f'<text x="{w - pad}" y="{h - 10}" font-size="11" text-anchor="end">{hi:.3g}</text>'
        + f'<text x="4" y="{pad - 6}" font-size="11">max {top}</text></svg></figure>'
    )


def distributions_html(cards: Sequence[CameraCard]) -> str:
    """Histograms over the cameras that have each figure (accepted and rejected)."""
    recs = [c.record for c in cards]

    def col(name: str) -> list[float]:
        return [float(getattr(r, name)) for r in recs if getattr(r, name) is not None]

    figs = [
        histogram_svg("focal fx", "px", col("fx")),
        histogram_svg("inliers", "count", col("num_inliers")),
        histogram_svg("reprojection error", "px", col("reprojection_error_px")),
        histogram_svg("focal uncertainty", "px", col("focal_sigma_px")),
        histogram_svg("position uncertainty", "m", col("position_sigma_m")),
    ]
    return f'<section id="distributions"><h2>Distributions</h2><div class="hists">{"".join(figs)}</div></section>'


def _figure(label: str, value: Any, fmt: str) -> str:
    shown = "-" if value is None else format(float(value), fmt)
    return f"<tr><th>{_e(label)}</th><td>{_e(shown)}</td></tr>"


def card_html(c: CameraCard) -> str:
    """One camera's card: pictures, status, reasons, figures."""
    r = c.record
    colour = STATUS_COLOURS.get(r.status, "#555")
    imgs = "".join(
        f'<img src="{_e(src)}" alt="{_e(r.camera_id)} {kind}">'
        for kind, src in (("overlay", c.overlay), ("bird's-eye view", c.birdseye))
        if src
    )
    reasons = "".join(f"<li>{_e(x.strip())}</li>" for x in (r.reason or "").split(";") if x.strip())
    figures = "".join(
        _figure(*f)
        for f in (
            ("fx (px)", r.fx, ".1f"),
            ("fy (px)", r.fy, ".1f"),
            ("focal σ (px)", r.focal_sigma_px, ".2f"),
            ("cx (px)", r.cx, ".1f"),
            ("cy (px)", r.cy, ".1f"),
            ("k1", r.k1, ".4f"),
            ("heading (°)", r.heading_deg, ".1f"),
            ("tilt (°)", r.tilt_deg, ".1f"),
            ("height (m)", r.camera_height_m, ".2f"),
            ("position σ (m)", r.position_sigma_m, ".2f"),
            ("inliers", r.num_inliers, ".0f"),
            ("inlier ratio", r.inlier_ratio, ".2f"),
            ("reprojection (px)", r.reprojection_error_px, ".2f"),
            ("matched views", r.matched_views, ".0f"),
        )  # fmt: skip
    )
    note = f'<p class="note">{_e(c.note)}</p>' if c.note and r.status != "failed" else ""
    if r.status == "failed" and r.fx is None:
        figures = ""  # nothing was estimated: the reasons say why
    text = (
        f"<details><summary>summary</summary><pre>{_e(chr(10).join(c.summary))}</pre></details>"
        if c.summary
        else ""
    )
    why = f'<ul class="reasons">{reasons}</ul>' if reasons else '<p class="ok">all gates passed</p>'
    return (
        f'<article class="card status-{_e(r.status)}" id="cam-{_e(r.camera_id)}">'
        f'<h3>{_e(r.camera_id)} <span class="pill" style="background:{colour}">{_e(r.status)}</span></h3>'
        f'<div class="pics">{imgs}</div>{why}{note}'
        + (f'<table class="figures">{figures}</table>' if figures else "")
        + f"{text}</article>"
    )


_CSS = """
body{font-family:system-ui,sans-serif;margin:0;background:#fafafa;color:#222}
header{background:#1f2d3d;color:#fff;padding:12px 20px}
main{padding:12px 20px} h2{border-bottom:2px solid #ccc}
.kv th{text-align:left;padding-right:12px} .num{text-align:right}
.pill{color:#fff;border-radius:10px;padding:2px 9px;margin-right:6px;font-size:0.85em}
.top{display:flex;flex-wrap:wrap;gap:24px}
.hists{display:flex;flex-wrap:wrap;gap:12px} figure.hist{margin:0}
.cards{display:grid;grid-template-columns:repeat(auto-fill,minmax(460px,1fr));gap:16px}
.card{background:#fff;border:1px solid #ccc;border-left:8px solid #999;padding:8px 12px}
.status-accepted{border-left-color:#1a9850}.status-rejected{border-left-color:#f08c00}
.status-failed{border-left-color:#d7301f}
.pics img{width:100%;display:block;margin-bottom:6px}
.reasons li{color:#b03000} .note{color:#666} .ok{color:#1a9850}
.figures{font-size:0.85em;columns:2} .figures th{text-align:left;font-weight:normal;color:#555}
"""


def render_report(
    out_html: Path, run: dict[str, Any] | None, cards: Sequence[CameraCard], title: str = ""
) -> Path:
    """Write the page to ``out_html`` (its pictures already in place, their paths relative
    to its folder); failed cards first, then rejected, then accepted, each by camera id."""
    order = {"failed": 0, "rejected": 1, "accepted": 2}
    cards = sorted(cards, key=lambda c: (order.get(c.record.status, 3), c.record.camera_id))
    run_id = (run or {}).get("run_id", "")
    title = title or f"planetcal report {run_id}".strip()
    page = (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>{_e(title)}</h1></header><main>"
        f'<div class="top">{summary_html(run, cards)}'
        f'<section id="map-section"><h2>Map</h2>{map_svg(cards)}</section></div>'
        f"{distributions_html(cards)}"
        f'<section id="cameras"><h2>Cameras</h2><div class="cards">'
        f"{''.join(card_html(c) for c in cards)}</div></section></main></body></html>\n"
    )
    out_html = Path(out_html)
    out_html.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_html.with_name(out_html.name + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(out_html)
    log.info("report: %d cameras -> %s", len(cards), out_html)
    return out_html
