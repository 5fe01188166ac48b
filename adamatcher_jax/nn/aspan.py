"""ASpanFormer's global-local attention (Chen et al., ECCV 2022) with static shapes, and its flow loss.

Global part: queries and keys / values average-pooled by `pool` (masked), softmax attention at
that reduced resolution, the message upsampled back (nearest). Local part: each `group` x `group`
block of queries shares one window in the other grid, centred on the flow-predicted position
(the mean of the block's flows) and spread by the predicted uncertainty: `samples` x `samples`
points at offsets (i - samples / 2 + 0.5) * span, span = max(2 sigma / samples, 1) cells with
sigma = radius * exp(log_var / 2), so a confident flow looks at a dense 8 x 8 neighbourhood and
an uncertain one at a wider, sparser one. Keys and values are sampled bilinearly (zero outside the
grid); a sample is valid when its nearest cell is inside the grid and valid. Every query then
attends (softmax) to its block's samples. The sampling positions are not differentiated (the
flow is trained by its own loss, as in ASpanFormer, which detaches it); keys and values are.

Conventions: q [Lq, H, D] on a row-major (hq, wq) grid, k / v [Lk, H, D] on (hk, wk), masks [L]
bool; flow [Lq, 2] (x, y) in the other grid's cell indices (cell (i, j) at x = j, y = i) and
log_var [Lq, 2]. Grid sides must be multiples of `pool` and of `group` (1/8 grids of images whose
sides are multiples of 32 are multiples of 4).

ASpanFormer itself also runs a middle level (both sides pooled by 2) and carries separate flow
features through its layers; here the two levels combine through the layer's projections, and the
flow head reads the layer's normalised query tokens (`adamatcher_jax.nn.attention.EncoderLayer`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..matching.refinement import bilinear
from .quadtree import NEG, masked_pool


def _softmax_attend(q, k, v, kmask):
    """q [..., L, H, D] over k, v [..., S, H, D] (kmask [..., S] or [..., L, S]) -> [..., L, H, D]."""
    s = jnp.einsum("...lhd,...shd->...hls", q, k) / q.shape[-1] ** 0.5
    m = kmask[..., None, None, :] if kmask.ndim == k.ndim - 2 else kmask[..., None, :, :]
    a = jax.nn.softmax(jnp.where(m, s, NEG), axis=-1)
    return jnp.einsum("...hls,...shd->...lhd", a, v)


def bilinear_sample(grid, m, pts):
    """grid [h, w, C], m [h, w] bool, pts [N, 2] (x, y) in cell indices -> (values [N, C] with
    zeros outside, valid [N]: the nearest cell is inside the grid and valid)."""
    h, w = m.shape
    x, y = pts[:, 0], pts[:, 1]
    nx, ny = jnp.round(x), jnp.round(y)
    inside = (nx >= 0) & (nx <= w - 1) & (ny >= 0) & (ny <= h - 1)
    near = (jnp.clip(ny, 0, h - 1) * w + jnp.clip(nx, 0, w - 1)).astype(jnp.int32)
    return bilinear(grid, x, y), inside & m.reshape(-1)[near]


def span_points(flow, log_var, q_hw, *, samples: int, radius: float, group: int):
    """Sample positions of each query block: [G, samples^2, 2] (x, y), G = (hq/group)(wq/group)."""
    hq, wq = q_hw
    sigma = jnp.exp(0.5 * log_var) * radius
    span = jnp.maximum(2.0 * sigma / samples, 1.0)

    def blocks(a):  # [Lq, 2] -> block means [G, 2]
        return a.reshape(hq // group, group, wq // group, group, 2).mean((1, 3)).reshape(-1, 2)

    centre, span = blocks(flow), blocks(span)
    r = jnp.arange(samples, dtype=flow.dtype) - samples / 2 + 0.5
    oy, ox = jnp.meshgrid(r, r, indexing="ij")
    offs = jnp.stack([ox.reshape(-1), oy.reshape(-1)], -1)  # [S^2, 2]
    return centre[:, None, :] + offs[None] * span[:, None, :]


def aspan_attention(q, k, v, q_hw, kv_hw, flow, log_var, q_mask=None, kv_mask=None, *, pool=4, samples=8, radius=5.0, group=2):
    """Global-local attention of one query grid over one key grid. Returns (global, local), each
    [Lq, H, D] (a masked query gets 0 in both); the layer merges them."""
    (hq, wq), (hk, wk) = q_hw, kv_hw
    lq, nh, d = q.shape
    for name, (a, b) in (("query", q_hw), ("key", kv_hw)):
        if a % pool or b % pool or a % group or b % group:
            raise ValueError(f"aspan_attention: the {name} grid {a}x{b} must have sides divisible by pool {pool} and group {group}")
    if hq * wq != lq or hk * wk != k.shape[0]:
        raise ValueError(f"aspan_attention: grids {q_hw} / {kv_hw} do not hold {lq} / {k.shape[0]} tokens")
    qm = jnp.ones((lq,), bool) if q_mask is None else q_mask
    km = jnp.ones((k.shape[0],), bool) if kv_mask is None else kv_mask
    qg, kg, vg = q.reshape(hq, wq, nh, d), k.reshape(hk, wk, nh, d), v.reshape(hk, wk, nh, d)
    qm2, km2 = qm.reshape(hq, wq), km.reshape(hk, wk)

    # global: both sides pooled, full attention, nearest upsampling
    qp, _ = masked_pool(qg, qm2, pool)
    kvp, kmp = masked_pool(jnp.concatenate([kg, vg], -1), km2, pool)
    g = _softmax_attend(qp.reshape(-1, nh, d), kvp[..., :d].reshape(-1, nh, d), kvp[..., d:].reshape(-1, nh, d), kmp.reshape(-1))
    g = g.reshape(hq // pool, wq // pool, nh, d)
    g = jnp.repeat(jnp.repeat(g, pool, axis=0), pool, axis=1).reshape(lq, nh, d)

    # local: a window per query block around its (stopped) flow
    pts = span_points(jax.lax.stop_gradient(flow), jax.lax.stop_gradient(log_var), q_hw, samples=samples, radius=radius, group=group)
    n_blocks, n_s = pts.shape[:2]
    kv_s, valid = bilinear_sample(jnp.concatenate([kg, vg], -1).reshape(hk, wk, -1), km2, pts.reshape(-1, 2))
    kv_s = kv_s.reshape(n_blocks, n_s, nh, 2 * d)
    valid = valid.reshape(n_blocks, n_s)
    qb = qg.reshape(hq // group, group, wq // group, group, nh, d).transpose(0, 2, 1, 3, 4, 5).reshape(n_blocks, group * group, nh, d)
    loc = _softmax_attend(qb, kv_s[..., :d], kv_s[..., d:], valid)
    loc = loc.reshape(hq // group, wq // group, group, group, nh, d).transpose(0, 2, 1, 3, 4, 5).reshape(lq, nh, d)
    keep = qm[:, None, None].astype(q.dtype)
    return g * keep, loc * keep


def decode_flow(raw, kv_hw):
    """The flow head's 4 outputs per token -> (flow [L, 2] in the other grid's cell indices,
    log_var [L, 2]): a sigmoid over the grid's extent (-0.5 .. side - 0.5), as ASpanFormer."""
    hk, wk = kv_hw
    ext = jnp.asarray([wk, hk], raw.dtype)
    return jax.nn.sigmoid(raw[..., :2]) * ext - 0.5, raw[..., 2:]


def flow_loss(flow, log_var, valid, target, w_other: int):
    """ASpanFormer's flow loss for one direction and layer: the Gaussian negative log-likelihood
    log_var + exp(-log_var) * (gt - flow)^2 per coordinate, averaged over the coordinates of the
    cells with a ground-truth match (`valid` [L], `target` [L]: the matched cell of the other
    image, whose (x, y) = (t % w, t // w) is the ground-truth flow). 0 without ground truth."""
    gt = jnp.stack([target % w_other, target // w_other], -1).astype(flow.dtype)
    nll = log_var + jnp.exp(-log_var) * (gt - flow) ** 2
    n = jnp.sum(valid)
    return jnp.sum(jnp.where(valid[:, None], nll, 0.0)) / jnp.maximum(2 * n, 1)
