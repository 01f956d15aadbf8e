"""Shared benchmark helpers: machine description, atomic JSON and Markdown writing into
``benchmarks/results/``, and small table/number formatting."""

from __future__ import annotations

import json
import math
import os
import platform
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "benchmarks" / "results"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def _clean(o: Any) -> Any:
    """Non-finite floats become None so the file is strict JSON."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    return o


def _atomic_write(path: Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_json(path: Path, obj: Any) -> Path:
    """Write ``obj`` as indented strict JSON (NaN/inf -> null), atomically."""
    text = json.dumps(
        _clean(json.loads(json.dumps(obj, default=_json_default))), indent=2, allow_nan=False
    )
    return _atomic_write(path, text + "\n")


def write_markdown(path: Path, text: str) -> Path:
    """Write Markdown ``text`` (newline-terminated), atomically."""
    return _atomic_write(path, text if text.endswith("\n") else text + "\n")


def fmt(v: Any, digits: int = 1) -> str:
    """A table cell: '–' for missing/non-finite, fixed digits for floats."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 1) -> str:
    """A GitHub Markdown table; cells through :func:`fmt`."""
    if any(len(r) != len(headers) for r in rows):
        raise ValueError("every row needs one cell per header")
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(fmt(c, digits) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def machine_info() -> dict[str, Any]:
    """CPU count, load averages, memory, Python and key library versions, UTC time."""
    info: dict[str, Any] = {
        "time_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "cpu_count": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    }
    try:
        info["load_avg_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        info["load_avg_1_5_15"] = None
    try:
        import psutil

        info["memory_total_gib"] = round(psutil.virtual_memory().total / (1 << 30), 1)
    except Exception:
        info["memory_total_gib"] = None
    for mod in ("pycolmap", "onnxruntime", "cv2", "numpy"):
        try:
            info[f"{mod}_version"] = __import__(mod).__version__
        except Exception:
            info[f"{mod}_version"] = None
    return info


def load_note(
    before: Sequence[float] | None, after: Sequence[float] | None, cpus: int | None
) -> str:
    """One sentence on machine load: 1-min load average before and after, against cores."""
    if not before or not after:
        return "machine load unknown"
    return (
        f"1-min load average {before[0]:.1f} before and {after[0]:.1f} after the run on "
        f"{cpus} cores (above {cpus} means other work was competing for the CPU)"
    )


def cached_world(cfg: Any, dest: Path) -> tuple[Path, float]:
    """The synthetic world of ``cfg`` (a ``tasks.simulate.SynthConfig``) in ``dest``, and the
    seconds generating it took now (0 when it was there). A folder without a manifest, or
    whose manifest names another config hash (an older preset, a changed generator
    parameter), is generated again: a benchmark must not score a stale world."""
    import shutil
    import time

    from planetcal.tasks.config import config_hash
    from planetcal.tasks.log import get_logger
    from planetcal.tasks.simulate import generate_world

    manifest = dest / "manifest.json"
    if manifest.is_file():
        try:
            if json.loads(manifest.read_text()).get("config_hash") == config_hash(cfg):
                return dest, 0.0
        except (OSError, ValueError):
            pass
    get_logger("benchmarks").info("generating the %s world into %s", cfg.preset, dest)
    t0 = time.perf_counter()
    if dest.exists():
        shutil.rmtree(dest)
    generate_world(cfg, dest)
    return dest, time.perf_counter() - t0


def tuned_recon_config(base_preset: str, tuning: dict[str, Any] | None = None) -> Any:
    """``tasks.reconstruct.PRESETS[base_preset]`` with the benchmarks' knobs applied; a knob
    that is absent or None keeps the preset's value: ``features`` (name), ``max_keypoints``
    (per view), ``resize_max`` (longest side the extractor sees, px), ``views`` (per
    panorama), ``view_px`` (square view size), ``view_pitch`` (degrees, up +),
    ``down_views`` (views of the tilted ring per panorama), ``down_pitch`` (its pitch,
    degrees), ``top_k`` (retrieval neighbours per view), ``gps_pairs`` (frustum neighbours
    per view); any other key is a ReconstructionConfig field (e.g. use_rig)."""
    import dataclasses

    from planetcal.tasks.sfm.reconstruct import PRESETS

    cfg = PRESETS[base_preset]
    t = {k: v for k, v in (tuning or {}).items() if v is not None}
    fc, cut, retrieval = cfg.features, cfg.cut, cfg.retrieval
    if "features" in t:
        fc = dataclasses.replace(fc, name=t.pop("features"))
    if "max_keypoints" in t:
        fc = dataclasses.replace(fc, max_keypoints=int(t.pop("max_keypoints")))
    if "resize_max" in t:
        fc = dataclasses.replace(fc, resize_max=int(t.pop("resize_max")))
    if "views" in t:
        cut = dataclasses.replace(cut, num_views=int(t.pop("views")))
    if "view_px" in t:
        px = int(t.pop("view_px"))
        cut = dataclasses.replace(cut, width=px, height=px)
    if "view_pitch" in t:
        cut = dataclasses.replace(cut, pitch_deg=float(t.pop("view_pitch")))
    if "down_views" in t:
        cut = dataclasses.replace(cut, down_views=int(t.pop("down_views")))
    if "down_pitch" in t:
        cut = dataclasses.replace(cut, down_pitch_deg=float(t.pop("down_pitch")))
    if "top_k" in t:
        retrieval = dataclasses.replace(retrieval, top_k=int(t.pop("top_k")))
    if "gps_pairs" in t:
        retrieval = dataclasses.replace(retrieval, max_gps_pairs_per_view=int(t.pop("gps_pairs")))
    return cfg.with_(features=fc, cut=cut, retrieval=retrieval, **t)


def _top_level_items(text: str) -> list[str]:
    """``text`` split at the commas outside brackets, so that tuple values stay whole."""
    items, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += (ch in "([{") - (ch in ")]}")
        if ch == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    return [*items, text[start:]]


def config_overrides(text: str, cls: type, flag: str, ap: Any) -> dict[str, Any]:
    """``key=value,...`` -> field overrides of the dataclass ``cls`` (given as ``flag``); an
    unknown field or a value that is not a Python literal is a usage error (``ap.error``)
    naming it; for the ``--localization`` and ``--reconstruction`` flags of the benchmarks."""
    import ast
    import dataclasses

    fields = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, Any] = {}
    for item in (t.strip() for t in _top_level_items(text) if t.strip()):
        key, sep, value = item.partition("=")
        if not sep or key.strip() not in fields:
            ap.error(f"{flag}: {item!r} is not FIELD=VALUE of {cls.__name__}")
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            ap.error(f"{flag}: {value!r} for {key} is not a Python literal")
    return out


def matcher_confidence_arg(text: str) -> tuple[tuple[str, float, float], ...]:
    """``NAME:DEPTH:WIDTH,...`` (e.g. ``xfeat:0.95:0.95``) -> the (features, depth, width)
    tuples of ``ReconstructionConfig.pair_matcher_confidence``; for argparse's ``type``."""
    import argparse

    out: list[tuple[str, float, float]] = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        parts = item.split(":")
        try:
            if len(parts) != 3:
                raise ValueError
            out.append((parts[0], float(parts[1]), float(parts[2])))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{item!r} is not NAME:DEPTH:WIDTH (e.g. xfeat:0.95:0.95; <= 0 disables one)"
            ) from None
    return tuple(out)


def add_pair_matcher_confidence_arg(ap: Any) -> None:
    """``--pair-matcher-confidence`` on an argparse parser (site_speed, synthcutc)."""
    ap.add_argument(
        "--pair-matcher-confidence",
        type=matcher_confidence_arg,
        default=None,
        help="NAME:DEPTH:WIDTH,...: the pairs' learned matcher thresholds "
        "(ReconstructionConfig.pair_matcher_confidence)",
    )
