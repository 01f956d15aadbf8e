"""Export: calibration records in the formats other tools read (OpenCV files, a COLMAP
model of the site with the traffic cameras in it, GeoJSON), read from the catalog."""
