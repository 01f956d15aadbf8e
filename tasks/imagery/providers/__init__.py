"""Street-level imagery providers, found through the ``planetcal.providers`` entry points.

``base`` (records, protocol, errors), ``registry`` (get_provider, open_provider,
list_providers), ``local`` / ``synthetic`` (folders), ``mapillary``, ``panoramax``, ``bing``,
``gsv`` (network adapters on ``remote`` and ``http``), ``cache`` (metadata and pixels on
disk, offline mode), ``selection`` (which images a camera uses), ``images`` (validation),
``pano_math`` (tile stitching, cube to equirectangular, levelling). See docs/providers.md.
"""
