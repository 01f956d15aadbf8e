"""The synthetic street world: procedural sites rendered as geo-tagged panoramas and
distorted traffic-camera frames, with full ground truth (issue 3).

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
