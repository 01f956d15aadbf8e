"""Building facades and roofs for the synthetic world: walls (brick, plaster, concrete,
stone, cladding) with weathering, windows with blinds, reflections and frames, and shop
fronts with signs and doors.

Like :mod:`.textures`, each call draws a new layout from its generator, so no two facades
share a texture. Images are sRGB ``uint8`` (H, W, 3), row 0 at the top of the wall.
"""

from __future__ import annotations

import cv2
import numpy as np

from planetcal.tasks.simulate.textures import (
    F32,
    U8,
    color_near,
    fbm,
    grain,
    put_text_fit,
    random_text,
    to_u8,
)

# Realistic wall colours (sRGB): plasters from white to ochre and muted pastels, bricks.
_PLASTERS = (
    (228, 224, 214),
    (214, 204, 182),
    (200, 186, 160),
    (222, 206, 170),
    (196, 170, 120),
    (186, 120, 90),
    (170, 178, 182),
    (206, 196, 196),
    (182, 196, 178),
    (160, 172, 190),
    (236, 230, 220),
    (150, 140, 128),
)
_BRICKS = ((150, 75, 55), (128, 62, 46), (166, 96, 70), (110, 70, 60), (176, 130, 96))


def _wall(shape: tuple[int, int], rng: np.random.Generator, texel_m: float) -> tuple[F32, str]:
    h, w = shape
    kind = str(
        rng.choice(
            ["brick", "plaster", "concrete", "stone", "cladding"], p=[0.3, 0.3, 0.15, 0.15, 0.1]
        )
    )
    yy, xx = np.mgrid[0:h, 0:w]
    if kind == "brick":
        base = np.array(color_near(rng, _BRICKS[int(rng.integers(len(_BRICKS)))], 10), np.float32)
        bh = 0.075 / texel_m
        bw = 0.225 / texel_m
        row = (yy / bh).astype(np.int32)
        off = (row % 2) * 0.5 * bw
        col = ((xx + off) / bw).astype(np.int32)
        tab = rng.normal(0, 14, (row.max() + 2, col.max() + 2, 3)).astype(np.float32)
        img = base + tab[row, col]
        mortar = ((yy % bh) < 0.012 / texel_m + 0.5) | (((xx + off) % bw) < 0.012 / texel_m + 0.5)
        img = np.where(
            mortar[:, :, None], np.array(color_near(rng, (185, 180, 170), 10), np.float32), img
        )
    elif kind == "stone":
        base = np.array(color_near(rng, (175, 165, 145), 15), np.float32)
        bh = rng.uniform(0.3, 0.5) / texel_m
        row = (yy / bh).astype(np.int32)
        n_rows = int(row.max()) + 2
        widths = rng.uniform(0.4, 1.2, (n_rows, 64)) / texel_m
        edges = np.cumsum(widths, axis=1) - rng.uniform(0, 1.0 / texel_m, (n_rows, 1))
        col = np.zeros_like(xx)
        for r in range(n_rows):
            m = row == r
            col[m] = np.searchsorted(edges[r], xx[m])
        tab = rng.normal(0, 10, (n_rows, 66, 3)).astype(np.float32)
        img = base + tab[row, np.minimum(col, 65)]
        jy = (yy % bh) < 1.2
        jx = np.zeros_like(jy)
        jx[:, 1:] = col[:, 1:] != col[:, :-1]
        img = np.where((jx | jy)[:, :, None], base * 0.6, img)
    elif kind == "concrete":
        base = np.array(color_near(rng, (170, 168, 160), 15), np.float32)
        pw, ph = rng.uniform(1.2, 3.0) / texel_m, rng.uniform(0.8, 1.6) / texel_m
        row, col = (yy / ph).astype(np.int32), (xx / pw).astype(np.int32)
        tab = rng.normal(0, 8, (row.max() + 2, col.max() + 2, 1)).astype(np.float32)
        img = base + tab[row, col]
        joint = ((yy % ph) < 1.5) | ((xx % pw) < 1.5)
        img = np.where(joint[:, :, None], base * 0.55, img)
        # formwork tie holes
        holes = (((yy % ph) - ph / 4) ** 2 + ((xx % pw) - pw / 4) ** 2) < 2.0
        img = np.where(holes[:, :, None], base * 0.4, img)
    elif kind == "cladding":
        base = np.array(color_near(rng, (125, 128, 132), 20), np.float32)
        sw = rng.uniform(0.15, 0.4) / texel_m
        ribs = np.abs(((xx % sw) / sw) - 0.5)[:, :, None] * 40
        img = base + ribs.astype(np.float32)
    else:  # plaster
        base = np.array(
            color_near(rng, _PLASTERS[int(rng.integers(len(_PLASTERS)))], 8), np.float32
        )
        img = np.tile(base, (h, w, 1))
    img = img + (12 * fbm(shape, rng, cells=w * texel_m / 2 + 2, octaves=7))[:, :, None]
    img = img + grain(shape, rng, 4)[:, :, None]
    # Weathering: streaks running down from the top and darker base.
    streak = cv2.resize(
        rng.uniform(0.0, 1.0, (1, max(2, w // 6))).astype(np.float32),
        (w, h),
        interpolation=cv2.INTER_LINEAR,
    )
    img = img * (1.0 - 0.12 * streak[:, :, None] * np.linspace(1, 0, h)[:, None, None])
    base_dirt = np.clip(1.0 - (h - yy) * texel_m / 1.0, 0.0, 1.0)  # darker in the lowest metre
    img = img * (1.0 - 0.15 * base_dirt)[:, :, None]
    return img.astype(np.float32), kind


def _window(
    img: U8,
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    rng: np.random.Generator,
    frame_col: tuple[int, int, int],
    lit: bool,
) -> None:
    w, h = x1 - x0, y1 - y0
    if w < 4 or h < 4:
        return
    sky = np.array(color_near(rng, (110, 130, 150), 25), np.float32)
    interior = np.array(color_near(rng, (60, 55, 50), 20), np.float32)
    if lit:
        interior = np.array(color_near(rng, (200, 180, 120), 25), np.float32)
    yy = np.linspace(0, 1, h)[:, None, None]
    xx = np.linspace(0, 1, w)[None, :, None]
    refl_dir = rng.uniform(-1.5, 1.5)
    refl = np.clip(0.5 + 0.8 * (xx * refl_dir - yy + rng.uniform(-0.5, 0.5)), 0, 1)
    glass = interior * (1 - 0.6 * refl) + sky * 0.6 * refl
    img[y0:y1, x0:x1] = np.clip(glass, 0, 255)
    # Curtains / blinds: random fraction from the top, with slats or folds.
    if rng.random() < 0.55:
        frac = rng.uniform(0.1, 0.9)
        ch = int(h * frac)
        cc = np.array(color_near(rng, (200, 190, 170), 40), np.float32)
        if rng.random() < 0.5:
            slats = 0.85 + 0.15 * ((np.arange(ch) % 4) < 2)
            img[y0 : y0 + ch, x0:x1] = np.clip(cc * slats[:, None, None], 0, 255)
        else:
            folds = 0.8 + 0.2 * np.sin(np.arange(w) * rng.uniform(0.8, 1.6))
            img[y0 : y0 + ch, x0:x1] = np.clip(cc * folds[None, :, None], 0, 255)
    # Something on the sill inside (plants, objects): a few blobs.
    if rng.random() < 0.3:
        for _ in range(int(rng.integers(1, 4))):
            cx = int(x0 + rng.uniform(0.1, 0.9) * w)
            r = max(1, int(rng.uniform(0.06, 0.15) * w))
            cv2.circle(img, (cx, y1 - r), r, color_near(rng, (60, 110, 50), 40), -1, cv2.LINE_AA)
    t = max(1, int(round(min(w, h) * rng.uniform(0.05, 0.1))))
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), frame_col, t)
    if rng.random() < 0.7:  # mullions
        n_v = int(rng.integers(1, 3))
        for k in range(1, n_v + 1):
            xm = x0 + k * w // (n_v + 1)
            cv2.line(img, (xm, y0), (xm, y1 - 1), frame_col, max(1, t // 2 + 1))
        if rng.random() < 0.5:
            ym = y0 + int(h * rng.uniform(0.25, 0.4))
            cv2.line(img, (x0, ym), (x1 - 1, ym), frame_col, max(1, t // 2 + 1))


def facade(
    width_m: float,
    height_m: float,
    rng: np.random.Generator,
    texel_m: float = 0.025,
    shops: bool = True,
    detail: float = 1.0,
) -> U8:
    """A building facade (H, W, 3) for a wall ``width_m`` x ``height_m``, row 0 at the top.

    Floors of windows (each window drawn with its own blinds, reflections and frame),
    a ground floor of shop fronts with signs and doors, balconies, drainpipes, posters
    and graffiti. ``detail`` < 1 draws fewer ornaments (side walls).
    """
    w = max(8, int(round(width_m / texel_m)))
    h = max(8, int(round(height_m / texel_m)))
    wall, kind = _wall((h, w), rng, texel_m)
    img = to_u8(wall)  # OpenCV draws text on 8-bit images only
    px = 1.0 / texel_m  # texels per metre

    def m(v: float) -> int:
        return int(round(v * px))

    ground_h = rng.uniform(3.6, 4.8) if shops else rng.uniform(3.0, 3.5)
    floor_h = rng.uniform(2.9, 3.5)
    n_floors = max(0, int((height_m - ground_h - 0.3) / floor_h))
    frame_col = (
        color_near(rng, (230, 230, 225), 40)
        if rng.random() < 0.7
        else color_near(rng, (50, 45, 40), 15)
    )
    win_w = rng.uniform(0.9, 1.6)
    win_h = rng.uniform(1.3, 1.9)
    pitch = win_w + rng.uniform(0.8, 2.2)
    n_cols = max(1, int((width_m - 0.8) / pitch))
    margin = (width_m - n_cols * pitch) / 2 + (pitch - win_w) / 2
    lit_p = rng.uniform(0.0, 0.25)
    cornice = rng.random() < 0.5
    # Upper floors.
    for f in range(n_floors):
        top_m = height_m - (ground_h + (f + 1) * floor_h)
        y0m = top_m + (floor_h - win_h) * 0.45
        if cornice and f == 0:
            cv2.rectangle(
                img,
                (0, m(height_m - ground_h) - m(0.2)),
                (w, m(height_m - ground_h)),
                color_near(rng, (200, 195, 185), 15),
                -1,
            )
        balcony_floor = rng.random() < 0.3 * detail
        for c in range(n_cols):
            if rng.random() < 0.05:  # a bricked-up or missing window breaks the pattern
                continue
            x0m = margin + c * pitch + rng.normal(0, 0.02)
            jitter_h = win_h * (1 + rng.normal(0, 0.02))
            x0, y0 = m(x0m), m(y0m)
            x1, y1 = m(x0m + win_w), m(y0m + jitter_h)
            _window(img, x0, y0, x1, y1, rng, frame_col, rng.random() < lit_p)
            cv2.rectangle(
                img,
                (x0 - m(0.06), y1),
                (x1 + m(0.06), y1 + m(0.07)),
                color_near(rng, (190, 185, 175), 20),
                -1,
            )  # sill
            if rng.random() < 0.25 * detail:  # shutters
                sc = color_near(rng, (60, 100, 70), 40)
                sw = m(win_w * 0.45)
                for xs0 in (x0 - sw, x1):
                    cv2.rectangle(img, (xs0, y0), (xs0 + sw, y1), sc, -1)
                    for yy in range(y0, y1, max(2, m(0.08))):
                        cv2.line(img, (xs0, yy), (xs0 + sw, yy), tuple(int(v * 0.7) for v in sc), 1)
            if rng.random() < 0.06 * detail:  # air conditioner box
                cv2.rectangle(
                    img, (x1 - m(0.7), y1 + m(0.1)), (x1, y1 + m(0.55)), (200, 200, 200), -1
                )
                for yy in range(y1 + m(0.15), y1 + m(0.5), 2):
                    cv2.line(img, (x1 - m(0.65), yy), (x1 - m(0.05), yy), (150, 150, 150), 1)
            if balcony_floor and rng.random() < 0.6:
                yb = y1 + m(0.05)
                bc = color_near(rng, (40, 40, 45), 20)
                cv2.rectangle(
                    img, (x0 - m(0.3), yb - m(0.9)), (x1 + m(0.3), yb), bc, max(1, m(0.04))
                )
                for xb in range(x0 - m(0.3), x1 + m(0.3), max(2, m(0.12))):
                    cv2.line(img, (xb, yb - m(0.9)), (xb, yb), bc, 1)
    # Parapet / roof cornice along the top edge.
    top_col = color_near(rng, (175, 170, 160), 25)
    cv2.rectangle(img, (0, 0), (w, max(1, m(rng.uniform(0.25, 0.6)))), top_col, -1)
    cv2.line(img, (0, m(0.6)), (w, m(0.6)), tuple(int(v * 0.7) for v in top_col), max(1, m(0.05)))
    # Ground floor.
    gy0 = m(height_m - ground_h)
    gy1 = h
    if shops:
        x = rng.uniform(0.2, 1.0)
        while x < width_m - 1.5:
            unit = min(rng.uniform(3.0, 8.0), width_m - x - 0.2)
            if unit < 1.5:
                break
            ux0, ux1 = m(x), m(x + unit)
            sign_h = rng.uniform(0.5, 0.9)
            sy0 = gy0 + m(0.25)
            sy1 = sy0 + m(sign_h)
            bg = color_near(rng, (120, 100, 90), 80)
            fg: tuple[int, int, int] = (
                (255 - bg[0], 255 - bg[1], 255 - bg[2])
                if rng.random() < 0.7
                else color_near(rng, (240, 230, 200), 15)
            )
            cv2.rectangle(img, (ux0, sy0), (ux1, sy1), bg, -1)
            cv2.rectangle(
                img, (ux0, sy0), (ux1, sy1), tuple(int(v * 0.5) for v in bg), max(1, m(0.03))
            )
            put_text_fit(img, random_text(rng), ux0 + m(0.1), sy0, ux1 - m(0.1), sy1, fg, rng)
            if rng.random() < 0.4:  # striped awning below the sign
                ay0, ay1 = sy1, sy1 + m(0.5)
                c1, c2 = color_near(rng, (180, 40, 40), 60), (235, 235, 230)
                sw = max(2, m(0.25))
                for k, xs in enumerate(range(ux0, ux1, sw)):
                    cv2.rectangle(img, (xs, ay0), (min(ux1, xs + sw), ay1), c1 if k % 2 else c2, -1)
            wy0 = sy1 + m(0.6)
            door_w = rng.uniform(0.9, 1.4)
            door_x = x + rng.uniform(0.2, max(0.3, unit - door_w - 0.2))
            # Shop window(s) around the door.
            for a, b in ((x + 0.2, door_x - 0.15), (door_x + door_w + 0.15, x + unit - 0.2)):
                if b - a > 0.5:
                    _window(
                        img,
                        m(a),
                        wy0,
                        m(b),
                        gy1 - m(0.45),
                        rng,
                        color_near(rng, (60, 60, 60), 30),
                        rng.random() < 0.5,
                    )
                    # Goods / posters in the window.
                    for _ in range(int(rng.integers(0, 4))):
                        px0 = int(rng.uniform(m(a), max(m(a) + 1, m(b) - m(0.6))))
                        py0 = int(rng.uniform(wy0, max(wy0 + 1, gy1 - m(1.3))))
                        cv2.rectangle(
                            img,
                            (px0, py0),
                            (px0 + m(0.5), py0 + m(0.7)),
                            color_near(rng, (150, 150, 150), 70),
                            -1,
                        )
                        put_text_fit(
                            img,
                            random_text(rng, 2, 5),
                            px0,
                            py0,
                            px0 + m(0.5),
                            py0 + m(0.35),
                            color_near(rng, (30, 30, 30), 20),
                            rng,
                        )
            dc = color_near(rng, (90, 60, 40), 40)
            cv2.rectangle(img, (m(door_x), wy0 - m(0.2)), (m(door_x + door_w), gy1), dc, -1)
            cv2.rectangle(
                img,
                (m(door_x + 0.12), wy0),
                (m(door_x + door_w - 0.12), gy1 - m(0.9)),
                (70, 80, 90),
                -1,
            )
            cv2.circle(
                img,
                (m(door_x + door_w - 0.15), gy1 - m(1.05)),
                max(1, m(0.04)),
                (200, 190, 120),
                -1,
            )
            x += unit + rng.uniform(0.2, 1.2)
    else:
        # Residential ground floor: a door and a few windows.
        door_x = rng.uniform(0.5, max(0.6, width_m - 2.0))
        for c in range(n_cols):
            x0m = margin + c * pitch
            if abs(x0m - door_x) < pitch:
                continue
            _window(
                img,
                m(x0m),
                gy0 + m(0.9),
                m(x0m + win_w),
                gy0 + m(0.9 + win_h),
                rng,
                frame_col,
                False,
            )
        cv2.rectangle(
            img,
            (m(door_x), gy1 - m(2.3)),
            (m(door_x + 1.1), gy1),
            color_near(rng, (80, 50, 30), 30),
            -1,
        )
        cv2.rectangle(
            img,
            (m(door_x + 0.15), gy1 - m(2.15)),
            (m(door_x + 0.95), gy1 - m(1.2)),
            (60, 70, 80),
            -1,
        )
    # Plinth, drainpipes, house number, posters, graffiti.
    cv2.rectangle(img, (0, gy1 - m(0.35)), (w, gy1), color_near(rng, (110, 105, 100), 20), -1)
    for _ in range(int(rng.integers(0, 3))):
        xp = m(rng.uniform(0.2, width_m - 0.2))
        cv2.rectangle(
            img, (xp, 0), (xp + max(1, m(0.1)), gy1), color_near(rng, (110, 110, 110), 30), -1
        )
    if rng.random() < 0.8:
        xn, yn = m(rng.uniform(0.3, max(0.4, width_m - 0.6))), gy0 + m(0.4)
        cv2.rectangle(img, (xn, yn), (xn + m(0.35), yn + m(0.25)), (30, 50, 120), -1)
        put_text_fit(
            img,
            str(int(rng.integers(1, 250))),
            xn,
            yn,
            xn + m(0.35),
            yn + m(0.25),
            (240, 240, 240),
            rng,
        )
    for _ in range(int(rng.poisson(2.0 * detail))):
        xg = m(rng.uniform(0, max(0.1, width_m - 1.5)))
        yg = gy1 - m(rng.uniform(0.5, 1.6))
        col = color_near(rng, (120, 120, 120), 90)
        pts = np.cumsum(rng.normal(0, m(0.12), (int(rng.integers(6, 20)), 2)), axis=0) + [
            xg + m(0.6),
            yg,
        ]
        cv2.polylines(img, [pts.astype(np.int32)], False, col, max(1, m(0.03)), cv2.LINE_AA)
    for _ in range(int(rng.poisson(1.0 * detail))):
        xp, yp = m(rng.uniform(0, max(0.1, width_m - 0.8))), gy1 - m(rng.uniform(1.2, 2.0))
        cv2.rectangle(
            img, (xp, yp), (xp + m(0.6), yp + m(0.85)), color_near(rng, (200, 200, 190), 50), -1
        )
        put_text_fit(
            img,
            random_text(rng, 3, 6),
            xp,
            yp + m(0.05),
            xp + m(0.6),
            yp + m(0.3),
            color_near(rng, (30, 30, 30), 30),
            rng,
        )
        cv2.rectangle(
            img,
            (xp + m(0.05), yp + m(0.35)),
            (xp + m(0.55), yp + m(0.8)),
            color_near(rng, (120, 90, 80), 60),
            -1,
        )
    _ = kind
    return img


def roof(shape: tuple[int, int], rng: np.random.Generator) -> U8:
    h, w = shape
    lum = 95 + 15 * fbm(shape, rng, cells=8, octaves=5) + grain(shape, rng, 10)
    return to_u8(np.repeat(lum[:, :, None], 3, axis=2))
