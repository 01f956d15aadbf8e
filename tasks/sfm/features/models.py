"""The ONNX models cache: where it is, what it holds, and onnxruntime sessions over it.

``planetcal models build`` (planetcal.tasks.model_build, the only place torch is used) writes
``<models_dir>/manifest.json`` beside the ONNX files and the licence texts; this module
reads them without torch. Sessions are created once per process and file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planetcal.tasks.config import file_sha256
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

MANIFEST_NAME = "manifest.json"
ENV_MODELS = "PLANETCAL_MODELS"
ENV_THREADS = "PLANETCAL_ORT_THREADS"
ENV_SPIN = "PLANETCAL_ORT_SPIN"

# Feature name -> (extractor, full-depth matcher, adaptive matcher's enc, layer, assign).
MODEL_SETS: dict[str, tuple[str, ...]] = {
    "aliked": (
        "aliked_n16.onnx",
        "lightglue_aliked.onnx",
        "lightglue_aliked_enc.onnx",
        "lightglue_aliked_layer.onnx",
        "lightglue_aliked_assign.onnx",
    ),
    "xfeat": (
        "xfeat.onnx",
        "lighterglue.onnx",
        "lighterglue_enc.onnx",
        "lighterglue_layer.onnx",
        "lighterglue_assign.onnx",
    ),
}

# Optional graphs, used when present: the adaptive matcher's layer split into one view's
# self block and the pair's cross block (a view's first self block is then computed once
# per view, not once per pair). Caches built before they existed lack them; the matcher
# falls back to the whole-layer graph there.
SPLIT_LAYER_MODELS: dict[str, tuple[str, str]] = {
    "aliked": ("lightglue_aliked_self.onnx", "lightglue_aliked_cross.onnx"),
    "xfeat": ("lighterglue_self.onnx", "lighterglue_cross.onnx"),
}


@dataclass(frozen=True)
class OrtSettings:
    """onnxruntime session settings (one cached session per model file and settings).

    threads: intra-op threads; spin: let idle pool threads busy-wait for work (faster
    hand-off between the many small ops of a matcher layer, but it burns cores that other
    workers on the box need); arena: onnxruntime's CPU memory arena; mem_pattern: reuse of
    a planned allocation pattern (pays off only for repeated identical shapes);
    denormal_as_zero: flush denormals, which make attention and sigmoid tails many times
    slower on x86 CPUs.
    """

    threads: int
    spin: bool = False
    arena: bool = True
    mem_pattern: bool = True
    denormal_as_zero: bool = True


_sessions: dict[tuple[str, OrtSettings], Any] = {}
_lock = threading.Lock()


class ModelsNotBuiltError(FileNotFoundError):
    """The ONNX models are missing or unreadable; ``planetcal models build`` makes them."""


def models_dir() -> Path:
    """The models cache: env ``PLANETCAL_MODELS``, default ``~/.cache/planetcal/models``."""
    from planetcal.tasks.settings import env_value

    env = env_value(ENV_MODELS)
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "planetcal" / "models"


def read_manifest(root: Path | None = None) -> dict[str, Any]:
    """The manifest of ``root`` (default :func:`models_dir`), or raise ModelsNotBuiltError."""
    root = Path(root) if root is not None else models_dir()
    path = root / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ModelsNotBuiltError(
            f"no model manifest at {path}: run `planetcal models build` "
            f"(or set {ENV_MODELS} to a folder that has one)"
        ) from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelsNotBuiltError(
            f"model manifest {path} is unreadable ({exc}): run `planetcal models build`"
        ) from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("models"), dict):
        raise ModelsNotBuiltError(f"model manifest {path} has no 'models' table: rebuild it")
    return manifest


def model_path(file_name: str, root: Path | None = None) -> Path:
    """Path of one ONNX file listed in the manifest, or raise ModelsNotBuiltError."""
    root = Path(root) if root is not None else models_dir()
    manifest = read_manifest(root)
    files = {m.get("file") for m in manifest["models"].values()}
    path = root / file_name
    if file_name not in files or not path.is_file():
        raise ModelsNotBuiltError(f"{path} is not built: run `planetcal models build`")
    return path


def files_available(file_names: tuple[str, ...], root: Path | None = None) -> bool:
    """Whether the manifest of ``root`` lists every file and each exists with its size.

    Cheap; ``planetcal models verify`` checks the sha256s.
    """
    root = Path(root) if root is not None else models_dir()
    try:
        manifest = read_manifest(root)
    except ModelsNotBuiltError:
        return False
    by_file = {m.get("file"): m for m in manifest["models"].values()}
    for file_name in file_names:
        entry = by_file.get(file_name)
        path = root / file_name
        if entry is None or not path.is_file() or path.stat().st_size != entry.get("bytes"):
            return False
    return True


def models_available(name: str, root: Path | None = None) -> bool:
    """Whether the ONNX files of feature set ``name`` ("aliked", "xfeat") are in the cache.

    Only the required files (:data:`MODEL_SETS`); the optional split-layer graphs
    (:data:`SPLIT_LAYER_MODELS`) are checked by :func:`split_layers_available`.
    """
    if name not in MODEL_SETS:
        return False
    return files_available(MODEL_SETS[name], root)


def split_layers_available(name: str, root: Path | None = None) -> bool:
    """Whether the optional self/cross graphs of set ``name`` are built (see export.py)."""
    return name in SPLIT_LAYER_MODELS and files_available(SPLIT_LAYER_MODELS[name], root)


def verify_models(root: Path | None = None, load: bool = True) -> list[str]:
    """Problems found in the cache: missing files, sha256 mismatches, sessions that fail.

    Returns an empty list when every model in the manifest (and every model set) is intact.
    """
    root = Path(root) if root is not None else models_dir()
    try:
        manifest = read_manifest(root)
    except ModelsNotBuiltError as exc:
        return [str(exc)]
    problems: list[str] = []
    listed = {m.get("file") for m in manifest["models"].values()}
    for set_name, files in MODEL_SETS.items():
        for file_name in files:
            if file_name not in listed:
                problems.append(f"{set_name}: {file_name} is not in the manifest")
    for key, entry in sorted(manifest["models"].items()):
        path = root / str(entry.get("file"))
        if not path.is_file():
            problems.append(f"{key}: {path} is missing")
            continue
        digest = file_sha256(path)
        if digest != entry.get("sha256"):
            problems.append(
                f"{key}: sha256 of {path} is {digest}, manifest says {entry.get('sha256')} "
                "(corrupted or replaced: run `planetcal models build`)"
            )
            continue
        if load:
            try:
                sess = _new_session(path, OrtSettings(threads=1))
            except Exception as exc:  # noqa: BLE001 - onnxruntime raises several types
                problems.append(f"{key}: onnxruntime cannot load {path}: {exc}")
                continue
            names = [i.name for i in sess.get_inputs()]
            want = [s["name"] for s in entry.get("inputs", [])]
            if want and names != want:
                problems.append(f"{key}: inputs {names} differ from the manifest's {want}")
    for rel in manifest.get("licenses", []):
        if not (root / rel).is_file():
            problems.append(f"licence text {root / rel} is missing")
    return problems


def ort_threads() -> int:
    """Intra-op threads: env ``PLANETCAL_ORT_THREADS``, default all cores."""
    from planetcal.tasks.settings import env_value

    env = env_value(ENV_THREADS)
    if env:
        try:
            value = int(env)
        except ValueError as exc:
            raise ValueError(f"{ENV_THREADS}={env!r} is not an integer thread count") from exc
        if value >= 1:
            return value
        raise ValueError(f"{ENV_THREADS}={env!r} must be >= 1")
    return os.cpu_count() or 1


_worker_share = threading.local()


@contextmanager
def ort_threads_shared_by(workers: int) -> Iterator[None]:
    """Within, the extractor sessions this thread runs use :func:`ort_threads` divided by
    ``workers`` intra-op threads (at least 1): for ``workers`` threads that extract side
    by side. Two views on two threads with one intra-op thread each took 0.90-0.94x the
    wall time and 0.88-0.90x the CPU time of two threads with two each (ALIKED at 1,024 px,
    8 views, the 2-core box): the pool's hand-offs cost more than they share."""
    before = getattr(_worker_share, "workers", 1)
    _worker_share.workers = max(1, workers)
    try:
        yield
    finally:
        _worker_share.workers = before


