# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Traffic on the road plane: a speed trap and an activity heatmap
#
# Why calibrate a traffic camera: to measure its traffic. This notebook renders a short
# synthetic clip of one camera of a synthetic world (vehicles whose every position and
# speed is known), measures it as `planetcal traffic measure` does (background
# subtraction, ByteTrack, ground contact points lifted onto the road plane through the
# calibration, speed at a trap line) and shows the trap, the speed histogram and the
# heatmap, with the speeds against the truth.
#
# Set `PLANETCAL_WORLD` to a world written by `planetcal synth` (default `build/demo/world`,
# which `make demo` writes) and optionally `PLANETCAL_CAMERA` (default: the tiny world's
# camera along its main road, the road with moving traffic) and `PLANETCAL_TRAFFIC_OUT`
# (default: a temporary folder). The calibration is the clip's true one, so the speed
# errors are the tracking floor; `planetcal traffic measure --db` measures with a
# planetcal calibration instead.

# %%
import json
import os
import tempfile
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from planetcal.tasks.ground.measure import ground_to_pixel
from planetcal.tasks.simulate.traffic import TrafficConfig as ClipConfig
from planetcal.tasks.simulate.traffic_video import render_traffic
from planetcal.tasks.traffic.config import TrafficConfig
from planetcal.tasks.traffic.measure import measure_traffic
from planetcal.tasks.traffic.truth import score_crossings, truth_record_of_clip, truth_trap_specs

world = Path(os.environ.get("PLANETCAL_WORLD", "build/demo/world"))
camera = os.environ.get("PLANETCAL_CAMERA", "s00-nairobi-cam01")
out = Path(os.environ.get("PLANETCAL_TRAFFIC_OUT") or tempfile.mkdtemp(prefix="traffic-"))

# %% [markdown]
# ## A clip with its ground truth
# Eight seconds at 25 fps, 480 pixels wide, as JPEG frames.

# %%
clip_dir = out / "clip"
if not (clip_dir / "clip.json").is_file():
    cfg = ClipConfig(seed=1, fps=25.0, duration_s=8.0, width=480, container="frames")
    render_traffic(world, camera, clip_dir, cfg)
meta = json.loads((clip_dir / "clip.json").read_text())
print(f"{meta['camera_id']}: {meta['n_frames']} frames {meta['width']}x{meta['height']}")

# %% [markdown]
# ## Measure it
# The clip's true traps (two lines across the carriageway) are the speed traps.

# %%
rec = truth_record_of_clip(clip_dir)
result = measure_traffic(str(clip_dir / "frames"), rec, out / "measured", TrafficConfig(),
                         truth_trap_specs(clip_dir))  # fmt: skip
score = score_crossings(result.crossings, result.tracks, clip_dir)
for m, _, true_speed in score.pairs:
    print(f"trap {m.trap_id} at {m.t_s:5.2f} s: {m.speed_mps * 3.6:5.1f} km/h "
          f"(true {true_speed * 3.6:5.1f}, {100 * (m.speed_mps / true_speed - 1):+.2f} %)")  # fmt: skip
print(json.dumps(score.to_dict(), indent=1))
assert score.false == 0 and score.doubles == 0 and score.parked == 0
assert score.matched and float(np.median(score.rel_error)) < 0.01

# %% [markdown]
# ## The trap and the tracks over the frame

# %%
frame = cv2.imread(str(sorted((clip_dir / "frames").glob("*.jpg"))[meta["n_frames"] // 2]))
fig, ax = plt.subplots(figsize=(8, 4.5))
ax.imshow(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
for g in result.tracks:
    ax.plot(g.uv[:, 0], g.uv[:, 1], "-", lw=1.5)
for t in result.traps:
    ends = np.array([[*t.a_en, 0.0], [*t.b_en, 0.0]])
    uv = ground_to_pixel(rec, ends)
    ax.plot(uv[:, 0], uv[:, 1], "c-", lw=3)
    ax.text(uv[0, 0], uv[0, 1], t.trap_id, color="c")
ax.set_axis_off()
ax.set_title("contact points of the tracks (lines) and the traps (cyan)")
plt.close(fig)

# %% [markdown]
# ## Speed histogram and heatmap

# %%
fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4))
a0.hist([c.speed_mps * 3.6 for c in result.crossings], bins=10, color="#3b6ea5")
a0.set_xlabel("speed at the traps (km/h)")
a0.set_ylabel("crossings")
heat = cv2.imread(str(result.files["heatmap_birdseye"]))
a1.imshow(cv2.cvtColor(heat, cv2.COLOR_BGR2RGB))
a1.set_axis_off()
a1.set_title("activity (bird's-eye, 0 none to 1 busiest cell)")
plt.close(fig)
print({k: str(v) for k, v in result.files.items()})
