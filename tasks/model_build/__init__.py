"""Model build: converting the pinned registry weights to ONNX (``planetcal models build``).

A build-time tool, not used while calibrating: it needs torch and the ``models`` extra,
imported only inside its functions (:mod:`.torch_import`). Calibration loads the ONNX files
it writes through ``planetcal.tasks.sfm.features.models``, which checks their sha256s. One
module per model family (:mod:`.aliked`, :mod:`.lightglue` for LightGlue and LighterGlue,
:mod:`.xfeat`) re-states the package's forward pass for static export; :mod:`.onnx_io`
holds the graphs' inputs and outputs, writes and checks them; :mod:`.sources` names the
pinned packages, their weights and licences; :func:`.build.build_models` is the entry the
CLI calls.
"""
