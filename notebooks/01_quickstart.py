# %% [markdown]
# # 1. Quick start: match two real images
# **What this shows:** load a model (the bundled default model, or converted official weights),
# match a real homography pair from `shared/data`, draw the matches and the predicted co-visible
# areas, estimate the homography with OpenCV and measure its error against the ground truth.
# Runs on CPU in well under a minute; no network.

# %%
import sys
from pathlib import Path

sys.path.insert(0, str(Path.cwd()))  # notebooks/_common.py when run from notebooks/
sys.path.insert(0, str(Path.cwd() / "notebooks"))
import numpy as np
from _common import DATA, default_weights, show

import adamatcher_jax as am
from adamatcher_jax.evaluation import metrics as M
from adamatcher_jax.evaluation.pipelines import homography_index

weights = default_weights()
matcher = am.Matcher.from_weights(weights)
print("model:", weights.name, "| preset dims:", matcher.model.cfg.block_dims)

# %% [markdown]
# Pick a pair with known homography (Oxford "boat": zoom + rotation). Images are resized so that
# the longest side is 320 px and padded to a square (the official protocol uses 832).

# %%
pair = [p for p in homography_index(DATA) if p.id.startswith("oxford_boat/1-2")][0]
rgb0 = am.io.read_image(pair.image0)
rgb1 = am.io.read_image(pair.image1)
res = matcher.match(rgb0, rgb1, resize=320)
print(f"{len(res.keypoints0)} matches, direction {res.direction}, estimated scale {res.scale:.2f}, {res.seconds:.2f} s")

# %%
pic = res.draw(rgb0, rgb1)
show(pic, "quickstart_matches.png")

# %% [markdown]
# Homography from the matches (RANSAC, 3 px) and the mean corner error against the ground truth.

# %%
H = M.estimate_homography(res.keypoints0, res.keypoints1, 3.0)
err = M.corner_error(H, pair.H_0to1, rgb0.shape[:2])
mma = M.mma(res.keypoints0, res.keypoints1, pair.H_0to1, thresholds=(1, 3, 5))
print(f"corner error {err:.2f} px; MMA@1/3/5 px = {mma['mma@1']:.2f} / {mma['mma@3']:.2f} / {mma['mma@5']:.2f}")
assert np.isfinite(res.keypoints0).all()
