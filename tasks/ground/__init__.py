"""Ground: geometry between a calibrated camera's pixels and the road plane.

Owns the image-to-ground homography and the mapping of pixels to points on the
road (site ENU metres). Calibration, evaluation and the notebooks use it; nothing
else reimplements it.
"""
