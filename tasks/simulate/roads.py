"""Road layouts of a synthetic site, in the site frame (roads along its x and y axes, the
junction at the origin, road surface at z = 0): the road strips of each site kind, the
sidewalk blocks between them, the painted markings whose corners serve as measurable
points, and the asphalt texture they are painted on.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.simulate import textures as tx

F64 = NDArray[np.float64]


@dataclass
class Road:
    """A road strip in the site frame: along ``axis`` ('x' or 'y'), |other| < width / 2,
    from ``a0`` to ``a1`` along the axis."""

    axis: str
    width: float
    a0: float
    a1: float


def roads_for(kind: str, wa: float, wb: float, E: float) -> list[Road]:
    """The road strips of a site of ``kind``: the main road (width ``wa``, along x) and the
    cross road's arms (width ``wb``, along y), out to the half extent ``E``."""
    if kind == "straight":
        return [Road("x", wa, -E, E)]
    if kind == "t_junction":
        return [Road("x", wa, -E, E), Road("y", wb, wa / 2, E)]
    return [Road("x", wa, -E, E), Road("y", wb, -E, -wa / 2), Road("y", wb, wa / 2, E)]


def blocks_for(
    kind: str, wa: float, wb: float, E: float
) -> list[tuple[float, float, float, float, str]]:
    """Sidewalk blocks (x0, x1, y0, y1, road-facing sides among 'SNEW')."""
    ha, hb = wa / 2, wb / 2
    if kind == "straight":
        return [(-E, E, ha, E, "S"), (-E, E, -E, -ha, "N")]
    if kind == "t_junction":
        return [(-E, E, -E, -ha, "N"), (hb, E, ha, E, "SW"), (-E, -hb, ha, E, "SE")]
    return [
        (hb, E, ha, E, "SW"),
        (-E, -hb, ha, E, "SE"),
        (hb, E, -E, -ha, "NW"),
        (-E, -hb, -E, -ha, "NE"),
    ]


def _rect(cx: float, cy: float, along: float, across: float, axis: str) -> F64:
    """Rectangle corners (4, 2) centred at (cx, cy), ``along`` the road axis."""
    if axis == "x":
        hx, hy = along / 2, across / 2
    else:
        hx, hy = across / 2, along / 2
    return np.array(
        [[cx - hx, cy - hy], [cx + hx, cy - hy], [cx + hx, cy + hy], [cx - hx, cy + hy]]
    )