_arena_release = threading.local()


@contextmanager
def arena_released_after_runs() -> Iterator[None]:
    """Within, the extractor runs this thread makes give their sessions' unused memory
    arena back when they end (onnxruntime's arena shrinkage). For the frame: each camera's
    frame is a new input size, and the arena kept what every earlier size needed. A 1080p
    frame extracted by ALIKED at 1,920 px grew the process by 1.1 GB, and by 1.0 GB more
    on the second run of the same frame; with shrinkage it ended each run within 0.5 GB
    of where it started, at no more CPU time. A site's views keep theirs until the last
    view (planetcal.tasks.sfm.features.learned._OnnxExtractor.release_arenas): shrinking after each
    view cost 15-20 % of ALIKED's extraction CPU (8 views, two threads)."""
    before = getattr(_arena_release, "on", False)
    _arena_release.on = True
    try:
        yield
    finally:
        _arena_release.on = before


def run_options() -> Any:
    """The onnxruntime RunOptions for this thread's extractor runs (None: the default);
    see :func:`arena_released_after_runs`."""
    if not getattr(_arena_release, "on", False):
        return None
    import onnxruntime as ort

    opts = ort.RunOptions()
    opts.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    return opts


def extractor_settings() -> OrtSettings:
    """:func:`ort_settings`, with the threads shared as :func:`ort_threads_shared_by` says."""
    settings = ort_settings()
    workers = getattr(_worker_share, "workers", 1)
    if workers <= 1:
        return settings
    return dataclasses.replace(settings, threads=max(1, settings.threads // workers))


def ort_settings() -> OrtSettings:
    """The run time's settings: threads from ``PLANETCAL_ORT_THREADS``, spinning only with
    ``PLANETCAL_ORT_SPIN=1`` (idle threads that spin burn cores that other Dask workers, or
    other users of a shared box, need), the memory arena and denormal flushing on."""
    from planetcal.tasks.settings import env_value

    return OrtSettings(threads=ort_threads(), spin=(env_value(ENV_SPIN) or "0") == "1")


def _new_session(path: Path, settings: OrtSettings) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = settings.threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.enable_cpu_mem_arena = settings.arena
    opts.enable_mem_pattern = settings.mem_pattern
    if settings.denormal_as_zero:
        opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if settings.spin else "0")
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def get_session(
    file_name: str, root: Path | None = None, settings: OrtSettings | None = None
) -> Any:
    """The process-wide onnxruntime session of one model file (created on first use).

    ``settings`` defaults to :func:`ort_settings`; each distinct settings value gets its own
    session (benchmarks compare them), the run time always asks with the default.
    """
    path = model_path(file_name, root)
    settings = settings if settings is not None else ort_settings()
    key = (str(path.resolve()), settings)
    with _lock:
        sess = _sessions.get(key)
        if sess is None:
            log.info("loading %s (%s)", path, settings)
            sess = _new_session(path, settings)
            _sessions[key] = sess
    return sess


def sessions_of(file_name: str, root: Path | None = None) -> list[Any]:
    """Every session this process holds of one model file (one per settings)."""
    path = str(model_path(file_name, root).resolve())
    with _lock:
        return [sess for (p, _), sess in _sessions.items() if p == path]


def session_count() -> int:
    """How many sessions this process holds (tests check that they are reused)."""
    with _lock:
        return len(_sessions)


def clear_sessions() -> None:
    """Drop cached sessions (tests that rebuild the cache)."""
    with _lock:
        _sessions.clear()


def feature_models_digest(root: Path | None = None) -> str:
    """sha256 (16 hex) of the ONNX models' manifest (it lists every model file's sha256),
    or ``"no-manifest"`` when none is built (SIFT needs none). Read on every call: the
    models may be rebuilt while a worker runs."""
    from planetcal.tasks.config import content_hash

    try:
        return content_hash(((root or models_dir()) / MANIFEST_NAME).read_bytes())
    except OSError:
        return "no-manifest"
