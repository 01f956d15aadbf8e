"""The importer interface: a public camera list in, camera catalog rows and a report out.

An importer reads one file in some published format and returns an :class:`ImportReport`:
the rows that became valid :class:`~catalog.cameras.CameraRow` objects, and one
:class:`Rejection` (where in the source, why) for every entry that did not. ``counts`` always
balances: ``counts["imported"] + sum of counts["rejected.<code>"] == counts["total"]``, where
``total`` is the number of entries the source lists.

A new list format is one module in this package with a class that has a ``name`` and an
``import_list(path)`` method, plus one line in :data:`catalog.importers.IMPORTERS`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, NamedTuple, Protocol, runtime_checkable

from planetcal.catalog.cameras import CameraRow


class ImportFileError(ValueError):
    """The source as a whole cannot be read (missing, not the expected format)."""


class Rejection(NamedTuple):
    """One source entry that was not imported.

    ``source_ref`` says where it is in the source (e.g. ``California/Fresno[12]``);
    ``reason`` starts with a short code (``duplicate: ...``) used for the counts.
    """

    source_ref: str
    reason: str

    @property
    def code(self) -> str:
        return self.reason.split(":", 1)[0].strip()


@dataclass
class ImportReport:
    """What an import produced. ``details`` holds counts that are not part of the balance
    (headings mapped, stream formats, rows marked for review, ...)."""

    importer: str
    source: str
    rows: list[CameraRow]
    rejected: list[Rejection]
    total: int
    details: dict[str, int] = field(default_factory=dict)

    @property
    def counts(self) -> dict[str, int]:
        """``total``, ``imported``, ``rejected`` and ``rejected.<code>`` per reason code."""
        by_code = Counter(r.code for r in self.rejected)
        out = {"total": self.total, "imported": len(self.rows), "rejected": len(self.rejected)}
        out.update({f"rejected.{k}": v for k, v in sorted(by_code.items())})
        return out

    @property
    def balanced(self) -> bool:
        """True when every source entry is either imported or rejected exactly once."""
        return len(self.rows) + len(self.rejected) == self.total


@runtime_checkable
class Importer(Protocol):
    """A reader of one public camera-list format."""

    name: ClassVar[str]
    description: ClassVar[str]

    def import_list(self, path: Path) -> ImportReport:
        """Read ``path``; raise :class:`ImportFileError` only when nothing can be read."""
        ...
