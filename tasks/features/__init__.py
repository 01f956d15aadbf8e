"""Local features and matchers: ALIKED+LightGlue, XFeat+LighterGlue (ONNX) and SIFT."""
