"""The traffic stage: a camera's video (file, HLS URL or folder of frames) through the
detector, the tracker and the ground module into tracks, trap crossings and heatmaps.

Writes into ``out_dir``: ``tracks.parquet`` (camera_id, track_id, frame, t_s, u, v of the
contact pixel, e_m, n_m, u_m site ENU, lat, lon, speed_mps, heading_deg),
``crossings.parquet`` (one row per :class:`~planetcal.tasks.traffic.traps.Crossing`),
``traps.json``, ``heatmap_frame.png``, ``heatmap_birdseye.png``, ``heatmap.geojson``,
``trap_<id>.png`` (speed histogram and speeds over time), ``config.json`` and
``summary.json``. Memory stays flat over a long stream except for the per-frame contact
points (a few numbers per vehicle and frame).
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from planetcal.tasks.config import config_dict
from planetcal.tasks.ground.measure import road_view
from planetcal.tasks.log import get_logger
from planetcal.tasks.traffic.config import TrafficConfig
from planetcal.tasks.traffic.detect import BackgroundSubtractionDetector, Detector, make_detector
from planetcal.tasks.traffic.heatmap import (
    accumulate,
    draw_birdseye_heatmap,
    draw_on_frame,
    heatmap_geojson,
    write_trap_plots,
)
from planetcal.tasks.traffic.lift import GroundTrack, contact_pixels, ground_track
from planetcal.tasks.traffic.track import Tracker
from planetcal.tasks.traffic.traps import Crossing, Trap, auto_trap, parse_trap, track_crossings

log = get_logger(__name__)
ImageBGR = NDArray[np.uint8]
_FRAME_EXT = (".jpg", ".jpeg", ".png")


class TrafficSourceError(ValueError):
    """A video, stream or frames folder that cannot be read; the message says which."""


def _frames_dir(path: Path) -> list[Path]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in _FRAME_EXT)
    if not files and (path / "frames").is_dir():
        files = sorted(p for p in (path / "frames").iterdir() if p.suffix.lower() in _FRAME_EXT)
    return files


def open_source(source: str, fps: float | None) -> tuple[Iterator[ImageBGR], float]:
    """(frames (H, W, 3) BGR in order, frames per second) of a video file, an HLS or other
    URL OpenCV's FFmpeg backend reads, or a folder of ``*.jpg``/``*.png`` (or its
    ``frames/`` subfolder; ``fps`` is then required unless a ``clip.json`` in the folder or
    above it gives ``fps``). Raises :class:`TrafficSourceError`."""
    p = Path(source)
    if p.is_dir():
        files = _frames_dir(p)
        if not files:
            raise TrafficSourceError(f"--video {source}: the folder holds no .jpg/.png frames")
        for clip in (p / "clip.json", p.parent / "clip.json"):  # beside or above frames/
            if fps is None and clip.is_file():
                fps = float(json.loads(clip.read_text()).get("fps") or 0) or None
        if fps is None:
            raise TrafficSourceError(f"--video {source}: a frames folder needs --fps")

        def read_files() -> Iterator[ImageBGR]:
            for f in files:
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise TrafficSourceError(f"--video {source}: frame {f.name} cannot be read")
                yield np.asarray(img, dtype=np.uint8)

        return read_files(), float(fps)
    is_url = "://" in source
    if not is_url and not p.is_file():
        raise TrafficSourceError(
            f"--video {source} does not exist (a video file, URL or frames folder)"
        )
    cap = cv2.VideoCapture(source, cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise TrafficSourceError(f"--video {source}: cannot be opened as a video or stream")
    rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    if fps is None and not (0 < rate < 1000):
        cap.release()
        raise TrafficSourceError(f"--video {source}: the stream gives no frame rate; pass --fps")

    def read_video() -> Iterator[ImageBGR]:
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    return
                yield np.asarray(img, dtype=np.uint8)
        finally:
            cap.release()

    return read_video(), float(fps if fps is not None else rate)


@dataclass
class TrafficResult:
    """What :func:`measure_traffic` measured and where it wrote it."""

    camera_id: str
    out_dir: Path
    fps: float
    frames: int
    duration_s: float
    processing_s: float
    traps: list[Trap]
    tracks: list[GroundTrack]
    crossings: list[Crossing]
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        """Video seconds processed per second of processing."""
        return self.duration_s / self.processing_s if self.processing_s > 0 else math.inf


def detect_and_track(
    frames: Iterator[ImageBGR], fps: float, cfg: TrafficConfig, detector: Detector | None = None
) -> tuple[dict[int, tuple[list[int], list[NDArray[np.float64]]]], int, ImageBGR | None]:
    """Per track id its frames and contact pixels (2,), the number of frames read and a
    background image of the road (the detector's model, else the first frame)."""
    det = detector if detector is not None else make_detector(cfg.detector)
    tracker = Tracker(cfg.tracker, fps)
    per_track: dict[int, tuple[list[int], list[NDArray[np.float64]]]] = defaultdict(
        lambda: ([], [])
    )
    n = 0
    first: ImageBGR | None = None
    limit = cfg.max_frames
    if cfg.duration_s is not None:
        by_time = int(math.ceil(cfg.duration_s * fps - 1e-9))
        limit = by_time if limit is None else min(limit, by_time)
    for img in frames:
        if limit is not None and n >= limit:
            break
        if first is None:
            first = img
        ids, boxes = tracker.update(det(img))
        for tid, uv in zip(ids.tolist(), contact_pixels(boxes.xyxy), strict=True):
            per_track[tid][0].append(n)
            per_track[tid][1].append(uv)
        n += 1
    bg = det.background() if isinstance(det, BackgroundSubtractionDetector) else None
    return dict(per_track), n, bg if bg is not None else first


def ground_tracks(
    rec: Any, per_track: dict[int, tuple[list[int], list[NDArray[np.float64]]]], fps: float,
    cfg: TrafficConfig,
) -> list[GroundTrack]:  # fmt: skip
    """Smoothed ground tracks of the moving vehicles: at least ``min_frames`` detections,
    ``min_travel_m`` travelled and no speed above ``max_speed_mps``."""
    out: list[GroundTrack] = []
    for tid, (frames, uvs) in sorted(per_track.items()):
        if len(frames) < cfg.tracker.min_frames:
            continue
        g = ground_track(rec, tid, np.asarray(frames), np.asarray(uvs), fps,
                         cfg.smooth_window_s, cfg.smooth_order)  # fmt: skip
        if g is None or g.travel_m < cfg.min_travel_m:
            continue
        if float(np.max(g.speed_mps)) > cfg.max_speed_mps:
            continue
        out.append(g)
    return out


def _tracks_table(rec: Any, tracks: list[GroundTrack]) -> pa.Table:
    view = road_view(rec)
    cols: dict[str, list[Any]] = defaultdict(list)
    for g in tracks:
        lla = view.frame.wgs84_from_enu(g.enu)
        heading = np.degrees(np.arctan2(g.vel_en[:, 0], g.vel_en[:, 1])) % 360.0
        n = len(g.t_s)
        cols["camera_id"] += [str(rec.camera_id)] * n
        cols["track_id"] += [g.track_id] * n
        cols["frame"] += g.frames.tolist()
        cols["t_s"] += g.t_s.tolist()
        cols["u"] += g.uv[:, 0].tolist()
        cols["v"] += g.uv[:, 1].tolist()
        cols["observed"] += g.observed.tolist()
        cols["e_m"] += g.enu[:, 0].tolist()
        cols["n_m"] += g.enu[:, 1].tolist()
        cols["u_m"] += g.enu[:, 2].tolist()
        cols["lat"] += lla[:, 0].tolist()
        cols["lon"] += lla[:, 1].tolist()
        cols["speed_mps"] += g.speed_mps.tolist()
        cols["heading_deg"] += heading.tolist()
    names = ["camera_id", "track_id", "frame", "t_s", "u", "v", "observed", "e_m", "n_m",
             "u_m", "lat", "lon", "speed_mps", "heading_deg"]  # fmt: skip
    return pa.table({k: cols.get(k, []) for k in names})


def crossing_rows(camera_id: str, crossings: Sequence[Crossing]) -> list[dict[str, Any]]:
    """JSON- and Parquet-ready rows of ``crossings``."""
    return [{"camera_id": camera_id, **asdict(c)} for c in crossings]


_CROSSING_SCHEMA = pa.schema([
    ("camera_id", pa.string()), ("trap_id", pa.string()), ("track_id", pa.int64()),
    ("t_s", pa.float64()), ("speed_mps", pa.float64()), ("speed_sigma_mps", pa.float64()),
    ("direction", pa.int8()), ("heading_deg", pa.float64()), ("offset_m", pa.float64()),
    ("lane", pa.int32()),
])  # fmt: skip


def measure_traffic(
    source: str,
    rec: Any,
    out_dir: Path,
    cfg: TrafficConfig = TrafficConfig(),
    trap_specs: Sequence[str] = ("auto",),
    detector: Detector | None = None,
) -> TrafficResult:
    """Measure the traffic of ``source`` seen by the calibrated camera ``rec`` and write
    the files of the module docstring into ``out_dir``. Raises :class:`TrafficSourceError`
    for an unreadable source and ValueError for a trap that cannot be placed."""
    view = road_view(rec)  # fails early, naming the camera, for a record without geometry
    traps: list[Trap | None] = [parse_trap(s, rec, i + 1) for i, s in enumerate(trap_specs)]
    log.info("traffic of camera %s from %s: %s", rec.camera_id, source, config_dict(cfg))
    t0 = time.perf_counter()
    frames, fps = open_source(source, cfg.fps)
    per_track, n, background = detect_and_track(frames, fps, cfg, detector)
    if n == 0:
        raise TrafficSourceError(f"--video {source}: no frames could be read")
    tracks = ground_tracks(rec, per_track, fps, cfg)
    edge = int(round(cfg.smooth_window_s * fps / 2))
    placed: list[Trap] = []
    for t in traps:
        if t is None:
            a = auto_trap(rec, tracks, cfg.auto_trap_rows, edge_frames=edge)
            if a is None:
                log.warning("camera %s: no moving tracks to place an auto trap", rec.camera_id)
                continue
            t = a
        placed.append(t)
    crossings = [c for t in placed for g in tracks
                 for c in track_crossings(rec, t, g, cfg.min_crossing_speed_mps,
                                          cfg.uncertainty_samples, edge)]  # fmt: skip
    crossings.sort(key=lambda c: (c.trap_id, c.t_s))
    hm = accumulate(tracks, cfg.grid_m)
    processing_s = time.perf_counter() - t0

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    files["tracks"] = out_dir / "tracks.parquet"
    pq.write_table(_tracks_table(rec, tracks), files["tracks"])
    files["crossings"] = out_dir / "crossings.parquet"
    pq.write_table(pa.Table.from_pylist(crossing_rows(str(rec.camera_id), crossings),
                                        schema=_CROSSING_SCHEMA), files["crossings"])  # fmt: skip
    files["traps"] = out_dir / "traps.json"
    files["traps"].write_text(json.dumps([t.to_dict(rec) for t in placed], indent=2))
    files["heatmap_geojson"] = out_dir / "heatmap.geojson"
    files["heatmap_geojson"].write_text(json.dumps(heatmap_geojson(hm, rec)))
    if background is not None:
        files["heatmap_frame"] = out_dir / "heatmap_frame.png"
        cv2.imwrite(str(files["heatmap_frame"]), draw_on_frame(hm, rec, background))
        files["heatmap_birdseye"] = out_dir / "heatmap_birdseye.png"
        cv2.imwrite(str(files["heatmap_birdseye"]), draw_birdseye_heatmap(hm, rec, background))
    for t in placed:
        mine = [c for c in crossings if c.trap_id == t.trap_id]
        files[f"trap_{t.trap_id}"] = write_trap_plots(
            t.trap_id,
            np.array([c.t_s for c in mine]),
            np.array([c.speed_mps for c in mine]),
            out_dir / f"trap_{t.trap_id}.png",
        )
    (out_dir / "config.json").write_text(json.dumps(config_dict(cfg), indent=2))
    result = TrafficResult(str(rec.camera_id), out_dir, fps, n, n / fps, processing_s,
                           placed, tracks, crossings, files)  # fmt: skip
    summary = {
        "camera_id": result.camera_id, "source": source, "fps": fps, "frames": n,
        "duration_s": result.duration_s, "processing_s": processing_s,
        "real_time_factor": result.real_time_factor, "tracks": len(tracks),
        "crossings": len(crossings), "site_origin": [view.frame.lat_deg, view.frame.lon_deg],
    }  # fmt: skip
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    log.info("camera %s: %d frames, %d tracks, %d crossings, %.1fx real time",
             rec.camera_id, n, len(tracks), len(crossings), result.real_time_factor)  # fmt: skip
    return result
