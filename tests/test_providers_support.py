"""Helpers shared by the provider tests (no tests here).

Imported as ``test_providers_support`` (pytest puts tests/ on sys.path).
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from planetcal.tasks.imagery.providers.http import HttpConfig

# Fast retries so that a persistent 500 costs milliseconds, not minutes.
FAST = HttpConfig(
    timeout_s=5.0,
    connect_timeout_s=2.0,
    max_attempts=3,
    backoff_initial_s=0.01,
    backoff_max_s=0.02,
    jitter_s=0.0,
    max_retry_after_s=0.5,
    rate_per_s=0.0,
)


def jpeg_bytes(w: int, h: int, seed: int = 0, quality: int = 90) -> bytes:
    rng = np.random.default_rng(seed)
    # Smooth content (a gradient plus a little noise) compresses like a photograph.
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)), (xx + yy) % 256], -1)
    img = np.clip(base + rng.integers(-8, 8, base.shape), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "JPEG", quality=quality)
    return buf.getvalue()


def png_bomb_bytes(w: int = 12000, h: int = 12000) -> bytes:
    """A tiny PNG whose header declares w x h pixels (a decompression bomb)."""
    buf = io.BytesIO()
    Image.new("1", (w, h)).save(buf, "PNG")
    return buf.getvalue()


def offset(lat: float, lon: float, east_m: float, north_m: float) -> tuple[float, float]:
    return lat + north_m / 111_195.0, lon + east_m / (111_195.0 * np.cos(np.radians(lat)))


def assert_secret_absent(
    secret: str, caplog: pytest.LogCaptureFixture, *roots: Path, extra: str = ""
) -> None:
    """The secret is in no captured log line, no file under ``roots`` and not in ``extra``."""
    assert secret not in caplog.text, "token leaked into the logs"
    for rec in caplog.records:
        assert secret not in rec.getMessage()
    assert secret not in extra
    for root in roots:
        for p in Path(root).rglob("*"):
            if p.is_file():
                assert secret.encode() not in p.read_bytes(), f"token leaked into {p}"


def capture_all_logs(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    caplog.set_level(logging.DEBUG, logger="httpx")
    caplog.set_level(logging.DEBUG, logger="httpcore")
    caplog.set_level(logging.DEBUG, logger="planetcal")


def world_colour(rays: np.ndarray) -> np.ndarray:
    """A smooth colour (N, 3) uint8 for unit rays (N, 3): each channel follows one axis."""
    return np.clip(np.round(127.5 * (1.0 + rays)), 0, 255).astype(np.uint8)


def render_face(face: str, size: int) -> np.ndarray:
    """An S x S cube face (H, W, 3) painted with :func:`world_colour` of its rays."""
    from planetcal.tasks.imagery.providers.pano_math import ray_from_cube_face

    u, v = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    rays = ray_from_cube_face(face, np.stack([u.ravel(), v.ravel()], 1), size)
    return world_colour(rays).reshape(size, size, 3)


def render_equirect(width: int, R_world_from_pano: np.ndarray | None = None) -> np.ndarray:
    """A W x W/2 panorama painted with :func:`world_colour` of world rays."""
    from planetcal.tasks.geo import ray_from_equirect

    h = width // 2
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(h) + 0.5)
    rays = ray_from_equirect(np.stack([u.ravel(), v.ravel()], 1), width, h)
    if R_world_from_pano is not None:
        rays = rays @ np.asarray(R_world_from_pano).T
    return world_colour(rays).reshape(h, width, 3)


def encode(img: np.ndarray, quality: int = 95) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


# --- a toy plugin package, written and installed by tests (E's calibrate test reuses it) ---

TOY_DIST = "planetcal-toy-folder-provider"
TOY_MODULE = "planetcal_toy_folder_provider"
TOY_NAME = "toyfolder"

_TOY_PYPROJECT = f'''[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "{TOY_DIST}"
version = "0.0.1"
description = "A planetcal imagery provider over a folder of pictures and a JSON index"

[project.entry-points."planetcal.providers"]
{TOY_NAME} = "{TOY_MODULE}:ToyFolderProvider"

[tool.setuptools]
py-modules = ["{TOY_MODULE}"]
'''

_TOY_MODULE = '''"""A third-party provider: pictures in a folder, positions in index.json.

index.json: [{"file": "a.jpg", "lat": ..., "lon": ..., "heading": ...}, ...]
Constructed with root= (the folder), like the built-in folder providers.
"""

import json
import shutil
from pathlib import Path
from typing import ClassVar

import numpy as np

from planetcal.tasks.geo import haversine_m
from planetcal.tasks.imagery.providers.base import ImageryRecord, ProviderError


class ToyFolderProvider:
    name: ClassVar[str] = "toyfolder"
    cache_metadata: ClassVar[bool] = True
    cache_pixels: ClassVar[bool] = True

    def __init__(self, root):
        self.root = Path(root)
        index = self.root / "index.json"
        if not index.is_file():
            raise ProviderError(f"toyfolder: {index} not found")
        self.items = json.loads(index.read_text())

    def search(self, lat, lon, radius_m):
        recs = []
        for it in self.items:
            d = float(haversine_m(lat, lon, it["lat"], it["lon"]))
            if d <= radius_m:
                w, h = it.get("width"), it.get("height")
                kind = "spherical" if w and h and w == 2 * h else "perspective"
                recs.append((d, ImageryRecord(
                    provider=self.name, image_id=it["file"], lat=it["lat"], lon=it["lon"],
                    alt=it.get("alt"), camera_type=kind, heading_deg=it.get("heading"), pitch_deg=0.0,
                    roll_deg=0.0, width=w, height=h, uri=str((self.root / it["file"]).resolve()),
                    licence="CC0",
                )))
        return [r for _, r in sorted(recs, key=lambda t: t[0])]

    def fetch(self, record, dest):
        dest = Path(dest)
        dest.mkdir(parents=True, exist_ok=True)
        out = dest / record.image_id
        shutil.copyfile(record.uri, out)
        return out
'''


def write_toy_plugin(folder: Path) -> Path:
    """Write the toy plugin's source package under ``folder``; return its directory."""
    pkg = Path(folder) / "toy-plugin"
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "pyproject.toml").write_text(_TOY_PYPROJECT)
    (pkg / f"{TOY_MODULE}.py").write_text(_TOY_MODULE)
    return pkg


def pip(*args: str) -> None:
    import subprocess
    import sys

    subprocess.run(
        [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )


def install_toy_plugin(folder: Path) -> None:
    """pip-install the toy plugin into this venv (offline: no deps, no build isolation)."""
    import importlib

    pip("install", "--no-deps", "--no-build-isolation", "--no-index", str(write_toy_plugin(folder)))
    importlib.invalidate_caches()


def uninstall_toy_plugin() -> None:
    import importlib
    import sys

    pip("uninstall", "-y", TOY_DIST)
    sys.modules.pop(TOY_MODULE, None)
    importlib.invalidate_caches()
