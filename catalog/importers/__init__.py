"""Importers of public camera lists into the camera catalog.

``IMPORTERS`` maps a list format's name to its importer class; :func:`get_importer` and
:func:`import_list` are what the CLI (``planetcal catalog import-list``) calls.
"""

from __future__ import annotations

from pathlib import Path

from planetcal.catalog.importers.base import Importer, ImportFileError, ImportReport, Rejection
from planetcal.catalog.importers.directions import heading_from_direction
from planetcal.catalog.importers.opentrafficcammap import OpenTrafficCamMapImporter

IMPORTERS: dict[str, type[Importer]] = {
    OpenTrafficCamMapImporter.name: OpenTrafficCamMapImporter,
}


def list_importers() -> dict[str, str]:
    """``{name: one-line description}`` of the registered importers."""
    return {name: cls.description for name, cls in sorted(IMPORTERS.items())}


def get_importer(name: str) -> Importer:
    """An importer instance by name; ``ValueError`` naming the known ones otherwise."""
    try:
        cls = IMPORTERS[name]
    except KeyError:
        known = ", ".join(sorted(IMPORTERS)) or "none"
        raise ValueError(f"unknown camera list format {name!r} (known: {known})") from None
    return cls()


def import_list(name: str, path: Path) -> ImportReport:
    """Import the list at ``path`` with the importer called ``name``."""
    return get_importer(name).import_list(Path(path))


__all__ = [
    "IMPORTERS",
    "ImportFileError",
    "ImportReport",
    "Importer",
    "OpenTrafficCamMapImporter",
    "Rejection",
    "get_importer",
    "heading_from_direction",
    "import_list",
    "list_importers",
]
