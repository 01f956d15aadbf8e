"""Metadata and pixel cache by provider and image id, terms flags, offline mode."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import pytest
from test_providers_support import jpeg_bytes, offset

from planetcal.tasks.imagery.providers.base import ImageryProvider, ImageryRecord, ProviderError
from planetcal.tasks.imagery.providers.cache import CachedProvider, ImageryCache, fetch_with_cache

LAT, LON = 51.5, -0.12


class Counting:
    """A provider over generated images that counts its calls."""

    name: ClassVar[str] = "counting"
    cache_metadata: ClassVar[bool] = True
    cache_pixels: ClassVar[bool] = True

    def __init__(self) -> None:
        self.searches = 0
        self.fetches = 0

    def search(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
        self.searches += 1
        out = []
        for i, east in enumerate([3.0, 12.0, 30.0]):
            la, lo = offset(lat, lon, east, 0.0)
            if east <= radius_m:
                out.append(
                    ImageryRecord(
                        provider=self.name, image_id=f"img/{i}", lat=la, lon=lo, width=64, height=32
                    )
                )
        return out

    def fetch(self, record: ImageryRecord, dest: Path) -> Path:
        self.fetches += 1
        dest.mkdir(parents=True, exist_ok=True)
        p = dest / (record.image_id.replace("/", "_") + ".jpg")
        p.write_bytes(jpeg_bytes(64, 32, seed=int(record.image_id[-1])))
        return p


class NoPixels(Counting):
    name: ClassVar[str] = "nopixels"
    cache_pixels: ClassVar[bool] = False


def test_rerun_hits_the_cache_and_offline_works(tmp_path: Path) -> None:
    inner = Counting()
    cp = CachedProvider(inner, tmp_path / "c")
    assert isinstance(cp, ImageryProvider) and cp.name == "counting"
    recs = cp.search(LAT, LON, 40.0)
    assert [r.image_id for r in recs] == ["img/0", "img/1", "img/2"]
    paths = [cp.fetch(r, tmp_path / "run1") for r in recs]
    assert cp.search(LAT, LON, 40.0) == recs and inner.searches == 1
    again = [cp.fetch(r, tmp_path / "run2") for r in recs]
    assert inner.fetches == 3 and [p.read_bytes() for p in again] == [p.read_bytes() for p in paths]
    # Stored by provider and image id.
    cache = ImageryCache(tmp_path / "c")
    assert cache.get_record("counting", "img/1") == recs[1]
    assert cache.pixel_path("counting", "img/1") is not None
    off = CachedProvider(Counting(), tmp_path / "c", offline=True)
    assert [r.image_id for r in off.search(LAT, LON, 20.0)] == [
        "img/0",
        "img/1",
    ]  # a covered circle
    assert off.fetch(recs[2], tmp_path / "run3").read_bytes() == paths[2].read_bytes()
    with pytest.raises(ProviderError, match="offline.*no cached search"):
        off.search(LAT + 1.0, LON, 40.0)
    lat2, lon2 = offset(LAT, LON, 30.0, 0.0)
    with pytest.raises(ProviderError, match="offline"):
        off.search(lat2, lon2, 40.0)  # overlaps the cached circle but is not inside it


def test_terms_flags_are_obeyed(tmp_path: Path) -> None:
    inner = NoPixels()
    cp = CachedProvider(inner, tmp_path / "c")
    [r, *_] = cp.search(LAT, LON, 40.0)
    cp.fetch(r, tmp_path / "run1")
    cp.fetch(r, tmp_path / "run2")
    assert inner.fetches == 2 and not (tmp_path / "c" / "nopixels" / "pixels").exists()
    with pytest.raises(ProviderError, match="may not cache pixels"):
        fetch_with_cache(inner, r, tmp_path / "run3", ImageryCache(tmp_path / "c"), offline=True)

    class Undeclared:
        """A third-party provider that says nothing about its terms: nothing is cached."""

        name: ClassVar[str] = "undeclared"

        def __init__(self) -> None:
            self.inner = Counting()

        def search(self, lat: float, lon: float, radius_m: float) -> list[ImageryRecord]:
            return self.inner.search(lat, lon, radius_m)

        def fetch(self, record: ImageryRecord, dest: Path) -> Path:
            return self.inner.fetch(record, dest)

    u = CachedProvider(Undeclared(), tmp_path / "c")
    [ur, *_] = u.search(LAT, LON, 40.0)
    u.fetch(ur, tmp_path / "run4")
    assert not (tmp_path / "c" / "undeclared").exists()


def test_cache_survives_a_corrupt_entry(tmp_path: Path) -> None:
    cp = CachedProvider(Counting(), tmp_path / "c")
    recs = cp.search(LAT, LON, 40.0)
    rec_file = next((tmp_path / "c" / "counting" / "records").glob("*.json"))
    rec_file.write_text("{not json")
    # A broken record makes the entry no answer: the provider is asked again.
    inner = Counting()
    assert (
        CachedProvider(inner, tmp_path / "c").search(LAT, LON, 40.0) == recs and inner.searches == 1
    )
