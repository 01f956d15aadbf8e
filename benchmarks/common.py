"""Shared benchmark helpers: a result's ``meta`` (commit, config hash, machine, date,
command) and its atomic JSON and Markdown files (:func:`write_result`), machine
description, and small table/number formatting."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import platform
import re
import shlex
import subprocess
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


def _plain(obj: Any) -> Any:
    """``obj`` as plain JSON values: numpy and paths converted, non-finite floats None."""
    return _clean(json.loads(json.dumps(obj, default=_json_default)))


def write_json(path: Path, obj: Any) -> Path:
    """Write ``obj`` as indented strict JSON (NaN/inf -> null), atomically."""
    text = json.dumps(_plain(obj), indent=2, allow_nan=False)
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


def cpu_model() -> str | None:
    """The CPU's model name (``/proc/cpuinfo``, else :func:`platform.processor`), or None."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip() or None
    except OSError:
        pass
    return platform.processor() or None


def machine_summary() -> dict[str, Any]:
    """The machine of a result's ``meta``: CPU model, cores, memory (GiB) and GPU ("none":
    onnxruntime runs on its CPU provider and pycolmap's wheel has no CUDA), OS, Python."""
    try:
        import psutil

        memory: float | None = round(psutil.virtual_memory().total / (1 << 30), 1)
    except Exception:
        memory = None
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_gib": memory,
        "gpu": "none",
        "platform": platform.platform(),
        "python": sys.version.split()[0],
    }


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(
            ["git", *args], cwd=REPO, capture_output=True, text=True, check=True, timeout=60
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip()


@functools.lru_cache(maxsize=1)
def code_version() -> str | None:
    """The commit a benchmark measures: ``git rev-parse HEAD``, with ``-dirty`` when the
    checkout differs from it outside ``benchmarks/results`` (results a run writes are not
    code); None outside a git checkout. The first call fixes it for the process: benchmarks
    call it when they start, so a commit made during a long run does not relabel it."""
    head = _git("rev-parse", "HEAD")
    if not head:
        return None
    changes = _git("status", "--porcelain", "--", ".", ":(exclude)benchmarks/results")
    return head + ("-dirty" if changes else "")


def bench_command(module: str, argv: Sequence[str] | None = None) -> str:
    """The command line of benchmark ``module`` (``site_speed``) run with ``argv`` (default:
    this process's arguments), as a user would type it."""
    args = list(sys.argv[1:] if argv is None else argv)
    return shlex.join(["python", "-m", f"benchmarks.{module}", *args])


def config_hashes(config: Any) -> Any:
    """``config`` as it goes into ``meta``: a dataclass config -> its hash
    (:func:`planetcal.tasks.config.config_hash`); a dict -> the same per value; a string (a hash
    already) or None as given."""
    from planetcal.tasks.config import config_hash

    if config is None or isinstance(config, str):
        return config
    if isinstance(config, dict):
        return {str(k): config_hashes(v) for k, v in config.items()}
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return config_hash(config)
    raise TypeError(f"not a config: {type(config).__name__}")


PATHS_NOTE = "relative to this file's folder; one outside the checkout is cut to .../<last part>"

# An absolute POSIX path of two or more parts, not inside a word or a relative path.
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~/-])/(?:[\w.@+-]+/)+[\w.@+-]*")


def result_meta(config: Any = None, command: str | None = None) -> dict[str, Any]:
    """A result's ``meta``: the commit it was measured on (:func:`code_version`), the hash
    of its config, the machine (:func:`machine_summary`), the date (UTC) and the command."""
    return {
        "commit": code_version(),
        "config_hash": config_hashes(config),
        "machine": machine_summary(),
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": command,
        "paths": PATHS_NOTE,
    }


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.relative_to(folder)
    except ValueError:
        return False
    return True


