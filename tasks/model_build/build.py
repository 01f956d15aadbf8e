"""The model build's entry, :func:`build_models` (``planetcal models build``): trace each
model set's graphs on fixed sample inputs, write them with their manifest, move them in.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from planetcal.tasks.log import get_logger
from planetcal.tasks.model_build.aliked import aliked_graph, load_aliked
from planetcal.tasks.model_build.lightglue import (
    adaptive_graphs,
    load_lighterglue,
    load_lightglue,
    matcher_graph,
    split_layer_graphs,
)
from planetcal.tasks.model_build.onnx_io import (
    ASSIGN_IO,
    CROSS_IO,
    ENC_IO,
    EXTRACTOR_IO,
    LAYER_IO,
    MATCHER_IO,
    OPSET,
    SELF_IO,
    export_graph,
    model_entry,
)
from planetcal.tasks.model_build.sources import copy_licences
from planetcal.tasks.model_build.torch_import import ExportError, import_torch
from planetcal.tasks.model_build.xfeat import load_xfeat, xfeat_graph
from planetcal.tasks.sfm.features.models import MANIFEST_NAME, MODEL_SETS, models_dir

__all__ = ["ExportError", "build_models", "export_aliked", "export_xfeat"]

log = get_logger(__name__)


def _sample_image(h: int, w: int) -> Any:
    """A textured test image (1,3,h,w) in [0,1], deterministic, for tracing."""
    torch = import_torch()
    gen = torch.Generator().manual_seed(0)
    base = torch.rand(1, 1, h // 8, w // 8, generator=gen)
    img = torch.nn.functional.interpolate(base, size=(h, w), mode="bilinear", align_corners=False)
    return img.repeat(1, 3, 1, 1).contiguous()


def _pair_args(m: int, n: int, d: int) -> tuple[Any, ...]:
    """A matcher's tracing inputs, deterministic: keypoints (1,m,2), (1,n,2) in a 300 px
    square, unit descriptors (1,m,d), (1,n,d) and image sizes (1,2) of 320 x 256."""
    torch = import_torch()
    gen = torch.Generator().manual_seed(1)
    return (
        torch.rand(1, m, 2, generator=gen) * 300,
        torch.rand(1, n, 2, generator=gen) * 300,
        torch.nn.functional.normalize(torch.randn(1, m, d, generator=gen), dim=-1),
        torch.nn.functional.normalize(torch.randn(1, n, d, generator=gen), dim=-1),
        torch.tensor([[320.0, 256.0]]),
        torch.tensor([[320.0, 256.0]]),
    )


def _export_matchers(net: Any, prefix: str, d: int, out: Path) -> list[tuple[Path, dict[str, Any]]]:
    """Full-depth matcher plus the three graphs of the adaptive matcher."""
    torch = import_torch()
    written = []
    margs = _pair_args(300, 280, d)
    full = out / f"{prefix}.onnx"
    export_graph(matcher_graph(net), margs, full, MATCHER_IO)
    written.append((full, MATCHER_IO))
    enc, layer, assign = adaptive_graphs(net)
    enc_path = out / f"{prefix}_enc.onnx"
    export_graph(enc, margs, enc_path, ENC_IO)
    written.append((enc_path, ENC_IO))
    with torch.no_grad():
        d0, d1, e0, e1 = enc(*margs)
    which = torch.tensor([1], dtype=torch.int64)
    layer_path = out / f"{prefix}_layer.onnx"
    export_graph(layer, (d0, d1, e0, e1, which), layer_path, LAYER_IO)
    written.append((layer_path, LAYER_IO))
    assign_path = out / f"{prefix}_assign.onnx"
    export_graph(assign, (d0, d1, which), assign_path, ASSIGN_IO)
    written.append((assign_path, ASSIGN_IO))
    self_graph, cross_graph = split_layer_graphs(layer)
    self_path = out / f"{prefix}_self.onnx"
    export_graph(self_graph, (d0, e0, which), self_path, SELF_IO)
    written.append((self_path, SELF_IO))
    cross_path = out / f"{prefix}_cross.onnx"
    export_graph(cross_graph, (d0, d1, which), cross_path, CROSS_IO)
    written.append((cross_path, CROSS_IO))
    return written


def _export_set(
    name: str, graph: Any, matcher: Any, prefix: str, dim: int, out: Path
) -> list[tuple[Path, dict[str, Any]]]:
    """Write one extractor graph and its matcher's graphs into ``out``; (path, io) pairs."""
    torch = import_torch()
    h, w = 256, 320
    args = (_sample_image(h, w), torch.ones(1, 1, h, w), torch.tensor([512], dtype=torch.int64))
    extractor = out / MODEL_SETS[name][0]
    export_graph(graph, args, extractor, EXTRACTOR_IO)
    return [(extractor, EXTRACTOR_IO), *_export_matchers(matcher, prefix, dim, out)]


