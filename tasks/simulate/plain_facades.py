"""A facade family unlike :mod:`.facades`: plain, regular walls with little texture.

Where :mod:`.facades` draws every window with its own blinds, reflections and frame on a
weathered wall, these walls are what modern and post-war streets show: glazed tiles in a
grid, horizontal bands of cladding with ribbon windows, a uniform brick bond, or large
flat colour areas with a few flat windows. They are regular, so a feature matcher finds
many alike corners and few unique ones. Procedural and seeded like the rest of the
world; images are sRGB ``uint8`` (H, W, 3), row 0 at the top of the wall.
"""

from __future__ import annotations

import cv2
import numpy as np

from planetcal.tasks.simulate.textures import U8, color_near, grain, to_u8

PLAIN_STYLES = ("tile", "stripes", "bond", "flat")

# Flat paint and cladding colours (sRGB): greys, off-whites, a few strong accents.
_FLAT = (
    (232, 232, 228),
    (200, 200, 196),
    (150, 152, 156),
    (96, 100, 108),
    (210, 190, 150),
    (180, 70, 60),
    (60, 90, 130),
    (70, 120, 90),
    (230, 200, 90),
)


def plain_facade(
    width_m: float,
    height_m: float,
    rng: np.random.Generator,
    texel_m: float = 0.025,
    style: str | None = None,
) -> U8:
    """A plain facade (H, W, 3) for a wall ``width_m`` x ``height_m`` metres, row 0 at the
    top; ``style`` one of :data:`PLAIN_STYLES` (None: drawn from ``rng``)."""
    if style is None:
        style = str(rng.choice(PLAIN_STYLES))
    if style not in PLAIN_STYLES:
        raise ValueError(f"plain facade style must be one of {PLAIN_STYLES}, got {style!r}")
    w = max(8, int(round(width_m / texel_m)))
    h = max(8, int(round(height_m / texel_m)))
    px = 1.0 / texel_m  # texels per metre

    def m(v: float) -> int:
        return int(round(v * px))

    base = np.array(color_near(rng, _FLAT[int(rng.integers(len(_FLAT)))], 6), np.float32)
    wall = np.empty((h, w, 3), np.float32)
    wall[:] = base
    yy, xx = np.mgrid[0:h, 0:w]
    if style == "tile":
        tile = float(rng.uniform(0.3, 0.6)) * px
        joint = (yy % tile < max(1.0, 0.01 * px)) | (xx % tile < max(1.0, 0.01 * px))
        wall[joint] = base * 0.7
    elif style == "bond":
        bh, bw = 0.075 * px, 0.225 * px
        row = (yy / bh).astype(np.int32)
        off = (row % 2) * 0.5 * bw
        mortar = (yy % bh < max(1.0, 0.012 * px)) | ((xx + off) % bw < max(1.0, 0.012 * px))
        wall[mortar] = np.array(color_near(rng, (205, 200, 190), 8), np.float32)
    elif style == "stripes":
        band = float(rng.uniform(0.6, 1.2)) * px
        alt = np.array(color_near(rng, _FLAT[int(rng.integers(len(_FLAT)))], 6), np.float32)
        wall[(yy // max(1, int(band))) % 2 == 1] = alt
    img = to_u8(wall + grain((h, w), rng, 1.5)[:, :, None])
    # Windows: one regular grid over the upper floors (ribbons for stripes), flat glass.
    glass = color_near(rng, (70, 85, 100), 12)
    frame = color_near(rng, (40, 40, 40), 8)
    floor_h = float(rng.uniform(3.0, 3.4))
    ground_h = float(rng.uniform(3.5, 4.5))
    win_h = float(rng.uniform(1.3, 1.7))
    if style == "stripes":
        win_w, pitch = width_m - 1.0, width_m  # one ribbon per floor
    else:
        win_w = float(rng.uniform(0.9, 1.5))
        pitch = win_w + float(rng.uniform(0.8, 1.8)) * (2.5 if style == "flat" else 1.0)
    n_cols = max(1, int((width_m - 0.6) / pitch))
    margin = (width_m - n_cols * pitch) / 2 + (pitch - win_w) / 2
    n_floors = max(0, int((height_m - ground_h - 0.3) / floor_h))
    for f in range(n_floors):
        y0m = height_m - (ground_h + (f + 1) * floor_h) + (floor_h - win_h) * 0.5
        for c in range(n_cols):
            x0m = margin + c * pitch
            p0, p1 = (m(x0m), m(y0m)), (m(x0m + win_w), m(y0m + win_h))
            cv2.rectangle(img, p0, p1, glass, -1)
            cv2.rectangle(img, p0, p1, frame, max(1, m(0.04)))
    # Ground floor: one wide glazed front and a door, flat.
    door_x = float(rng.uniform(0.5, max(0.6, width_m - 1.7)))
    gy0 = m(height_m - ground_h + 0.5)
    cv2.rectangle(img, (m(0.4), gy0), (w - m(0.4), h - m(0.3)), glass, -1)
    cv2.rectangle(img, (m(door_x), gy0 + m(0.6)), (m(door_x + 1.1), h - 1), frame, -1)
    return img