def markings(
    roads: list[Road], kind: str, wa: float, wb: float, rng: np.random.Generator
) -> tuple[list[F64], list[F64], list[tuple[Road, float, int]], tuple[float, float] | None]:
    """Marking polygons (site frame, (K, 2)), their measurable corner points, lanes, and a
    straight street's mid-block crossing (centre along x, half-length) or None.

    Straight streets get a mid-block zebra crossing with stop lines: without it a narrow
    two-lane street has one measurable line (the dashed centre line), and every marker
    pair would lie along it; the crossing's stripe corners and stop-line ends give pairs
    across the road."""
    polys: list[F64] = []
    corners: list[F64] = []
    lanes: list[tuple[Road, float, int]] = []
    junction = kind != "straight"
    crossing: tuple[float, float] | None = None
    for road in roads:
        w = road.width
        other = wb if road.axis == "x" else wa
        n_lanes = max(2, int(round(w / 3.4)) // 2 * 2)
        lane_w = (w - 1.0) / n_lanes
        # Keep markings out of the junction box (|a| < other/2 + crossing + stop line).
        zebra_len = rng.uniform(3.0, 4.5)
        gap_to_zebra = 0.5
        stop_gap = 1.0
        clear = (other / 2 + gap_to_zebra + zebra_len + stop_gap + 0.5) if junction else 0.0
        if not junction:
            # Near the middle of the site, where the cameras look (cameras.camera_candidate).
            mid = float(rng.uniform(-8.0, 8.0))
            crossing = (mid, zebra_len / 2 + stop_gap + 1.0)

        def seg_ranges(
            a0: float,
            a1: float,
            _clear: float = clear,
            _crossing: tuple[float, float] | None = crossing,
        ) -> list[tuple[float, float]]:
            if _crossing is not None:
                # Lines stop short of the crossing and its stop lines.
                return [(a0, _crossing[0] - _crossing[1]), (_crossing[0] + _crossing[1], a1)]
            if not junction:
                return [(a0, a1)]
            out = []
            if a0 < -_clear:
                out.append((a0, min(a1, -_clear)))
            if a1 > _clear:
                out.append((max(a0, _clear), a1))
            return out

        def put(
            cx_along: float,
            off: float,
            along: float,
            across: float,
            measurable: bool,
            _road: Road = road,
        ) -> None:
            if _road.axis == "x":
                r = _rect(cx_along, off, along, across, "x")
            else:
                r = _rect(off, cx_along, along, across, "y")
            polys.append(r)
            if measurable:
                corners.extend(list(r))

        for i in range(n_lanes):
            off = -w / 2 + 0.5 + (i + 0.5) * lane_w
            lanes.append(
                (road, off, 1 if off < 0 else -1)
                if road.axis == "x"
                else (road, off, -1 if off < 0 else 1)
            )
        for a0, a1 in seg_ranges(road.a0, road.a1):
            # Edge lines (solid, 0.15 m) 0.3 m from the kerb.
            for s in (-1, 1):
                put((a0 + a1) / 2, s * (w / 2 - 0.4), a1 - a0, 0.15, False)
            # Centre line: double solid on wide roads, dashed otherwise.
            if w >= 14:
                for s in (-1, 1):
                    put((a0 + a1) / 2, s * 0.15, a1 - a0, 0.12, False)
            else:
                dash, gap = 3.0, rng.uniform(4.0, 6.0)
                a = a0 + rng.uniform(0, gap)
                while a + dash < a1:
                    put(a + dash / 2, 0.0, dash, 0.12, True)
                    a += dash + gap
            # Lane dividers between lanes of one direction: dashed.
            for i in range(1, n_lanes):
                off = -w / 2 + 0.5 + i * lane_w
                if abs(off) < 0.3:
                    continue
                dash, gap = rng.choice([3.0, 4.5]), rng.uniform(5.0, 9.0)
                a = a0 + rng.uniform(0, gap)
                while a + dash < a1:
                    put(a + dash / 2, off, dash, 0.12, True)
                    a += dash + gap
        if junction:
            # Zebra crossing and stop line on each arm of this road next to the junction.
            for s in (-1, 1):
                arm_start = s * (other / 2 + gap_to_zebra)
                if not (min(road.a0, road.a1) - 1 <= arm_start <= max(road.a0, road.a1) + 1):
                    continue
                za = arm_start + s * zebra_len / 2
                stripe, sgap = 0.5, rng.uniform(0.45, 0.7)
                x = -w / 2 + 0.6
                while x + stripe < w / 2 - 0.6:
                    put(za, x + stripe / 2, zebra_len, stripe, True)
                    x += stripe + sgap
                stop_a = arm_start + s * (zebra_len + stop_gap)
                # Stop line across the incoming half (the lanes arriving at the junction).
                sw = rng.uniform(0.3, 0.5)
                half = -1 if (road.axis == "x") == (s < 0) else 1
                put(stop_a, half * w / 4 - half * 0.1, sw, w / 2 - 0.5, True)
                # Arrows (triangular heads) in the incoming lanes.
                for i in range(n_lanes):
                    off = -w / 2 + 0.5 + (i + 0.5) * lane_w
                    if np.sign(off) != half:
                        continue
                    aa = stop_a + s * rng.uniform(4.0, 7.0)
                    tip = aa - s * 1.2
                    head = aa - s * 0.2
                    pts = [
                        (tip, off),
                        (head, off - 0.45),
                        (head, off - 0.12),
                        (aa + s * 2.5, off - 0.12),
                        (aa + s * 2.5, off + 0.12),
                        (head, off + 0.12),
                        (head, off + 0.45),
                    ]
                    arr = (
                        np.array(pts) if road.axis == "x" else np.array([(p[1], p[0]) for p in pts])
                    )
                    polys.append(arr)
                    corners.append(arr[0])
        if crossing is not None:
            # Mid-block zebra (stripes along the road) with a stop line before it in each
            # direction, across the incoming half.
            za = crossing[0]
            stripe, sgap = 0.5, rng.uniform(0.45, 0.7)
            x = -w / 2 + 0.6
            while x + stripe < w / 2 - 0.6:
                put(za, x + stripe / 2, zebra_len, stripe, True)
                x += stripe + sgap
            for s in (-1, 1):
                sw = rng.uniform(0.3, 0.5)
                stop_a = za + s * (zebra_len / 2 + stop_gap)
                half = -1 if s < 0 else 1  # traffic arriving from -x drives in the y < 0 half
                put(stop_a, half * w / 4 - half * 0.1, sw, w / 2 - 0.5, True)
    return polys, corners, lanes, crossing


def road_texture(
    road: Road, polys: list[F64], texel: float, rng: np.random.Generator, tone: float
) -> tuple[NDArray[np.uint8], tuple[float, float, float, float]]:
    """Asphalt texture with painted markings for a road strip; returns (image, extent
    (x0, x1, y0, y1) of the strip in the site frame). Image row 0 is at y1 (north)."""
    if road.axis == "x":
        x0, x1, y0, y1 = road.a0, road.a1, -road.width / 2, road.width / 2
    else:
        x0, x1, y0, y1 = -road.width / 2, road.width / 2, road.a0, road.a1
    w = int(np.ceil((x1 - x0) / texel))
    h = int(np.ceil((y1 - y0) / texel))
    img = tx.asphalt((h, w), rng, tone)
    paint = np.array(tx.color_near(rng, (225, 225, 215), 10), np.float64)
    wear = tx.fbm((h, w), rng, cells=w / 150 + 2, octaves=5)
    layer = np.zeros((h, w), np.uint8)
    shift = 4
    for p in polys:
        px = np.stack([(p[:, 0] - x0) / texel, (y1 - p[:, 1]) / texel], axis=1)
        if (
            px[:, 0].max() < -2
            or px[:, 0].min() > w + 2
            or px[:, 1].max() < -2
            or px[:, 1].min() > h + 2
        ):
            continue
        # Texel (i, j) covers [i, i+1) in these units; cv2 addresses texel centres by
        # integers, hence the -0.5.
        pts = np.round((px - 0.5) * (1 << shift)).astype(np.int32)
        cv2.fillPoly(layer, [pts], 255, cv2.LINE_AA, shift)
    alpha = (layer.astype(np.float32) / 255.0) * np.clip(0.92 + 0.25 * wear, 0.5, 1.0)
    out = (
        img.astype(np.float32) * (1 - alpha[:, :, None])
        + paint[None, None].astype(np.float32) * alpha[:, :, None]
    )
    return np.clip(out, 0, 255).astype(np.uint8), (x0, x1, y0, y1)
