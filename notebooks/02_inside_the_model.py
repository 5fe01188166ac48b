# %% [markdown]
# # 2. Inside the model: every stage of one pair
# **What this shows:** the intermediate results of AdaMatcher on one pair, tied to the paper:
# co-visibility scores (Sec. 3.2, CFI + co-visible area segmentation), the two probability
# matrices P0/P1 and the patch-level overlap scores (Sec. 3.3, adaptive assignment), the estimated
# scale and the many-to-one assignments, and the refinement heatmaps of the scale-aligned
# sub-pixel stage (Sec. 3.4).

# %%
import sys
from pathlib import Path

sys.path.insert(0, str(Path.cwd()))
sys.path.insert(0, str(Path.cwd() / "notebooks"))
import numpy as np
from _common import DATA, FIXTURE_WEIGHTS, default_weights, show

import adamatcher_jax as am
from adamatcher_jax.evaluation.pipelines import homography_index
from adamatcher_jax.viz import line_plot

# the official architecture (parity-fixture weights) when available: the bundled tiny model is
# trained too briefly to produce many confident matches
model = am.load_official(FIXTURE_WEIGHTS if FIXTURE_WEIGHTS.exists() else default_weights())
pair = [p for p in homography_index(DATA) if p.id.startswith("oxford_boat/1-3")][0]
p0 = am.io.prepare(am.io.read_image(pair.image0), 256)
p1 = am.io.prepare(am.io.read_image(pair.image1), 256)
matches, inter = model(p0.image, p1.image, p0.mask, p1.mask, p0.scale, p1.scale, return_intermediates=True)

# %% [markdown]
# **Co-visible area segmentation.** Probability that each 1/8 cell is visible in the other image.

# %%
import cv2


def heat(x, side=256):
    x = np.asarray(x, np.float32)
    x = (255 * (x - x.min()) / max(x.max() - x.min(), 1e-9)).astype(np.uint8)
    return cv2.cvtColor(
        cv2.applyColorMap(cv2.resize(x, (side, side), interpolation=cv2.INTER_NEAREST), cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB
    )


show(np.concatenate([heat(inter.interaction.cas0), heat(inter.interaction.cas1)], 1), "inside_covisibility.png")

# %% [markdown]
# **Adaptive assignment.** P1 = softmax over image-0 cells (where each image-1 cell lies), P0 the
# other way; the overlap scores s0/s1 count cells captured per co-visible 1/32 patch and give the
# direction and the scale between the images.

# %%
c = inter.coarse
print("P1", c.scores.p1.shape, "max", float(c.scores.p1.max()), "| P0", c.scores.p0.shape)
print(
    f"overlap scores s0 = {float(c.overlap0):.2f}, s1 = {float(c.overlap1):.2f}; direction {int(c.direction)}, scale {float(c.scale):.3f}"
)
valid = np.asarray(matches.valid)
partners = np.asarray(matches.cell0 if int(c.direction) == 1 else matches.cell1)[valid]
counts = np.bincount(partners)
counts = counts[counts > 0]
print(f"{valid.sum()} matches; a refined-image cell receives up to {counts.max()} query cells (many-to-one), mean {counts.mean():.2f}")
show(
    line_plot(
        {"cells per partner": (np.arange(1, counts.max() + 1), [np.sum(counts == k) for k in range(1, counts.max() + 1)])},
        xlabel="query cells per partner cell",
        ylabel="count",
    ),
    "inside_many_to_one.png",
)

# %% [markdown]
# **Scale-aligned refinement.** For the first matches: the heatmap over the (possibly upsampled)
# window of the refined image, and its expectation (the sub-pixel offset).

# %%
from adamatcher_jax.matching import refinement as R
from adamatcher_jax.nn.fine import FinePair

s = inter.slots
k = 4
nw = R.window_size(c.scale)
canvas = int(max(model.cfg.fine_canvas_sizes[R.canvas_index(nw, model.cfg.fine_canvas_sizes)], 5))
pair = FinePair(
    inter.features.f2_0, inter.features.f2_1, inter.interaction.y0, inter.interaction.y1, p0.image.shape[1] // 8, p1.image.shape[1] // 8
)
_, fi = model.fine_module.intermediates(pair, s.cell0[:k], s.cell1[:k], c.direction, nw, canvas)
print("window side nW =", int(nw), "| offsets:", np.round(np.asarray(inter.fine.rel[:k]), 3).tolist())
show(np.concatenate([heat(fi.heatmap[i, : int(nw), : int(nw)], 128) for i in range(k)], 1), "inside_heatmaps.png")
