"""Ground: geometry between a calibrated camera's pixels and the road plane.

``measure`` maps pixels to road points (site ENU metres, WGS84) and back, measures
distances and areas on the road and gives the horizon line; ``uncertainty`` gives a
distance's sigma from the record's; ``homography`` holds the ray-plane intersection and
the image-to-ground homography stored in every record. Calibration, evaluation, the
exports and the notebooks use them; nothing else reimplements them.
"""
