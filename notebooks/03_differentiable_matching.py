# %% [markdown]
# # 3. Differentiable matching inside a larger JAX model
# **What this shows:** the matcher is a pure JAX function, so it composes with `jax.jit`,
# `jax.vmap` and `jax.grad`. We fine-tune one head of the model -- the refinement heatmap head --
# on a small batch of synthetic pairs with a *geometric* loss built from the matcher's outputs:
# the confidence-weighted reprojection error of the matches under the true homography. Gradients
# flow from the keypoints through the sub-pixel refinement into the head's parameters; the rest of
# the network is frozen. Everything is jitted and vmapped over the batch; the loss is plotted.

# %%
import sys
from pathlib import Path

sys.path.insert(0, str(Path.cwd()))
sys.path.insert(0, str(Path.cwd() / "notebooks"))
import jax
import jax.numpy as jnp
import numpy as np
import optax
from _common import BUNDLED, DATA, show
from flax import nnx

import adamatcher_jax as am
from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, list_images
from adamatcher_jax.viz import line_plot

# the small bundled model (a freshly initialised tiny network if this checkout has none): the
# point is the gradient path, which is the same for every preset
model = am.load_official(BUNDLED) if BUNDLED.exists() else am.AdaMatcher(am.tiny(), rngs=nnx.Rngs(0))
model.eval()
apply, (params, rest) = am.functional(model, differentiable=True)

# a batch of 2 synthetic pairs (256 x 256) with known homographies
src = SyntheticPairs(list_images(DATA / "natural"), SyntheticConfig(size=256, max_zoom=2.0), seed=7)
pairs = [src[i] for i in range(2)]
im0 = jnp.stack([p["image0"] for p in pairs])
im1 = jnp.stack([p["image1"] for p in pairs])
H = jnp.stack([p["H_0to1"] for p in pairs])

# %% [markdown]
# The trainable part: the parameters under `fine_module.heatmap_conv_*`; everything else is a
# constant of the loss.

# %%
flat = nnx.to_flat_state(params)
is_head = [any(str(k).startswith("heatmap_conv") for k in path) for path, _ in flat]
head = [v.get_value() for (path, v), h in zip(flat, is_head) if h]
print("trainable arrays:", sum(is_head), "of", len(flat), "| values:", sum(int(np.prod(x.shape)) for x in head))


def with_head(head_values):
    it = iter(head_values)
    new = [(path, v.replace(next(it)) if h else v) for (path, v), h in zip(flat, is_head)]
    return nnx.from_flat_state(new)


def reprojection_loss(head_values, im0, im1, H):
    def one(a, b, h):
        m = apply((with_head(head_values), rest), a, b)
        x = jnp.concatenate([m.keypoints0, jnp.ones_like(m.keypoints0[:, :1])], 1) @ h.T
        proj = x[:, :2] / x[:, 2:]
        err = jnp.sum((proj - m.keypoints1) ** 2, -1)
        w = m.confidence * m.valid * (err < 16.0)  # robust: only matches within 4 px count
        return jnp.sum(w * err) / jnp.maximum(jnp.sum(w), 1.0)

    return jnp.mean(jax.vmap(one)(im0, im1, H))


tx = optax.adam(3e-3)
opt = tx.init(head)


@jax.jit
def step(head_values, opt, im0, im1, H):
    loss, g = jax.value_and_grad(reprojection_loss)(head_values, im0, im1, H)
    up, opt = tx.update(g, opt, head_values)
    return optax.apply_updates(head_values, up), opt, loss


# %%
losses = []
for i in range(4):
    head, opt, loss = step(head, opt, im0, im1, H)
    losses.append(float(loss))
    print(f"step {i}: mean squared reprojection error {losses[-1]:.3f} px^2")
show(line_plot({"reprojection loss": (np.arange(len(losses)), losses)}, xlabel="step", ylabel="px^2"), "differentiable_loss.png")
assert np.all(np.isfinite(losses))
