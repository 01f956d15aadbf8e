"""Procedural textures for the synthetic world (numpy + OpenCV drawing).

Every generator takes a :class:`numpy.random.Generator` and returns an sRGB ``uint8``
image of shape (H, W, 3). Nothing repeats: each call draws new layouts, colours and
noise, so that two facades never share a texture and feature matchers find real,
unique corners (window frames, sign letters, brick joints) rather than aliasing.
"""

from __future__ import annotations

import string
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
_SIGN_WORDS = (
    "CAFE",
    "BAR",
    "HOTEL",
    "PHARMACY",
    "BAKERY",
    "BANK",
    "MARKET",
    "BOOKS",
    "PIZZA",
    "SUSHI",
    "SHOES",
    "OPTIK",
    "KEBAB",
    "FLOWERS",
    "DELI",
    "TAILOR",
    "FITNESS",
    "KIOSK",
    "GALLERY",
    "DENTIST",
    "LAUNDRY",
    "TOBACCO",
    "BISTRO",
    "FERRETERIA",
    "APOTEK",
)


def fbm(
    shape: tuple[int, int],
    rng: np.random.Generator,
    cells: float = 4.0,
    octaves: int = 5,
    gain: float = 0.5,
) -> F32:
    """Fractal value noise (H, W) in about [-1, 1]; ``cells`` = features across the width."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    c = cells
    for _ in range(octaves):
        gw = max(2, int(round(c)) + 2)
        gh = max(2, int(round(c * h / max(w, 1))) + 2)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= gain
        c *= 2.0
        if c > w:
            break
    return out / (total * 1.2)


def _blend_poly(img: F32, pts: NDArray[np.int32], color: tuple[float, ...], alpha: float) -> None:
    """Blend a filled polygon into ``img`` (H, W, 3) in place, touching only its bounding box."""
    h, w = img.shape[:2]
    x0, y0 = np.maximum(pts.min(axis=0) - 2, 0)
    x1, y1 = np.minimum(pts.max(axis=0) + 3, [w, h])
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.float32)
    cv2.fillPoly(mask, [pts - [x0, y0]], 1.0, cv2.LINE_AA)
    a = (alpha * mask)[:, :, None]
    sub = img[y0:y1, x0:x1]
    sub += a * (np.asarray(color, np.float32)[None, None] - sub)


def _grain(shape: tuple[int, int], rng: np.random.Generator, sigma: float) -> F32:
    return (rng.standard_normal(shape) * sigma).astype(np.float32)


def _to_u8(img: F32) -> U8:
    return np.clip(img, 0, 255).astype(np.uint8)


def _color(
    rng: np.random.Generator, base: tuple[float, float, float], spread: float
) -> tuple[int, int, int]:
    c = np.array(base) + rng.normal(0, spread, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))  # type: ignore[return-value]


def random_text(rng: np.random.Generator, n_min: int = 3, n_max: int = 9) -> str:
    if rng.random() < 0.6:
        return str(rng.choice(_SIGN_WORDS))
    n = int(rng.integers(n_min, n_max + 1))
    letters = list(string.ascii_uppercase + string.digits + "  &-")
    return "".join(rng.choice(letters, n)).strip() or "A1"


def put_text_fit(
    img: NDArray[Any],
    text: str,
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    color: tuple[int, int, int],
    rng: np.random.Generator,
) -> None:
    """Draw ``text`` scaled to fit the box (x0, y0)-(x1, y1), anti-aliased."""
    font = int(rng.choice(_FONTS))
    bw, bh = max(1, x1 - x0), max(1, y1 - y0)
    thick = max(1, int(bh / 12))
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, thick)
    scale = min(bw * 0.9 / max(tw, 1), bh * 0.75 / max(th, 1))
    if scale <= 0.05:
        return
    thick = max(1, int(round(thick * scale * 0.8)))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    ox = x0 + (bw - tw) // 2
    oy = y0 + (bh + th) // 2
    cv2.putText(img, text, (ox, oy), font, scale, color, thick, cv2.LINE_AA)


# --- ground ---------------------------------------------------------------------------


def asphalt(shape: tuple[int, int], rng: np.random.Generator, tone: float = 70.0) -> U8:
    """Asphalt (H, W, 3): aggregate grain, patches, tar seams and wear."""
    h, w = shape
    base = tone + 14.0 * fbm(shape, rng, cells=w / 400.0, octaves=6)
    base += _grain(shape, rng, 9.0)
    # Aggregate: sparse bright and dark stones a few texels across.
    n = int(h * w / 60)
    ys, xs = rng.integers(0, h, n), rng.integers(0, w, n)
    base[ys, xs] += rng.normal(0, 35, n).astype(np.float32)
    base = np.asarray(cv2.GaussianBlur(base, (3, 3), 0.6), np.float32)
    img = np.repeat(base[:, :, None], 3, axis=2)
    img[:, :, 2] += 2.0  # a slight warm cast (RGB order)
    img[:, :, 0] -= 1.0
    # Repair patches and cracks: dark polygons and polylines.
    for _ in range(int(h * w / 250_000) + 2):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = rng.uniform(15, 70)
        k = int(rng.integers(4, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        rad = r * rng.uniform(0.5, 1.0, k)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
        shade = float(rng.uniform(-12, 8))
        _blend_poly(img, pts, (tone + shade,) * 3, 0.6)
    for _ in range(int(h * w / 120_000) + 3):
        p = np.array([rng.integers(0, w), rng.integers(0, h)], float)
        path = [p.copy()]
        d = rng.uniform(0, 2 * np.pi)
        for _ in range(int(rng.integers(5, 25))):
            d += rng.normal(0, 0.5)
            p += rng.uniform(5, 25) * np.array([np.cos(d), np.sin(d)])
            path.append(p.copy())
        cv2.polylines(img, [np.array(path, np.int32)], False, (tone - 35,) * 3, 1, cv2.LINE_AA)
    return _to_u8(img)


def pavers(shape: tuple[int, int], rng: np.random.Generator, texel_m: float) -> U8:
    """Sidewalk paving slabs with per-slab tone, joints, stains and grain (H, W, 3)."""
    h, w = shape
    slab = rng.choice([0.3, 0.4, 0.5, 0.6])
    sw = max(3, int(round(slab / texel_m)))
    sh = max(3, int(round(slab * rng.choice([1.0, 0.5, 1.5]) / texel_m)))
    base = np.array(_color(rng, (150, 148, 142), 18), np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    row = yy // sh
    offs = (row % 2) * (sw // 2) if rng.random() < 0.5 else 0
    col = (xx + offs) // sw
    tone_tab = rng.normal(0, 9, (int(h // sh) + 2, int(w // sw) + 3)).astype(np.float32)
    tone = tone_tab[row, col]
    joint = ((yy % sh) < 1) | (((xx + offs) % sw) < 1)
    lum = tone + 10 * fbm(shape, rng, cells=w / 300, octaves=6) + _grain(shape, rng, 6)
    lum = np.where(joint, lum - 45, lum)
    img = base[None, None, :] + lum[:, :, None]
    for _ in range(int(h * w / 200_000) + 2):  # stains
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        ax = (int(rng.uniform(5, 60)), int(rng.uniform(5, 60)))
        poly = np.asarray(cv2.ellipse2Poly(c, ax, int(rng.uniform(0, 180)), 0, 360, 10), np.int32)
        _blend_poly(img, poly, (60.0, 60.0, 60.0), 0.2)
    return _to_u8(img)


def concrete(shape: tuple[int, int], rng: np.random.Generator, tone: float = 165.0) -> U8:
    h, w = shape
    lum = tone + 15 * fbm(shape, rng, cells=w / 200 + 2, octaves=6) + _grain(shape, rng, 5)
    img = np.repeat(lum[:, :, None], 3, axis=2) + rng.normal(0, 4, 3).astype(np.float32)
    return _to_u8(img)


def foliage(shape: tuple[int, int], rng: np.random.Generator) -> U8:
    """Leafy crown texture: dense small blobs of varying greens (H, W, 3)."""
    h, w = shape
    base = np.array(_color(rng, (55, 95, 40), 15), np.float32)
    img = np.tile(base, (h, w, 1)) * 0.6
    n = int(h * w / 12)
    xs, ys = rng.integers(0, w, n), rng.integers(0, h, n)
    shades = rng.uniform(0.4, 1.5, n)
    for x, y, s in zip(xs[: n // 4], ys[: n // 4], shades[: n // 4], strict=True):
        c = tuple(float(v) for v in np.clip(base * s, 0, 255))
        cv2.circle(img, (int(x), int(y)), int(rng.integers(1, 4)), c, -1, cv2.LINE_AA)
    img += 25 * fbm(shape, rng, cells=6, octaves=5)[:, :, None]
    return _to_u8(img)


def bark(shape: tuple[int, int], rng: np.random.Generator) -> U8:
    h, w = shape
    lum = 70 + 20 * fbm((h, w), rng, cells=w / 4 + 2, octaves=4) + _grain((h, w), rng, 8)
    stripes = 15 * np.sin(np.arange(w) * rng.uniform(0.5, 1.5))[None, :]
    lum = lum + stripes
    img = np.stack([lum * 0.85, lum * 0.7, lum * 0.55], axis=2)
    return _to_u8(img)


def painted_metal(
    shape: tuple[int, int], rng: np.random.Generator, color: tuple[int, int, int] | None = None
) -> U8:
    h, w = shape
    c = np.array(color if color is not None else _color(rng, (90, 90, 95), 30), np.float32)
    img = np.tile(c, (h, w, 1)) + (8 * fbm(shape, rng, cells=3, octaves=4))[:, :, None]
    img += _grain(shape, rng, 3)[:, :, None]
    return _to_u8(img)


def sign_plate(rng: np.random.Generator, size: int = 96) -> U8:
    """A traffic or street sign face with its own symbol or text."""
    kind = int(rng.integers(0, 4))
    img = np.full((size, size, 3), 235, np.uint8)
    c = size // 2
    if kind == 0:  # round prohibition sign with a number
        img[:] = (190, 190, 190)
        cv2.circle(img, (c, c), int(size * 0.47), (200, 20, 25), -1, cv2.LINE_AA)
        cv2.circle(img, (c, c), int(size * 0.36), (245, 245, 245), -1, cv2.LINE_AA)
        put_text_fit(
            img,
            str(int(rng.choice([20, 30, 40, 50, 60, 70]))),
            c - 30,
            c - 25,
            c + 30,
            c + 25,
            (10, 10, 10),
            rng,
        )
    elif kind == 1:  # blue info sign with a letter
        img[:] = (20, 70, 170)
        cv2.rectangle(img, (4, 4), (size - 5, size - 5), (240, 240, 240), 3, cv2.LINE_AA)
        put_text_fit(
            img, str(rng.choice(list("PHi"))), 15, 10, size - 15, size - 10, (245, 245, 245), rng
        )
    elif kind == 2:  # warning triangle
        img[:] = (180, 180, 180)
        pts = np.array([[c, 4], [size - 4, size - 8], [4, size - 8]], np.int32)
        cv2.fillPoly(img, [pts], (200, 25, 25), cv2.LINE_AA)
        pts2 = np.array([[c, 22], [size - 20, size - 16], [20, size - 16]], np.int32)
        cv2.fillPoly(img, [pts2], (245, 240, 230), cv2.LINE_AA)
        cv2.putText(
            img, "!", (c - 6, size - 22), cv2.FONT_HERSHEY_DUPLEX, 1.2, (0, 0, 0), 3, cv2.LINE_AA
        )
    else:  # street name plate
        img = np.full(
            (size // 3, size, 3), (25, 90, 40) if rng.random() < 0.5 else (30, 40, 120), np.uint8
        )
        put_text_fit(
            img, random_text(rng, 4, 10), 4, 3, size - 4, size // 3 - 3, (240, 240, 240), rng
        )
        img = np.asarray(cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST), np.uint8)
    return img


# --- vehicles and people ----------------------------------------------------------------

_CAR_COLORS = (
    (200, 200, 205),
    (30, 30, 35),
    (120, 120, 125),
    (150, 20, 25),
    (20, 50, 130),
    (230, 230, 225),
    (60, 90, 60),
    (180, 140, 40),
    (90, 60, 40),
)


def car_body(rng: np.random.Generator, shape: tuple[int, int] = (64, 160)) -> U8:
    """Car body side texture: paint, door seams, wheel arches and a plate."""
    h, w = shape
    col = np.array(_CAR_COLORS[int(rng.integers(len(_CAR_COLORS)))], np.float32)
    col = np.clip(col + rng.normal(0, 8, 3), 0, 255)
    img = np.tile(col, (h, w, 1)) + (10 * fbm(shape, rng, cells=4, octaves=3))[:, :, None]
    img[int(h * 0.78) :] *= 0.35  # dark sill / bumper band
    for fx in (0.2, 0.8):  # wheels
        cv2.circle(img, (int(w * fx), h), int(h * 0.42), (20, 20, 20), -1, cv2.LINE_AA)
        cv2.circle(img, (int(w * fx), h), int(h * 0.22), (140, 140, 140), -1, cv2.LINE_AA)
    for fx in (0.42, 0.62):  # door seams
        cv2.line(
            img,
            (int(w * fx), 2),
            (int(w * fx), int(h * 0.75)),
            tuple(float(v) for v in col * 0.5),
            1,
            cv2.LINE_AA,
        )
    cv2.rectangle(
        img, (int(w * 0.45), int(h * 0.3)), (int(w * 0.5), int(h * 0.36)), (40, 40, 40), -1
    )
    return _to_u8(img)


def car_cabin(rng: np.random.Generator, body: U8, shape: tuple[int, int] = (40, 128)) -> U8:
    h, w = shape
    col = body[4, 4].astype(np.float32)
    img = np.tile(col, (h, w, 1))
    glass = np.array([35, 45, 55], np.float32) + rng.normal(0, 6, 3)
    cv2.rectangle(img, (4, 4), (w - 5, h - 3), tuple(float(v) for v in glass), -1, cv2.LINE_AA)
    img[4 : h - 3, 4 : w - 4] += np.linspace(40, 0, h - 7)[:, None, None].astype(np.float32)
    cv2.line(img, (w // 2, 3), (w // 2, h - 2), tuple(float(v) for v in col), 3)
    return _to_u8(img)


def clothing(rng: np.random.Generator, shape: tuple[int, int] = (96, 32)) -> U8:
    """A pedestrian seen from the side: hair, skin, shirt and trousers bands."""
    h, w = shape
    img = np.zeros((h, w, 3), np.float32)
    skin = np.array(_color(rng, (170, 125, 95), 35), np.float32)
    shirt = np.array(_color(rng, (120, 110, 110), 70), np.float32)
    pants = np.array(_color(rng, (60, 60, 80), 35), np.float32)
    img[: int(h * 0.05)] = np.array(_color(rng, (40, 30, 25), 20))
    img[int(h * 0.05) : int(h * 0.14)] = skin
    img[int(h * 0.14) : int(h * 0.5)] = shirt
    img[int(h * 0.5) : int(h * 0.95)] = pants
    img[int(h * 0.95) :] = (25, 25, 25)
    img += _grain((h, w), rng, 6)[:, :, None]
    return _to_u8(img)


# --- facades ----------------------------------------------------------------------------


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
        base = np.array(_color(rng, _BRICKS[int(rng.integers(len(_BRICKS)))], 10), np.float32)
        bh = 0.075 / texel_m
        bw = 0.225 / texel_m
        row = (yy / bh).astype(np.int32)
        off = (row % 2) * 0.5 * bw
        col = ((xx + off) / bw).astype(np.int32)
        tab = rng.normal(0, 14, (row.max() + 2, col.max() + 2, 3)).astype(np.float32)
        img = base + tab[row, col]
        mortar = ((yy % bh) < 0.012 / texel_m + 0.5) | (((xx + off) % bw) < 0.012 / texel_m + 0.5)
        img = np.where(
            mortar[:, :, None], np.array(_color(rng, (185, 180, 170), 10), np.float32), img
        )
    elif kind == "stone":
        base = np.array(_color(rng, (175, 165, 145), 15), np.float32)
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
        base = np.array(_color(rng, (170, 168, 160), 15), np.float32)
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
        base = np.array(_color(rng, (125, 128, 132), 20), np.float32)
        sw = rng.uniform(0.15, 0.4) / texel_m
        ribs = np.abs(((xx % sw) / sw) - 0.5)[:, :, None] * 40
        img = base + ribs.astype(np.float32)
    else:  # plaster
        base = np.array(_color(rng, _PLASTERS[int(rng.integers(len(_PLASTERS)))], 8), np.float32)
        img = np.tile(base, (h, w, 1))
    img = img + (12 * fbm(shape, rng, cells=w * texel_m / 2 + 2, octaves=7))[:, :, None]
    img = img + _grain(shape, rng, 4)[:, :, None]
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
    sky = np.array(_color(rng, (110, 130, 150), 25), np.float32)
    interior = np.array(_color(rng, (60, 55, 50), 20), np.float32)
    if lit:
        interior = np.array(_color(rng, (200, 180, 120), 25), np.float32)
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
        cc = np.array(_color(rng, (200, 190, 170), 40), np.float32)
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
            cv2.circle(img, (cx, y1 - r), r, _color(rng, (60, 110, 50), 40), -1, cv2.LINE_AA)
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
    img = _to_u8(wall)  # OpenCV draws text on 8-bit images only
    px = 1.0 / texel_m  # texels per metre

    def m(v: float) -> int:
        return int(round(v * px))

    ground_h = rng.uniform(3.6, 4.8) if shops else rng.uniform(3.0, 3.5)
    floor_h = rng.uniform(2.9, 3.5)
    n_floors = max(0, int((height_m - ground_h - 0.3) / floor_h))
    frame_col = (
        _color(rng, (230, 230, 225), 40) if rng.random() < 0.7 else _color(rng, (50, 45, 40), 15)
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
                _color(rng, (200, 195, 185), 15),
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
                _color(rng, (190, 185, 175), 20),
                -1,
            )  # sill
            if rng.random() < 0.25 * detail:  # shutters
                sc = _color(rng, (60, 100, 70), 40)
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
                bc = _color(rng, (40, 40, 45), 20)
                cv2.rectangle(
                    img, (x0 - m(0.3), yb - m(0.9)), (x1 + m(0.3), yb), bc, max(1, m(0.04))
                )
                for xb in range(x0 - m(0.3), x1 + m(0.3), max(2, m(0.12))):
                    cv2.line(img, (xb, yb - m(0.9)), (xb, yb), bc, 1)
    # Parapet / roof cornice along the top edge.
    top_col = _color(rng, (175, 170, 160), 25)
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
            bg = _color(rng, (120, 100, 90), 80)
            fg: tuple[int, int, int] = (
                (255 - bg[0], 255 - bg[1], 255 - bg[2])
                if rng.random() < 0.7
                else _color(rng, (240, 230, 200), 15)
            )
            cv2.rectangle(img, (ux0, sy0), (ux1, sy1), bg, -1)
            cv2.rectangle(
                img, (ux0, sy0), (ux1, sy1), tuple(int(v * 0.5) for v in bg), max(1, m(0.03))
            )
            put_text_fit(img, random_text(rng), ux0 + m(0.1), sy0, ux1 - m(0.1), sy1, fg, rng)
            if rng.random() < 0.4:  # striped awning below the sign
                ay0, ay1 = sy1, sy1 + m(0.5)
                c1, c2 = _color(rng, (180, 40, 40), 60), (235, 235, 230)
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
                        _color(rng, (60, 60, 60), 30),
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
                            _color(rng, (150, 150, 150), 70),
                            -1,
                        )
                        put_text_fit(
                            img,
                            random_text(rng, 2, 5),
                            px0,
                            py0,
                            px0 + m(0.5),
                            py0 + m(0.35),
                            _color(rng, (30, 30, 30), 20),
                            rng,
                        )
            dc = _color(rng, (90, 60, 40), 40)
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
            _color(rng, (80, 50, 30), 30),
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
    cv2.rectangle(img, (0, gy1 - m(0.35)), (w, gy1), _color(rng, (110, 105, 100), 20), -1)
    for _ in range(int(rng.integers(0, 3))):
        xp = m(rng.uniform(0.2, width_m - 0.2))
        cv2.rectangle(
            img, (xp, 0), (xp + max(1, m(0.1)), gy1), _color(rng, (110, 110, 110), 30), -1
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
        col = _color(rng, (120, 120, 120), 90)
        pts = np.cumsum(rng.normal(0, m(0.12), (int(rng.integers(6, 20)), 2)), axis=0) + [
            xg + m(0.6),
            yg,
        ]
        cv2.polylines(img, [pts.astype(np.int32)], False, col, max(1, m(0.03)), cv2.LINE_AA)
    for _ in range(int(rng.poisson(1.0 * detail))):
        xp, yp = m(rng.uniform(0, max(0.1, width_m - 0.8))), gy1 - m(rng.uniform(1.2, 2.0))
        cv2.rectangle(
            img, (xp, yp), (xp + m(0.6), yp + m(0.85)), _color(rng, (200, 200, 190), 50), -1
        )
        put_text_fit(
            img,
            random_text(rng, 3, 6),
            xp,
            yp + m(0.05),
            xp + m(0.6),
            yp + m(0.3),
            _color(rng, (30, 30, 30), 30),
            rng,
        )
        cv2.rectangle(
            img,
            (xp + m(0.05), yp + m(0.35)),
            (xp + m(0.55), yp + m(0.8)),
            _color(rng, (120, 90, 80), 60),
            -1,
        )
    _ = kind
    return img


def roof(shape: tuple[int, int], rng: np.random.Generator) -> U8:
    h, w = shape
    lum = 95 + 15 * fbm(shape, rng, cells=8, octaves=5) + _grain(shape, rng, 10)
    return _to_u8(np.repeat(lum[:, :, None], 3, axis=2))


def sky_texture(rng: np.random.Generator, width: int = 1024, cloudiness: float = 0.5) -> F32:
    """Cloud cover on an equirectangular upper hemisphere (H, W) in [0, 1], row 0 = zenith."""
    h = width // 4
    n = fbm((h, width), rng, cells=10, octaves=6)
    # Wrap horizontally: blend with a shifted copy so azimuth 0 and 360 meet.
    # Seamless in azimuth: near the seam use a copy shifted by half a turn (continuous
    # there), in the middle the original; the weights change smoothly.
    a = np.abs(np.linspace(-1, 1, width, dtype=np.float32))[None, :]
    n = n * (1 - a) + np.roll(n, width // 2, axis=1) * a
    thresh = 0.35 - 0.6 * cloudiness
    return np.clip((n - thresh) * 3.0, 0.0, 1.0).astype(np.float32)
