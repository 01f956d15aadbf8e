"""Procedural textures for the synthetic world (numpy + OpenCV drawing): ground, street
furniture, vehicles, people and sky, and the noise, colour and text primitives they share
with the facades (:mod:`.facades`).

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


def grain(shape: tuple[int, int], rng: np.random.Generator, sigma: float) -> F32:
    """Gaussian grain (H, W) of standard deviation ``sigma`` (8-bit units)."""
    return (rng.standard_normal(shape) * sigma).astype(np.float32)


def to_u8(img: F32) -> U8:
    """``img`` clipped to 0..255 as ``uint8``."""
    return np.clip(img, 0, 255).astype(np.uint8)


def color_near(
    rng: np.random.Generator, base: tuple[float, float, float], spread: float
) -> tuple[int, int, int]:
    """An sRGB colour near ``base``: Gaussian noise of ``spread`` per channel, clipped."""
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
    base += grain(shape, rng, 9.0)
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
    return to_u8(img)


def pavers(shape: tuple[int, int], rng: np.random.Generator, texel_m: float) -> U8:
    """Sidewalk paving slabs with per-slab tone, joints, stains and grain (H, W, 3)."""
    h, w = shape
    slab = rng.choice([0.3, 0.4, 0.5, 0.6])
    sw = max(3, int(round(slab / texel_m)))
    sh = max(3, int(round(slab * rng.choice([1.0, 0.5, 1.5]) / texel_m)))
    base = np.array(color_near(rng, (150, 148, 142), 18), np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    row = yy // sh
    offs = (row % 2) * (sw // 2) if rng.random() < 0.5 else 0
    col = (xx + offs) // sw
    tone_tab = rng.normal(0, 9, (int(h // sh) + 2, int(w // sw) + 3)).astype(np.float32)
    tone = tone_tab[row, col]
    joint = ((yy % sh) < 1) | (((xx + offs) % sw) < 1)
    lum = tone + 10 * fbm(shape, rng, cells=w / 300, octaves=6) + grain(shape, rng, 6)
    lum = np.where(joint, lum - 45, lum)
    img = base[None, None, :] + lum[:, :, None]
    for _ in range(int(h * w / 200_000) + 2):  # stains
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        ax = (int(rng.uniform(5, 60)), int(rng.uniform(5, 60)))
        poly = np.asarray(cv2.ellipse2Poly(c, ax, int(rng.uniform(0, 180)), 0, 360, 10), np.int32)
        _blend_poly(img, poly, (60.0, 60.0, 60.0), 0.2)
    return to_u8(img)


def concrete(shape: tuple[int, int], rng: np.random.Generator, tone: float = 165.0) -> U8:
    h, w = shape
    lum = tone + 15 * fbm(shape, rng, cells=w / 200 + 2, octaves=6) + grain(shape, rng, 5)
    img = np.repeat(lum[:, :, None], 3, axis=2) + rng.normal(0, 4, 3).astype(np.float32)
    return to_u8(img)


def foliage(shape: tuple[int, int], rng: np.random.Generator) -> U8:
    """Leafy crown texture: dense small blobs of varying greens (H, W, 3)."""
    h, w = shape
    base = np.array(color_near(rng, (55, 95, 40), 15), np.float32)
    img = np.tile(base, (h, w, 1)) * 0.6
    n = int(h * w / 12)
    xs, ys = rng.integers(0, w, n), rng.integers(0, h, n)
    shades = rng.uniform(0.4, 1.5, n)
    for x, y, s in zip(xs[: n // 4], ys[: n // 4], shades[: n // 4], strict=True):
        c = tuple(float(v) for v in np.clip(base * s, 0, 255))
        cv2.circle(img, (int(x), int(y)), int(rng.integers(1, 4)), c, -1, cv2.LINE_AA)
    img += 25 * fbm(shape, rng, cells=6, octaves=5)[:, :, None]
    return to_u8(img)


def bark(shape: tuple[int, int], rng: np.random.Generator) -> U8:
    h, w = shape
    lum = 70 + 20 * fbm((h, w), rng, cells=w / 4 + 2, octaves=4) + grain((h, w), rng, 8)
    stripes = 15 * np.sin(np.arange(w) * rng.uniform(0.5, 1.5))[None, :]
    lum = lum + stripes
    img = np.stack([lum * 0.85, lum * 0.7, lum * 0.55], axis=2)
    return to_u8(img)


def painted_metal(
    shape: tuple[int, int], rng: np.random.Generator, color: tuple[int, int, int] | None = None
) -> U8:
    h, w = shape
    c = np.array(color if color is not None else color_near(rng, (90, 90, 95), 30), np.float32)
    img = np.tile(c, (h, w, 1)) + (8 * fbm(shape, rng, cells=3, octaves=4))[:, :, None]
    img += grain(shape, rng, 3)[:, :, None]
    return to_u8(img)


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
    return to_u8(img)


def car_cabin(rng: np.random.Generator, body: U8, shape: tuple[int, int] = (40, 128)) -> U8:
    h, w = shape
    col = body[4, 4].astype(np.float32)
    img = np.tile(col, (h, w, 1))
    glass = np.array([35, 45, 55], np.float32) + rng.normal(0, 6, 3)
    cv2.rectangle(img, (4, 4), (w - 5, h - 3), tuple(float(v) for v in glass), -1, cv2.LINE_AA)
    img[4 : h - 3, 4 : w - 4] += np.linspace(40, 0, h - 7)[:, None, None].astype(np.float32)
    cv2.line(img, (w // 2, 3), (w // 2, h - 2), tuple(float(v) for v in col), 3)
    return to_u8(img)


def clothing(rng: np.random.Generator, shape: tuple[int, int] = (96, 32)) -> U8:
    """A pedestrian seen from the side: hair, skin, shirt and trousers bands."""
    h, w = shape
    img = np.zeros((h, w, 3), np.float32)
    skin = np.array(color_near(rng, (170, 125, 95), 35), np.float32)
    shirt = np.array(color_near(rng, (120, 110, 110), 70), np.float32)
    pants = np.array(color_near(rng, (60, 60, 80), 35), np.float32)
    img[: int(h * 0.05)] = np.array(color_near(rng, (40, 30, 25), 20))
    img[int(h * 0.05) : int(h * 0.14)] = skin
    img[int(h * 0.14) : int(h * 0.5)] = shirt
    img[int(h * 0.5) : int(h * 0.95)] = pants
    img[int(h * 0.95) :] = (25, 25, 25)
    img += grain((h, w), rng, 6)[:, :, None]
    return to_u8(img)


# --- sky ------------------------------------------------------------------------------


def sky_texture(rng: np.random.Generator, width: int = 1024, cloudiness: float = 0.5) -> F32:
    """Cloud cover on an equirectangular upper hemisphere (H, W) in [0, 1], row 0 = zenith."""
    h = width // 4
    n = fbm((h, width), rng, cells=10, octaves=6)
    # Seamless in azimuth: near the seam use a copy shifted by half a turn (continuous
    # there), in the middle the original; the weights change smoothly.
    a = np.abs(np.linspace(-1, 1, width, dtype=np.float32))[None, :]
    n = n * (1 - a) + np.roll(n, width // 2, axis=1) * a
    thresh = 0.35 - 0.6 * cloudiness
    return np.clip((n - thresh) * 3.0, 0.0, 1.0).astype(np.float32)
