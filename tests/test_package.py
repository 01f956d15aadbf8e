"""The installable package: one `planetcal` namespace, its package data, the public API."""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import planetcal
from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame, world_from_cam_rotation
from planetcal.tasks.localization.result import LocalizationResult
from planetcal.tasks.pipeline.calibrate import build_record

REPO = Path(__file__).resolve().parents[1]
SOURCE_FOLDERS = ("tasks", "flows", "catalog", "infra", "planetcal")
GENERIC_NAMES = ("tasks", "flows", "catalog", "infra")


def test_no_source_file_imports_a_generic_top_level_name() -> None:
    """Everything imports through planetcal.*, so an installation needs no source checkout."""
    offenders = []
    for folder in (*SOURCE_FOLDERS, "tests", "benchmarks", "notebooks"):
        for path in sorted((REPO / folder).rglob("*.py")):
            if folder != "planetcal" and "planetcal" in path.relative_to(REPO).parts[1:]:
                continue
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = []
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names = [node.module]
                elif isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                for name in names:
                    if name.split(".")[0] in GENERIC_NAMES:
                        offenders.append(f"{path.relative_to(REPO)}:{node.lineno} {name}")
    assert offenders == []


def test_the_wheel_holds_only_the_planetcal_namespace_and_its_data(tmp_path: Path) -> None:
    # Built from a copy, so that setuptools' build/ and egg-info never land in the checkout.
    import shutil

    src = tmp_path / "src"
    skip = shutil.ignore_patterns(".venv", "build", ".git", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(REPO, src, symlinks=True, ignore=skip)
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp_path), str(src)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = tmp_path.glob("planetcal-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"planetcal", next(t for t in tops if t.endswith(".dist-info"))}
    for needed in (
        "planetcal/__init__.py",
        "planetcal/tasks/pipeline/cost_figures.json",
        "planetcal/catalog/migrations/0001_initial.sql",
        "planetcal/infra/dask/local.yaml",
        "planetcal/flows/cli.py",
    ):
        assert needed in names, needed
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "planetcal = planetcal.flows.cli:main" in text
    assert "local = planetcal.tasks.imagery.providers.local:LocalProvider" in text


def test_the_public_api_is_documented() -> None:
    for name in planetcal.__all__:
        obj = getattr(planetcal, name)
        assert name == "__version__" or (obj.__doc__ and len(obj.__doc__) > 40), name
    assert planetcal.__version__ == planetcal.tasks.__version__


@dataclass
class _Site:
    frame: EnuFrame
    plane: tuple[np.ndarray, float]
    status: str = "ok"


def _down_record() -> object:
    """A pinhole 10 m above a level road at the ENU origin, looking straight down."""
    cam = CameraIntrinsics(960, 540, 500.0, 500.0, 480.0, 270.0)
    R = world_from_cam_rotation(0.0, 90.0, 0.0).T
    t = -R @ np.array([0.0, 0.0, 10.0])
    res = LocalizationResult(
        ok=True, width=960, height=540, intrinsics=cam, R_cam_from_enu=R, t_cam_from_enu=t,
        num_inliers=500, num_correspondences=600, inlier_ratio=0.83, reprojection_error_px=0.7,
        matched_views=5, focal_sigma_px=0.5, position_sigma_m=0.02,
    )  # fmt: skip
    site = _Site(EnuFrame(48.85, 2.35, 35.0), (np.array([0.0, 0.0, 1.0]), 0.0))
    return build_record("cam0", "r1", res, site, "accepted", [], "h")


def test_ground_distance_through_the_public_api() -> None:
    rec = _down_record()
    # 100 px at f = 500 px from 10 m up is 2 m on the road.
    assert planetcal.ground_distance(rec, (480.0, 270.0), (580.0, 270.0)) == pytest.approx(2.0)
    pts = planetcal.ground_points(rec, [[480.0, 270.0], [480.0, 370.0]])
    assert pts.shape == (2, 3) and np.allclose(pts[:, 2], 0.0, atol=1e-9)


def test_ground_measurement_refuses_a_record_without_a_road_plane() -> None:
    rec = _down_record()
    rec.plane_nz = None  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="cam0.*plane_nz"):
        planetcal.ground_points(rec, [[480.0, 270.0]])


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[0] != "planetcal":
        parts.insert(0, "planetcal")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(tree: ast.Module) -> list[str]:
    """Every import of a module, deferred ones inside functions included (a cycle through a
    deferred import is still a cycle of concepts); ``if TYPE_CHECKING`` blocks left out.
    ``from m import a, b`` is written ``m?a,b``."""
    out: list[str] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module + "?" + ",".join(a.name for a in node.names))
        elif isinstance(node, ast.Import):
            out.extend(a.name for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


def test_no_import_cycles() -> None:
    modules: dict[str, list[str]] = {}
    for folder in SOURCE_FOLDERS:
        for path in sorted((REPO / folder).rglob("*.py")):
            if folder != "planetcal" and "planetcal" in path.relative_to(REPO).parts[1:]:
                continue
            name = _module_name(path)
            modules[name] = _imports(ast.parse(path.read_text(), str(path)))

    def targets(deps: list[str]) -> set[str]:
        found: set[str] = set()
        for d in deps:
            base, _, names = d.partition("?")
            subs = [f"{base}.{n}" for n in names.split(",")] if names else []
            found.update(s for s in subs if s in modules)
            # The module itself, unless every imported name was one of its submodules.
            if base in modules and not (subs and all(s in modules for s in subs)):
                found.add(base)
        return found

    graph = {m: sorted(targets(deps) - {m}) for m, deps in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            strongconnect(v)
    assert cycles == []


@pytest.mark.slow
def test_public_api_end_to_end_shares_the_store(tmp_path: Path) -> None:
    """build_site then calibrate_camera on the tiny world: one site model in the store,
    reused by the calibration, and the accepted camera within the gates' quality."""
    import json

    import pyarrow.parquet as pq
    from synth_cache import synth_world

    world = synth_world("tiny", 0)
    gt = json.loads((world / "ground_truth.json").read_text())
    cam = gt["cameras"][0]
    row = next(
        r for r in pq.read_table(world / "cameras.parquet").to_pylist()
        if r["camera_id"] == cam["camera_id"]
    )  # fmt: skip
    store = tmp_path / "store"
    with pytest.raises(ValueError, match="unknown reconstruction preset"):
        planetcal.build_site(row["lat"], row["lon"], provider="synthetic", preset="nope")
    rec = planetcal.calibrate_camera(
        world / cam["image"], row["lat"], row["lon"], provider="synthetic", imagery=world,
        store=store, camera_id=cam["camera_id"], preset="small",
    )  # fmt: skip
    assert rec.status in ("accepted", "rejected") and rec.config_hash, rec.reason
    built = sorted(p.name for p in (store / "sites").iterdir())
    assert len(built) == 1
    site = planetcal.build_site(
        row["lat"], row["lon"], provider="synthetic", imagery=world, store=store,
        preset="small", radius_m=row.get("radius_m") or 40.0,
    )  # fmt: skip
    assert site.frame is not None
    if rec.status == "accepted":
        true_fx = cam["intrinsics"]["fx"]
        assert abs(rec.fx - true_fx) / true_fx < 0.05
        d = planetcal.ground_distance(rec, cam["marker_pairs"][0]["a_px"],
                                      cam["marker_pairs"][0]["b_px"])  # fmt: skip
        assert d == pytest.approx(cam["marker_pairs"][0]["distance_m"], rel=0.05)