def export_aliked(out: Path) -> list[tuple[Path, dict[str, Any]]]:
    """Write ALIKED-n16 and its LightGlue graphs into ``out``; returns (path, io) pairs."""
    return _export_set(
        "aliked", aliked_graph(load_aliked()), load_lightglue(), "lightglue_aliked", 128, out
    )


def export_xfeat(out: Path) -> list[tuple[Path, dict[str, Any]]]:
    """Write XFeat and LighterGlue graphs into ``out``; returns (path, io) pairs."""
    return _export_set(
        "xfeat", xfeat_graph(load_xfeat()), load_lighterglue().net, "lighterglue", 64, out
    )


def build_models(out_dir: Path | None = None, names: tuple[str, ...] = ("aliked", "xfeat")) -> Path:
    """Convert the named model sets to ONNX in ``out_dir`` (default :func:`models_dir`).

    Writes into a temporary folder beside ``out_dir`` and moves the files in at the end,
    so a failed build never leaves a half-written model set. Returns the manifest path.
    """
    torch = import_torch()
    out = Path(out_dir) if out_dir is not None else models_dir()
    out.mkdir(parents=True, exist_ok=True)
    unknown = [n for n in names if n not in MODEL_SETS]
    if unknown:
        raise ExportError(f"unknown model set(s) {unknown}; choose from {sorted(MODEL_SETS)}")
    # Tracing needs little parallelism; keep torch from oversubscribing a shared machine.
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    started = time.perf_counter()
    models: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix=".build-", dir=out) as tmp_name:
        tmp = Path(tmp_name)
        for name in names:
            t0 = time.perf_counter()
            exporter = export_aliked if name == "aliked" else export_xfeat
            for path, io in exporter(tmp):
                models[path.stem] = model_entry(path, io, name)
            log.info("exported %s in %.1f s", name, time.perf_counter() - t0)
        licences = copy_licences(tmp)
        old: dict[str, Any] = {}
        manifest_path = out / MANIFEST_NAME
        if manifest_path.exists():
            with contextlib.suppress(json.JSONDecodeError, OSError):
                old = json.loads(manifest_path.read_text()).get("models", {})
        merged = {k: v for k, v in old.items() if k not in models} | models
        manifest = {
            "version": 1,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "opset": OPSET,
            "exporter": {
                "torch": torch.__version__,
                "onnx": importlib.metadata.version("onnx"),
            },
            "build_seconds": round(time.perf_counter() - started, 1),
            "models": merged,
            "licenses": licences,
        }
        for entry in models.values():
            os.replace(tmp / entry["file"], out / entry["file"])
        (out / "licenses").mkdir(exist_ok=True)
        for rel in licences:
            os.replace(tmp / rel, out / rel)
        tmp_manifest = tmp / MANIFEST_NAME
        tmp_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
        os.replace(tmp_manifest, manifest_path)
    log.info("models written to %s in %.1f s", out, time.perf_counter() - started)
    return manifest_path
