"""The camera's response: linear radiance from :mod:`.render` to 8-bit sRGB pixels, with
exposure, white balance, sensor noise and a soft highlight roll-off, and the split of the
noise draws that lets a worker process convert an image with the parent's random stream.
"""

from __future__ import annotations

import copy

import numpy as np
from numpy.typing import NDArray

from planetcal.tasks.simulate.render import Lighting

F32 = NDArray[np.float32]

# The conversion to 8 bits runs on bands of this many rows, and the noise that skip_noise
# passes over is drawn in pieces of this many values: the element-wise numpy temporaries
# then stay in the CPU cache. Neither changes a value (the operations are element-wise, and
# drawing in pieces consumes the same stream as one call).
_SRGB_ROWS = 64
_NOISE_PIECE = 1 << 18

# Roll-off normaliser 1 - exp(-1.6) as a float64 scalar: dividing the float32 image by it
# promotes the rest of the conversion to float64, and the worlds' bytes depend on that.
_ROLLOFF = 1.0 - np.exp(-1.6)


def to_srgb8(
    img: F32, lighting: Lighting, rng: np.random.Generator | None = None, noise_sigma: float = 0.0
) -> NDArray[np.uint8]:
    """Exposure, white balance, optional sensor noise (in 8-bit units) and gamma: linear RGB
    (H, W, 3) -> uint8 (H, W, 3).

    Works on bands of rows with in-place operations (the whole-image float64 temporaries
    cost more in memory traffic than the arithmetic). The noise is drawn band by band in
    row-major order, which is the same stream as one ``standard_normal((H, W, 3))`` call, so
    the bytes match the whole-image formula exactly; :func:`skip_noise` mirrors the draws."""
    gain = (lighting.exposure * np.asarray(lighting.white_balance, np.float32))[None, None]
    noisy = rng is not None and noise_sigma > 0
    res = np.empty(img.shape, np.uint8)
    for r0 in range(0, img.shape[0], _SRGB_ROWS):
        x = img[r0 : r0 + _SRGB_ROWS] * gain
        np.clip(x, 0.0, None, out=x)
        np.sqrt(x, out=x)  # linear -> display (gamma 2, matches the albedo decode)
        np.multiply(x, -1.6, out=x)  # soft highlight roll-off: 1 - exp(-1.6 x), normalised
        np.exp(x, out=x)
        np.subtract(1.0, x, out=x)
        out = x / _ROLLOFF
        out *= 255.0
        if noisy:
            assert rng is not None
            # Shot noise grows with signal, read noise is constant.
            n = rng.standard_normal(out.shape).astype(np.float32)
            s = np.clip(out, 0, 255)
            s /= 255.0
            np.sqrt(s, out=s)
            s *= 0.5
            s += 0.5
            s *= noise_sigma
            s *= n
            out += s
        out += 0.5
        np.clip(out, 0, 255, out=out)
        res[r0 : r0 + _SRGB_ROWS] = out
    return res


def skip_noise(
    rng: np.random.Generator, shape: tuple[int, ...], noise_sigma: float
) -> np.random.Generator | None:
    """Split off the sensor-noise draws of ``to_srgb8(img, light, rng, noise_sigma)`` for an
    image of ``shape`` (H, W, 3), to convert that image elsewhere (a worker process).

    Returns a copy of ``rng`` in its current state (pass it to :func:`to_srgb8` in place of
    ``rng``) and advances ``rng`` past exactly the draws that call would make, so the
    caller's later draws, and hence the whole world, stay what they are in serial order.
    None (and ``rng`` untouched) when ``noise_sigma`` <= 0: to_srgb8 then draws nothing."""
    if noise_sigma <= 0:
        return None
    twin = copy.deepcopy(rng)
    n = int(np.prod(shape))
    buf = np.empty(min(n, _NOISE_PIECE), np.float64)
    # Drawing in pieces consumes the same stream as one call of the full size.
    for s in range(0, n, len(buf)):
        rng.standard_normal(out=buf[: min(len(buf), n - s)])
    return twin
