"""Contact sheet of a synthetic world: panoramas, camera frames with their marker pairs,
and a top-down map per site with panorama positions and camera frusta."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.camera import CameraIntrinsics

U8 = NDArray[np.uint8]

TILE_H = 360
SHEET_W = 2400
_KIND_COLORS = {
    "road": (70, 70, 72),
    "sidewalk": (175, 172, 165),
    "kerb": (150, 150, 150),
    "building": (150, 112, 92),
    "tree": (60, 125, 55),
    "car": (200, 70, 60),
    "person": (230, 200, 40),
    "pole": (30, 30, 30),
    "sign": (200, 40, 40),
}


def _label(img: U8, text: str) -> None:
    cv2.rectangle(img, (0, 0), (min(img.shape[1], 12 + 9 * len(text)), 22), (0, 0, 0), -1)
    cv2.putText(img, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def _fit(img: U8, h: int = TILE_H) -> U8:
    scale = h / img.shape[0]
    return np.asarray(
        cv2.resize(img, (max(1, int(img.shape[1] * scale)), h), interpolation=cv2.INTER_AREA),
        np.uint8,
    )


def draw_pairs(img: U8, pairs: list[dict[str, Any]]) -> U8:
    """The frame with each marker pair drawn: points, a line and the true distance."""
    out = img.copy()
    scale = max(1, img.shape[1] // 960)
    for i, p in enumerate(pairs):
        hsv = np.array([[[int(i * 37) % 180, 220, 255]]], np.uint8)
        col = tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])
        a = tuple(int(round(v - 0.5)) for v in p["a_px"])
        b = tuple(int(round(v - 0.5)) for v in p["b_px"])
        cv2.line(out, a, b, col, scale, cv2.LINE_AA)
        for q in (a, b):
            cv2.circle(out, q, 4 * scale, col, scale, cv2.LINE_AA)
        mid = ((a[0] + b[0]) // 2, (a[1] + b[1]) // 2)
        cv2.putText(
            out,
            f"{p['distance_m']:.2f}m",
            mid,
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45 * scale,
            col,
            scale,
            cv2.LINE_AA,
        )
    return out


def site_map(
    site: Any, panos: list[dict[str, Any]], cams: list[dict[str, Any]], size: int = 720
) -> U8:
    """Top-down map (size, size, 3) RGB of a site: geometry by kind, panoramas (dots with
    heading ticks), cameras (frusta on the ground), marker points."""
    extent = site.half_extent + 5.0
    img = np.full((size, size, 3), 235, np.uint8)

    def px(xy: NDArray[np.float64]) -> NDArray[np.int32]:
        u = (xy[:, 0] + extent) / (2 * extent) * size
        v = (extent - xy[:, 1]) / (2 * extent) * size
        return np.stack([u, v], axis=1).round().astype(np.int32)

    tris = []
    for m in site.meshes:
        if m.kind not in _KIND_COLORS:
            continue
        v = m.vertices[m.triangles]  # (T, 3, 3)
        for t in v:
            if np.ptp(t[:, 0]) + np.ptp(t[:, 1]) < 1e-6:
                continue  # a vertical face seen edge-on
            if np.abs(t[:, :2]).max() > extent * 3:
                continue
            tris.append((float(t[:, 2].max()), m.kind, t))
    tris.sort(key=lambda x: x[0])
    for _, kind, t in tris:
        cv2.fillPoly(img, [px(t[:, :2])], _KIND_COLORS[kind], cv2.LINE_AA)
    for p in site.marker_points:
        cv2.circle(img, tuple(px(p[None, :2])[0]), 1, (255, 255, 255), -1)
    for c in cams:
        intr = CameraIntrinsics.from_dict(c["intrinsics"])
        R = np.array(c["cam_from_enu"]["R"])
        centre = -R.T @ np.array(c["cam_from_enu"]["t"])
        # Frustum: where the frame's corner and edge rays meet the road plane (or 40 m out).
        border = [
            (0, 0),
            (intr.width / 2, 0),
            (intr.width, 0),
            (intr.width, intr.height),
            (intr.width / 2, intr.height),
            (0, intr.height),
        ]
        rays = intr.ray_from_pixel(np.array(border, float)) @ R
        pts = []
        for d in rays:
            s = -centre[2] / d[2] if d[2] < -1e-3 else 40.0
            pts.append(centre + min(s, 40.0) * d)
        poly = px(np.array(pts)[:, :2])
        overlay = img.copy()
        cv2.fillPoly(overlay, [poly], (255, 140, 0))
        img = np.asarray(cv2.addWeighted(overlay, 0.25, img, 0.75, 0), np.uint8)
        cv2.polylines(img, [poly], True, (220, 100, 0), 1, cv2.LINE_AA)
        cp = tuple(px(centre[None, :2])[0])
        for q in (poly[0], poly[2]):
            cv2.line(img, cp, tuple(q), (220, 100, 0), 1, cv2.LINE_AA)
        cv2.circle(img, cp, 5, (200, 60, 0), -1, cv2.LINE_AA)
        cv2.putText(
            img,
            c["camera_id"].split("-")[-1],
            (cp[0] + 6, cp[1] - 6),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (120, 40, 0),
            1,
            cv2.LINE_AA,
        )
    for p in panos:
        pos = np.array(p["position_enu"])
        q = tuple(px(pos[None, :2])[0])
        h = np.radians(p["heading_deg"])
        tip = tuple(px((pos[:2] + 3.0 * np.array([np.sin(h), np.cos(h)]))[None])[0])
        colour = (230, 0, 200) if p["capture_run"] % 2 == 0 else (0, 200, 230)
        cv2.line(img, q, tip, colour, 2, cv2.LINE_AA)
        cv2.circle(img, q, 6, (255, 255, 255), -1, cv2.LINE_AA)
        cv2.circle(img, q, 5, colour, -1, cv2.LINE_AA)
    # Scale bar: 10 m.
    bar = int(10.0 / (2 * extent) * size)
    cv2.line(img, (12, size - 14), (12 + bar, size - 14), (0, 0, 0), 3)
    cv2.putText(
        img, "10 m", (14, size - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA
    )
    # North arrow.
    cv2.arrowedLine(img, (size - 20, 50), (size - 20, 15), (0, 0, 0), 2, tipLength=0.3)
    cv2.putText(img, "N", (size - 26, 66), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def contact_sheet(items: list[dict[str, Any]], path: Path) -> Path:
    """Tile panoramas, camera frames (marker pairs drawn) and site maps into one PNG."""
    tiles: list[U8] = []
    for it in items:
        if it["kind"] == "pano":
            t = _fit(it["image"])
            _label(t, f"{it['site']} panorama")
        elif it["kind"] == "camera":
            t = _fit(draw_pairs(it["image"], it.get("pairs", [])))
            _label(t, f"{it['site']} camera, {len(it.get('pairs', []))} marker pairs")
        else:
            t = _fit(site_map(it["site_obj"], it["panos"], it["cams"]))
            _label(t, f"{it['site']} map ({it['site_obj'].kind})")
        tiles.append(t)
    rows: list[U8] = []
    row: list[U8] = []
    width = 0
    for t in tiles:
        if row and width + t.shape[1] > SHEET_W:
            rows.append(_pad_row(row))
            row, width = [], 0
        row.append(t)
        width += t.shape[1] + 4
    if row:
        rows.append(_pad_row(row))
    sheet_w = max(r.shape[1] for r in rows)
    sheet = np.concatenate(
        [np.pad(r, ((0, 4), (0, sheet_w - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    )
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path


def _pad_row(row: list[U8]) -> U8:
    parts = []
    for t in row:
        parts.append(t)
        parts.append(np.full((t.shape[0], 4, 3), 255, np.uint8))
    return np.concatenate(parts, axis=1)