def strip_machine_paths(obj: Any, out_dir: Path) -> Any:
    """``obj`` (plain JSON values, or a string) with each absolute path in its strings made
    relative to ``out_dir`` when it lies in ``out_dir`` or in the same checkout, else cut
    to ``.../<last part>``: a result names no folder of the machine it was measured on."""
    out = Path(os.path.abspath(out_dir))
    repo = Path(os.path.abspath(REPO))

    def fix(match: re.Match[str]) -> str:
        p = Path(os.path.normpath(match.group(0)))
        if _inside(p, out) or (_inside(p, repo) and _inside(out, repo)):
            return os.path.relpath(p, out)
        return f".../{p.name}"

    if isinstance(obj, str):
        return _ABSOLUTE_PATH.sub(fix, obj)
    if isinstance(obj, dict):
        return {
            strip_machine_paths(k, out_dir): strip_machine_paths(v, out_dir) for k, v in obj.items()
        }
    if isinstance(obj, list):
        return [strip_machine_paths(v, out_dir) for v in obj]
    return obj


def meta_line(meta: dict[str, Any]) -> str:
    """One Markdown paragraph naming the commit, machine, date and command of ``meta``."""
    m = meta.get("machine") or {}
    commit = str(meta.get("commit") or "unknown")
    head, dirty, _ = commit.partition("-dirty")
    commit = head[:12] + dirty
    parts = [
        m.get("cpu_model"),
        f"{m['cores']} cores" if m.get("cores") else None,
        f"{m['memory_gib']} GiB" if m.get("memory_gib") else None,
    ]
    machine = ", ".join(p for p in parts if p) or "a machine not recorded"
    if m.get("note"):
        machine += f" ({m['note']})"
    gpu = m.get("gpu") or "none"
    machine += ", no GPU" if gpu == "none" else f", GPU {gpu}"
    text = (
        f"Measured at commit `{commit}`"
        + (f" ({meta['commit_note']})" if meta.get("commit_note") else "")
        + f" on {machine}, {str(meta.get('date') or '')[:10] or 'date unknown'}"
    )
    if meta.get("command"):
        text += f": `{meta['command']}`"
    return text + "."


def write_result(
    out_dir: Path,
    name: str,
    data: dict[str, Any],
    markdown: str,
    config: Any = None,
    command: str | None = None,
) -> tuple[Path, Path]:
    """Write a benchmark's result as ``OUT/NAME.json`` (``data`` with ``meta`` first, see
    :func:`result_meta`) and ``OUT/NAME.md`` (``markdown`` and a line naming the commit,
    machine and command), atomically; absolute paths in both become relative
    (:func:`strip_machine_paths`). ``config``: the benchmark's config dataclass, a dict of
    them (per variant), or None where it has none. Returns the two paths."""
    out_dir = Path(out_dir)
    meta = result_meta(config, command)
    body = {k: v for k, v in _plain(data).items() if k != "meta"}
    doc = strip_machine_paths({"meta": meta, **body}, out_dir)
    md = strip_machine_paths(markdown, out_dir).rstrip("\n") + "\n\n" + meta_line(doc["meta"])
    return write_json(out_dir / f"{name}.json", doc), write_markdown(out_dir / f"{name}.md", md)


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
    """The synthetic world of ``cfg`` (a ``planetcal.tasks.simulate.config.SynthConfig``) in ``dest``, and the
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
    """``planetcal.tasks.sfm.config.PRESETS[base_preset]`` with the benchmarks' knobs applied; a knob
    that is absent or None keeps the preset's value: ``features`` (name), ``max_keypoints``
    (per view), ``resize_max`` (longest side the extractor sees, px), ``views`` (per
    panorama), ``view_px`` (square view size), ``view_pitch`` (degrees, up +),
    ``down_views`` (views of the tilted ring per panorama), ``down_pitch`` (its pitch,
    degrees), ``top_k`` (retrieval neighbours per view), ``gps_pairs`` (frustum neighbours
    per view); any other key is a ReconstructionConfig field (e.g. use_rig)."""
    import dataclasses

    from planetcal.tasks.sfm.config import PRESETS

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
