"""Export: a calibration record in the formats other tools read (OpenCV files)."""
