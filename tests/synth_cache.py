"""A cached synthetic world for tests: ``synth_world("tiny", 0) -> Path``.

Generated once into ``build/test-cache/<preset>-<seed>-<source hash>/`` where the hash
covers the simulator's source (tasks/simulate/*.py and the conventions it renders with),
so a change to the renderer regenerates the world. A lock file serialises parallel test
processes; the world itself appears atomically (written under a temporary name).
"""

from __future__ import annotations

import fcntl
import hashlib
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE_DIR = REPO / "build" / "test-cache"
_SOURCES = ("tasks/simulate/*.py", "tasks/geo.py", "tasks/camera.py")


def source_hash() -> str:
    """sha256 (16 hex digits) of the simulator's source files."""
    h = hashlib.sha256()
    for pattern in _SOURCES:
        for p in sorted(REPO.glob(pattern)):
            if p.name.startswith("traffic") or p.name == "view_sequence.py":
                continue  # traffic clips and view sequences read a world, never change one
            h.update(p.relative_to(REPO).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def synth_world(preset: str = "tiny", seed: int = 0, photos: int = 0) -> Path:
    """The folder of a generated world for ``preset`` and ``seed`` (generated on first use),
    with ``photos`` perspective street photos per site when > 0 (a name of its own, so
    that the clean-up of one variant's old worlds leaves the others alone)."""
    from planetcal.tasks.simulate import generate_world, preset_config

    name = f"{preset}photos{photos}" if photos else preset
    key = f"{name}-{seed}-{source_hash()}"
    dest = CACHE_DIR / key
    if (dest / "manifest.json").is_file():
        return dest
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    with open(CACHE_DIR / f"{name}-{seed}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if (dest / "manifest.json").is_file():  # another process made it meanwhile
                return dest
            # Worlds of older simulator versions are dead weight: drop them.
            for old in CACHE_DIR.glob(f"{name}-{seed}-*"):
                if old.is_dir() and old != dest:
                    shutil.rmtree(old, ignore_errors=True)
            if dest.exists():  # a folder without a manifest is not a finished world
                shutil.rmtree(dest)
            overrides = {"n_street_photos": photos} if photos else {}
            generate_world(preset_config(preset, seed=seed, **overrides), dest)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return dest
