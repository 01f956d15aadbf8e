"""``planetcal reconstruct``: build a site model from a provider folder and print its stats.

Exit codes: 0 the site model is ``ok``; 1 it ran and the site was ``rejected`` (the reason
is printed and written to SITE_DIR/site.json); 2 bad usage or an unreadable folder.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, cast

import typer

from planetcal.tasks.sfm.features.base import FeatureName

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2


def _fmt(x: Any, unit: str = "", nd: int = 2) -> str:
    if isinstance(x, int | float) and x == x:
        return f"{x:.{nd}f}{unit}"
    return "n/a"


def summary_lines(status: str, reason: str, stats: dict[str, Any]) -> list[str]:
    """Human-readable lines for a site's statistics."""
    lines = [f"status: {status}" + (f" ({reason})" if reason else "")]
    lines.append(
        f"images: {stats.get('images_total', 0)} given, {stats.get('images_skipped', 0)} skipped, "
        f"{stats.get('panoramas', 0)} panoramas, {stats.get('photos', 0)} photos"
    )
    for s in stats.get("skipped", [])[:20]:
        lines.append(f"  skipped {s['image_id']}: {s['reason']}")
    if "views_total" in stats:
        lines.append(
            f"views registered: {stats.get('views_registered', 0)} of {stats['views_total']} "
            f"({_fmt(100 * stats.get('registered_fraction', 0.0), ' %', 1)}); "
            f"images registered: {stats.get('images_registered', 0)}"
        )
    if "pairs" in stats:
        p = stats["pairs"]
        lines.append(
            f"pairs: {p['pairs']} matched of {p['pairs_exhaustive']} exhaustive "
            f"(retrieval {p['pairs_retrieval']}, GPS/frusta {p['pairs_gps_frustum']})"
        )
    if "points" in stats:
        lines.append(f"points: {stats['points']}")
    reg = stats.get("registration")
    if reg:
        lines.append(
            f"registration residual: {_fmt(reg.get('rmse_horizontal_m'), ' m')} horizontal, "
            f"{_fmt(reg.get('rmse_vertical_m'), ' m')} vertical, {reg.get('inliers', 0)} of "
            f"{reg.get('positions', 0)} positions inliers (up from {reg.get('up_source', '?')})"
        )
    plane = stats.get("plane")
    if plane:
        if plane.get("ok", True) and "normal" in plane:
            lines.append(
                f"plane fit: tilt {_fmt(plane['tilt_deg'], ' deg')}, rmse {_fmt(plane['rmse_m'], ' m', 3)}, "
                f"{plane['inliers']} inliers, camera height {_fmt(plane['camera_height_m'], ' m')}"
            )
        else:
            lines.append(f"plane fit: failed ({plane.get('reason', '')})")
    t = stats.get("timings", {})
    if "total_s" in t:
        lines.append(f"time: {t['total_s']:.1f} s")
    return lines


def reconstruct_command(
    imagery: Path = typer.Option(
        ..., "--imagery", help="Provider folder (images/ + images.csv, or a synth world)."
    ),
    out: Path = typer.Option(..., "--out", help="Site model folder to write (SITE_DIR)."),
    provider: str = typer.Option("local", "--provider", help="synthetic or local."),
    lat: float | None = typer.Option(
        None, "--lat", help="Centre latitude (with --lon): search around it."
    ),
    lon: float | None = typer.Option(None, "--lon", help="Centre longitude."),
    radius: float = typer.Option(
        40.0, "--radius", help="Search radius in metres around --lat/--lon."
    ),
    features: str = typer.Option("aliked", "--features", help="aliked, xfeat or sift."),
    no_rig: bool = typer.Option(
        False, "--no-rig", help="Turn the panoramic rig constraint off (ablation)."
    ),
    preset: str = typer.Option(
        "default", "--preset", help="Reconstruction preset: default, paper, fast, small."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the statistics as JSON."),
) -> None:
    """Build a metric, geo-registered site model from street-level imagery."""
    from planetcal.tasks.imagery.providers.base import ProviderError
    from planetcal.tasks.imagery.providers.local import LocalProvider
    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider
    from planetcal.tasks.sfm.reconstruct import PRESETS, reconstruct_site

    if provider not in ("synthetic", "local"):
        typer.echo(f"error: --provider must be synthetic or local, got {provider!r}", err=True)
        raise typer.Exit(EXIT_USAGE)
    if features not in ("aliked", "xfeat", "sift"):
        typer.echo(f"error: --features must be aliked, xfeat or sift, got {features!r}", err=True)
        raise typer.Exit(EXIT_USAGE)
    if (lat is None) != (lon is None):
        typer.echo("error: give both --lat and --lon, or neither", err=True)
        raise typer.Exit(EXIT_USAGE)
    if preset not in PRESETS:
        typer.echo(
            f"error: unknown --preset {preset!r}; choose one of {', '.join(PRESETS)}", err=True
        )
        raise typer.Exit(EXIT_USAGE)
    try:
        prov = SyntheticProvider(imagery) if provider == "synthetic" else LocalProvider(imagery)
        records = prov.records if lat is None or lon is None else prov.search(lat, lon, radius)
    except (ProviderError, OSError) as exc:
        typer.echo(f"error: cannot read imagery folder {imagery}: {exc}", err=True)
        raise typer.Exit(EXIT_USAGE) from exc
    base = PRESETS[preset]
    cfg = base.with_(
        features=dataclasses.replace(base.features, name=cast(FeatureName, features)),
        use_rig=not no_rig,
    )
    images = [(r, Path(r.uri)) for r in records if r.uri]
    result = reconstruct_site(images, out, cfg)
    stats = dict(result.stats)
    provider_errors = [
        {"image_id": e.name, "reason": e.reason} for e in getattr(prov, "errors", [])
    ]
    if provider_errors:
        stats["skipped"] = provider_errors + list(stats.get("skipped", []))
        stats["images_skipped"] = stats.get("images_skipped", 0) + len(provider_errors)
        stats["images_total"] = stats.get("images_total", 0) + len(provider_errors)
    if as_json:
        typer.echo(
            json.dumps(
                {"status": result.status, "reason": result.reason, "stats": stats}, default=str
            )
        )
    else:
        for line in summary_lines(result.status, result.reason, stats):
            typer.echo(line)
        typer.echo(f"site model: {out}" + (" (cached)" if result.cached else ""))
    raise typer.Exit(EXIT_OK if result.status == "ok" else EXIT_FAILURE)


def register(app: typer.Typer) -> None:
    app.command("reconstruct")(reconstruct_command)
