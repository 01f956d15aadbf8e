"""Imagery: where pixels come from.

Owns the street-level imagery providers (the ``planetcal.providers`` entry points:
synthetic, local folders, Mapillary, Google Street View, Bing Streetside, Panoramax),
their HTTP client, caches and selection of images around a camera; the traffic
camera's still frame from a file, an http(s) snapshot URL or an HLS stream, with
its content checks; and the equirectangular panorama maths and cutting into
perspective views.
"""
