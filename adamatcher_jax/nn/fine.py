"""Fine module parameters and the per-match network (spec section 9).

`FineModule.refine` takes cells of both images for K match slots and returns the sub-pixel
offsets in the refined image. The heavy part (window attention and heatmap head) is applied
chunk by chunk; at inference only chunks that hold valid matches are computed (a while loop), in
differentiable mode every slot is refined in one static pass (reverse-mode friendly).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from ..matching import refinement
from .attention import EncoderLayer
from .layers import GroupNorm, conv, linear


class FineOutput(NamedTuple):
    """Refinement of K match slots.

    rel [K, 2]: expectation in [-1, 1] (x, y) of the refined image's heatmap.
    std [K]: sum of the x and y standard deviations of the heatmap.
    """

    rel: jax.Array
    std: jax.Array


class FinePair(NamedTuple):
    """What the refinement reads of one pair: the 1/2 feature maps f2_0 [H0/2, W0/2, C], f2_1, the
    coarse tokens y0 [L0, Cc], y1 (after the interaction module) and the 1/8 grid widths w0, w1."""

    f2_0: jax.Array
    f2_1: jax.Array
    y0: jax.Array
    y1: jax.Array
    w0: int
    w1: int


class FineIntermediates(NamedTuple):
    """Per-match tensors of the fine stage (for inspection and parity tests).

    win_query, win_other [K, 25, C]: raw 5x5 windows; merged_query, merged_other: after merge_feat;
    self_query, self_other: after the self layer; att_query, att_other: after the cross layer;
    aligned [K, c, c, C]; heatmap_logits, heatmap [K, c, c] on canvas c (zero beyond nW).
    """

    win_query: jax.Array
    win_other: jax.Array
    merged_query: jax.Array
    merged_other: jax.Array
    self_query: jax.Array
    self_other: jax.Array
    att_query: jax.Array
    att_other: jax.Array
    aligned: jax.Array
    heatmap_logits: jax.Array
    heatmap: jax.Array


class FeatureAttention(nnx.Module):
    def __init__(self, d: int, nhead: int, *, rngs: nnx.Rngs):
        self.layers = nnx.List([EncoderLayer(d, nhead, rngs=rngs), EncoderLayer(d, nhead, rngs=rngs)])


class FineModule(nnx.Module):
    def __init__(self, d_coarse: int, d: int, nhead: int, groups: int, *, rngs: nnx.Rngs):
        self.attention = FeatureAttention(d, nhead, rngs=rngs)
        self.down_proj = linear(d_coarse, d, bias=True, rngs=rngs)
        self.merge_feat = linear(2 * d, d, bias=True, rngs=rngs)
        self.heatmap_conv_0 = conv(d, d, 3, bias=True, rngs=rngs)
        self.heatmap_conv_1 = GroupNorm(groups, d)
        self.heatmap_conv_3 = conv(d, 1, 1, bias=True, rngs=rngs)

    def head(self, sim, mask):
        """Heatmap logits [K, c, c] from correlation maps [K, c, c, C] (mask: valid region)."""
        h = self.heatmap_conv_0(sim)
        h = jax.nn.relu(self.heatmap_conv_1(h, mask))
        return self.heatmap_conv_3(h)[..., 0]

    def merge(self, win, coarse_token):
        """merge_feat(cat([window, repeat(down_proj(token))])) computed without the repeat."""
        d = win.shape[-1]
        kernel = self.merge_feat.kernel[...]
        fc = self.down_proj(coarse_token)
        return win @ kernel[:d] + (fc @ kernel[d:] + self.merge_feat.bias[...])[:, None, :]

    def windows(self, pair: FinePair, cell0, cell1, direction, centres=None):
        """Merged windows of both images; returns (query, other) according to the direction.
        centres: None (windows at the cells' grid points) or (c0, c1), each [K, 2] (x, y) in
        1/2-resolution pixels: windows sampled there (`refinement.sample_windows`; the cells then
        only pick the coarse tokens). Used to refine another matcher's keypoints."""
        if centres is None:
            win0 = refinement.gather_windows(pair.f2_0, cell0, pair.w0)
            win1 = refinement.gather_windows(pair.f2_1, cell1, pair.w1)
        else:
            win0 = refinement.sample_windows(pair.f2_0, centres[0])
            win1 = refinement.sample_windows(pair.f2_1, centres[1])
        m0 = self.merge(win0, pair.y0[cell0])
        m1 = self.merge(win1, pair.y1[cell1])
        d1 = direction == 1
        q = jnp.where(d1, m1, m0)
        o = jnp.where(d1, m0, m1)
        return (jnp.where(d1, win1, win0), jnp.where(d1, win0, win1)), (q, o)

    def attend(self, q, o, *, short: bool = False):
        """Window self + cross attention; short: the forward-only contraction (`linear_attention`)."""
        sa, ca = self.attention.layers
        q = sa(q, q, short=short)
        o = sa(o, o, short=short)
        q_self, o_self = q, o
        q = ca(q, o, short=short)
        o = ca(o, q, short=short)  # sequential: uses the updated query
        return (q_self, o_self), (q, o)

    def chunk(self, pair: FinePair, cell0, cell1, direction, nw, canvas: int, *, short: bool = False, centres=None):
        _, (q, o) = self.windows(pair, cell0, cell1, direction, centres)
        _, (q, o) = self.attend(q, o, short=short)
        rel, std, *_ = refinement.heatmap_expectation(self.head, o, q[:, (refinement.WINDOW**2) // 2], nw, canvas)
        return rel, std

    def intermediates(self, pair: FinePair, cell0, cell1, direction, nw, canvas: int, *, short: bool = True):
        """Everything the fine stage computes for K slots (static canvas; for inspection/tests).
        short: the attention contraction of inference (True) or of training (False)."""
        (wq, wo), (q, o) = self.windows(pair, cell0, cell1, direction)
        (qs, os_), (qa, oa) = self.attend(q, o, short=short)
        centre = qa[:, (refinement.WINDOW**2) // 2]
        rel, std, heat, aligned, logits = refinement.heatmap_expectation(self.head, oa, centre, nw, canvas)
        inter = FineIntermediates(wq, wo, q, o, qs, os_, qa, oa, aligned, logits, heat)
        return FineOutput(rel, std), inter

    def refine(
        self,
        pair: FinePair,
        cell0,
        cell1,
        direction,
        scale,
        num_valid,
        *,
        canvas_sizes,
        chunk: int,
        differentiable: bool = False,
        batch_axis: str | None = None,
        centres=None,
    ) -> FineOutput:
        """Refine K slots. Slots [0, num_valid) must hold the valid matches (invalid ones follow).

        pair: `FinePair`; cell_i [K] int32; direction [] int32; scale [] f32.
        centres: optional (c0, c1) window centres [K, 2] in 1/2-resolution pixels (`windows`).
        batch_axis: name of an enclosing vmap over pairs; the canvas and the number of chunks are
        then the batch's maximum, so the switch and the loop stay unbatched (one canvas computed).
        """
        k = cell0.shape[0]
        nw = refinement.window_size(scale)
        n_chunks = -(-k // chunk)
        kp = n_chunks * chunk
        c0 = jnp.pad(cell0, (0, kp - k))
        c1 = jnp.pad(cell1, (0, kp - k))
        cen = None if centres is None else tuple(jnp.pad(c, ((0, kp - k), (0, 0))) for c in centres)

        def branch(canvas):
            def run():
                def body(state):
                    i, rel, std = state
                    s = i * chunk
                    cc0 = jax.lax.dynamic_slice(c0, (s,), (chunk,))
                    cc1 = jax.lax.dynamic_slice(c1, (s,), (chunk,))
                    ce = None if cen is None else tuple(jax.lax.dynamic_slice(c, (s, 0), (chunk, 2)) for c in cen)
                    r, d = self.chunk(pair, cc0, cc1, direction, nw, canvas, short=True, centres=ce)
                    rel = jax.lax.dynamic_update_slice(rel, r, (s, 0))
                    std = jax.lax.dynamic_update_slice(std, d, (s,))
                    return i + 1, rel, std

                needed = (num_valid + chunk - 1) // chunk
                if batch_axis is not None:
                    needed = jax.lax.pmax(needed, batch_axis)
                init = (jnp.int32(0), jnp.zeros((kp, 2), jnp.float32), jnp.zeros((kp,), jnp.float32))
                _, rel, std = jax.lax.while_loop(lambda st: st[0] < needed, body, init)
                return rel, std

            return run

        if differentiable:
            # One static pass on the largest canvas (exact for every nW, masked). The reverse pass of
            # a lax.switch over the canvases measured ~9x slower than this single branch on CPU
            # (tiny preset, 307 rows at nW = 15: 3.9 s vs 0.44 s), so training does not switch.
            rel, std = self.chunk(pair, c0, c1, direction, nw, canvas_sizes[-1], centres=cen)
            return FineOutput(rel[:k], std[:k])
        branches = [branch(c) for c in canvas_sizes]
        idx = refinement.canvas_index(nw, canvas_sizes)
        if batch_axis is not None:
            idx = jax.lax.pmax(idx, batch_axis)
        rel, std = jax.lax.switch(idx, branches)
        return FineOutput(rel[:k], std[:k])
