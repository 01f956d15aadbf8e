"""Activity heatmaps on a ground grid: every frame's ground position of every moving
track counted per cell (site ENU east/north), normalised by the busiest cell (0 none,
1 busiest), with the mean speed per cell; drawn over the frame and over a bird's-eye view
of the road (both through the ground module) and written as a GeoJSON grid for a GIS.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.export.overlay import (
    InspectConfig,
    birdseye_pixel,
    birdseye_window,
    draw_birdseye,
)
from planetcal.tasks.ground.measure import road_view
from planetcal.tasks.traffic.lift import GroundTrack

FloatArray = NDArray[np.float64]
ImageBGR = NDArray[np.uint8]


@dataclass(frozen=True)
class Heatmap:
    """Cell (i, j) covers east ``[e0 + j c, e0 + (j+1) c)`` and north ``[n0 + i c, ...)``
    with ``c = cell_m``; ``counts`` (NY, NX) track-frames, ``speed_sum`` (NY, NX) m/s."""

    origin_en: FloatArray
    cell_m: float
    counts: NDArray[np.int64]
    speed_sum: FloatArray

    @property
    def activity(self) -> FloatArray:
        """(NY, NX) counts over the busiest cell's: 0 none, 1 busiest."""
        top = int(self.counts.max()) if self.counts.size else 0
        return self.counts / top if top else np.zeros(self.counts.shape)

    @property
    def mean_speed_mps(self) -> FloatArray:
        """(NY, NX) mean speed of the samples in each cell, NaN where none."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.counts > 0, self.speed_sum / self.counts, np.nan)

    def cell_of(
        self, en: FloatArray
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        """Rows, columns and in-grid mask of east/north points ``en`` (N, 2)."""
        fin: NDArray[np.bool_] = np.asarray(np.isfinite(en).all(axis=1), dtype=bool)
        en = np.where(fin[:, None], en, self.origin_en - self.cell_m)
        j = np.floor((en[:, 0] - self.origin_en[0]) / self.cell_m).astype(np.int64)
        i = np.floor((en[:, 1] - self.origin_en[1]) / self.cell_m).astype(np.int64)
        ny, nx = self.counts.shape
        ok = fin & (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        return i, j, ok


def accumulate(tracks: list[GroundTrack], cell_m: float = 0.5) -> Heatmap:
    """The heatmap of ``tracks`` on a grid of ``cell_m`` metres over their extent."""
    if cell_m <= 0:
        raise ValueError(f"heatmap cell must be > 0 m, got {cell_m}")
    if not tracks:
        return Heatmap(np.zeros(2), cell_m, np.zeros((0, 0), np.int64), np.zeros((0, 0)))
    en = np.vstack([t.enu[:, :2] for t in tracks])
    sp = np.concatenate([t.speed_mps for t in tracks])
    lo = np.floor(en.min(axis=0) / cell_m) * cell_m
    nx, ny = (np.floor((en.max(axis=0) - lo) / cell_m).astype(int) + 1).tolist()
    hm = Heatmap(lo, cell_m, np.zeros((ny, nx), np.int64), np.zeros((ny, nx)))
    i, j, ok = hm.cell_of(en)
    np.add.at(hm.counts, (i[ok], j[ok]), 1)
    np.add.at(hm.speed_sum, (i[ok], j[ok]), sp[ok])
    return hm


def _colour(activity: FloatArray) -> NDArray[np.uint8]:
    """(N, 3) BGR of activities (N,) in [0, 1] (OpenCV's inferno map)."""
    a = np.clip(np.round(activity * 255), 0, 255).astype(np.uint8).reshape(-1, 1)
    return np.asarray(cv2.applyColorMap(a, cv2.COLORMAP_INFERNO), dtype=np.uint8).reshape(-1, 3)


def _blend(img: ImageBGR, mask: NDArray[np.bool_], colours: NDArray[np.uint8]) -> None:
    img[mask] = (0.35 * img[mask] + 0.65 * colours).astype(np.uint8)


def draw_on_frame(hm: Heatmap, rec: Any, frame: ImageBGR) -> ImageBGR:
    """``frame`` (H, W, 3) with each pixel whose road point falls in an active cell tinted
    by that cell's activity."""
    out = frame.copy()
    if hm.counts.size == 0:
        return out
    h, w = frame.shape[:2]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pts = road_view(rec).ground_points(np.column_stack([u.ravel(), v.ravel()]))
    i, j, ok = hm.cell_of(pts[:, :2])
    act = np.zeros(len(pts))
    act[ok] = hm.activity[i[ok], j[ok]]
    on = (act > 0).reshape(h, w)
    _blend(out, on, _colour(act[act > 0]))
    return out


def draw_birdseye_heatmap(
    hm: Heatmap, rec: Any, frame: ImageBGR, cfg: InspectConfig = InspectConfig()
) -> ImageBGR:
    """The bird's-eye view of :func:`planetcal.tasks.export.overlay.draw_birdseye` with
    the active cells tinted by their activity."""
    out = draw_birdseye(frame, rec, cfg)
    if hm.counts.size == 0:
        return out
    view = road_view(rec)
    centre, half = birdseye_window(view, cfg.range_m)
    size = out.shape[0]
    act = hm.activity
    for i, j in zip(*np.nonzero(act > 0), strict=True):
        e0 = hm.origin_en[0] + j * hm.cell_m
        n0 = hm.origin_en[1] + i * hm.cell_m
        x0, y0 = birdseye_pixel(np.array([e0, n0 + hm.cell_m]), centre, half, size)
        x1, y1 = birdseye_pixel(np.array([e0 + hm.cell_m, n0]), centre, half, size)
        c = tuple(int(x) for x in _colour(np.array([act[i, j]]))[0])
        cv2.rectangle(out, (int(round(x0)), int(round(y0))), (int(round(x1)), int(round(y1))),
                      c, -1)  # fmt: skip
    return out


def heatmap_geojson(hm: Heatmap, rec: Any) -> dict[str, Any]:
    """A FeatureCollection: one WGS84 polygon per active cell with ``activity``,
    ``count`` and ``mean_speed_mps``."""
    view = road_view(rec)
    feats: list[dict[str, Any]] = []
    act, ms = hm.activity, hm.mean_speed_mps
    for i, j in zip(*np.nonzero(hm.counts > 0), strict=True):
        e0 = hm.origin_en[0] + j * hm.cell_m
        n0 = hm.origin_en[1] + i * hm.cell_m
        c = hm.cell_m
        ring = np.array([[e0, n0], [e0 + c, n0], [e0 + c, n0 + c], [e0, n0 + c], [e0, n0]])
        p = np.c_[ring, -(ring @ view.normal[:2] + view.d) / view.normal[2]]
        lla = view.frame.wgs84_from_enu(p)
        feats.append({
            "type": "Feature",
            "geometry": {"type": "Polygon",
                         "coordinates": [[[round(float(lo), 8), round(float(la), 8)]
                                          for la, lo, _ in lla]]},
            "properties": {"row": int(i), "col": int(j), "count": int(hm.counts[i, j]),
                           "activity": round(float(act[i, j]), 4),
                           "mean_speed_mps": round(float(ms[i, j]), 3)},
        })  # fmt: skip
    return {"type": "FeatureCollection", "features": feats,
            "properties": {"camera_id": str(rec.camera_id), "cell_m": hm.cell_m}}  # fmt: skip


def write_trap_plots(trap_id: str, t_s: FloatArray, speed_mps: FloatArray, path: Path) -> Path:
    """One PNG: the trap's speed histogram (km/h) and its speeds over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kmh = np.asarray(speed_mps) * 3.6
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax0.hist(kmh, bins=max(5, min(30, len(kmh))), color="#c0392b")
    ax0.set_xlabel("speed (km/h)")
    ax0.set_ylabel("vehicles")
    ax0.set_title(f"trap {trap_id}: {len(kmh)} crossings")
    ax1.plot(t_s, kmh, "o", color="#2c3e50", ms=4)
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("speed (km/h)")
    ax1.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
