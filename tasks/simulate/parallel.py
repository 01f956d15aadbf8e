"""Render the synthetic world's images in worker processes, deterministically.

A :class:`RenderPool` renders :class:`RenderJob` s (a panorama or a camera frame against the
site's static scene plus the job's own moving objects) and hands back the 8-bit images in
job order. Each job carries everything random it needs (its moving objects, its sky, and a
copy of the generator positioned at its sensor-noise draws, see
:func:`planetcal.tasks.simulate.sensor.skip_noise`), so an image's bytes depend only on its job: the
same seed gives the same bytes with 1 worker or many.

Worker count: ``workers`` argument, else ``$PLANETCAL_RENDER_WORKERS``, else
``min(os.cpu_count(), MAX_DEFAULT_WORKERS)``. Workers are *spawned* (not forked: the
parent may hold open3d / OpenCV thread pools, which do not survive a fork). Inside a
daemonic process (a Dask worker, a multiprocessing pool worker), which may not have
children, the pool renders in-process instead.

The static scene (about 90 MB of mipmapped textures per site) reaches the workers once per
site through a pickle file in a private temporary folder, not once per job.
"""

from __future__ import annotations

import copy
import multiprocessing
import os
import pickle
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.log import get_logger
from planetcal.tasks.simulate.mesh import Mesh, Texture
from planetcal.tasks.simulate.render import Lighting, Renderer, render_camera, render_panorama
from planetcal.tasks.simulate.sensor import to_srgb8

log = get_logger(__name__)

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

WORKERS_ENV = "PLANETCAL_RENDER_WORKERS"
# More workers than this rarely pay: each holds a site's textures (~90 MB) and a panorama's
# working arrays (~1 GB at 4096 x 2048), and open3d already uses several threads per cast.
MAX_DEFAULT_WORKERS = 8


