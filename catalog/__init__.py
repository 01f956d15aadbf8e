"""planetcal's catalogs: the Parquet camera catalog (input, :mod:`catalog.cameras`) and the
DuckDB results catalog (output, :mod:`catalog.db`)."""
