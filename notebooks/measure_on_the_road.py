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

from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.ground.measure import image_to_ground_homography, pixel_to_ground
from planetcal.tasks.ground.uncertainty import distance_estimates
from planetcal.tasks.record import CalibrationRecord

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
# The truth is written into a record of the same shape, so both are measured by the same
# code: `planetcal.tasks.ground.measure`.

# %%
record_path = os.environ.get("PLANETCAL_RECORD")
if record_path:
    rec = CalibrationRecord.from_row(json.loads(Path(record_path).read_text()))
    source = "planetcal's calibration"
else:
    origin = EnuFrame(site["origin"]["lat"], site["origin"]["lon"], site["origin"]["alt"])
    intr = camera["intrinsics"]
    qw, qx, qy, qz = camera["cam_from_ecef"]["qvec_wxyz"]
    tx, ty, tz = camera["cam_from_ecef"]["t"]
    (nx, ny, nz), d = site["road_plane_enu"]["normal"], site["road_plane_enu"]["d"]
    rec = CalibrationRecord(
        camera["camera_id"], "truth", "accepted", site_id=site["site_id"],
        width=intr["width"], height=intr["height"], fx=intr["fx"], fy=intr["fy"],
        cx=intr["cx"], cy=intr["cy"], k1=intr.get("k1", 0.0), k2=intr.get("k2", 0.0),
        p1=intr.get("p1", 0.0), p2=intr.get("p2", 0.0), qw=qw, qx=qx, qy=qy, qz=qz,
        tx=tx, ty=ty, tz=tz, plane_nx=nx, plane_ny=ny, plane_nz=nz, plane_d=d,
        enu_origin_lat=origin.lat_deg, enu_origin_lon=origin.lon_deg,
        enu_origin_alt=origin.alt_m,
    )  # fmt: skip
    source = "ground truth"
print(f"using {source}: fx={rec.fx:.1f} px")

# %% [markdown]
# ## Distances between marker pairs, by ray-plane intersection
#
# Each marker pixel (in the distorted frame, pixel centres at +0.5) is undistorted into a
# ray and intersected with the road plane; the error is |measured - true| / measured.
# A planetcal record also gives each distance's uncertainty from its sigmas.

# %%
errors = []
for pair in camera["marker_pairs"]:
    (est,) = distance_estimates(rec, np.array([pair["a_px"], pair["b_px"]]))
    errors.append(abs(est.distance_m - pair["distance_m"]) / est.distance_m)
    sigma = f" +- {est.sigma_m:.3f}" if est.sigma_m is not None else ""
    print(f"true {pair['distance_m']:7.3f} m   measured {est.distance_m:7.3f}{sigma} m")
errors_pct = 100.0 * np.array(errors)
print(f"median error {np.median(errors_pct):.2f} %, max {errors_pct.max():.2f} %")
if source == "ground truth":
    # The truth must measure its own markers to rounding.
    assert errors_pct.max() < 0.5, errors_pct

# %% [markdown]
# ## A virtual speed trap
#
# A vehicle seen at two pixels 0.5 s apart: its speed is the distance on the road between
# their road points over the time. The image-to-ground homography (a record's
# `ground_homography`, for undistorted pixels) gives the same east/north metres.

# %%
pair = camera["marker_pairs"][0]
a, b = pixel_to_ground(rec, np.array([pair["a_px"], pair["b_px"]]))
speed_kmh = float(np.linalg.norm(b - a) / 0.5 * 3.6)
print(f"a vehicle moving between these pixels in 0.5 s drives {speed_kmh:.1f} km/h")
H = image_to_ground_homography(rec)
print("image -> road homography (undistorted pixels -> east, north metres):")
print(np.array2string(H, precision=5))
