"""Street-level imagery providers, found through the ``planetcal.providers`` entry points."""
