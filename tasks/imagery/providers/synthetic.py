"""The ``synthetic`` provider: a synthetic world's street imagery (``planetcal synth``).

A synth world writes all its panoramas as one local-provider folder, ``WORLD/imagery``
(``images/`` + ``images.csv``), so this is :class:`~planetcal.tasks.imagery.providers.local.LocalProvider`
under another name. ``root`` may be the world folder (holding ``imagery/``) or the
``imagery/`` folder itself.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import ClassVar

from planetcal.tasks.imagery.providers.base import ProviderError
from planetcal.tasks.imagery.providers.images import ImageLimits
from planetcal.tasks.imagery.providers.local import IMAGES_DIR, LocalProvider

IMAGERY_DIR = "imagery"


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
