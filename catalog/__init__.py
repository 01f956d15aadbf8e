"""planetcal's catalogs: the Parquet camera catalog (input, :mod:`planetcal.catalog.cameras`) and the
DuckDB results catalog (output, :mod:`planetcal.catalog.db`)."""
