"""The one package logger. Modules call ``get_logger(__name__)``; never ``print``."""

from __future__ import annotations

import logging

ROOT = "planetcal"


def get_logger(name: str | None = None) -> logging.Logger:
    """A child of the ``planetcal`` logger (``planetcal.tasks.geo`` for ``tasks.geo``)."""
    if not name or name == ROOT:
        return logging.getLogger(ROOT)
    return logging.getLogger(f"{ROOT}.{name}")


def configure(level: int = logging.INFO, log_file: str | None = None) -> None:
    """Send the package logger to rich on stderr and, optionally, to a file."""
    from rich.console import Console
    from rich.logging import RichHandler

    root = logging.getLogger(ROOT)
    root.setLevel(level)
    if not any(isinstance(h, RichHandler) for h in root.handlers):
        # stderr, so that logs never mix into CSV/JSON a command writes to stdout.
        root.addHandler(
            RichHandler(console=Console(stderr=True), show_path=False, rich_tracebacks=True)
        )
    if log_file and not any(
        isinstance(h, logging.FileHandler) and h.baseFilename == log_file for h in root.handlers
    ):
        fh = logging.FileHandler(log_file)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(fh)
