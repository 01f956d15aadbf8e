"""A small example camera catalog (for tests, docs and trying the CLI).

Eight cameras at two road junctions in Pittsburgh (where the paper's authors work), with
relative frame paths ``cameras/<camera_id>.jpg`` and a folder-provider root ``imagery``.
The frames and imagery are not shipped: the catalog is for validation, import and queries;
runs use the synthetic world (``planetcal synth``), which writes its own catalog.
``examples/cameras.parquet`` and ``examples/cameras_with_errors.parquet`` are these catalogs
as files (a test keeps them in step with this module).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from planetcal.catalog.cameras import CAMERA_SCHEMA, CameraRow, write_cameras

# (name, lat, lon, heading_deg) per camera; the two groups lie ~1.4 km apart.
_EXAMPLE: tuple[tuple[str, float, float, float | None], ...] = (
    ("forbes-morewood-n", 40.444520, -79.942900, 180.0),
    ("forbes-morewood-s", 40.444210, -79.942950, 0.0),
    ("forbes-morewood-e", 40.444380, -79.942600, 270.0),
    ("forbes-morewood-w", 40.444360, -79.943250, None),
    ("fifth-craig-n", 40.447750, -79.950900, 170.0),
    ("fifth-craig-s", 40.447420, -79.951020, 350.0),
    ("fifth-craig-e", 40.447600, -79.950600, 260.0),
    ("fifth-craig-w", 40.447580, -79.951300, 80.0),
)


def example_cameras() -> list[CameraRow]:
    """The example cameras, valid against :data:`planetcal.catalog.cameras.CAMERA_SCHEMA`."""
    rows = []
    for i, (name, lat, lon, heading) in enumerate(_EXAMPLE):
        site = name.rsplit("-", 1)[0]
        rows.append(
            CameraRow(
                camera_id=f"pgh.{name}",
                lat=lat,
                lon=lon,
                image_uri=f"cameras/pgh.{name}.jpg",
                name=name.replace("-", " ").title(),
                heading_deg=heading,
                radius_m=40.0 if i % 2 == 0 else 35.0,
                providers=("local",),
                enabled=name != "forbes-morewood-w",
                tags={"site": site, "city": "pittsburgh"},
                imagery_uri="imagery",
            )
        )
    return rows


def write_example_catalog(path: str | os.PathLike[str]) -> Path:
    """Write the example catalog to ``path`` (Parquet) and return it."""
    write_cameras(example_cameras(), path, providers={"local"})
    return Path(path)


# Rows with one mistake each, for showing what `planetcal catalog validate` reports.
_BAD_ROWS: tuple[dict[str, Any], ...] = (
    {"camera_id": "pgh.forbes-morewood-n", "lat": 40.4446, "lon": -79.9430,
     "image_uri": "cameras/dup.jpg"},  # duplicate id
    {"camera_id": "pgh/liberty bridge", "lat": 40.4349, "lon": -79.9960,
     "image_uri": "cameras/liberty.jpg"},  # characters outside [A-Za-z0-9_.-]
    {"camera_id": "pgh.lost-decimal-point", "lat": 404.406, "lon": -79.9959,
     "image_uri": "cameras/lost.jpg"},  # lat outside [-90, 90]
    {"camera_id": "pgh.no-frame", "lat": 40.4406, "lon": -79.9959,
     "image_uri": None},  # missing image_uri
    {"camera_id": "pgh.street-view", "lat": 40.4410, "lon": -79.9962,
     "image_uri": "https://frames.example.org/sv.jpg",
     "providers": ["streetview"]},  # unknown provider
)  # fmt: skip


def example_rows_with_errors() -> list[dict[str, Any]]:
    """The example cameras as raw rows followed by five bad rows (one mistake each)."""
    return [r.to_row() for r in example_cameras()] + [dict(r) for r in _BAD_ROWS]


def write_example_with_errors(path: str | os.PathLike[str]) -> Path:
    """Write :func:`example_rows_with_errors` as Parquet (no validation: it is meant to fail)."""
    loose = pa.schema([f.with_nullable(True) for f in CAMERA_SCHEMA])
    pq.write_table(pa.Table.from_pylist(example_rows_with_errors(), schema=loose), path)
    return Path(path)
