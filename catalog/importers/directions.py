"""Free-text camera directions ("N", "Eastbound", "SW", "Both Directions") -> heading hints.

Public camera lists say which way a camera looks in words. A compass point or a travel
direction ("NB", "Northbound": the camera watches northbound traffic, so it looks north)
becomes a compass heading in degrees clockwise from north; words that name no single
direction ("Both Directions", "Median", "NS", "Unknown") become no hint. The hint is only a
prior: calibration measures the real heading.
"""

from __future__ import annotations

import re
from typing import Literal

DirectionStatus = Literal["mapped", "none", "missing", "unrecognized"]

_POINTS: dict[str, float] = {
    "n": 0.0, "nne": 22.5, "ne": 45.0, "ene": 67.5,
    "e": 90.0, "ese": 112.5, "se": 135.0, "sse": 157.5,
    "s": 180.0, "ssw": 202.5, "sw": 225.0, "wsw": 247.5,
    "w": 270.0, "wnw": 292.5, "nw": 315.0, "nnw": 337.5,
}  # fmt: skip
_WORDS = {"north": "n", "south": "s", "east": "e", "west": "w"}
# Words that say "no single direction": recognised, deliberately no hint.
_NO_DIRECTION = frozenset(
    {
        "", "both", "bothdirections", "bothways", "bidirectional", "all", "alldirections",
        "any", "multiple", "various", "median", "unknown", "unk", "u", "na", "none", "null",
        "ptz", "pantiltzoom", "inbound", "outbound", "ns", "sn", "ew", "we", "nsew",
        "intersection", "overview", "other",
    }
)  # fmt: skip
# Suffixes of travel directions and filler words around them.
_TRAVEL_SUFFIX = re.compile(r"(bound|ward|wards|b)$")
_FILLER = re.compile(r"\b(facing|looking|view|towards?|to|the|direction|dir|traffic|lanes?)\b")
_NUMBER = re.compile(r"^\s*(-?\d+(?:\.\d+)?)\s*(?:°|deg|degrees)?\s*$")


def heading_from_direction(direction: object) -> tuple[float | None, DirectionStatus]:
    """Map a direction text to (heading in degrees [0, 360) or None, how it was read).

    ``status`` is ``mapped`` (a heading), ``none`` (recognised, means no single direction),
    ``missing`` (no value) or ``unrecognized`` (text we cannot read; no heading).
    """
    if direction is None:
        return None, "missing"
    if isinstance(direction, bool):
        return None, "unrecognized"
    if isinstance(direction, int | float):
        return _from_number(float(direction))
    if not isinstance(direction, str):
        return None, "unrecognized"
    text = direction.strip().lower()
    if not text:
        return None, "missing"
    m = _NUMBER.match(text)
    if m and float(m.group(1)) == 360.0:
        return None, "none"  # "360" / "360°" in camera lists means a pan-tilt-zoom camera
    if m:
        return _from_number(float(m.group(1)))
    text = _FILLER.sub(" ", text)
    compact = re.sub(r"[^a-z]", "", text)
    if compact in _NO_DIRECTION:
        return None, "none"
    # "north bound", "n/b", "n.b.", "northbound", "north-east", "northeastward"
    stem = _TRAVEL_SUFFIX.sub("", compact) if len(compact) > 1 else compact
    for word, letter in _WORDS.items():
        stem = stem.replace(word, letter)
    if stem in _POINTS:
        return _POINTS[stem], "mapped"
    if stem in _NO_DIRECTION:
        return None, "none"
    return None, "unrecognized"


def _from_number(x: float) -> tuple[float | None, DirectionStatus]:
    if x != x or x in (float("inf"), float("-inf")) or not -360.0 <= x <= 360.0:
        return None, "unrecognized"
    return x % 360.0, "mapped"
