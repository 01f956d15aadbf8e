"""Traffic: vehicles detected and tracked in a calibrated camera's video, their tracks
lifted onto the road plane through the ground module, speeds at virtual speed traps and
activity heatmaps on a ground grid.

``detect`` (detector interface, background subtraction default), ``track`` (ByteTrack from
supervision), ``lift`` (ground contact points, smoothed ground tracks), ``traps``,
``heatmap``, ``measure`` (the stage function), ``config``.
"""
