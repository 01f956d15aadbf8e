"""``planetcal reconstruct``: build a site model from a provider folder and print its stats.

The model is built in the store every command shares, under the same key as the site job
of ``planetcal run`` gives it (:func:`planetcal.tasks.pipeline.site_task.site_model_key`:
the imagery ids and the reconstruction config), so that ``run`` and ``calibrate`` reuse it
for the same images, and a second ``reconstruct`` does no work; ``--out`` gets a copy,
with the resolved configuration in ``SITE_DIR/config.toml``.

Exit codes: 0 the site model is ``ok``; 1 it ran and the site was ``rejected`` (the reason
is printed and written to SITE_DIR/site.json) or its reconstruction failed; 2 bad usage
or an unreadable folder.
"""

from __future__ import annotations

import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any

import typer

from planetcal.flows.cli_options import (
    EXIT_FAILURE,
    EXIT_OK,
    IMAGERY_HELP,
    OutputFormat,
    check_features,
    config_option,
    emit_json,
    emit_rows,
    fail,
    features_option,
    format_option,
    given,
    overrides_or_exit,
    resolve_or_exit,
    set_option,
    store_option,
)
from planetcal.tasks.config_file import ReconstructOptions, resolved_header, write_resolved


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


def _replace_dir(src: Path, dest: Path) -> None:
    """Copy the folder ``src`` to ``dest``, replacing an earlier site model there whole."""
    if dest.exists() and any(dest.iterdir()) and not (dest / "site.json").is_file():
        fail(f"--out {dest} exists and is not a site model folder: give a new or empty folder")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
    shutil.copytree(src, tmp)
    if dest.exists():
        old = dest.with_name(f".{dest.name}.old-{uuid.uuid4().hex[:8]}")
        dest.rename(old)
        shutil.rmtree(old, ignore_errors=True)
    tmp.rename(dest)


def reconstruct_command(
    ctx: typer.Context,
    imagery: Path = typer.Option(..., "--imagery", help=IMAGERY_HELP),
    out: Path = typer.Option(..., "--out", help="Site model folder to write (SITE_DIR)."),
    provider: str = typer.Option("local", "--provider", help="local or synthetic."),
    store: str | None = store_option(),
    lat: float | None = typer.Option(
        None, "--lat", help="Centre latitude (with --lon): search around it."
    ),
    lon: float | None = typer.Option(None, "--lon", help="Centre longitude."),
    radius: float = typer.Option(
        40.0, "--radius", help="Search radius in metres around --lat/--lon."
    ),
    features: str | None = features_option(),
    no_rig: bool = typer.Option(
        False, "--no-rig", help="Turn the panoramic rig constraint off (ablation)."
    ),
    preset: str = typer.Option(
        "default", "--preset", help="Reconstruction preset: default, paper, fast or small."
    ),
    config: Path | None = config_option(),
    sets: list[str] = set_option(),
    fmt: OutputFormat = format_option(),
) -> None:
    """Build a metric, geo-registered site model from street-level imagery."""
    from planetcal.tasks.imagery.providers.base import ProviderError
    from planetcal.tasks.imagery.providers.local import LocalProvider
    from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig
    from planetcal.tasks.pipeline.children import ChildCrashed, build_site_model
    from planetcal.tasks.pipeline.site_task import SiteJobConfig
    from planetcal.tasks.pipeline.store import open_store

    if provider not in ("synthetic", "local"):
        fail(f"--provider must be synthetic or local, got {provider!r}")
    check_features(features)
    if (lat is None) != (lon is None):
        fail("give both --lat and --lon, or neither")
    pairs: list[tuple[str, Any]] = []
    if given(ctx, "radius"):
        pairs.append(("reconstruct.radius_m", radius))
    if features is not None:
        pairs.append(("reconstruction.features.name", features))
    if no_rig:
        pairs.append(("reconstruction.use_rig", False))
    overrides = overrides_or_exit(config, sets, pairs)
    sections = resolve_or_exit(ReconstructOptions(), overrides, preset, "reconstruct")
    sections = {k: sections[k] for k in ("reconstruct", "reconstruction")}
    options: ReconstructOptions = sections["reconstruct"]
    try:
        prov = SyntheticProvider(imagery) if provider == "synthetic" else LocalProvider(imagery)
        records = (
            prov.records if lat is None or lon is None else prov.search(lat, lon, options.radius_m)
        )
    except (ProviderError, OSError) as exc:
        fail(f"cannot read imagery folder {imagery}: {exc}")
    art = open_store(store)
    images = [(r, Path(r.uri)) for r in records if r.uri]
    job = SiteJobConfig(
        calibrate=CalibrateConfig(reconstruction=sections["reconstruction"]),
        reconstruct_timeout_s=options.reconstruct_timeout_s,
    )
    work = Path(tempfile.mkdtemp(prefix="reconstruct-", dir=_work_root(art)))
    try:
        key, site_dir, cached, info = build_site_model(art, images, job, work)
    except (ChildCrashed, TimeoutError, RuntimeError) as exc:
        fail(f"reconstruction failed: {exc}", EXIT_FAILURE)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = out.resolve()
    _replace_dir(site_dir, out)
    config_path = out / "config.toml"
    write_resolved(config_path, sections, resolved_header(sections, None))
    status, reason = str(info.get("status", "")), str(info.get("reason", ""))
    stats = dict(info.get("stats") or {})
    provider_errors = [
        {"image_id": e.name, "reason": e.reason} for e in getattr(prov, "errors", [])
    ]
    if provider_errors:
        stats["skipped"] = provider_errors + list(stats.get("skipped", []))
        stats["images_skipped"] = stats.get("images_skipped", 0) + len(provider_errors)
        stats["images_total"] = stats.get("images_total", 0) + len(provider_errors)
    doc = {
        "status": status,
        "reason": reason,
        "stats": stats,
        "site_dir": str(out),
        "store_key": key,
        "store": art.url,
        "cached": cached,
        "config": str(config_path),
    }
    if fmt is OutputFormat.json:
        emit_json(doc)
    elif fmt is OutputFormat.csv:
        flat = {k: v for k, v in doc.items() if k != "stats"}
        flat.update({k: v for k, v in stats.items() if not isinstance(v, dict | list)})
        emit_rows([{"what": k, "value": v} for k, v in flat.items()], fmt)
    else:
        for line in summary_lines(status, reason, stats):
            typer.echo(line)
        typer.echo(f"site model: {out}" + (" (from the store)" if cached else ""))
        typer.echo(f"store: {art.url} ({key}); config: {config_path}")
    raise typer.Exit(EXIT_OK if status == "ok" else EXIT_FAILURE)


def _work_root(art: Any) -> Path:
    root = Path(art.cache_dir) / "work"
    root.mkdir(parents=True, exist_ok=True)
    return root


def register(app: typer.Typer) -> None:
    app.command("reconstruct")(reconstruct_command)
