"""QuadTree attention, variant B (Tang et al., ICLR 2022), with static shapes and masks.

Queries, keys and values of the finest level are average-pooled into a pyramid (2x2 per level).
At the coarsest level every query attends to every key (softmax). At each finer level a query
attends only to the 4 children of each of the top-K keys its parent query selected at the level
above (softmax over those 4K candidates), and selects its own top-K among them for the next level.
The message of every level is upsampled to the finest grid (nearest) and the levels are combined
with softmax-normalised weights (learned in the layer; coarsest level first and initialised
N(0, 1), as the original `QTAttB.weight`, so that QuadTree-LoFTR weights map one to one). K is fixed per level, so every shape is
static; the selection is not differentiated (top-K indices), the scores and values are.

Conventions: q [Lq, H, D] on a (hq, wq) row-major grid, k / v [Lk, H, D] on (hk, wk); masks [L]
bool. Masked keys get no weight; a pooled token averages its valid children and is valid when any
child is; grids whose sides are not multiples of 2^(levels-1) are padded with masked tokens. A
masked query gets 0. Leading batch axes are vmapped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from jax import lax

from .layers import layer_norm, linear

NEG = -1e30  # logit of a masked key (finite: a query with no valid key gets a uniform, not NaN, row)


def masked_pool(x, m, f: int = 2):
    """f x f average of the valid tokens. x [h, w, ...], m [h, w] bool -> ([h/f, w/f, ...], mask):
    a pooled token is valid when any of its children is."""
    if f == 1:
        return x, m
    h, w = m.shape
    mf = m.astype(x.dtype).reshape(h // f, f, w // f, f)
    extra = (None,) * (x.ndim - 2)
    count = mf.sum((1, 3))
    total = (x.reshape(h // f, f, w // f, f, *x.shape[2:]) * mf[(...,) + extra]).sum((1, 3))
    return total / jnp.maximum(count, 1.0)[(...,) + extra], count > 0


def _pad_grid(x, m, hw, mult):
    h, w = hw
    ph, pw = -h % mult, -w % mult
    x = x.reshape(h, w, *x.shape[1:])
    m = jnp.ones((h, w), bool) if m is None else m.reshape(h, w)
    if ph or pw:
        x = jnp.pad(x, [(0, ph), (0, pw)] + [(0, 0)] * (x.ndim - 2))
        m = jnp.pad(m, [(0, ph), (0, pw)])
    return x, m


def pyramid(x, m, levels: int):
    """[(x, m)] finest first: x [h, w, H, D] pooled 2x2 per level."""
    out = [(x, m)]
    for _ in range(levels - 1):
        out.append(masked_pool(*out[-1]))
    return out


def level_topk(topk: tuple[int, ...], n_keys: list[int]) -> list[int]:
    """The K actually used per selecting level (coarsest first), clamped to the candidates there:
    all keys at the coarsest level, 4 x the previous K below it."""
    ks, cand = [], n_keys[-1]
    for i, k in enumerate(topk):
        ks.append(min(k, cand))
        cand = min(4 * ks[-1], n_keys[-2 - i])
    return ks


def quadtree_attention(q, k, v, q_hw, kv_hw, q_mask=None, kv_mask=None, *, topk=(16, 8), level_weights=None):
    """QuadTree-B attention. topk: keys kept per level, coarsest first (len + 1 levels; the
    official LoFTR setting is (16, 8) with 3 levels). level_weights [levels], coarsest level first
    as the original's `QTAttB.weight`: logits of the level combination (None: equal weights).
    Returns [..., Lq, H, D]."""
    return quadtree_levels(q, k, v, q_hw, kv_hw, q_mask, kv_mask, topk=topk, level_weights=level_weights)[0]


def quadtree_levels(q, k, v, q_hw, kv_hw, q_mask=None, kv_mask=None, *, topk=(16, 8), level_weights=None):
    """`quadtree_attention` with its intermediates: (output [..., Lq, H, D], the level messages
    coarsest first [..., h_l, w_l, H, D] on the padded grids, and the top-K selections of the
    selecting levels, coarsest first, [..., H, L_l, K_l]: for each query of level l the keys it
    keeps, as flat raster indices into level l's (padded) key grid)."""
    if q.ndim > 3:
        lead = q.shape[:-3]
        fn = lambda *a: quadtree_levels(*a[:3], q_hw, kv_hw, *a[3:], topk=topk, level_weights=level_weights)  # noqa: E731
        flat = lambda x: None if x is None else x.reshape(-1, *x.shape[len(lead) :])  # noqa: E731
        out = jax.vmap(fn, in_axes=(0, 0, 0, None if q_mask is None else 0, None if kv_mask is None else 0))(
            flat(q), flat(k), flat(v), flat(q_mask), flat(kv_mask)
        )
        return jax.tree.map(lambda x: x.reshape(*lead, *x.shape[1:]), out)
    levels = len(topk) + 1
    mult = 2 ** (levels - 1)
    (hq, wq), (hk, wk) = q_hw, kv_hw
    if hq * wq != q.shape[0] or hk * wk != k.shape[0]:
        raise ValueError(f"quadtree_attention: grids {q_hw} / {kv_hw} do not hold {q.shape[0]} / {k.shape[0]} tokens")
    _, nh, d = q.shape
    scale = 1.0 / d**0.5
    qg, qm = _pad_grid(q, q_mask, q_hw, mult)
    kg, km = _pad_grid(k, kv_mask, kv_hw, mult)
    vg, _ = _pad_grid(v, kv_mask, kv_hw, mult)
    qp = pyramid(qg, qm, levels)
    kp = pyramid(jnp.concatenate([kg, vg], -1), km, levels)  # keys and values pool together
    n_keys = [x.shape[0] * x.shape[1] for x, _ in kp]
    ks = level_topk(tuple(topk), n_keys)

    messages, selected = [], []
    idx = None  # [H, Lq_level, K] key indices at the level above
    for lev in range(levels - 1, -1, -1):
        (ql, _), (kvl, kml) = qp[lev], kp[lev]
        qh, qw = ql.shape[:2]
        kh, kw_ = kml.shape
        qt = ql.reshape(qh * qw, nh, d)
        kl = kvl[..., :d].reshape(kh * kw_, nh, d)
        vl = kvl[..., d:].reshape(kh * kw_, nh, d)
        kmask = kml.reshape(-1)
        if idx is None:  # coarsest: every key
            s = jnp.einsum("lhd,shd->hls", qt, kl) * scale
            s = jnp.where(kmask[None, None, :], s, NEG)
            a = jax.nn.softmax(s, axis=-1)
            msg = jnp.einsum("hls,shd->lhd", a, vl)
            cand = None
        else:
            # the parent of query (y, x) is (y // 2, x // 2) one level up; its keys' children here
            pw_ = qw // 2
            yy, xx = jnp.meshgrid(jnp.arange(qh), jnp.arange(qw), indexing="ij")
            parent = ((yy // 2) * pw_ + xx // 2).reshape(-1)
            pidx = idx[:, parent]  # [H, L, K] keys one level up (width kw_ // 2)
            py, px = pidx // (kw_ // 2), pidx % (kw_ // 2)
            kids = [(2 * py + dy) * kw_ + 2 * px + dx for dy in (0, 1) for dx in (0, 1)]
            cand = jnp.stack(kids, -1).reshape(nh, qh * qw, -1)  # [H, L, 4K]
            kk = jnp.take_along_axis(jnp.swapaxes(kl, 0, 1), cand.reshape(nh, -1)[..., None], axis=1).reshape(*cand.shape, d)
            vv = jnp.take_along_axis(jnp.swapaxes(vl, 0, 1), cand.reshape(nh, -1)[..., None], axis=1).reshape(*cand.shape, d)
            s = jnp.einsum("lhd,hlkd->hlk", qt, kk) * scale
            s = jnp.where(kmask[cand], s, NEG)
            a = jax.nn.softmax(s, axis=-1)
            msg = jnp.einsum("hlk,hlkd->lhd", a, vv)
        messages.append(msg.reshape(qh, qw, nh, d))
        if lev > 0:
            kk_ = ks[levels - 1 - lev]
            _, top = lax.top_k(lax.stop_gradient(a), kk_)  # [H, L, K] positions among the candidates
            idx = top if cand is None else jnp.take_along_axis(cand, top, axis=-1)
            selected.append(idx)

    w = jnp.full((levels,), 1.0 / levels, q.dtype) if level_weights is None else jax.nn.softmax(level_weights).astype(q.dtype)
    out = 0.0
    for i, msg in enumerate(messages):  # coarsest first, as the weights
        f = 2 ** (levels - 1 - i)
        up = jnp.repeat(jnp.repeat(msg, f, axis=0), f, axis=1) if f > 1 else msg
        out = out + w[i] * up
    out = out[:hq, :wq].reshape(hq * wq, nh, d)
    if q_mask is not None:
        out = out * q_mask[:, None, None].astype(out.dtype)
    return out, messages, selected


class _LevelWeights(nnx.Module):
    """`QTAttB`'s only parameter, `weight` [levels] (coarsest first, N(0, 1))."""

    def __init__(self, levels: int, *, rngs: nnx.Rngs):
        self.weight = nnx.Param(jax.random.normal(rngs.params(), (levels,), jnp.float32))


class QuadtreeAttentionModule(nnx.Module):
    """QuadTree-LoFTR's `QuadtreeAttention`: q / k / v projections without bias, QTAttB, an
    output Linear with bias. Parameter names follow the original (`py_att.weight`, `proj`)."""

    def __init__(self, d: int, nhead: int, topk: tuple[int, ...], *, rngs: nnx.Rngs):
        self.nhead, self.topk = nhead, tuple(topk)
        self.q_proj = linear(d, d, rngs=rngs)
        self.k_proj = linear(d, d, rngs=rngs)
        self.v_proj = linear(d, d, rngs=rngs)
        self.py_att = _LevelWeights(len(self.topk) + 1, rngs=rngs)
        self.proj = linear(d, d, bias=True, rngs=rngs)

    def __call__(self, x, target, q_hw, kv_hw, x_mask=None, target_mask=None):
        def heads(t):
            return t.reshape(*t.shape[:-1], self.nhead, -1)

        o = quadtree_attention(
            heads(self.q_proj(x)), heads(self.k_proj(target)), heads(self.v_proj(target)), q_hw, kv_hw, x_mask, target_mask,
            topk=self.topk, level_weights=self.py_att.weight[...],
        )  # fmt: skip
        return self.proj(o.reshape(*o.shape[:-2], -1))


class QuadtreeBlock(nnx.Module):
    """QuadTree-LoFTR's coarse layer (`QuadtreeBlock`): x + attn(norm1(x), norm1(target)), then
    x + mlp(norm2(x)) with mlp = fc2(GELU(depth-wise 3x3 conv(ReLU(fc1(.))))) at 4x width. The
    LoFTR interaction with attention="quadtree" is made of these, so QuadTree-LoFTR's
    `loftr_coarse` weights load into it (`convert.load_quadtree_loftr`). Unlike the original,
    masks are honoured (the original ignores them) and the two grids may differ in size."""

    def __init__(self, d: int, nhead: int, topk: tuple[int, ...], *, rngs: nnx.Rngs, mlp_ratio: int = 4):
        self.norm1 = layer_norm(d, rngs=rngs)
        self.attn = QuadtreeAttentionModule(d, nhead, topk, rngs=rngs)
        self.norm2 = layer_norm(d, rngs=rngs)
        self.mlp = _QuadtreeMlp(d, mlp_ratio * d, rngs=rngs)

    def __call__(self, x, source, x_mask=None, source_mask=None, *, grids, short: bool = False):
        del short
        (q_hw, kv_hw) = grids
        x = x + self.attn(self.norm1(x), self.norm1(source), q_hw, kv_hw, x_mask, source_mask)
        return x + self.mlp(self.norm2(x), q_hw)


class _QuadtreeMlp(nnx.Module):
    def __init__(self, d: int, hidden: int, *, rngs: nnx.Rngs):
        self.fc1 = linear(d, hidden, bias=True, rngs=rngs)
        self.dwconv = _DWConv(hidden, rngs=rngs)
        self.fc2 = linear(hidden, d, bias=True, rngs=rngs)

    def __call__(self, x, hw):
        h = jax.nn.relu(self.fc1(x))
        h = self.dwconv.dwconv(h.reshape(1, *hw, -1)).reshape(h.shape)
        return self.fc2(jax.nn.gelu(h, approximate=False))


class _DWConv(nnx.Module):
    def __init__(self, d: int, *, rngs: nnx.Rngs):
        self.dwconv = nnx.Conv(d, d, (3, 3), padding=((1, 1), (1, 1)), feature_group_count=d, use_bias=True, rngs=rngs)
