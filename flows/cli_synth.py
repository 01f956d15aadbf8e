"""``planetcal synth``: generate a synthetic street world with full ground truth.

Exit codes: 0 ok, 2 bad options (unknown preset, impossible parameters, an output folder
that exists and is not empty without ``--overwrite``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from planetcal.tasks.log import get_logger

log = get_logger(__name__)

EXIT_OK = 0
EXIT_USAGE = 2


def _range(text: str | None, option: str) -> tuple[float, float] | None:
    if text is None:
        return None
    parts = text.replace(":", ",").split(",")
    try:
        vals = [float(p) for p in parts if p.strip()]
    except ValueError:
        raise typer.BadParameter(f"{option} takes LOW:HIGH numbers, got {text!r}") from None
    if len(vals) == 1:
        return (vals[0], vals[0])
    if len(vals) != 2:
        raise typer.BadParameter(f"{option} takes LOW:HIGH (or one number), got {text!r}")
    return (vals[0], vals[1])


def synth_command(
    ctx: typer.Context,
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Output folder (must not exist or be empty)."
    ),
    preset: str = typer.Option(
        "standard",
        "--preset",
        "-p",
        help="tiny, easy, standard, hard, synthcutc, or the issue-34 worlds crossroads, "
        "crossroads32, phone, phone-nometa.",
    ),
    seed: int | None = typer.Option(None, "--seed", help="Random seed (default: the preset's)."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace an existing synthetic world in --out."
    ),
    preview: bool = typer.Option(
        False, "--preview", help="Also write OUT/preview.png (contact sheet)."
    ),
    sites: int | None = typer.Option(None, "--sites", help="Number of sites."),
    panoramas: int | None = typer.Option(None, "--panoramas", help="Panoramas per site."),
    pano_width: int | None = typer.Option(
        None, "--pano-width", help="Panorama width in pixels (2:1)."
    ),
    hfov: str | None = typer.Option(
        None, "--hfov-deg", help="Camera horizontal FoV range LOW:HIGH."
    ),
    camera_height: str | None = typer.Option(
        None, "--camera-height-m", help="Camera height range above the road LOW:HIGH."
    ),
    cameras: str | None = typer.Option(None, "--cameras", help="Cameras per site LOW:HIGH."),
    photos: int | None = typer.Option(None, "--photos", help="Perspective street photos per site."),
    workers: int | None = typer.Option(
        None,
        "--workers",
        help="Render processes (default: PLANETCAL_RENDER_WORKERS, else min(CPUs, 8); "
        "the bytes are the same for any number).",
    ),
) -> None:
    """Generate a synthetic world: imagery folder, camera catalog, frames and ground truth
    (`planetcal synth traffic`: a traffic video of one of its cameras)."""
    from planetcal.tasks.simulate import OutputExistsError, generate_world, preset_config

    if ctx.invoked_subcommand is not None:
        return
    if out is None:
        typer.echo("error: missing option --out: the folder to write the world into", err=True)
        raise typer.Exit(EXIT_USAGE)

    overrides: dict[str, Any] = {
        "seed": seed,
        "n_sites": sites,
        "n_panoramas": panoramas,
        "pano_width": pano_width,
        "camera_hfov_deg": _range(hfov, "--hfov-deg"),
        "camera_height_m": _range(camera_height, "--camera-height-m"),
        "n_street_photos": photos,
    }
    cam_range = _range(cameras, "--cameras")
    if cam_range is not None:
        overrides["n_cameras"] = (int(cam_range[0]), int(cam_range[1]))
    try:
        cfg = preset_config(preset, **overrides)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_USAGE) from None
    try:
        summary = generate_world(cfg, out, overwrite=overwrite, preview=preview, workers=workers)
    except OutputExistsError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_USAGE) from None
    typer.echo(
        f"wrote {summary.out_dir}: {summary.n_sites} site(s), {summary.n_panoramas} panoramas, "
        f"{summary.n_photos} street photos, {summary.n_cameras} cameras, "
        f"{summary.n_marker_pairs} marker pairs "
        f"({summary.total_s:.1f} s)"
    )
    if preview:
        typer.echo(f"preview: {summary.out_dir / 'preview.png'}")


def traffic_command(
    world: Path = typer.Option(..., "--world", "-w", help="A synthetic world's folder."),
    camera: str = typer.Option(..., "--camera", "-c", help="Camera id of that world."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (new or empty)."),
    duration: float = typer.Option(30.0, "--duration-s", help="Clip length in seconds."),
    fps: float = typer.Option(25.0, "--fps", help="Frames per second."),
    width: int = typer.Option(0, "--width", help="Video width (0: the camera's own)."),
    frames: bool = typer.Option(False, "--frames", help="JPEG frames instead of video.mp4."),
    flow: float = typer.Option(700.0, "--flow", help="Vehicles per lane and hour."),
    seed: int = typer.Option(0, "--seed", help="Random seed of the traffic."),
) -> None:
    """Render a traffic video of one camera with its ground truth (trajectories, trap
    crossings)."""
    from planetcal.tasks.simulate.traffic import TrafficConfig
    from planetcal.tasks.simulate.traffic_video import render_traffic

    try:
        cfg = TrafficConfig(
            seed=seed,
            fps=fps,
            duration_s=duration,
            width=width,
            container="frames" if frames else "mp4",
            flow_veh_per_h=flow,
        )
        clip = render_traffic(world, camera, out, cfg)
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_USAGE) from None
    typer.echo(
        f"wrote {clip.video}: {clip.n_frames} frames, {clip.n_vehicles} vehicles, "
        f"{clip.n_crossings} trap crossings ({clip.background_s + clip.frames_s:.1f} s)"
    )


def register(app: typer.Typer) -> None:
    """Add the ``synth`` command (and its ``synth traffic``) to ``app``."""
    synth_app = typer.Typer(invoke_without_command=True, add_completion=False)
    synth_app.callback()(synth_command)
    synth_app.command("traffic")(traffic_command)
    app.add_typer(synth_app, name="synth")
