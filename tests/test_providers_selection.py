"""Imagery selection for a camera: radius, panoramas first, spread, cap, report."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from test_providers_support import offset

from planetcal.tasks.geo import haversine_m
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.imagery.providers.selection import (
    SelectionConfig,
    select_imagery,
    select_imagery_report,
)

LAT, LON = 40.0, -80.0
T0 = datetime(2024, 1, 1, tzinfo=UTC)


def rec(
    i: str, east: float, north: float, kind: str = "spherical", day: int = 0, provider: str = "p"
) -> ImageryRecord:
    lat, lon = offset(LAT, LON, east, north)
    return ImageryRecord(
        provider=provider,
        image_id=i,
        lat=lat,
        lon=lon,
        camera_type=kind,  # type: ignore[arg-type]
        captured_at=T0 + timedelta(days=day),
    )


def test_radius_and_panoramas_first() -> None:
    recs = [
        rec("far", 60, 0),
        rec("p1", 10, 0),
        rec("p2", -10, 0),
        rec("p3", 0, 10),
        rec("ph", 1, 1, "perspective"),
    ]
    rep = select_imagery_report(recs, LAT, LON, SelectionConfig())
    assert {r.image_id for r in rep.selected} == {"p1", "p2", "p3"}
    why = {r.image_id: reason for r, reason in rep.skipped}
    assert "beyond the radius" in why["far"] and "panoramas suffice" in why["ph"]
    assert all(float(haversine_m(LAT, LON, r.lat, r.lon)) <= 40 for r in rep.selected)
    # Too few panoramas: photos fill in, after the panoramas.
    few = select_imagery([rec("p1", 10, 0), rec("ph", 1, 1, "perspective")], LAT, LON)
    assert [r.image_id for r in few] == ["p1", "ph"]
    only_photos = select_imagery(
        [rec("ph", 1, 1, "perspective")], LAT, LON, SelectionConfig(prefer_spherical=False)
    )
    assert [r.image_id for r in only_photos] == ["ph"]


def test_spread_over_directions_beats_nearness() -> None:
    # Ten panoramas east of the camera (near) and one each north, west, south (farther).
    east = [rec(f"e{i}", 5 + i, 0.1 * i, day=i % 2) for i in range(10)]
    others = [rec("n", 0, 30), rec("w", -30, 0), rec("s", 0, -30)]
    chosen = select_imagery(east + others, LAT, LON, SelectionConfig(max_images=4))
    assert {r.image_id for r in chosen} == {"e0", "n", "w", "s"}


def test_spread_over_capture_dates_and_cap() -> None:
    # Same spot and direction, four capture days, three images each.
    recs = [rec(f"d{d}_{k}", 10 + 3 * k, 0, day=d) for d in range(4) for k in range(3)]
    rep = select_imagery_report(recs, LAT, LON, SelectionConfig(max_images=4, direction_bins=1))
    assert sorted(r.captured_at.day for r in rep.selected if r.captured_at) == [1, 2, 3, 4]
    assert len(rep.skipped) == 8 and all("cap of 4" in why for _, why in rep.skipped)
    d = rep.to_dict()
    assert len(d["selected"]) == 4 and d["skipped"][0]["reason"].startswith("cap")  # type: ignore[index]


def test_duplicates_and_determinism() -> None:
    a = rec("a", 10, 0)
    near_a = rec("a2", 10.3, 0)  # same day, 30 cm away: a duplicate capture
    other_day = rec("a3", 10.3, 0, day=5)
    recs = [a, near_a, other_day, a, rec("b", -10, 0), rec("c", 0, -10, provider="q")]
    rep = select_imagery_report(recs, LAT, LON)
    ids = [r.image_id for r in rep.selected]
    assert "a2" not in ids and {"a", "a3", "b", "c"} <= set(ids)
    why = {r.image_id: reason for r, reason in rep.skipped}
    assert "within 1 m of a" in why["a2"] and why["a"] == "duplicate record"
    assert select_imagery(list(reversed(recs)), LAT, LON) == select_imagery(recs, LAT, LON)
    assert [
        r.image_id for r in select_imagery(recs, LAT, LON, SelectionConfig(providers=("q",)))
    ] == ["c"]
