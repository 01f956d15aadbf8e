"""Versioned DuckDB migrations: ``NNNN_name.sql``, applied in order by :mod:`catalog.db`.

Never edit a migration that has shipped; add the next number instead."""
