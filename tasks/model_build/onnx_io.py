"""The ONNX graphs' inputs and outputs, writing and checking them, and their manifest entries.

Graphs (all float32, batch 1):

``aliked_n16.onnx``   image (1,3,H,W) RGB in [0,1], H and W multiples of 32; allowed
                      (1,1,H,W) 1 where keypoints may be, 0 elsewhere; max_keypoints (1,)
                      int64 -> keypoints (N,2) pixels of the input (pixel centres at integer
                      coordinates), scores (N,), descriptors (N,128); ranked by detection score.
``lightglue_aliked.onnx``  kpts0 (1,M,2), kpts1 (1,N,2) pixels; desc0 (1,M,128),
                      desc1 (1,N,128); size0, size1 (1,2) image (width, height) ->
                      matches0 (1,M) int64 best index in image 1, mscores0 (1,M) float,
                      0 where the best match is not mutual. All 9 layers, no early stop or
                      pruning, so the result does not depend on the pair's difficulty.
``xfeat.onnx``        like ALIKED, descriptors (N,64); scores may be <= 0 for padding-like
                      points, which the run time drops as XFeat does. Keypoints are refined
                      below the pixel and descriptors sampled there; scores are the
                      package's, at the whole-pixel peak (:mod:`.xfeat`).
``lighterglue.onnx``  like LightGlue with 64-d descriptors, 6 layers.
``<matcher>_enc.onnx``, ``<matcher>_layer.onnx``, ``<matcher>_assign.onnx``  the same matcher
                      split for adaptive depth and width (LightGlue's early stop and point
                      pruning, run by planetcal.tasks.sfm.features.learned between layer calls); the
                      layer and assignment graphs take the layer index as an input and
                      gather that layer's stacked weights, so one graph serves every layer.
``<matcher>_self.onnx``, ``<matcher>_cross.onnx``  the layer graph cut in two: one view's
                      self-attention block (desc (1,M,E), enc, layer -> desc_out) and the
                      pair's cross block (desc0, desc1, layer -> the layer graph's six
                      outputs), so that a view's first self block is computed once per view
                      and reused in all its pairs. Optional: the run time falls back to the
                      layer graph when a models folder lacks them.

The export is deterministic: rebuilding with the same packages gives the same sha256s.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path
from typing import Any

from planetcal.tasks.config import file_sha256
from planetcal.tasks.model_build.sources import SOURCES, package_file
from planetcal.tasks.model_build.torch_import import ExportError, import_torch

OPSET = 17


def _spec(name: str, shape: list[Any], dtype: str) -> dict[str, Any]:
    return {"name": name, "shape": shape, "dtype": dtype}


EXTRACTOR_IO = {
    "inputs": [
        _spec("image", [1, 3, "H", "W"], "float32"),
        _spec("allowed", [1, 1, "H", "W"], "float32"),
        _spec("max_keypoints", [1], "int64"),
    ],
    "outputs": [
        _spec("keypoints", ["N", 2], "float32"),
        _spec("scores", ["N"], "float32"),
        _spec("descriptors", ["N", "D"], "float32"),
    ],
}
MATCHER_IO = {
    "inputs": [
        _spec("kpts0", [1, "M", 2], "float32"),
        _spec("kpts1", [1, "N", 2], "float32"),
        _spec("desc0", [1, "M", "D"], "float32"),
        _spec("desc1", [1, "N", "D"], "float32"),
        _spec("size0", [1, 2], "float32"),
        _spec("size1", [1, 2], "float32"),
    ],
    "outputs": [_spec("matches0", [1, "M"], "int64"), _spec("mscores0", [1, "M"], "float32")],
}


_PAIR_INPUTS = MATCHER_IO["inputs"]
ENC_IO = {
    "inputs": _PAIR_INPUTS,
    "outputs": [
        _spec("d0", [1, "M", "E"], "float32"),
        _spec("d1", [1, "N", "E"], "float32"),
        _spec("enc0", [2, 1, 1, "M", "Dh"], "float32"),
        _spec("enc1", [2, 1, 1, "N", "Dh"], "float32"),
    ],
}
LAYER_IO = {
    "inputs": [
        _spec("desc0", [1, "M", "E"], "float32"),
        _spec("desc1", [1, "N", "E"], "float32"),
        _spec("enc0", [2, 1, 1, "M", "Dh"], "float32"),
        _spec("enc1", [2, 1, 1, "N", "Dh"], "float32"),
        _spec("layer", [1], "int64"),
    ],
    "outputs": [
        _spec("desc0_out", [1, "M", "E"], "float32"),
        _spec("desc1_out", [1, "N", "E"], "float32"),
        _spec("token0", [1, "M"], "float32"),
        _spec("token1", [1, "N"], "float32"),
        _spec("match0", [1, "M"], "float32"),
        _spec("match1", [1, "N"], "float32"),
    ],
}
SELF_IO = {
    "inputs": [
        _spec("desc", [1, "M", "E"], "float32"),
        _spec("enc", [2, 1, 1, "M", "Dh"], "float32"),
        _spec("layer", [1], "int64"),
    ],
    "outputs": [_spec("desc_out", [1, "M", "E"], "float32")],
}
CROSS_IO = {
    "inputs": [
        _spec("desc0", [1, "M", "E"], "float32"),
        _spec("desc1", [1, "N", "E"], "float32"),
        _spec("layer", [1], "int64"),
    ],
    "outputs": LAYER_IO["outputs"],
}
ASSIGN_IO = {
    "inputs": [
        _spec("desc0", [1, "M", "E"], "float32"),
        _spec("desc1", [1, "N", "E"], "float32"),
        _spec("layer", [1], "int64"),
    ],
    "outputs": MATCHER_IO["outputs"],
}
DYNAMIC_AXES = {"M", "N", "H", "W"}


def export_graph(module: Any, args: tuple[Any, ...], path: Path, io: dict[str, Any]) -> None:
    """Trace ``module`` on ``args`` into ``path`` with the names and dynamic axes of ``io``,
    then check the file: the ONNX checker, an onnxruntime session, and no ``Einsum`` left."""
    torch = import_torch()
    inputs = [s["name"] for s in io["inputs"]]
    outputs = [s["name"] for s in io["outputs"]]
    dynamic: dict[str, dict[int, str]] = {}
    for spec in io["inputs"] + io["outputs"]:
        axes = {i: d for i, d in enumerate(spec["shape"]) if d in DYNAMIC_AXES}
        if axes:
            dynamic[spec["name"]] = axes
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=dynamic,
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    import onnx

    graph = onnx.load(str(path))
    onnx.checker.check_model(graph)
    import onnxruntime

    # Fails here, at build time, rather than at the first use.
    onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    einsums = [n.name for n in graph.graph.node if n.op_type == "Einsum"]
    if einsums:
        raise ExportError(f"{path.name}: Einsum nodes left in the graph: {einsums}")


def model_entry(path: Path, io: dict[str, Any], set_name: str) -> dict[str, Any]:
    """The manifest entry of the graph written at ``path``: its file, sha256 and size, its
    model set, the package and weights it was converted from, and its inputs and outputs."""
    src = SOURCES[path.stem]
    weights = package_file(src.module, src.weights)
    return {
        "file": path.name,
        "sha256": file_sha256(path),
        "bytes": path.stat().st_size,
        "set": set_name,
        "source": {
            "package": src.package,
            "version": importlib.metadata.version(src.package),
            "weights": src.weights,
            "weights_sha256": file_sha256(weights),
        },
        "inputs": io["inputs"],
        "outputs": io["outputs"],
    }
