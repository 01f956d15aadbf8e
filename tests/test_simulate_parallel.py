"""Rendering the synthetic world in worker processes: the same seed gives the same bytes
whatever the worker count, the band-wise 8-bit conversion and its noise split match the
whole-image formula exactly, and a daemonic process (a Dask worker) renders in-process."""

from __future__ import annotations

import copy
import multiprocessing
from pathlib import Path

import numpy as np
import pytest

from planetcal.tasks.simulate import generate_world, preset_config
from planetcal.tasks.simulate.mesh import Texture, quad
from planetcal.tasks.simulate.parallel import (
    WORKERS_ENV,
    RenderJob,
    RenderPool,
    default_workers,
    render_all,
    resolve_workers,
)
from planetcal.tasks.simulate.render import Lighting
from planetcal.tasks.simulate.sensor import skip_noise, to_srgb8


def _srgb8_whole_image(
    img: np.ndarray, light: Lighting, rng: np.random.Generator | None, sigma: float
) -> np.ndarray:
    """The conversion as one whole-image expression (the renderer's formula before it was
    split into bands): the reference the fast version must match bit for bit."""
    x = img * (light.exposure * np.asarray(light.white_balance, np.float32))[None, None]
    x = np.sqrt(np.clip(x, 0.0, None))
    x = 1.0 - np.exp(-1.6 * x)
    x = x / (1.0 - np.exp(-1.6))
    out = x * 255.0
    if rng is not None and sigma > 0:
        out = out + rng.standard_normal(out.shape).astype(np.float32) * (
            sigma * (0.5 + 0.5 * np.sqrt(np.clip(out, 0, 255) / 255.0))
        )
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("sigma", [0.0, 1.0, 3.0])
def test_to_srgb8_matches_the_whole_image_formula(sigma: float) -> None:
    rng = np.random.default_rng(3)
    img = (rng.random((150, 97, 3), dtype=np.float32) * 1.4 - 0.1).astype(np.float32)
    light = Lighting(exposure=1.2, white_balance=(1.03, 1.0, 0.96))
    a, b = np.random.default_rng(8), np.random.default_rng(8)
    fast = to_srgb8(img, light, a, sigma)
    ref = _srgb8_whole_image(img, light, b, sigma)
    np.testing.assert_array_equal(fast, ref)
    assert a.random() == b.random()  # the same draws, so later draws do not move


def test_skip_noise_splits_off_exactly_the_conversion_draws() -> None:
    img = np.random.default_rng(0).random((70, 130, 3), dtype=np.float32)
    light = Lighting()
    serial = np.random.default_rng(21)
    split = np.random.default_rng(21)
    expected = to_srgb8(img, light, serial, 3.0)
    twin = skip_noise(split, img.shape, 3.0)
    assert twin is not None
    np.testing.assert_array_equal(to_srgb8(img, light, twin, 3.0), expected)
    assert split.random() == serial.random()
    untouched = np.random.default_rng(5)
    state = copy.deepcopy(untouched.bit_generator.state)
    assert skip_noise(untouched, img.shape, 0.0) is None
    assert untouched.bit_generator.state == state


def _tiny_scene() -> tuple[list, list[Texture], list[RenderJob]]:
    rng = np.random.default_rng(4)
    tex = [Texture(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), 0.05)]
    ground = quad(
        np.array([-20.0, 20.0, 0.0]),
        np.array([20.0, 20.0, 0.0]),
        np.array([20.0, -20.0, 0.0]),
        np.array([-20.0, -20.0, 0.0]),
        0,
        "road",
    )
    jobs = [
        RenderJob(
            np.array([0.0, 0.0, 2.5 + k]),
            np.eye(3),
            Lighting(),
            width=64,
            noise_rng=np.random.default_rng(k),
            noise_sigma=2.0,
        )
        for k in range(3)
    ]
    return [ground], tex, jobs


def test_pool_results_do_not_depend_on_the_worker_count() -> None:
    meshes, tex, jobs = _tiny_scene()
    serial = render_all(meshes, tex, jobs, workers=1)
    parallel = render_all(meshes, tex, jobs, workers=2)
    assert [r.image.shape for r in serial] == [(32, 64, 3)] * 3
    for a, b in zip(serial, parallel, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
    # A job renders the same again (its noise generator is not used up).
    np.testing.assert_array_equal(
        render_all(meshes, tex, jobs[:1], workers=1)[0].image, serial[0].image
    )


def test_world_bytes_do_not_depend_on_the_worker_count(tmp_path: Path) -> None:
    """One small site with a street photo, rendered in-process and by two workers."""
    cfg = preset_config(
        "tiny",
        seed=3,
        n_panoramas=3,
        pano_width=256,
        n_cameras=(2, 2),
        camera_sizes=((320, 180),),
        n_street_photos=1,
        photo_size=(160, 120),
        texel_m=0.08,
    )
    generate_world(cfg, tmp_path / "one", workers=1)
    generate_world(cfg, tmp_path / "two", workers=2)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*"))
    files = [f for f in files if (tmp_path / "one" / f).is_file()]
    assert len(files) >= 10
    assert files == sorted(
        p.relative_to(tmp_path / "two") for p in (tmp_path / "two").rglob("*") if p.is_file()
    )
    for f in files:
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f


def _in_daemon(q: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    meshes, tex, jobs = _tiny_scene()
    with RenderPool(2) as pool:
        pool.set_scene(meshes, tex)
        imgs = [r.image for r in pool.map(jobs[:1])]
        q.put((resolve_workers(2), pool.workers, imgs[0].shape))


def test_a_daemonic_process_renders_in_process() -> None:
    """Dask workers are daemonic and may not have children: the pool falls back to serial."""
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_in_daemon, args=(q,), daemon=True)
    p.start()
    got = q.get(timeout=120)
    p.join(timeout=30)
    assert got == (1, 1, (32, 64, 3))


def test_worker_count_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(WORKERS_ENV, raising=False)
    assert 1 <= default_workers() <= 8
    monkeypatch.setenv(WORKERS_ENV, "3")
    assert default_workers() == 3 and resolve_workers(None) == 3
    assert resolve_workers(1) == 1
    monkeypatch.setenv(WORKERS_ENV, "zero")
    with pytest.raises(ValueError, match=WORKERS_ENV):
        default_workers()
    with pytest.raises(ValueError, match="workers"):
        resolve_workers(0)
