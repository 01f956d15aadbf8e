"""The OpenCV camera model (``fx fy cx cy k1 k2 p1 p2``), as ``cv2.projectPoints`` and
COLMAP's ``OPENCV`` model define it. Pixel coordinates follow :mod:`planetcal.tasks.geo`
(pixel centres at +0.5, COLMAP's convention)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Image size in pixels, focal lengths and principal point in pixels, distortion unitless."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        vals = [self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2]
        if not np.isfinite(vals).all():
            raise ValueError(f"camera parameters must be finite, got {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    # --- constructors -----------------------------------------------------------

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, **dist: float) -> CameraIntrinsics:
        """A centred pinhole with horizontal field of view ``hfov_deg`` (0 < fov < 180)."""
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError(
                f"horizontal field of view must be in (0, 180) degrees, got {hfov_deg}"
            )
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, width / 2.0, height / 2.0, **dist)

    @classmethod
    def from_colmap_params(cls, width: int, height: int, params: ArrayLike) -> CameraIntrinsics:
        """From COLMAP ``OPENCV`` params ``[fx, fy, cx, cy, k1, k2, p1, p2]``."""
        p = [float(x) for x in np.asarray(params).ravel()]
        if len(p) != 8:
            raise ValueError(f"OPENCV params need 8 values, got {len(p)}")
        return cls(width, height, *p)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraIntrinsics:
        keys = ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
        return cls(**{k: d[k] for k in keys if k in d})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_(self, **changes: Any) -> CameraIntrinsics:
        return replace(self, **changes)

    # --- views --------------------------------------------------------------------

    @property
    def K(self) -> FloatArray:
        """Calibration matrix (3, 3) in our pixel convention (centres at +0.5)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_opencv(self) -> FloatArray:
        """Calibration matrix for OpenCV functions that put pixel centres on integers."""
        return np.array(
            [[self.fx, 0.0, self.cx - 0.5], [0.0, self.fy, self.cy - 0.5], [0.0, 0.0, 1.0]]
        )

    @property
    def dist_coeffs(self) -> FloatArray:
        """OpenCV ``distCoeffs`` (4,): k1, k2, p1, p2."""
        return np.array([self.k1, self.k2, self.p1, self.p2])

    @property
    def colmap_params(self) -> list[float]:
        return [self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2]

    @property
    def hfov_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(self.width / (2.0 * self.fx))))

    @property
    def has_distortion(self) -> bool:
        return any(v != 0.0 for v in (self.k1, self.k2, self.p1, self.p2))

    # --- the model ----------------------------------------------------------------

    def distort(self, xy: ArrayLike) -> FloatArray:
        """Normalized undistorted coordinates (N, 2) -> normalized distorted (N, 2)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        x, y = p[:, 0], p[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort(self, xy_distorted: ArrayLike, iterations: int = 30) -> FloatArray:
        """Normalized distorted (N, 2) -> normalized undistorted (N, 2), by Newton steps.

        Points with no undistorted preimage (beyond the fold-over radius) come back NaN.
        """
        pd = np.asarray(xy_distorted, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return pd.copy()
        k1, k2, p1, p2 = self.k1, self.k2, self.p1, self.p2
        xd, yd = pd[:, 0], pd[:, 1]
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            # distort() inline, on the coordinates apart: the same arithmetic, without the
            # (N, 2) stacks that took half of each step's time.
            r2 = x * x + y * y
            radial = 1.0 + k1 * r2 + k2 * r2 * r2
            dradial = k1 + 2.0 * k2 * r2  # d radial / d r2
            fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
            fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
            # Jacobian of distort at (x, y).
            j00 = radial + x * dradial * 2 * x + 2 * p1 * y + p2 * 6 * x
            j01 = x * dradial * 2 * y + 2 * p1 * x + p2 * 2 * y
            j10 = y * dradial * 2 * x + p1 * 2 * x + 2 * p2 * y
            j11 = radial + y * dradial * 2 * y + p1 * 6 * y + 2 * p2 * x
            det = j00 * j11 - j01 * j10
            det = np.where(np.abs(det) < 1e-12, np.nan, det)
            x = x - (j11 * fx - j01 * fy) / det
            y = y - (-j10 * fx + j00 * fy) / det
        p = np.stack([x, y], axis=-1)
        ok = np.linalg.norm(self.distort(p) - pd, axis=1) < 1e-9
        ok &= self._radial_increasing(np.sum(p * p, axis=1))
        p[~ok] = np.nan
        return p

    def _radial_increasing(self, r2: FloatArray) -> NDArray[np.bool_]:
        # d/dr [r (1 + k1 r^2 + k2 r^4)] = 1 + 3 k1 r^2 + 5 k2 r^4 > 0
        return np.asarray(1.0 + 3.0 * self.k1 * r2 + 5.0 * self.k2 * r2 * r2 > 0.0)

    def normalized_from_pixel(self, uv: ArrayLike) -> FloatArray:
        """Pixels (N, 2) -> normalized distorted coordinates (N, 2)."""
        p = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        return np.stack([(p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy], axis=-1)

    def pixel_from_normalized(self, xy: ArrayLike) -> FloatArray:
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.stack([p[:, 0] * self.fx + self.cx, p[:, 1] * self.fy + self.cy], axis=-1)

    def project(self, p_in_cam: ArrayLike) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Camera-frame points (N, 3) -> distorted pixels (N, 2) and a validity mask (N,).

        Valid means in front of the camera and inside the distortion's monotonic range,
        so the pixel is not a fold-over ghost of a point far outside the frame.
        """
        p = np.asarray(p_in_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        xy = p[:, :2] / zs[:, None]
        valid = front & self._radial_increasing(np.sum(xy * xy, axis=1))
        return self.pixel_from_normalized(self.distort(xy)), valid

    def ray_from_pixel(self, uv: ArrayLike) -> FloatArray:
        """Distorted pixels (N, 2) -> unit rays (N, 3) in the camera frame (NaN where none)."""
        xy = self.undistort(self.normalized_from_pixel(uv))
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def undistort_pixels(self, uv: ArrayLike) -> FloatArray:
        """Distorted pixels (N, 2) -> pixels of the same camera without distortion (N, 2)."""
        return self.pixel_from_normalized(self.undistort(self.normalized_from_pixel(uv)))

    def is_monotonic_in_frame(self, samples: int = 64) -> bool:
        """True if the radial map increases out to every frame corner (no fold-over inside)."""
        corners = np.array(
            [[0, 0], [self.width, 0], [0, self.height], [self.width, self.height]], float
        )
        border = np.concatenate(
            [
                np.stack([np.linspace(0, self.width, samples), np.zeros(samples)], 1),
                np.stack([np.linspace(0, self.width, samples), np.full(samples, self.height)], 1),
                np.stack([np.zeros(samples), np.linspace(0, self.height, samples)], 1),
                np.stack([np.full(samples, self.width), np.linspace(0, self.height, samples)], 1),
                corners,
            ]
        )
        und = self.undistort(self.normalized_from_pixel(border))
        return bool(np.isfinite(und).all())
