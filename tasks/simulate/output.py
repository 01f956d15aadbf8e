"""The world's files: the folder layout, refusing to replace a folder that holds no world,
JPEGs, the local-provider images.csv, the camera catalog, ground truth and manifest.

The formats are the product's contracts (docs/formats.md, "Synthetic world")::

    OUT/manifest.json      OUT/cameras.parquet      OUT/ground_truth.json
    OUT/imagery/images/*.jpg + OUT/imagery/images.csv    (one local-provider folder)
    OUT/cameras/<camera_id>.jpg                            (distorted still frames)
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.config import config_dict, config_hash
from planetcal.tasks.imagery.providers.local import CSV_COLUMNS
from planetcal.tasks.simulate.config import SynthConfig

IMAGERY_DIR = "imagery"
CAMERAS_DIR = "cameras"
# The local-provider folder format (docs/formats.md) is defined once, by the provider that
# reads it; the capture height columns are added where that list lacks them.
CAPTURE_HEIGHT_COLUMNS = ("capture_height_m", "capture_height_sigma_m")
PANO_CSV_COLUMNS = CSV_COLUMNS + tuple(c for c in CAPTURE_HEIGHT_COLUMNS if c not in CSV_COLUMNS)


class OutputExistsError(FileExistsError):
    """The output folder exists and is not empty (pass overwrite=True to replace it)."""


def prepare_out(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise OutputExistsError(f"output path {out_dir} exists and is not a folder")
        if any(out_dir.iterdir()):
            if not overwrite:
                raise OutputExistsError(
                    f"output folder {out_dir} exists and is not empty; choose another --out or pass --overwrite"
                )
            marker = out_dir / "manifest.json"
            if not marker.exists():
                raise OutputExistsError(
                    f"output folder {out_dir} is not empty and holds no synthetic world (manifest.json); "
                    "refusing to delete it even with --overwrite"
                )


def write_jpeg(path: Path, rgb: NDArray[np.uint8], quality: int) -> None:
    ok = cv2.imwrite(
        str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise OSError(f"could not write {path}")


def capture_height_columns(cfg: SynthConfig, height_m: float) -> dict[str, str]:
    """A panorama's capture height cells for images.csv (height above the road and its
    sigma, metres), or none where the world keeps the height out of its metadata."""
    if not cfg.capture_height_in_metadata:
        return {}
    return {
        "capture_height_m": f"{height_m:.3f}",
        "capture_height_sigma_m": f"{cfg.capture_height_sigma_m:.3f}",
    }


def csv_columns(cfg: SynthConfig) -> tuple[str, ...]:
    """images.csv's columns for ``cfg``: without the capture height columns when the world
    keeps the height out of its metadata, so that a reader finds no such column at all."""
    if cfg.capture_height_in_metadata:
        return PANO_CSV_COLUMNS
    return tuple(c for c in PANO_CSV_COLUMNS if c not in CAPTURE_HEIGHT_COLUMNS)


def write_csv(
    path: Path, rows: list[dict[str, Any]], columns: tuple[str, ...] = PANO_CSV_COLUMNS
) -> None:
    """Write the local-provider ``images.csv``; cells a row lacks are left empty."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        w.writerows(rows)


def write_records(
    out: Path,
    cfg: SynthConfig,
    csv_rows: list[dict[str, Any]],
    catalog_rows: list[dict[str, Any]],
    gt_sites: list[dict[str, Any]],
    gt_cameras: list[dict[str, Any]],
) -> None:
    """Write the world's tables into ``out``: imagery/images.csv, cameras.parquet,
    ground_truth.json and, last, manifest.json (the marker of a complete world)."""
    write_csv(out / IMAGERY_DIR / "images.csv", csv_rows, csv_columns(cfg))
    from planetcal.catalog.cameras import write_cameras

    write_cameras(catalog_rows, out / "cameras.parquet")
    gt = {
        "version": 1,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "config": config_dict(cfg),
        "config_hash": config_hash(cfg),
        "sites": gt_sites,
        "cameras": gt_cameras,
    }
    (out / "ground_truth.json").write_text(json.dumps(gt, indent=1))
    manifest = {
        "version": 1,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "sites": [s["site_id"] for s in gt_sites],
        "config_hash": config_hash(cfg),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
