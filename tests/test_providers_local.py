"""The local-folder and synthetic providers and the entry-point registry."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from planetcal.tasks.geo import haversine_m
from planetcal.tasks.imagery.providers.base import ImageryProvider, ProviderError
from planetcal.tasks.imagery.providers.images import InvalidImageError
from planetcal.tasks.imagery.providers.local import CSV_COLUMNS, LocalProvider
from planetcal.tasks.imagery.providers.registry import get_provider, list_providers, open_provider
from planetcal.tasks.imagery.providers.synthetic import SyntheticProvider

LAT0, LON0 = 40.4433, -79.9436


def _write_image(path: Path, w: int, h: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path, quality=90)


def _folder(root: Path, rows: list[dict[str, object]], sizes: dict[str, tuple[int, int]]) -> Path:
    for name, (w, h) in sizes.items():
        _write_image(root / "images" / name, w, h)
    with (root / "images.csv").open("w", newline="") as fp:
        wr = csv.DictWriter(fp, fieldnames=list(CSV_COLUMNS))
        wr.writeheader()
        for r in rows:
            wr.writerow({k: r.get(k, "") for k in CSV_COLUMNS})
    return root


def _offset(lat: float, lon: float, east_m: float, north_m: float) -> tuple[float, float]:
    dlat = north_m / 111_195.0
    dlon = east_m / (111_195.0 * np.cos(np.radians(lat)))
    return lat + dlat, lon + dlon


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    rows = []
    sizes = {}
    for i, dist in enumerate([30.0, 5.0, 60.0, 15.0]):
        lat, lon = _offset(LAT0, LON0, dist, 0.0)
        name = f"pano_{i}.jpg"
        rows.append(
            {
                "name": name,
                "lat": lat,
                "lon": lon,
                "alt": 250.0 + i,
                "camera_type": "spherical",
                "heading_deg": 10.0 * i,
                "pitch_deg": 0,
                "roll_deg": 0,
                "captured_at": f"2024-05-0{i + 1}T10:00:00Z",
            }
        )
        sizes[name] = (256, 128)
    lat, lon = _offset(LAT0, LON0, 0.0, 10.0)
    rows.append(
        {
            "name": "sub/photo.jpg",
            "lat": lat,
            "lon": lon,
            "camera_type": "perspective",
            "fx": 300,
            "cx": 160,
            "cy": 120,
            "captured_at": "2024-06-01T08:00:00",
        }
    )
    sizes["sub/photo.jpg"] = (320, 240)
    return _folder(tmp_path / "imagery", rows, sizes)


def test_search_within_radius_nearest_first(folder: Path) -> None:
    p = LocalProvider(folder)
    assert isinstance(p, ImageryProvider)
    found = p.search(LAT0, LON0, 40.0)
    assert [r.image_id for r in found] == [
        "pano_1.jpg",
        "sub/photo.jpg",
        "pano_3.jpg",
        "pano_0.jpg",
    ]
    d = [float(haversine_m(LAT0, LON0, r.lat, r.lon)) for r in found]
    assert d == sorted(d) and d[-1] <= 40.0
    assert all(Path(r.uri or "").is_absolute() and Path(r.uri or "").is_file() for r in found)
    pano = found[0]
    assert pano.camera_type == "spherical" and (pano.width, pano.height) == (256, 128)
    assert pano.heading_deg == 10.0 and pano.alt == 251.0
    assert pano.captured_at is not None and pano.captured_at.utcoffset() is not None
    photo = found[1]
    assert (photo.fx, photo.fy, photo.cx, photo.cy) == (300.0, 300.0, 160.0, 120.0)
    # A naive capture time is taken as UTC so all records compare.
    assert photo.captured_at is not None and photo.captured_at.tzinfo is not None
    assert p.search(LAT0 + 1.0, LON0, 40.0) == []


def test_fetch_copies_and_validates(folder: Path, tmp_path: Path) -> None:
    p = LocalProvider(folder)
    rec = p.search(LAT0, LON0, 12.0)[1]
    assert rec.image_id == "sub/photo.jpg"
    out = p.fetch(rec, tmp_path / "dest")
    assert out.parent == tmp_path / "dest" and out.name == "sub__photo.jpg"
    assert out.read_bytes() == Path(rec.uri or "").read_bytes()
    assert p.fetch(rec, tmp_path / "dest") == out  # idempotent
    # A copy: rewriting the fetched file in place leaves the source alone.
    src_bytes = Path(rec.uri or "").read_bytes()
    with out.open("r+b") as fp:
        fp.write(b"\0" * 16)
    assert Path(rec.uri or "").read_bytes() == src_bytes
    # A truncated file is refused and nothing lands in dest.
    bad = folder / "images" / "pano_1.jpg"
    bad.write_bytes(bad.read_bytes()[:300])
    with pytest.raises(InvalidImageError, match="pano_1.jpg"):
        p.fetch(p.search(LAT0, LON0, 6.0)[0], tmp_path / "dest2")
    assert not any((tmp_path / "dest2").glob("*.jpg"))


def test_bad_rows_are_reported_and_others_kept(tmp_path: Path) -> None:
    rows = [
        {"name": "ok.jpg", "lat": LAT0, "lon": LON0},
        {"name": "missing.jpg", "lat": LAT0, "lon": LON0},
        {"name": "badlat.jpg", "lat": "north", "lon": LON0},
        {"name": "nopos.jpg"},
        {"name": "badtype.jpg", "lat": LAT0, "lon": LON0, "camera_type": "fisheye"},
        {"name": "notpano.jpg", "lat": LAT0, "lon": LON0, "camera_type": "spherical"},
        {"name": "../escape.jpg", "lat": LAT0, "lon": LON0},
    ]
    sizes = {
        n: (64, 48) for n in ["ok.jpg", "badlat.jpg", "nopos.jpg", "badtype.jpg", "notpano.jpg"]
    }
    _write_image(tmp_path / "escape.jpg", 8, 8)
    root = _folder(tmp_path / "f", rows, sizes)
    p = LocalProvider(root)
    assert [r.image_id for r in p.records] == ["ok.jpg"]
    assert p.records[0].camera_type == "perspective"  # 4:3 -> perspective by default
    reasons = {e.name: e.reason for e in p.errors}
    assert set(reasons) == {
        "missing.jpg",
        "badlat.jpg",
        "nopos.jpg",
        "badtype.jpg",
        "notpano.jpg",
        "../escape.jpg",
    }
    assert "not found" in reasons["missing.jpg"]
    assert "'lat'" in reasons["badlat.jpg"]
    assert "no position" in reasons["nopos.jpg"]
    assert "fisheye" in reasons["badtype.jpg"]
    assert "2:1" in reasons["notpano.jpg"]
    assert "outside" in reasons["../escape.jpg"]


def test_exif_only_folder(shared_data: Path) -> None:
    # opensfm-lund has images/ with EXIF GPS and focal but no images.csv.
    root = shared_data / "opensfm-lund"
    assert not (root / "images.csv").exists()
    p = LocalProvider(root)
    assert len(p.records) == 29 and p.errors == []
    r = p.records[0]
    assert r.camera_type == "perspective" and (r.width, r.height) == (1024, 768)
    assert r.fx == pytest.approx(35.0 / 36.0 * 1024, rel=1e-9)  # README: about 996 px
    assert (r.cx, r.cy) == (512.0, 384.0)
    assert 55.69 < r.lat < 55.70 and 13.19 < r.lon < 13.20 and r.alt is not None
    assert r.captured_at is not None and r.captured_at.year == 2014
    assert r.extra["position_source"] == "exif"
    near = p.search(r.lat, r.lon, 40.0)
    assert near[0].image_id == "01.jpg" and 3 <= len(near) < 29


def test_exif_fills_empty_csv_columns(shared_data: Path, tmp_path: Path) -> None:
    src = shared_data / "opensfm-lund" / "images" / "05.jpg"
    (tmp_path / "images").mkdir()
    shutil.copyfile(src, tmp_path / "images" / "05.jpg")
    (tmp_path / "images.csv").write_text("name,lat,lon,alt,heading_deg\n05.jpg,,,,123.5\n")
    r = LocalProvider(tmp_path).records[0]
    exif = LocalProvider(shared_data / "opensfm-lund")
    ref = next(x for x in exif.records if x.image_id == "05.jpg")
    assert (r.lat, r.lon, r.alt) == (ref.lat, ref.lon, ref.alt)
    assert r.heading_deg == 123.5  # the column wins over EXIF
    assert r.fx == ref.fx


def test_folder_errors_name_the_fix(tmp_path: Path) -> None:
    with pytest.raises(ProviderError, match="does not exist"):
        LocalProvider(tmp_path / "nope")
    with pytest.raises(ProviderError, match="no images/"):
        LocalProvider(tmp_path)
    (tmp_path / "images").mkdir()
    (tmp_path / "images.csv").write_text("file,lat\n")
    with pytest.raises(ProviderError, match="'name'"):
        _ = LocalProvider(tmp_path).records


def test_synthetic_accepts_world_or_imagery(folder: Path, tmp_path: Path) -> None:
    world = folder.parent  # tmp_path, holding imagery/
    a = SyntheticProvider(world)
    b = SyntheticProvider(folder)
    assert a.root == b.root == folder.resolve()
    recs = a.search(LAT0, LON0, 40.0)
    assert recs and all(r.provider == "synthetic" for r in recs)
    with pytest.raises(ProviderError, match="planetcal synth"):
        SyntheticProvider(tmp_path / "imagery" / "images")


def test_registry_builtins(folder: Path) -> None:
    names = {i.name for i in list_providers()}
    assert {"local", "synthetic", "mapillary", "gsv", "bing", "panoramax"} <= names
    p = get_provider("local", root=folder)
    assert isinstance(p, LocalProvider) and p.name == "local"
    q = open_provider("synthetic", root=folder.parent, cache_dir=None, offline=True)
    assert isinstance(q, SyntheticProvider)
    # Generic options for every camera: each provider gets only what it accepts.
    m = open_provider("mapillary", root=folder, cache_dir=folder.parent / "c", offline=True)
    assert m.name == "mapillary" and getattr(m, "offline", False) is True
    with pytest.raises(ProviderError, match="unknown imagery provider 'nosuch'.*local"):
        get_provider("nosuch")
    with pytest.raises(ProviderError, match="rejected its options"):
        get_provider("local", rooot=folder)
