"""The ``synthetic`` provider: a synthetic world's street imagery (``planetcal synth``).

A synth world writes all its panoramas as one local-provider folder, ``WORLD/imagery``
(``images/`` + ``images.csv``), so this is :class:`~planetcal.tasks.imagery.providers.local.LocalProvider`
under another name. ``root`` may be the world folder (holding ``imagery/``) or the
``imagery/`` folder itself.

Like a provider that knows its vehicle, it gives each panorama's capture camera height
above the road: ``record.extra["capture_height_m"]`` and ``["capture_height_sigma_m"]``
(metres), from images.csv's columns of those names. A world made with
``capture_height_in_metadata=False`` has no such columns, and its records no such keys.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import ClassVar

from planetcal.tasks.imagery.providers.base import ImageryRecord, ProviderError
from planetcal.tasks.imagery.providers.images import ImageLimits
from planetcal.tasks.imagery.providers.local import IMAGES_DIR, LocalProvider

IMAGERY_DIR = "imagery"
CAPTURE_HEIGHT_KEYS = ("capture_height_m", "capture_height_sigma_m")


class SyntheticProvider(LocalProvider):
    """Panoramas rendered by the synthetic world, read like a local folder."""

    name: ClassVar[str] = "synthetic"
    licence_default: ClassVar[str | None] = "synthetic (planetcal)"

    def __init__(self, root: str | os.PathLike[str], limits: ImageLimits | None = None) -> None:
        root_p = Path(root).expanduser()
        if (root_p / IMAGERY_DIR / IMAGES_DIR).is_dir():
            root_p = root_p / IMAGERY_DIR
        elif not (root_p / IMAGES_DIR).is_dir():
            raise ProviderError(
                f"synthetic: {root_p} is neither a synthetic world (with {IMAGERY_DIR}/) nor its "
                f"{IMAGERY_DIR}/ folder; create one with `planetcal synth --preset tiny --out DIR`"
            )
        super().__init__(root_p, limits)

    def _record(self, name: str, row: dict[str, str | None]) -> ImageryRecord:
        rec = super()._record(name, row)
        for key in CAPTURE_HEIGHT_KEYS:
            if rec.extra.get(key) is not None:
                continue  # the local provider read the column already
            text = (row.get(key) or "").strip()
            if not text:
                rec.extra.pop(key, None)
                continue
            try:
                value = float(text)
            except ValueError:
                value = float("nan")
            if not 0.0 <= value < 1e3:
                raise ValueError(f"column {key!r} is not a height in metres: {text!r}")
            rec.extra[key] = value
        return rec
