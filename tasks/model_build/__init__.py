"""Model build: converting the pinned registry weights to ONNX (``planetcal models build``).

A build-time tool, not used while calibrating: it needs torch and the ``models``
extra. Calibration loads the ONNX files it writes through
``planetcal.tasks.sfm.features.models``, which checks their sha256s.
"""
