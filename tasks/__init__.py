"""planetcal's pipeline stages as plain, typed functions (no Prefect here)."""

__version__ = "0.1.0"
