"""Versioned DuckDB migrations: ``NNNN_name.sql``, applied in order by :mod:`planetcal.catalog.db`.

Never edit a migration that has shipped; add the next number instead."""
