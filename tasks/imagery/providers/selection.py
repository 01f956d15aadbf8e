"""Pick the street-level images a camera's site model is built from.

:func:`select_imagery` keeps images within ``radius_m`` of the camera, prefers
panoramas (spherical or cube maps) over perspective photos, spreads the choice over the
directions around the camera and over capture dates (several capture runs give
independent GPS errors: DESIGN.md, "Error budget"), drops near-duplicates and caps the
count. It is deterministic: the same records give the same choice in the same order.
:func:`select_imagery_report` also says why each other image was left out, for the
run's provenance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planetcal.tasks.geo import haversine_m
from planetcal.tasks.imagery.providers.base import ImageryRecord

PANORAMIC = ("spherical", "cubemap")


@dataclass(frozen=True)
class SelectionConfig:
    """How many images, from where. Distances in metres."""

    radius_m: float = 40.0
    max_images: int = 12
    prefer_spherical: bool = True
    # Perspective photos join only when fewer panoramas than this are found (or always
    # when prefer_spherical is False).
    min_panoramas: int = 3
    direction_bins: int = 8  # sectors of the bearing from the camera to the image
    min_separation_m: float = 1.0  # closer images of the same capture day are duplicates
    providers: tuple[str, ...] = ()  # empty: any provider


@dataclass(frozen=True)
class SelectionReport:
    """The chosen records (in selection order) and the others with their reasons."""

    selected: list[ImageryRecord]
    skipped: list[tuple[ImageryRecord, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        return {
            "selected": [
                {
                    "provider": r.provider,
                    "image_id": r.image_id,
                    "captured_at": r.captured_at.isoformat() if r.captured_at else None,
                }
                for r in self.selected
            ],
            "skipped": [
                {"provider": r.provider, "image_id": r.image_id, "reason": why}
                for r, why in self.skipped
            ],
        }


def _bearing_deg(lat0: float, lon0: float, lat: float, lon: float) -> float:
    p0, p1 = math.radians(lat0), math.radians(lat)
    dl = math.radians(lon - lon0)
    x = math.sin(dl) * math.cos(p1)
    y = math.cos(p0) * math.sin(p1) - math.sin(p0) * math.cos(p1) * math.cos(dl)
    return math.degrees(math.atan2(x, y)) % 360.0


def _day(r: ImageryRecord) -> str:
    return r.captured_at.date().isoformat() if r.captured_at else "unknown"


def select_imagery_report(
    records: list[ImageryRecord], lat: float, lon: float, cfg: SelectionConfig | None = None
) -> SelectionReport:
    """See the module docstring; ``records`` in any order, (lat, lon) the camera."""
    cfg = cfg or SelectionConfig()
    skipped: list[tuple[ImageryRecord, str]] = []
    seen: set[tuple[str, str]] = set()
    cands: list[tuple[ImageryRecord, float, float]] = []  # record, distance, bearing
    for r in records:
        key = (r.provider, r.image_id)
        if key in seen:
            skipped.append((r, "duplicate record"))
            continue
        seen.add(key)
        if cfg.providers and r.provider not in cfg.providers:
            skipped.append((r, f"provider {r.provider} not in {list(cfg.providers)}"))
            continue
        if not (np.isfinite(r.lat) and np.isfinite(r.lon)):
            skipped.append((r, "no position"))
            continue
        d = float(haversine_m(lat, lon, r.lat, r.lon))
        if d > cfg.radius_m:
            skipped.append((r, f"{d:.1f} m away, beyond the radius of {cfg.radius_m:g} m"))
            continue
        cands.append((r, d, _bearing_deg(lat, lon, r.lat, r.lon)))

    panos = [c for c in cands if c[0].camera_type in PANORAMIC]
    photos = [c for c in cands if c[0].camera_type not in PANORAMIC]
    if cfg.prefer_spherical and len(panos) >= cfg.min_panoramas:
        tiers = [panos]
        skipped += [(c[0], f"perspective photo; {len(panos)} panoramas suffice") for c in photos]
    elif cfg.prefer_spherical:
        tiers = [panos, photos]  # too few panoramas: photos fill in after them
    else:
        tiers = [cands]

    chosen: list[tuple[ImageryRecord, float, float]] = []
    bin_count: dict[int, int] = {}
    day_count: dict[str, int] = {}

    def sector(b: float) -> int:
        return int(b // (360.0 / max(cfg.direction_bins, 1))) % max(cfg.direction_bins, 1)

    for tier in tiers:
        remaining = sorted(tier, key=lambda c: (c[1], c[0].provider, c[0].image_id))
        while remaining and len(chosen) < cfg.max_images:
            # Greedy spread: the image from the least-covered direction sector, then the
            # least-used capture day, then the nearest.
            best = min(
                remaining,
                key=lambda c: (
                    bin_count.get(sector(c[2]), 0),
                    day_count.get(_day(c[0]), 0),
                    c[1],
                    c[0].provider,
                    c[0].image_id,
                ),
            )
            remaining.remove(best)
            dup = next(
                (
                    o
                    for o in chosen
                    if _day(o[0]) == _day(best[0])
                    and float(haversine_m(o[0].lat, o[0].lon, best[0].lat, best[0].lon))
                    < cfg.min_separation_m
                ),
                None,
            )
            if dup is not None:
                skipped.append(
                    (best[0], f"within {cfg.min_separation_m:g} m of {dup[0].image_id} (same day)")
                )
                continue
            chosen.append(best)
            bin_count[sector(best[2])] = bin_count.get(sector(best[2]), 0) + 1
            day_count[_day(best[0])] = day_count.get(_day(best[0]), 0) + 1
        for c in remaining:
            skipped.append((c[0], f"cap of {cfg.max_images} images reached"))
    return SelectionReport([c[0] for c in chosen], skipped)


def select_imagery(
    records: list[ImageryRecord], lat: float, lon: float, cfg: SelectionConfig | None = None
) -> list[ImageryRecord]:
    """The images to use for the camera at (lat, lon), in selection order."""
    return select_imagery_report(records, lat, lon, cfg).selected
