"""Structure from motion: the metric, geo-registered site model around a camera.

Owns feature extraction and matching (SIFT and the learned ALIKED/XFeat models run
with onnxruntime), image retrieval and pair selection, dynamic-object masks, the
perspective views cut from panoramas, the COLMAP database and rig-constrained
mapping, geo-registration of the model to ECEF from the panoramas' GPS, the road
plane, and the site model that localization reads.
"""
