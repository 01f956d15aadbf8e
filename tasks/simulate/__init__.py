"""The synthetic street world: procedural sites rendered as geo-tagged panoramas and
distorted traffic-camera frames, with full ground truth, written in the formats a real
imagery folder and camera catalog use. Besides the conventions floor it uses only the
definitions of those formats (the local provider's CSV columns, the camera catalog's
writer). Configuration and presets are :mod:`.config`; the generator is :mod:`.world`
(with :mod:`.captures`, :mod:`.cameras`, :mod:`.markers`, :mod:`.photos` and
:mod:`.output`); the scene is :mod:`.scene` (with :mod:`.roads`, :mod:`.mesh`,
:mod:`.textures`, :mod:`.facades`); images are made by :mod:`.render`, :mod:`.sensor` and
:mod:`.parallel`; :mod:`.preview` draws a contact sheet.

Entry points: :func:`generate_world` (write a world to a folder), :func:`preset_config`
(named presets ``tiny easy standard hard synthcutc``)."""

from planetcal.tasks.simulate.config import PRESETS, SynthConfig, preset_config
from planetcal.tasks.simulate.world import OutputExistsError, WorldSummary, generate_world

__all__ = [
    "PRESETS",
    "OutputExistsError",
    "SynthConfig",
    "WorldSummary",
    "generate_world",
    "preset_config",
]
