"""Ray-casting renderer for the synthetic world (open3d ``RaycastingScene`` + numpy).

Each output pixel's ray comes from the camera model itself: equirectangular panoramas
through :func:`planetcal.tasks.geo.ray_from_equirect`, traffic cameras through
:meth:`planetcal.tasks.camera.CameraIntrinsics.ray_from_pixel` (the distorted pixel's own ray), so
a rendered frame follows the conventions of :mod:`planetcal.tasks.geo` exactly.

Anti-aliasing: textures are mipmapped and sampled trilinearly at the level matching
the pixel's footprint on the surface, and pixels on geometric edges (object, depth or
normal discontinuities) are re-rendered with four extra rotated-grid samples. Images come
out in linear RGB; :mod:`.sensor` turns them into 8-bit pixels.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import ray_from_equirect
from planetcal.tasks.simulate.mesh import Mesh, Texture

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

_CHUNK = 1 << 20
# Per-pixel camera maths (undistortion) runs on blocks of this many pixels: the element-wise
# numpy temporaries then stay in the CPU cache instead of streaming through memory. The
# operations are element-wise, so the result does not depend on the block size.
_BLOCK = 1 << 16
# Edge pixels get extra samples on N-rooks patterns (each row and column of an N x N
# sub-grid used once), which keep coverage errors small on small objects.
_ROOKS = {4: np.array([1, 3, 0, 2]), 8: np.array([3, 6, 0, 5, 2, 7, 4, 1])}


def _subsamples(n: int) -> F64:
    if n not in _ROOKS:
        raise ValueError(f"edge_samples must be one of {sorted(_ROOKS)}, got {n}")
    return np.stack([(np.arange(n) + 0.5) / n - 0.5, (_ROOKS[n] + 0.5) / n - 0.5], axis=1)


@dataclass(frozen=True)
class Lighting:
    """Lighting and exposure of one capture. Angles in degrees, colours linear RGB."""

    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 40.0
    sun_rgb: tuple[float, float, float] = (1.0, 0.95, 0.88)
    sun_intensity: float = 1.0
    ambient_rgb: tuple[float, float, float] = (0.42, 0.46, 0.55)
    zenith_rgb: tuple[float, float, float] = (0.25, 0.45, 0.85)
    horizon_rgb: tuple[float, float, float] = (0.75, 0.82, 0.92)
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    cloudiness: float = 0.4
    shadows: bool = True

    @property
    def sun_dir(self) -> F64:
        az, el = np.radians(self.sun_azimuth_deg), np.radians(self.sun_elevation_deg)
        return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])


@dataclass(frozen=True)
class Hits:
    """Ray-cast results for N rays: t (N,) metres (inf = miss), tri (N,) global triangle
    index (-1 = miss), normal (N, 3) unit world normals facing the ray origin."""

    t: F32
    tri: NDArray[np.int64]
    bary: F32
    normal: F32


class Renderer:
    """A static scene (meshes + textures) ready for ray casting and shading."""

    def __init__(
        self,
        meshes: Sequence[Mesh],
        textures: Sequence[Texture],
        sky: F32 | None = None,
        nthreads: int = 0,
    ) -> None:
        """``nthreads``: ray-casting threads of open3d (0 = all cores; worker processes that
        share the cores pass their share)."""
        if not meshes:
            raise ValueError("a scene needs at least one mesh")
        if len(textures) >= np.iinfo(np.int16).max:
            raise ValueError(f"too many textures ({len(textures)}); at most 32766")
        verts, tris, uvs, tex, obj = [], [], [], [], []
        off = 0
        for i, m in enumerate(meshes):
            verts.append(m.vertices)
            tris.append(m.triangles + off)
            uvs.append(m.uvs)
            tex.append(np.full(len(m.triangles), m.texture, np.int64))
            obj.append(np.full(len(m.triangles), i, np.int64))
            off += len(m.vertices)
        self.vertices = np.concatenate(verts)
        self.triangles = np.concatenate(tris)
        self.tri_uvs = np.concatenate(uvs).astype(np.float32)
        # Per-triangle uv origin and edge vectors (T, 2), gathered per hit instead of the
        # (T, 3, 2) corners: the same float32 values shade() would compute per hit.
        self.tri_uv0 = np.ascontiguousarray(self.tri_uvs[:, 0])
        self.tri_uv_e1 = np.ascontiguousarray(self.tri_uvs[:, 1] - self.tri_uvs[:, 0])
        self.tri_uv_e2 = np.ascontiguousarray(self.tri_uvs[:, 2] - self.tri_uvs[:, 0])
        self.tri_texture = np.concatenate(tex)
        self.tri_object = np.concatenate(obj)
        self.tri_kind = np.array([m.kind for m in meshes])[self.tri_object]
        self.textures = list(textures)
        self.texel_m = np.array([t.texel_m for t in self.textures], np.float64)
        self.texel_m32 = self.texel_m.astype(np.float32)
        self.tri_texel_m32 = self.texel_m32[self.tri_texture]
        self.sky = sky
        self.nthreads = int(nthreads)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.vertices, dtype=np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.triangles, dtype=np.uint32)),
        )

    # --- geometry ---------------------------------------------------------------

    def cast(self, origins: NDArray[np.floating], dirs: NDArray[np.floating]) -> Hits:
        """Cast rays: (N, 3) origins, (N, 3) unit directions (float32 inside open3d)."""
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        r = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        t = r["t_hit"].numpy()
        hit = np.isfinite(t)
        tri = np.where(hit, r["primitive_ids"].numpy().astype(np.int64), -1)
        n = r["primitive_normals"].numpy()
        # Face the normal toward the viewer (quads are seen from both sides).
        flip = np.einsum("ij,ij->i", n, rays[:, 3:]) > 0
        n[flip] *= -1.0
        return Hits(t, tri, r["primitive_uvs"].numpy(), n)

    def occluded(
        self, origins: NDArray[np.floating], dirs: NDArray[np.floating]
    ) -> NDArray[np.bool_]:
        rays = np.empty((len(origins), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        occ = self.scene.test_occlusions(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        return occ.numpy().astype(bool)

    # --- shading ----------------------------------------------------------------

    def _sample(self, tex_id: NDArray[np.int64], uv: F32, lod: F32) -> F32:
        """Trilinear albedo (N, 3) float32, 0..255, of texture ``tex_id`` (N,) at ``uv``
        (N, 2) and mip level ``lod`` (N,)."""
        out = np.empty((len(uv), 3), np.float32)
        if len(uv) == 0:
            return out
        # Texture ids fit int16: numpy sorts those with a fast radix sort. The sorted ids
        # split into runs where they change (np.unique would sort them again).
        order = np.argsort(tex_id.astype(np.int16), kind="stable")
        ts = tex_id[order]
        cuts = np.flatnonzero(ts[1:] != ts[:-1]) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [len(ts)]])
        for s, e in zip(starts, ends, strict=True):
            idx = order[s:e]
            out[idx] = _trilinear(self.textures[int(ts[s])], uv[idx], lod[idx])
        return out

    def shade(
        self,
        origins: NDArray[np.floating],
        dirs: NDArray[np.floating],
        pixel_angle: float,
        lighting: Lighting,
    ) -> tuple[F32, Hits]:
        """Linear RGB (N, 3) float32 for rays from ``origins`` ((N, 3), or (3,) for one shared
        origin) along unit ``dirs`` (N, 3), plus the hits (for edge detection).

        Albedo from the mipmapped texture at the level of the pixel's footprint on the
        surface (distance x pixel angle, widened at grazing incidence); Lambertian sun
        with cast shadows, plus sky ambient."""
        h = self.cast(origins, dirs)
        rgb = np.empty((len(dirs), 3), np.float32)
        hit = h.tri >= 0
        if hit.any():
            tri = h.tri[hit]
            b = h.bary[hit]
            b1, b2 = b[:, :1], b[:, 1:]
            uv = self.tri_uv0[tri] + b1 * self.tri_uv_e1[tri] + b2 * self.tri_uv_e2[tri]
            n = h.normal[hit]
            d = dirs[hit].astype(np.float32, copy=False)
            th = h.t[hit]
            cos = np.abs(np.einsum("ij,ij->i", n, d))
            # Footprint widened by 1/sqrt(cos) at grazing incidence: between isotropic (1) and
            # the long axis (1/cos), trading a little blur for little aliasing.
            foot = th * np.float32(pixel_angle) / np.sqrt(np.maximum(cos, np.float32(0.12)))
            tex = self.tri_texture[tri]
            lod = np.log2(np.maximum(foot / self.tri_texel_m32[tri], np.float32(1e-6)))
            albedo = self._sample(tex, uv, lod)
            albedo *= np.float32(1.0 / 255.0)
            albedo *= albedo  # sRGB -> about linear (gamma 2)
            sun = lighting.sun_dir.astype(np.float32)
            ndl = np.clip(np.einsum("ij,j->i", n, sun), 0.0, None)
            if lighting.shadows and lighting.sun_intensity > 0:
                lit = np.flatnonzero(ndl > 0)
                if len(lit):
                    o = np.asarray(origins if origins.ndim == 1 else origins[hit][lit], np.float32)
                    p = o + d[lit] * th[lit, None] + n[lit] * np.float32(0.02)
                    occ = self.occluded(p, np.broadcast_to(sun, p.shape))
                    ndl[lit[occ]] = 0.0
            sky_vis = np.float32(0.7) + np.float32(0.3) * n[:, 2]
            amb = np.asarray(lighting.ambient_rgb, np.float32)
            sun_rgb = np.asarray(lighting.sun_rgb, np.float32) * np.float32(lighting.sun_intensity)
            albedo *= sky_vis[:, None] * amb[None] + ndl[:, None] * sun_rgb[None]
            rgb[hit] = albedo
        if (~hit).any():
            rgb[~hit] = self._sky(np.asarray(dirs[~hit], np.float32), lighting)
        return rgb, h

    def _sky(self, d: F32, lighting: Lighting) -> F32:
        el = np.arcsin(np.clip(d[:, 2], -1.0, 1.0))
        s = np.sqrt(np.clip(el * np.float32(2 / np.pi), 0.0, 1.0))[:, None]
        zen = np.asarray(lighting.zenith_rgb, np.float32)
        hor = np.asarray(lighting.horizon_rgb, np.float32)
        col = hor[None] + (zen - hor)[None] * s
        if self.sky is not None:
            sh, sw = self.sky.shape
            az = np.arctan2(d[:, 0], d[:, 1])
            u = ((az * np.float32(0.5 / np.pi)) % 1.0) * sw - 0.5
            v = np.clip(1.0 - el * np.float32(2 / np.pi), 0.0, 1.0) * sh - 0.5
            c = _remap_points(self.sky, u.astype(np.float32), v.astype(np.float32), cv2.BORDER_WRAP)
            c = c.reshape(-1, 1)
            cloud = np.asarray([0.9, 0.9, 0.92], np.float32)[None] * (0.8 + 0.2 * s)
            col = col * (1 - c) + cloud * c
        sun_cos = np.einsum("ij,j->i", d, lighting.sun_dir.astype(np.float32))
        glow = np.float32(lighting.sun_intensity * 0.8) * np.clip(sun_cos, 0, 1) ** 64
        col += np.asarray(lighting.sun_rgb, np.float32)[None] * glow[:, None]
        col[el < 0] = hor * 0.5  # below the horizon (beyond the far ground): hazy
        return col.astype(np.float32)

    # --- images -----------------------------------------------------------------

    def render_image(
        self,
        width: int,
        height: int,
        origin: F64,
        rays_for_pixels: Callable[[F64], F64],
        pixel_angle: float,
        lighting: Lighting,
        supersample_edges: bool = True,
        edge_samples: int = 8,
    ) -> F32:
        """Linear RGB image (H, W, 3) for an image whose pixel (u, v) (continuous, centres at
        +0.5) sees along ``rays_for_pixels(uv (N, 2)) -> unit world rays (N, 3)`` from
        ``origin`` (3,). NaN rays (no pixel preimage) render black. Pixels on object, depth
        or normal edges get ``edge_samples`` (4 or 8) extra samples."""
        offsets = _subsamples(edge_samples)
        n = width * height
        img = np.zeros((n, 3), np.float32)
        obj = np.full(n, -1, np.int64)
        depth = np.full(n, np.inf, np.float32)
        normal = np.zeros((n, 3), np.float32)
        grid = getattr(rays_for_pixels, "grid", None)
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            if grid is not None:
                d = grid(s, e)
            else:
                idx = np.arange(s, e)
                d = rays_for_pixels(np.stack([(idx % width) + 0.5, (idx // width) + 0.5], axis=1))
            c, h = self._shade_dirs(d, origin, pixel_angle, lighting)
            # Slices, not index arrays: a chunk is a contiguous run of pixels.
            img[s:e] = c
            obj[s:e] = np.where(h.tri >= 0, self.tri_object[np.maximum(h.tri, 0)], -1)
            depth[s:e] = h.t
            normal[s:e] = h.normal
        if supersample_edges:
            edge = _edges(
                obj.reshape(height, width),
                depth.reshape(height, width),
                normal.reshape(height, width, 3),
            ).ravel()
            eidx = np.flatnonzero(edge)
            for s in range(0, len(eidx), _CHUNK // 4):
                idx = eidx[s : s + _CHUNK // 4]
                base = np.stack([(idx % width) + 0.5, (idx // width) + 0.5], axis=1)
                acc = img[idx].copy()
                for off in offsets:
                    c, _ = self._shade_uv(
                        base + off, origin, rays_for_pixels, pixel_angle, lighting
                    )
                    acc += c
                img[idx] = acc / (1 + len(offsets))
        return img.reshape(height, width, 3)

    def _shade_uv(
        self,
        uv: F64,
        origin: F64,
        rays_for_pixels: Callable[[F64], F64],
        pixel_angle: float,
        lighting: Lighting,
    ) -> tuple[F32, Hits]:
        return self._shade_dirs(rays_for_pixels(uv), origin, pixel_angle, lighting)

    def _shade_dirs(
        self, d: F64, origin: F64, pixel_angle: float, lighting: Lighting
    ) -> tuple[F32, Hits]:
        bad = ~np.isfinite(d).all(axis=1)
        if bad.any():
            d = d.copy()
            d[bad] = [0.0, 0.0, -1.0]
        c, h = self.shade(
            np.asarray(origin, np.float64).reshape(3), d.astype(np.float32), pixel_angle, lighting
        )
        c[bad] = 0.0
        return c, h


def _edges(obj: NDArray[np.int64], depth: F32, normal: F32) -> NDArray[np.bool_]:
    """Pixels whose right or lower neighbour differs in object, depth (> 3 %) or normal."""
    e = np.zeros(obj.shape, bool)
    for ax in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[ax] = slice(0, -1)
        b[ax] = slice(1, None)
        ta, tb = tuple(a), tuple(b)
        da, db = depth[ta], depth[tb]
        with np.errstate(invalid="ignore"):
            diff = (obj[ta] != obj[tb]) | (np.abs(da - db) > 0.03 * np.minimum(da, db))
        diff |= np.einsum("ijk,ijk->ij", normal[ta], normal[tb]) < 0.98
        diff &= ~(np.isinf(da) & np.isinf(db))
        e[ta] |= diff
        e[tb] |= diff
    return e


def _trilinear(tex: Texture, uv: F32, lod: F32) -> F32:
    """Samples (N, 3) float32 of ``tex`` at ``uv`` (N, 2) in [0, 1], blended between the two
    mip levels around ``lod`` (N,) (clamped to the pyramid)."""
    nl = len(tex.levels)
    lod = np.clip(lod, 0.0, nl - 1.0)
    l0 = np.floor(lod).astype(np.int64)
    frac = (lod - l0).astype(np.float32)[:, None]
    out = np.empty((len(uv), 3), np.float32)
    if len(uv) == 0:
        return out
    # Group the samples by level with one radix sort (levels < 12 fit int8) instead of a
    # mask pass per level.
    order = np.argsort(l0.astype(np.int8), kind="stable")
    ls = l0[order]
    cuts = np.flatnonzero(ls[1:] != ls[:-1]) + 1
    for m in np.split(order, cuts):
        lev = l0[m[0]]
        c0 = _bilinear(tex.levels[int(lev)], uv[m])
        out[m] = c0
        if lev + 1 < nl:
            # Only samples with a non-zero weight on the next level look it up: with weight
            # 0 the blend c0 + (c1 - c0) * 0 is c0 exactly, so skipping changes no bit. Many
            # samples have it (magnified textures near the camera clamp to level 0).
            f = frac[m]
            mix = np.flatnonzero(f[:, 0] > 0)
            if len(mix):
                mm = m[mix]
                c1 = _bilinear(tex.levels[int(lev) + 1], uv[mm])
                c0m = c0[mix]
                out[mm] = c0m + (c1 - c0m) * f[mix]
    return out


_REMAP_COLS = 1024


def _remap_points(img: NDArray[Any], x: F32, y: F32, border: int) -> NDArray[Any]:
    """Bilinear samples of ``img`` at N texel-centre coordinates ``x``, ``y`` (cv2.remap:
    fast and multi-threaded); returns (N, C) or (N,) for a one-channel image."""
    n = len(x)
    rows = -(-n // _REMAP_COLS)
    mx = np.zeros(rows * _REMAP_COLS, np.float32)
    my = np.zeros(rows * _REMAP_COLS, np.float32)
    mx[:n] = x
    my[:n] = y
    out = cv2.remap(
        img,
        mx.reshape(rows, _REMAP_COLS),
        my.reshape(rows, _REMAP_COLS),
        cv2.INTER_LINEAR,
        borderMode=border,
    )
    chans = img.shape[2] if img.ndim == 3 else 1
    flat = out.reshape(-1, chans)[:n]
    return flat if img.ndim == 3 else flat[:, 0]


def _bilinear(img: NDArray[np.uint8], uv: F32) -> F32:
    """Bilinear lookup (N, 3) float32 at texture coordinates ``uv`` (N, 2) in [0, 1],
    clamped at the border. Texel i covers [i, i + 1) / w in uv; cv2 addresses texel
    centres by integers, hence the -0.5."""
    h, w = img.shape[:2]
    x = uv[:, 0] * np.float32(w) - np.float32(0.5)
    y = uv[:, 1] * np.float32(h) - np.float32(0.5)
    return _remap_points(img, x, y, cv2.BORDER_REPLICATE).astype(np.float32)


def _rotate(v: F64, R: F64) -> F64:
    """``v @ R.T`` for (N, 3) rows (einsum: numpy's matmul is slow for this shape)."""
    return np.einsum("ij,kj->ik", v, R)


class PanoramaRays:
    """Pixel -> world ray function of a 2:1 equirectangular panorama (planetcal.tasks.geo convention).

    ``grid(start, stop)`` gives the rays of pixel centres ``start..stop`` (row-major) fast:
    :func:`planetcal.tasks.geo.ray_from_equirect` is separable (azimuth from the column, elevation from
    the row), so a centre row and a centre column of it are combined instead of
    evaluating trigonometry per pixel."""

    def __init__(self, R_world_from_pano: F64, width: int) -> None:
        self.R = np.asarray(R_world_from_pano, np.float64)
        self.width, self.height = width, width // 2
        u = np.arange(width) + 0.5
        v = np.arange(self.height) + 0.5
        col = ray_from_equirect(
            np.stack([u, np.full(width, self.height / 2)], 1), width, self.height
        )
        row = ray_from_equirect(
            np.stack([np.full(self.height, width / 2), v], 1), width, self.height
        )
        self._sin_az, self._cos_az = col[:, 0], col[:, 2]  # elevation 0: (sin az, 0, cos az)
        self._minus_sin_el, self._cos_el = row[:, 1], row[:, 2]  # azimuth 0: (0, -sin el, cos el)

    def __call__(self, uv: F64) -> F64:
        return _rotate(ray_from_equirect(uv, self.width, self.height), self.R)

    def grid(self, start: int, stop: int) -> F64:
        idx = np.arange(start, stop)
        c, r = idx % self.width, idx // self.width
        ce = self._cos_el[r]
        d = np.stack([self._sin_az[c] * ce, self._minus_sin_el[r], self._cos_az[c] * ce], axis=1)
        return _rotate(d, self.R)


class CameraRays:
    """Pixel -> world ray function of a distorted OpenCV camera: each pixel's own ray by
    inverting the distortion (:meth:`CameraIntrinsics.undistort`; a few Newton steps, and
    the full count for the pixels that have not converged by then)."""

    def __init__(self, intr: CameraIntrinsics, R_world_from_cam: F64) -> None:
        self.intr = intr
        self.R = np.asarray(R_world_from_cam, np.float64)

    def __call__(self, uv: F64) -> F64:
        """World rays (N, 3) of distorted pixels ``uv`` (N, 2), NaN where none."""
        out = np.empty((len(uv), 3), np.float64)
        # Blocks small enough for the Newton iterations' temporaries to stay in cache.
        for s in range(0, len(uv), _BLOCK):
            out[s : s + _BLOCK] = self._rays(uv[s : s + _BLOCK])
        return out

    def _rays(self, uv: F64) -> F64:
        xd = self.intr.normalized_from_pixel(uv)
        xy = self.intr.undistort(xd, iterations=6)
        slow = ~np.isfinite(xy).all(axis=1)
        if slow.any():
            xy[slow] = self.intr.undistort(xd[slow])
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return _rotate(rays, self.R)

    def grid(self, start: int, stop: int) -> F64:
        idx = np.arange(start, stop)
        w = self.intr.width
        return self(np.stack([(idx % w) + 0.5, (idx // w) + 0.5], axis=1))


def panorama_rays(R_world_from_pano: F64, width: int) -> PanoramaRays:
    return PanoramaRays(R_world_from_pano, width)


def camera_rays(intr: CameraIntrinsics, R_world_from_cam: F64) -> CameraRays:
    return CameraRays(intr, R_world_from_cam)


def render_panorama(
    renderer: Renderer,
    position: F64,
    R_world_from_pano: F64,
    width: int,
    lighting: Lighting,
    supersample_edges: bool = True,
    edge_samples: int = 4,
) -> F32:
    """Linear RGB (W/2, W, 3) equirectangular panorama seen from ``position`` (3,) ENU."""
    return renderer.render_image(
        width,
        width // 2,
        position,
        panorama_rays(R_world_from_pano, width),
        2 * np.pi / width,
        lighting,
        supersample_edges,
        edge_samples,
    )


def render_camera(
    renderer: Renderer,
    intr: CameraIntrinsics,
    R_world_from_cam: F64,
    centre: F64,
    lighting: Lighting,
    supersample_edges: bool = True,
    edge_samples: int = 4,
) -> F32:
    """Linear RGB (H, W, 3) frame of a distorted camera at ``centre`` (3,) ENU."""
    return renderer.render_image(
        intr.width,
        intr.height,
        centre,
        camera_rays(intr, R_world_from_cam),
        1.0 / intr.fx,
        lighting,
        supersample_edges,
        edge_samples,
    )
