"""A synthetic traffic clip for the traffic tests (``from traffic_fixtures import ...``):
3D box vehicles at constant speeds on straight lanes, projected through a calibration
record (with its distortion) by the ground module onto a textured road, with their true
speeds and positions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from planetcal.tasks.ground.measure import ground_to_pixel, road_view


@dataclass(frozen=True)
class Vehicle:
    """A box ``length_m x width_m x height_m`` whose footprint centre starts at ``start_en``
    (2,) metres at ``t0_s`` and moves along unit ``dir_en`` (2,) at ``speed_mps``."""

    vehicle_id: int
    start_en: tuple[float, float]
    dir_en: tuple[float, float]
    speed_mps: float
    t0_s: float = 0.0
    length_m: float = 4.5
    width_m: float = 1.8
    height_m: float = 1.5
    colour: tuple[int, int, int] = (40, 40, 200)

    def centre_at(self, t_s: float) -> np.ndarray:
        return np.asarray(self.start_en) + np.asarray(self.dir_en) * self.speed_mps * (
            t_s - self.t0_s
        )

    def corners(self, t_s: float) -> np.ndarray:
        """(8, 3) ENU corners of the box at ``t_s`` on the plane z = 0."""
        c = self.centre_at(t_s)
        f = np.asarray(self.dir_en)
        s = np.array([-f[1], f[0]])
        out = []
        for a in (-0.5, 0.5):
            for b in (-0.5, 0.5):
                for z in (0.0, self.height_m):
                    p = c + a * self.length_m * f + b * self.width_m * s
                    out.append([p[0], p[1], z])
        return np.asarray(out)


def road_background(rec: Any, seed: int = 0) -> np.ndarray:
    """A static frame (H, W, 3): textured asphalt below the horizon, sky above."""
    h, w = int(rec.height), int(rec.width)
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pts = road_view(rec).ground_points(np.column_stack([u.ravel(), v.ravel()]))
    road = np.isfinite(pts).all(axis=1).reshape(h, w)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (200, 170, 140)
    tex = 110 + rng.integers(-12, 12, (h, w))
    for k in range(3):
        img[..., k] = np.where(road, tex, img[..., k])
    # Lane markings every 3.5 m across the road axis give the background structure.
    e = pts[:, 0].reshape(h, w)
    with np.errstate(invalid="ignore"):
        mark = road & (np.abs(np.mod(e, 3.5) - 1.75) > 1.68)
    img[mark] = (230, 230, 230)
    return cv2.GaussianBlur(img, (3, 3), 0)


def render_frame(
    rec: Any, background: np.ndarray, vehicles: list[Vehicle], t_s: float
) -> np.ndarray:
    """The frame at ``t_s``: each vehicle's projected box (hull of its corners), far ones
    first, shaded faces so a vehicle is not one flat colour."""
    img = background.copy()
    view = road_view(rec)
    cam = view.centre_in_enu
    order = sorted(vehicles, key=lambda vh: -np.linalg.norm(np.r_[vh.centre_at(t_s), 0] - cam))
    for vh in order:
        uv = ground_to_pixel(rec, vh.corners(t_s))
        if not np.isfinite(uv).all():
            continue
        if (uv[:, 0] < -200).all() or (uv[:, 0] > rec.width + 200).all():
            continue
        if (uv[:, 1] < -200).all() or (uv[:, 1] > rec.height + 200).all():
            continue
        hull = cv2.convexHull((uv - 0.5).astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(img, hull, vh.colour, cv2.LINE_AA)
        top = uv[[1, 3, 5, 7]]  # the roof
        roof = cv2.convexHull((top - 0.5).astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(img, roof, tuple(min(255, c + 50) for c in vh.colour), cv2.LINE_AA)
    return img


def two_lane_scene(rec: Any) -> list[Vehicle]:
    """Vehicles both ways on two lanes along the camera's heading, 8-18 m/s."""
    view = road_view(rec)
    foot = view.centre_in_enu[:2]
    hd = np.radians(float(rec.heading_deg))
    f = np.array([np.sin(hd), np.cos(hd)])
    s = np.array([-f[1], f[0]])
    toward = tuple(-f)
    away = tuple(f)
    out = []
    specs = [  # (lane offset m, dir, start distance m, speed, t0, colour)
        (-1.75, toward, 70.0, 14.0, 0.0, (40, 40, 200)),
        (1.75, away, 5.0, 11.0, 1.0, (200, 60, 30)),
        (-1.75, toward, 75.0, 17.5, 2.2, (30, 160, 30)),
        (1.75, away, 2.0, 8.0, 2.6, (20, 200, 220)),
    ]
    for i, (off, d, dist, v, t0, col) in enumerate(specs):
        start = foot + f * dist + s * off
        out.append(Vehicle(i + 1, (float(start[0]), float(start[1])), d, v, t0, colour=col))
    return out


def write_clip(rec: Any, out: Path, vehicles: list[Vehicle], seconds: float = 5.0,
               fps: float = 25.0, as_video: bool = False) -> Path:  # fmt: skip
    """Frames ``out/frames/000000.png ...`` and ``out/clip.json`` (fps), or with
    ``as_video`` an ``out/video.avi`` (MJPG); returns the folder or the video."""
    bg = road_background(rec)
    out.mkdir(parents=True, exist_ok=True)
    n = int(round(seconds * fps))
    if as_video:
        path = out / "video.avi"
        wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps,
                             (int(rec.width), int(rec.height)))  # fmt: skip
        for k in range(n):
            wr.write(render_frame(rec, bg, vehicles, k / fps))
        wr.release()
        return path
    (out / "frames").mkdir(exist_ok=True)
    for k in range(n):
        cv2.imwrite(str(out / "frames" / f"{k:06d}.png"), render_frame(rec, bg, vehicles, k / fps))
    (out / "clip.json").write_text(f'{{"fps": {fps}}}')
    return out
