"""A provider in a separate package, installed with pip, is found through its entry point."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_providers_support import (
    TOY_DIST,
    TOY_NAME,
    install_toy_plugin,
    jpeg_bytes,
    offset,
    uninstall_toy_plugin,
)
from typer.testing import CliRunner

from planetcal.tasks.imagery.providers.base import ImageryProvider
from planetcal.tasks.imagery.providers.cache import CachedProvider
from planetcal.tasks.imagery.providers.registry import get_provider, list_providers, provider_names
from planetcal.tasks.imagery.providers.selection import select_imagery

LAT, LON = 45.0, 7.0


@pytest.fixture(scope="module")
def toy_installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    install_toy_plugin(tmp_path_factory.mktemp("plugin-src"))
    try:
        yield
    finally:
        uninstall_toy_plugin()


@pytest.fixture()
def toy_folder(tmp_path: Path) -> Path:
    items = []
    for i, east in enumerate([4.0, 18.0, 90.0]):
        name = f"pano{i}.jpg"
        (tmp_path / name).write_bytes(jpeg_bytes(64, 32, seed=i))
        lat, lon = offset(LAT, LON, east, 0.0)
        items.append(
            {"file": name, "lat": lat, "lon": lon, "heading": 30.0 * i, "width": 64, "height": 32}
        )
    (tmp_path / "index.json").write_text(json.dumps(items))
    return tmp_path


def test_plugin_is_listed_and_usable(toy_installed: None, toy_folder: Path, tmp_path: Path) -> None:
    assert TOY_NAME in provider_names()
    info = next(i for i in list_providers() if i.name == TOY_NAME)
    assert info.load_error is None and info.distribution == TOY_DIST
    assert info.credentials_configured is None and not info.opt_in
    p = get_provider(TOY_NAME, root=toy_folder)
    assert isinstance(p, ImageryProvider) and type(p).__module__ == "planetcal_toy_folder_provider"
    recs = p.search(LAT, LON, 40.0)
    assert [r.image_id for r in recs] == ["pano0.jpg", "pano1.jpg"]
    chosen = select_imagery(recs, LAT, LON)
    assert {r.image_id for r in chosen} == {"pano0.jpg", "pano1.jpg"}
    cached = CachedProvider(p, tmp_path / "cache")
    out = cached.fetch(recs[0], tmp_path / "dest")
    assert out.read_bytes() == (toy_folder / "pano0.jpg").read_bytes()
    assert (tmp_path / "cache" / TOY_NAME / "pixels").is_dir()  # the plugin's terms allow it


def test_cli_lists_the_plugin(toy_installed: None) -> None:
    from planetcal.flows.cli import app

    res = CliRunner().invoke(app, ["providers", "list", "--format", "json"])
    assert res.exit_code == 0, res.output
    names = {d["name"] for d in json.loads(res.stdout)}
    assert {TOY_NAME, "local", "synthetic", "mapillary", "gsv", "bing", "panoramax"} <= names


@pytest.mark.slow
def test_planetcal_calibrate_uses_the_plugin(toy_installed: None, tmp_path: Path) -> None:
    """Issue 6: a provider from a separately installed package serves `planetcal calibrate`
    with no change to planetcal: the synthetic world's panoramas, re-indexed for the toy
    provider, build the site model and the camera is localized and gated."""
    import csv
    import shutil

    from synth_cache import synth_world

    from planetcal.flows.cli import app

    world = synth_world("tiny", 0)
    folder = tmp_path / "toy"
    folder.mkdir()
    items = []
    with open(world / "imagery" / "images.csv", newline="") as f:
        for row in csv.DictReader(f):
            shutil.copyfile(world / "imagery" / "images" / row["name"], folder / row["name"])
            items.append({"file": row["name"], "lat": float(row["lat"]), "lon": float(row["lon"]),
                          "alt": float(row["alt"]), "heading": float(row["heading_deg"]),
                          "width": 2048, "height": 1024})  # fmt: skip
    (folder / "index.json").write_text(json.dumps(items))
    truth = json.loads((world / "ground_truth.json").read_text())
    cam = truth["cameras"][1]
    out = tmp_path / "out"
    res = CliRunner().invoke(app, [
        "calibrate", "--image", str(world / cam["image"]), "--lat", str(cam["lat"]),
        "--lon", str(cam["lon"]), "--provider", TOY_NAME, "--imagery", str(folder),
        "--out", str(out), "--camera-id", cam["camera_id"], "--features", "sift",
    ])  # fmt: skip
    assert res.exit_code in (0, 1), res.output
    rec = json.loads((out / f"{cam['camera_id']}.json").read_text())
    assert rec["status"] in ("accepted", "rejected"), rec["reason"]
    assert rec["fx"] is not None and rec["imagery_ids"]
    # The site model was built from the toy provider's records (its image ids are file names).
    assert set(rec["imagery_ids"]) <= {it["file"] for it in items}
