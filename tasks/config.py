"""Frozen config dataclasses: canonical JSON and the hash that goes into cache keys and rows."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any


def config_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) dataclass config."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"expected a dataclass instance, got {type(cfg).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str, sort_keys=True))


def config_hash(cfg: Any, length: int = 16) -> str:
    """sha256 of the canonical JSON of ``cfg`` (and its class name), first ``length`` hex digits."""
    payload = json.dumps(
        {"type": type(cfg).__qualname__, "value": config_dict(cfg)}, sort_keys=True
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:length]


def content_hash(*parts: str | bytes, length: int = 16) -> str:
    """sha256 over several strings or byte strings, order-sensitive."""
    h = hashlib.sha256()
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()[:length]


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks (models, frames, parts)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()