@dataclass(frozen=True)
class RenderJob:
    """One image to render: a panorama (``width`` > 0, ``R_world_from`` = world_from_pano)
    or a distorted camera frame (``intrinsics``, ``R_world_from`` = world_from_cam).

    ``position`` (3,) ENU metres; ``extra_meshes`` / ``extra_textures``: this capture's
    moving objects (texture ids continue the static scene's list); ``sky`` (h, w) cloud
    cover or None; ``noise_rng``: the generator for :func:`to_srgb8`'s sensor noise (a copy
    from :func:`planetcal.tasks.simulate.sensor.skip_noise`), ``noise_sigma`` in 8-bit units."""

    position: F64
    R_world_from: F64
    lighting: Lighting
    width: int = 0
    intrinsics: CameraIntrinsics | None = None
    extra_meshes: tuple[Mesh, ...] = ()
    extra_textures: tuple[Texture, ...] = ()
    sky: F32 | None = None
    supersample_edges: bool = True
    edge_samples: int = 4
    noise_rng: np.random.Generator | None = None
    noise_sigma: float = 0.0

    def __post_init__(self) -> None:
        if (self.width > 0) == (self.intrinsics is not None):
            raise ValueError("a render job is either a panorama (width) or a camera (intrinsics)")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, W, 3) of the image this job renders."""
        if self.intrinsics is not None:
            return (self.intrinsics.height, self.intrinsics.width, 3)
        return (self.width // 2, self.width, 3)


@dataclass(frozen=True)
class RenderResult:
    """A rendered job: ``image`` (H, W, 3) uint8 sRGB, ``render_s`` seconds of ray casting
    and shading (without the conversion to 8 bits) in the process that rendered it."""

    image: NDArray[np.uint8]
    render_s: float


@dataclass(frozen=True)
class StaticScene:
    """The meshes and textures every job of one site shares."""

    meshes: tuple[Mesh, ...]
    textures: tuple[Texture, ...]


def render_job(scene: StaticScene, job: RenderJob, nthreads: int = 0) -> RenderResult:
    """Render ``job`` against ``scene`` in this process (what a worker runs)."""
    rend = Renderer(
        list(scene.meshes) + list(job.extra_meshes),
        list(scene.textures) + list(job.extra_textures),
        sky=job.sky,
        nthreads=nthreads,
    )
    t0 = time.perf_counter()
    if job.intrinsics is not None:
        lin = render_camera(
            rend,
            job.intrinsics,
            job.R_world_from,
            job.position,
            job.lighting,
            job.supersample_edges,
            job.edge_samples,
        )
    else:
        lin = render_panorama(
            rend,
            job.position,
            job.R_world_from,
            job.width,
            job.lighting,
            job.supersample_edges,
            job.edge_samples,
        )
    dt = time.perf_counter() - t0
    # A copy: the job stays as it was (rendering it again gives the same bytes), as it does
    # when it travels to a worker.
    noise = copy.deepcopy(job.noise_rng)
    return RenderResult(to_srgb8(lin, job.lighting, noise, job.noise_sigma), dt)


def default_workers() -> int:
    """``$PLANETCAL_RENDER_WORKERS`` if set, else the CPU count capped at MAX_DEFAULT_WORKERS."""
    from planetcal.tasks.settings import env_value

    env = (env_value(WORKERS_ENV) or "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"{WORKERS_ENV} must be an integer >= 1, got {env!r}") from None
        if n < 1:
            raise ValueError(f"{WORKERS_ENV} must be an integer >= 1, got {env!r}")
        return n
    return max(1, min(os.cpu_count() or 1, MAX_DEFAULT_WORKERS))


def can_start_workers() -> bool:
    """False inside a daemonic process (Dask workers are), which may not have children."""
    return not multiprocessing.current_process().daemon


def resolve_workers(workers: int | None) -> int:
    """The number of processes that will render: ``workers`` (None: :func:`default_workers`),
    1 where this process may not start children."""
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        # A spawned worker is importing the caller's main module, and that module renders a
        # world at import time: stop it here, before it builds anything (the parent then
        # renders in-process; see RenderPool.map).
        raise RuntimeError(
            "a synthetic world is being generated while a render worker imports the main "
            "module; guard the script's work with `if __name__ == '__main__':`"
        )
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise ValueError(f"render workers must be >= 1, got {workers}")
    if n > 1 and not can_start_workers():
        log.info("rendering in-process: a daemonic process (e.g. a Dask worker) has no children")
        return 1
    return n


# --- worker side ----------------------------------------------------------------------

_worker_threads = 0
_worker_scene: tuple[str, StaticScene] | None = None


def _init_worker(threads: int) -> None:
    global _worker_threads
    _worker_threads = threads
    import cv2

    # The workers share the cores: each uses its share for OpenCV's remap and open3d's casts.
    cv2.setNumThreads(threads)


def _warm() -> None:
    """A no-op job: submitting one per worker starts the workers (and their imports) now."""


def _worker_render(scene_path: str, job: RenderJob) -> RenderResult:
    global _worker_scene
    if _worker_scene is None or _worker_scene[0] != scene_path:
        _worker_scene = None  # drop the previous site's textures before loading the next
        with open(scene_path, "rb") as f:
            _worker_scene = (scene_path, pickle.load(f))
    return render_job(_worker_scene[1], job, _worker_threads)


# --- parent side ----------------------------------------------------------------------


class RenderPool:
    """Renders jobs in ``workers`` spawned processes (or in-process for 1), results in job
    order. Use as a context manager; call :meth:`set_scene` before :meth:`map`.

    Start it early: the workers import numpy/open3d while the caller builds the site."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = resolve_workers(workers)
        self._scene: StaticScene | None = None
        self._scene_path: str | None = None
        self._tmp: Path | None = None
        self._executor: ProcessPoolExecutor | None = None
        self._n_scenes = 0
        if self.workers > 1:
            threads = max(1, (os.cpu_count() or 1) // self.workers)
            try:
                self._executor = ProcessPoolExecutor(
                    self.workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_init_worker,
                    initargs=(threads,),
                )
                self._tmp = Path(tempfile.mkdtemp(prefix="planetcal-render-"))
                # Start the processes now (they spawn on demand, one per submission), so
                # their imports overlap the caller's site building.
                for _ in range(self.workers):
                    self._executor.submit(_warm)
            except (OSError, RuntimeError) as e:  # no process or file limit to spare
                log.warning("rendering in-process: cannot start render workers (%s)", e)
                self._shutdown()
                self.workers = 1
        log.debug("render pool: %d process(es)", self.workers)

    def __enter__(self) -> RenderPool:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Stop the workers and remove the scene files."""
        self._shutdown()

    def _shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def set_scene(self, meshes: Sequence[Mesh], textures: Sequence[Texture]) -> None:
        """The static scene of the following jobs (copied now: later changes to the lists
        do not reach jobs already set up)."""
        self._scene = StaticScene(tuple(meshes), tuple(textures))
        if self._executor is not None and self._tmp is not None:
            old = self._scene_path
            path = self._tmp / f"scene{self._n_scenes:04d}.pkl"
            self._n_scenes += 1
            with open(path, "wb") as f:
                pickle.dump(self._scene, f, protocol=pickle.HIGHEST_PROTOCOL)
            self._scene_path = str(path)
            if old is not None:
                # Jobs of the old scene are all done (map() drains before returning).
                Path(old).unlink(missing_ok=True)

    def map(self, jobs: Iterable[RenderJob]) -> Iterator[RenderResult]:
        """Render ``jobs`` (consumed lazily, a few ahead of the results, so the caller can
        prepare job k + 1 while job k renders); yields their results in job order."""
        if self._scene is None:
            raise RuntimeError("RenderPool.set_scene() must come before map()")
        if self._executor is None:
            for job in jobs:
                yield render_job(self._scene, job)
            return
        assert self._scene_path is not None
        ahead = 2 * self.workers  # enough to keep every worker busy, few images in memory
        pending: deque[tuple[Future[RenderResult], RenderJob]] = deque()
        it = iter(jobs)
        held: RenderJob | None = None  # taken from ``jobs`` but not yet submitted
        try:
            for job in it:
                held = job
                pending.append((self._executor.submit(_worker_render, self._scene_path, job), job))
                held = None
                if len(pending) >= ahead:
                    yield pending[0][0].result()
                    pending.popleft()
            while pending:
                yield pending[0][0].result()
                pending.popleft()
        except BrokenProcessPool as e:
            # A worker died (killed for memory, or it could not import the main module).
            # Results depend only on their jobs, so rendering the rest here is exact.
            log.warning("render workers failed (%s); rendering the rest in-process", e)
            left = [job for _, job in pending] + ([held] if held is not None else [])
            pending.clear()
            self._shutdown()
            self.workers = 1
            for job in left:
                yield render_job(self._scene, job)
            for job in it:
                yield render_job(self._scene, job)
        finally:
            # Abandoned early (an error downstream): drop what has not started and let the
            # running jobs finish, so no worker still reads this scene's file afterwards.
            for fut, _ in pending:
                fut.cancel()
            wait([fut for fut, _ in pending])


def render_all(
    meshes: Sequence[Mesh],
    textures: Sequence[Texture],
    jobs: Iterable[RenderJob],
    workers: int | None = None,
) -> list[RenderResult]:
    """Render ``jobs`` against one static scene with a pool of its own (convenience)."""
    with RenderPool(workers) as pool:
        pool.set_scene(meshes, textures)
        return list(pool.map(jobs))
