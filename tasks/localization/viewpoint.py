"""How far a localized camera's viewpoint is from the viewpoints that matched it.

A frame's keypoint matches a site view's only when both see the surface from roughly the
same side: neither SIFT nor the learned descriptors survive a change of viewpoint much
beyond 60-80 deg, and none survives seeing a facade from behind. So for each inlier 3D
point the ray from the camera to it must lie near the ray from some view that observed
it. A camera localized facing the wrong way (a street that looks alike both ways) has its
inliers seen from the opposite side, about 180 deg from every observing view.

Points in the site's ENU frame (metres); angles in degrees.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def viewpoint_change_deg(
    camera_centre: FloatArray, xyz: FloatArray, observer_centres: Sequence[FloatArray]
) -> float:
    """Median over the points of the smallest angle (deg) between the ray from
    ``camera_centre`` (3,) to the point and the rays from the point's observers to it.

    ``xyz`` (N, 3) the points; ``observer_centres[i]`` (K_i, 3) the centres of the views
    that observed point i (points without observers are left out). NaN with no point."""
    angles: list[float] = []
    c = np.asarray(camera_centre, dtype=np.float64).reshape(3)
    for x, obs in zip(
        np.asarray(xyz, dtype=np.float64).reshape(-1, 3), observer_centres, strict=True
    ):
        o = np.asarray(obs, dtype=np.float64).reshape(-1, 3)
        if len(o) == 0:
            continue
        ray = x - c
        rays = x[None, :] - o
        cos = rays @ ray / (np.linalg.norm(rays, axis=1) * np.linalg.norm(ray) + 1e-12)
        angles.append(float(np.degrees(np.arccos(np.clip(cos.max(), -1.0, 1.0)))))
    return float(np.median(angles)) if angles else float("nan")


def observer_centres(reconstruction: Any, point3D_ids: NDArray[np.int64]) -> list[FloatArray]:
    """For each id, the projection centres (K, 3) of the registered images of the
    pycolmap ``reconstruction`` whose tracks hold that 3D point (empty where unknown)."""
    centres: dict[int, FloatArray] = {}
    out: list[FloatArray] = []
    for pid in (int(v) for v in np.asarray(point3D_ids, dtype=np.int64).ravel()):
        if not reconstruction.exists_point3D(pid):
            out.append(np.zeros((0, 3)))
            continue
        rows = []
        for el in reconstruction.point3D(pid).track.elements:
            iid = int(el.image_id)
            if iid not in centres:
                image = reconstruction.image(iid)
                centres[iid] = (
                    np.asarray(image.projection_center(), dtype=np.float64)
                    if image.has_pose
                    else np.full(3, np.nan)
                )
            if np.all(np.isfinite(centres[iid])):
                rows.append(centres[iid])
        out.append(np.asarray(rows, dtype=np.float64).reshape(-1, 3))
    return out
