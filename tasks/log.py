"""The one package logger. Modules call ``get_logger(__name__)``; never ``print``.

Records written to a file are one line each (:class:`OneLineFormatter`: a message's or a
traceback's line breaks become `` | ``), so that a log can be grepped; rich formats them
only for a terminal, where it wraps to the terminal's width.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

ROOT = "planetcal"
LINE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
LINE_BREAK = " | "
_STDERR_HANDLER = "planetcal-stderr"


def get_logger(name: str | None = None) -> logging.Logger:
    """A child of the ``planetcal`` logger (``get_logger(__name__)`` in ``planetcal.tasks.geo`` gives ``planetcal.tasks.geo``)."""
    if not name or name == ROOT:
        return logging.getLogger(ROOT)
    if name.startswith(ROOT + "."):
        return logging.getLogger(name)
    return logging.getLogger(f"{ROOT}.{name}")


class OneLineFormatter(logging.Formatter):
    """``LINE_FORMAT`` with every line break of the message and of an attached traceback
    replaced by `` | ``: one record, one line."""

    def __init__(self, fmt: str = LINE_FORMAT) -> None:
        super().__init__(fmt)

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return text.replace("\r\n", "\n").strip("\n").replace("\n", LINE_BREAK)


def file_handler(
    path: str | Path, keep: Callable[[logging.LogRecord], bool] | None = None
) -> logging.FileHandler:
    """A handler appending one line per record to ``path``; ``keep`` filters records."""
    handler = logging.FileHandler(path)
    handler.setFormatter(OneLineFormatter())
    if keep is not None:
        handler.addFilter(keep)
    return handler


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """A stream handler writing to whatever ``sys.stderr`` is at the time of each record
    (a test runner or a progress display may swap it after the handler was made)."""

    @property  # type: ignore[override]
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, value: TextIO) -> None:
        pass


def _is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def configure(level: int = logging.INFO, log_file: str | None = None) -> None:
    """Send the package logger to stderr (rich on a terminal, one line per record
    otherwise) and, optionally, to a file (one line per record)."""
    root = logging.getLogger(ROOT)
    root.setLevel(level)
    ours = [h for h in root.handlers if h.get_name() == _STDERR_HANDLER]
    if not ours:
        handler: logging.Handler
        # stderr, so that logs never mix into CSV/JSON a command writes to stdout.
        if _is_terminal(sys.stderr):
            from rich.console import Console
            from rich.logging import RichHandler

            handler = RichHandler(
                console=Console(stderr=True), show_path=False, rich_tracebacks=True
            )
        else:
            handler = _StderrHandler()
            handler.setFormatter(OneLineFormatter())
        handler.set_name(_STDERR_HANDLER)
        root.addHandler(handler)
    if log_file and not any(
        isinstance(h, logging.FileHandler) and h.baseFilename == str(Path(log_file).resolve())
        for h in root.handlers
    ):
        root.addHandler(file_handler(log_file))
