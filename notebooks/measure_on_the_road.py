# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Measuring on the road with a calibrated camera
#
# What a calibration is for: distances and speeds on the road from pixels. This notebook
# takes a synthetic world (whose every camera's truth is known), reads the calibration of
# its first camera, and measures the world's marker pairs (pairs of road-marking points
# whose true distance is known) by casting the pixels' rays onto the road plane, as the
# paper's ground-distance metric does.
#
# Set `PLANETCAL_WORLD` to a world written by `planetcal synth` (default `build/demo/world`,
# which `make demo` writes), and optionally `PLANETCAL_RECORD` to that camera's
# calibration record (`OUT/<camera_id>.json`, written by `planetcal calibrate`). Without a
# record the notebook uses the camera's ground truth, which must measure its own markers
# exactly.

# %%
import json
import os
from pathlib import Path

import numpy as np

from planetcal.tasks.camera import CameraIntrinsics
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.ground.homography import ground_homography, ground_points
from planetcal.tasks.record import CalibrationRecord, pose_from_record

world = Path(os.environ.get("PLANETCAL_WORLD", "build/demo/world"))
truth = json.loads((world / "ground_truth.json").read_text())
camera = truth["cameras"][0]
site = next(s for s in truth["sites"] if s["site_id"] == camera["site_id"])
print(f"camera {camera['camera_id']} at site {site['site_id']} ({site['kind']})")

# %% [markdown]
# ## The calibration: a record from planetcal, or the truth
#
# A record stores the pose as `cam_from_ecef`; the road plane and every measurement live
# in the site's local ENU frame (east, north, up metres), whose anchor the record carries.

# %%
record_path = os.environ.get("PLANETCAL_RECORD")
if record_path:
    rec = CalibrationRecord.from_row(json.loads(Path(record_path).read_text()))
    intr = CameraIntrinsics(
        rec.width, rec.height, rec.fx, rec.fy, rec.cx, rec.cy, rec.k1, rec.k2, rec.p1, rec.p2
    )
    R_ecef, t_ecef = pose_from_record(rec)
    frame = EnuFrame(rec.enu_origin_lat, rec.enu_origin_lon, rec.enu_origin_alt)
    R, t = frame.cam_from_enu(R_ecef, t_ecef)
    normal = np.array([rec.plane_nx, rec.plane_ny, rec.plane_nz])
    d = float(rec.plane_d)
    source = "planetcal's calibration"
else:
    intr = CameraIntrinsics.from_dict(camera["intrinsics"])
    R = np.array(camera["cam_from_enu"]["R"])
    t = np.array(camera["cam_from_enu"]["t"])
    normal = np.array(site["road_plane_enu"]["normal"])
    d = float(site["road_plane_enu"]["d"])
    source = "ground truth"
print(f"using {source}: fx={intr.fx:.1f} px, hfov={intr.hfov_deg:.1f} deg")

# %% [markdown]
# ## Distances between marker pairs, by ray-plane intersection
#
# Each marker pixel (in the distorted frame, pixel centres at +0.5) is undistorted into a
# ray and intersected with the road plane; the error is |measured - true| / measured.

# %%
errors = []
for pair in camera["marker_pairs"]:
    a, b = ground_points(intr, R, t, normal, d, np.array([pair["a_px"], pair["b_px"]]))
    measured = float(np.linalg.norm(a - b))
    errors.append(abs(measured - pair["distance_m"]) / measured)
    print(f"true {pair['distance_m']:7.3f} m   measured {measured:7.3f} m")
errors_pct = 100.0 * np.array(errors)
print(f"median error {np.median(errors_pct):.2f} %, max {errors_pct.max():.2f} %")
if source == "ground truth":
    # The truth must measure its own markers to rounding.
    assert errors_pct.max() < 0.5, errors_pct

# %% [markdown]
# ## A virtual speed trap
#
# A vehicle seen at two pixels 0.5 s apart. The image-to-ground homography (a record's
# `ground_homography`) maps undistorted pixels to east/north metres on the road, so a
# speed follows from two detections and their times.

# %%
H = ground_homography(intr, R, t, normal, d)
uv = intr.undistort_pixels(
    np.array([camera["marker_pairs"][0]["a_px"], camera["marker_pairs"][0]["b_px"]])
)
en = (H @ np.c_[uv, np.ones(2)].T).T
en = en[:, :2] / en[:, 2:]
speed_kmh = float(np.linalg.norm(en[1] - en[0]) / 0.5 * 3.6)
print(f"a vehicle moving between these pixels in 0.5 s drives {speed_kmh:.1f} km/h")
