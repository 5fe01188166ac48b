"""ASpanFormer's coarse transformer (Chen et al., ECCV 2022) as its released code computes it.

The pieces, in the original's terms (`apple/ml-aspanformer`, `src/ASpanFormer/aspan_module`):

- `hierarchical_attention` (`HierachicalAttention`): three levels of one query grid over one key
  grid. Global: queries pooled by ds0 and keys / values by ds1 (plain average pooling), softmax
  attention with a learnable temperature. Middle (both sides pooled by 2) and fine (unpooled):
  every 2x2 query block reads 8x8 bilinear samples of the keys and values around its flow, spaced
  by the flow's uncertainty. The three messages, upsampled (nearest) to the query grid, are
  concatenated and fused by a two-layer 1x1 MLP.
- `ASpanLayer` (`messageLayer_gla`): a cross layer. A flow head decodes each cell's predicted
  position in the other grid and its log-variance from the layer's separate flow features; the
  visual and flow features are updated together from the attention message (values see the
  positional encoding).
- `FlowInitializer` (`flow_initializer`): two full-attention cross layers on features pooled by
  ds, a decoupler into visual and flow features, bilinear upsampling and a merge.
- `ASpanTransformer` (`LocalFeatureTransformer_Flow`): positional-encoding projection, the
  initializer, then the span layers (the last one does not update the flow features).

Conventions of the released code kept as they are (each is covered by the fixtures of the
original code in shared/reference/variants): flows are pixel-edge coordinates of the other grid
(cell (i, j) spans [j, j+1] x [i, i+1]); samples outside the grid keep logit 0 and zero keys and
values unless masks are given; local-level validity comes from the query image's mask; pooled
masks are valid only where every child is; masked logits are -1e8 before the scaling; layer norms
over channels with the unbiased standard deviation plus 1e-6. The one change from the released
code is the default block order (`block_order="fixed"`): the released code writes each local
level's messages back in 2x2-block order without undoing it (`block_order="released"` keeps
that).

Tokens are [L, C] on row-major grids with head-major channels (c = head * D + d), one pair per call
(vmap for batches).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from .layers import conv, linear

NEG = -1e8  # the original's masked logit, applied before the temperature
BLOCK_ORDERS = ("fixed", "released")


class ASpanOptions(NamedTuple):
    """The span settings (the released model's: 8 x 8 samples per 2 x 2 query block, radius 5)."""

    nsample: tuple[int, int] = (2, 8)
    radius: float = 5.0
    block_order: str = "fixed"
    coarsest: tuple[int, int] = (26, 26)  # COARSEST_LEVEL: the global pooling rule (`global_pooling`)


def _grid(x, hw):
    return x.reshape(*hw, x.shape[-1])


def avg_pool(x, f):
    """x [h, w, C] averaged over f = (fy, fx) blocks (torch's avg_pool2d: the remainder dropped)."""
    fy, fx = f
    h, w, c = x.shape
    x = x[: h // fy * fy, : w // fx * fx]
    return x.reshape(h // fy, fy, w // fx, fx, c).mean((1, 3))


def min_pool(m, f):
    """m [h, w] float 0/1: 1 where every child of the f block is 1 (`-max_pool2d(-m)`)."""
    fy, fx = f
    h, w = m.shape
    m = m[: h // fy * fy, : w // fx * fx]
    return m.reshape(h // fy, fy, w // fx, fx).min((1, 3))


def upsample_nearest(x, f):
    return jnp.repeat(jnp.repeat(x, f[0], axis=0), f[1], axis=1)


def upsample_bilinear(x, f):
    """x [h, w, C] bilinearly upsampled by f = (fy, fx) as torch's `F.upsample(mode='bilinear')`
    (align_corners=False: source = max((dst + 0.5) / f - 0.5, 0), the upper neighbour clamped)."""

    def taps(n, s):
        src = jnp.maximum((jnp.arange(n * s) + 0.5) / s - 0.5, 0.0)
        lo = jnp.floor(src).astype(jnp.int32)
        hi = jnp.minimum(lo + 1, n - 1)
        return lo, hi, src - lo

    h, w, _ = x.shape
    y0, y1, ty = taps(h, f[0])
    x0, x1, tx = taps(w, f[1])
    rows = x[y0] * (1 - ty)[:, None, None] + x[y1] * ty[:, None, None]
    return rows[:, x0] * (1 - tx)[None, :, None] + rows[:, x1] * tx[None, :, None]


def layernorm2d(x, affine, bias):
    """ASpanFormer's `layernorm2d` over the channels of x [..., C]: unbiased std, eps on the std."""
    mean = x.mean(-1, keepdims=True)
    std = jnp.sqrt(jnp.sum((x - mean) ** 2, -1, keepdims=True) / (x.shape[-1] - 1))
    return affine * (x - mean) / (std + 1e-6) + bias


class LayerNorm2d(nnx.Module):
    def __init__(self, d: int):
        self.affine = nnx.Param(jnp.ones((d,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((d,), jnp.float32))

    def __call__(self, x):
        return layernorm2d(x, self.affine[...], self.bias[...])


def full_attention(q, k, v, nhead: int, m0=None, m1=None, temp=1.0):
    """`FullAttention`: q [L, C], k, v [S, C]; m0 [L], m1 [S] float 0/1 (both or neither). A
    logit whose query or key is masked is -1e8 before the scaling temp / sqrt(D); a masked query
    row is thus uniform. Returns [L, C]."""
    d = q.shape[-1] // nhead
    qh, kh, vh = (x.reshape(x.shape[0], nhead, d) for x in (q, k, v))
    s = jnp.einsum("lhd,shd->hls", qh, kh)
    if m0 is not None:
        s = jnp.where((m0[:, None] * m1[None, :])[None] > 0, s, NEG)
    a = jax.nn.softmax(temp / d**0.5 * s, axis=-1)
    return jnp.einsum("hls,shd->lhd", a, vh).reshape(q.shape[0], -1)


def _sample_offsets(n: int):
    """[n^2, 2] (x, y) offsets in span units, sample m = n * a + b at ((a - n/2 + 0.5), (b - n/2 + 0.5))."""
    r = jnp.arange(n, dtype=jnp.float32) - n / 2 + 0.5
    a, b = jnp.meshgrid(r, r, indexing="ij")
    return jnp.stack([a.reshape(-1), b.reshape(-1)], -1)


def _grid_sample_bilinear(x, px, py):
    """torch's grid_sample(align_corners=False, zeros padding) of x [h, w, C] at pixel-edge
    coordinates (px, py) (any equal shapes): each of the 4 corners outside the grid contributes 0."""
    h, w, _ = x.shape
    u = ((px / (w / 2) - 1 + 1) * w - 1) / 2
    v = ((py / (h / 2) - 1 + 1) * h - 1) / 2
    x0, y0 = jnp.floor(u), jnp.floor(v)
    out = 0.0
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - jnp.abs(u - xi)) * (1 - jnp.abs(v - yi))
            ok = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            val = x[jnp.clip(yi, 0, h - 1).astype(jnp.int32), jnp.clip(xi, 0, w - 1).astype(jnp.int32)]
            out = out + jnp.where(ok, wgt, 0.0)[..., None] * val
    return out


def _nearest_valid(mask, px, py, key_hw):
    """The released validity lookup: torch's grid_sample(mode='nearest') of the query level's
    mask [hq, wq] at coordinates normalised by the KEY grid (`key_hw`); True where the nearest
    cell (round half to even) is inside and valid."""
    hq, wq = mask.shape
    hk, wk = key_hw
    ix = jnp.round(((px / (wk / 2) - 1 + 1) * wq - 1) / 2)
    iy = jnp.round(((py / (hk / 2) - 1 + 1) * hq - 1) / 2)
    inside = (ix >= 0) & (ix <= wq - 1) & (iy >= 0) & (iy <= hq - 1)
    val = mask[jnp.clip(iy, 0, hq - 1).astype(jnp.int32), jnp.clip(ix, 0, wq - 1).astype(jnp.int32)]
    return inside & (val == 1)


def _local_level(q, k, v, centre, span, mask_q, nhead: int, n: int, order: str):
    """One local level (`partition_token` + `group_attention`): q [hq, wq, C]; k, v [hk, wk, C];
    centre, span [G, 2] per 2x2 query block (block raster order); mask_q [hq, wq] or None.
    Returns (message [hq, wq, C], sample positions [G, n^2, 2], validity [G, n^2] or None)."""
    hq, wq, c = q.shape
    d = c // nhead
    pts = centre[:, None, :] + _sample_offsets(n)[None] * span[:, None, :]  # [G, n^2, 2]
    px, py = pts[..., 0], pts[..., 1]
    ks, vs = _grid_sample_bilinear(k, px, py), _grid_sample_bilinear(v, px, py)  # [G, n^2, C]
    g = (hq // 2) * (wq // 2)
    qb = q.reshape(hq // 2, 2, wq // 2, 2, c).transpose(0, 2, 1, 3, 4).reshape(g, 4, nhead, d)
    s = jnp.einsum("gnhd,gmhd->ghnm", qb, ks.reshape(g, -1, nhead, d))
    valid = None
    if mask_q is not None:
        valid = _nearest_valid(mask_q, px, py, k.shape[:2])
        s = jnp.where(valid[:, None, None, :], s, NEG)
    a = jax.nn.softmax(s / d**0.5, axis=-1)
    out = jnp.einsum("ghnm,gmhd->gnhd", a, vs.reshape(g, -1, nhead, d)).reshape(g, 4, c)
    if order == "fixed":
        msg = out.reshape(hq // 2, wq // 2, 2, 2, c).transpose(0, 2, 1, 3, 4).reshape(hq, wq, c)
    else:  # released: (block, in-block) order read as a raster
        msg = out.reshape(hq, wq, c)
    return msg, pts, valid


class AttentionLevels(NamedTuple):
    """`hierarchical_attention`'s intermediates: the global [h0/ds0, w0/ds0, C], middle
    [h0/2, w0/2, C] and fine [h0, w0, C] messages, the sample positions [G, 64, 2] of the two local
    levels and their validity [G, 64] (None without masks)."""

    msg_global: jax.Array
    msg_middle: jax.Array
    msg_fine: jax.Array
    pixel_middle: jax.Array
    pixel_fine: jax.Array
    valid_middle: jax.Array | None
    valid_fine: jax.Array | None


def hierarchical_attention(q, k, v, flow, hw0, hw1, nhead, temp, merge0, merge2, m0=None, m1=None, ds0=(4, 4), ds1=(4, 4), opts=None):
    """`HierachicalAttention.forward`: q [L0, C] on hw0, k, v [L1, C] on hw1, flow [L0, 4] (x, y
    in hw1's pixel-edge coordinates, log-variances), masks [L] float 0/1 or None, temp the global
    softmax temperature, merge0 [3C, C] / merge2 [C, C] the fusion MLP. Returns (fused [L0, C],
    `AttentionLevels`)."""
    opts = opts or ASpanOptions()
    if opts.block_order not in BLOCK_ORDERS:
        raise ValueError(f"aspan block_order must be one of {', '.join(BLOCK_ORDERS)}, got {opts.block_order!r}")
    h0, w0 = hw0
    ng, ns = opts.nsample
    qg, kg, vg = _grid(q, hw0), _grid(k, hw1), _grid(v, hw1)
    sigma = jnp.exp(0.5 * flow[:, 2:]) * opts.radius
    span = _grid(jnp.maximum(sigma * 2 / ns, 1.0), hw0)
    offset = _grid(flow[:, :2], hw0)
    mg0 = mg1 = None
    if m0 is not None:
        mg0, mg1 = m0.reshape(hw0), m1.reshape(hw1)

    # global: pooled by ds, full attention with the temperature
    q0, k0, v0 = avg_pool(qg, ds0), avg_pool(kg, ds1), avg_pool(vg, ds1)
    pm0 = pm1 = None
    if m0 is not None:
        pm0, pm1 = min_pool(mg0, ds0).reshape(-1), min_pool(mg1, ds1).reshape(-1)
    glob = full_attention(q0.reshape(-1, q0.shape[-1]), k0.reshape(-1, k0.shape[-1]), v0.reshape(-1, v0.shape[-1]), nhead, pm0, pm1, temp)
    glob = glob.reshape(*q0.shape)

    msgs, pixels, valids = [], [], []
    for sub in (2, 1):
        f = (sub, sub)
        ql, kl, vl = avg_pool(qg, f), avg_pool(kg, f), avg_pool(vg, f)
        centre = avg_pool(offset, (sub * ng, sub * ng)).reshape(-1, 2) / sub
        sp = avg_pool(span, (sub * ng, sub * ng)).reshape(-1, 2)
        mq = None if mg0 is None else min_pool(mg0, f)
        msg, pts, valid = _local_level(ql, kl, vl, centre, sp, mq, nhead, ns, opts.block_order)
        msgs.append(msg)
        pixels.append(pts)
        valids.append(valid)

    ups = [upsample_nearest(glob, ds0), upsample_nearest(msgs[0], (2, 2)), msgs[1]]
    cat = jnp.concatenate(ups, -1).reshape(h0 * w0, -1)
    fused = jax.nn.relu(cat @ merge0) @ merge2
    return fused, AttentionLevels(glob, msgs[0], msgs[1], pixels[0], pixels[1], valids[0], valids[1])


def decode_flow(raw, other_hw):
    """The flow head's 4 outputs [L, 4] -> (x, y) = sigmoid * (w, h) of the other grid (pixel-edge
    coordinates) and the raw log-variances: [L, 4]."""
    h, w = other_hw
    return jnp.concatenate([jax.nn.sigmoid(raw[:, :2]) * jnp.asarray([w, h], raw.dtype), raw[:, 2:]], -1)


class HierarchicalAttention(nnx.Module):
    """The parameters of `HierachicalAttention`: the fusion MLP and the global temperature."""

    def __init__(self, d: int, nhead: int, *, rngs: nnx.Rngs, opts: ASpanOptions | None = None):
        self.nhead, self.opts = nhead, opts
        self.merge_head_0 = linear(3 * d, d, rngs=rngs)
        self.merge_head_2 = linear(d, d, rngs=rngs)
        self.temp = nnx.Param(jnp.asarray(1.0, jnp.float32))

    def __call__(self, q, k, v, flow, hw0, hw1, m0=None, m1=None, ds0=(4, 4), ds1=(4, 4)):
        return hierarchical_attention(
            q, k, v, flow, hw0, hw1, self.nhead, self.temp[...], self.merge_head_0.kernel[...], self.merge_head_2.kernel[...],
            m0, m1, ds0, ds1, self.opts,
        )  # fmt: skip


class ASpanLayer(nnx.Module):
    """`messageLayer_gla`: one span cross layer over visual features x [L, C] and flow features
    [L, F]; with update_flow=False (the last layer) only the visual features are updated."""

    def __init__(self, d: int, d_flow: int, nhead: int, *, rngs: nnx.Rngs, update_flow: bool = True, opts: ASpanOptions | None = None):
        self.d, self.update_flow = d, update_flow
        extra = d_flow if update_flow else 0
        self.flow_decoder_0 = linear(d_flow, d_flow // 2, rngs=rngs)
        self.flow_decoder_2 = linear(d_flow // 2, 4, rngs=rngs)
        self.attention = HierarchicalAttention(d, nhead, rngs=rngs, opts=opts)
        self.q_proj = linear(d, d, rngs=rngs)
        self.k_proj = linear(d, d, rngs=rngs)
        self.v_proj = linear(d + d_flow, d, rngs=rngs)
        self.merge_f_0 = linear(2 * d + extra, d + d_flow, rngs=rngs)
        self.merge_f_2 = conv(d + d_flow, d + extra, 3, rngs=rngs)
        self.norm1 = LayerNorm2d(d)
        self.norm2 = LayerNorm2d(d + extra)

    def flow(self, ff, other_hw):
        """The flow head on flow features ff [L, F]: [L, 4] (x, y, log-var x, log-var y)."""
        return decode_flow(self.flow_decoder_2(jax.nn.relu(self.flow_decoder_0(ff))), other_hw)

    def update(self, x0, x1, flow0, ff0, pos1, hw0, hw1, m0, m1, ds0, ds1):
        """One direction: (x0_new [L0, C], ff0_new [L0, F] or None, (message [L0, C], `AttentionLevels`))."""
        msg, levels = self.attention(
            self.q_proj(x0), self.k_proj(x1), self.v_proj(jnp.concatenate([x1, pos1], -1)), flow0, hw0, hw1, m0, m1, ds0, ds1
        )
        u = jnp.concatenate([x0, ff0], -1) if self.update_flow else x0
        h = jax.nn.relu(self.merge_f_0(jnp.concatenate([u, self.norm1(msg)], -1)))
        u = u + self.norm2(self.merge_f_2(h.reshape(1, *hw0, -1)).reshape(u.shape[0], -1))
        return u[:, : self.d], (u[:, self.d :] if self.update_flow else None), (msg, levels)

    def __call__(self, x0, x1, ff0, ff1, pos0, pos1, hw0, hw1, m0=None, m1=None, ds0=(4, 4), ds1=(4, 4)):
        """Returns (x0, x1, ff0, ff1 (None after the last layer), flow0 [L0, 4], flow1 [L1, 4],
        ((message, levels) of image 0 -> 1, (...) of 1 -> 0)). The attention reads the stopped flows."""
        flow0, flow1 = self.flow(ff0, hw1), self.flow(ff1, hw0)
        sg = jax.lax.stop_gradient
        x0n, ff0n, l0 = self.update(x0, x1, sg(flow0), ff0, pos1, hw0, hw1, m0, m1, ds0, ds1)
        x1n, ff1n, l1 = self.update(x1, x0, sg(flow1), ff1, pos0, hw1, hw0, m1, m0, ds1, ds0)
        return x0n, x1n, ff0n, ff1n, flow0, flow1, (l0, l1)


class InitLayer(nnx.Module):
    """`messageLayer_ini`: a full-attention cross layer of the flow initializer."""

    def __init__(self, d: int, d_flow: int, nhead: int, *, rngs: nnx.Rngs):
        self.nhead = nhead
        self.q_proj = linear(d, d, rngs=rngs)
        self.k_proj = linear(d, d, rngs=rngs)
        self.v_proj = linear(d + d_flow, d, rngs=rngs)
        self.merge_head = linear(d, d, rngs=rngs)
        self.merge_f_0 = linear(2 * d, 2 * d, rngs=rngs)
        self.merge_f_2 = linear(2 * d, d, rngs=rngs)
        self.norm1 = LayerNorm2d(d)
        self.norm2 = LayerNorm2d(d)

    def update(self, f0, f1, p1, m0, m1):
        msg = full_attention(self.q_proj(f0), self.k_proj(f1), self.v_proj(jnp.concatenate([f1, p1], -1)), self.nhead, m0, m1)
        msg = self.merge_head(msg)
        return f0 + self.norm2(self.merge_f_2(jax.nn.relu(self.merge_f_0(jnp.concatenate([f0, self.norm1(msg)], -1)))))

    def __call__(self, f0, f1, p0, p1, m0=None, m1=None):
        return self.update(f0, f1, p1, m0, m1), self.update(f1, f0, p0, m1, m0)


class FlowInitializer(nnx.Module):
    """`flow_initializer`: init layers on ds-pooled features, decoupled into visual and flow
    features, upsampled (bilinear) and merged into the full-resolution features."""

    def __init__(self, d: int, d_flow: int, nhead: int, layers: int, *, rngs: nnx.Rngs):
        self.d = d
        self.layers_coarse = nnx.List([InitLayer(d, d_flow, nhead, rngs=rngs) for _ in range(layers)])
        self.decoupler = linear(d, d + d_flow, bias=True, rngs=rngs)
        self.up_merge = linear(2 * d, d, bias=True, rngs=rngs)

    def __call__(self, f0, f1, p0, p1, hw0, hw1, m0=None, m1=None, ds0=(4, 4), ds1=(4, 4)):
        """Returns (f0, f1, flow features 0, 1, [(s0, s1) after each init layer], (decoupled 0, 1))."""
        s0, s1 = avg_pool(_grid(f0, hw0), ds0), avg_pool(_grid(f1, hw1), ds1)
        shw0, shw1 = s0.shape[:2], s1.shape[:2]
        s0, s1 = s0.reshape(-1, self.d), s1.reshape(-1, self.d)
        q0 = avg_pool(_grid(p0, hw0), ds0).reshape(s0.shape[0], -1)
        q1 = avg_pool(_grid(p1, hw1), ds1).reshape(s1.shape[0], -1)
        if m0 is not None:
            m0, m1 = min_pool(m0.reshape(hw0), ds0).reshape(-1), min_pool(m1.reshape(hw1), ds1).reshape(-1)
        trace = []
        for layer in self.layers_coarse:
            s0, s1 = layer(s0, s1, q0, q1, m0, m1)
            trace.append((s0, s1))
        dec0, dec1 = self.decoupler(s0), self.decoupler(s1)
        up0 = upsample_bilinear(dec0.reshape(*shw0, -1), ds0).reshape(f0.shape[0], -1)
        up1 = upsample_bilinear(dec1.reshape(*shw1, -1), ds1).reshape(f1.shape[0], -1)
        f0 = f0 + self.up_merge(jnp.concatenate([f0, up0[:, : self.d]], -1))
        f1 = f1 + self.up_merge(jnp.concatenate([f1, up1[:, : self.d]], -1))
        return f0, f1, up0[:, self.d :], up1[:, self.d :], trace, (dec0, dec1)


class TransformerOutput(NamedTuple):
    """feat0 [L0, C], feat1 [L1, C]; flows0 [layers, L0, 4], flows1 [layers, L1, 4] (the flow
    head of every span layer, for the flow loss); init: the initializer's outputs (f0, f1, flow
    features 0, 1, per-layer pooled features, decoupled features); layers: per span layer
    (x0, x1, ff0, ff1, flow0, flow1, levels)."""

    feat0: jax.Array
    feat1: jax.Array
    flows0: jax.Array
    flows1: jax.Array
    init: tuple
    layers: list


class ASpanTransformer(nnx.Module):
    """`LocalFeatureTransformer_Flow`: pos_transform, flow initializer, `layers` span layers."""

    def __init__(
        self, d: int, d_flow: int, nhead: int, *, rngs: nnx.Rngs, init_layers: int = 2, layers: int = 4, opts: ASpanOptions | None = None
    ):
        self.pos_transform = linear(d, d_flow, rngs=rngs)
        self.ini_layer = FlowInitializer(d, d_flow, nhead, init_layers, rngs=rngs)
        self.layers = nnx.List([ASpanLayer(d, d_flow, nhead, rngs=rngs, update_flow=i < layers - 1, opts=opts) for i in range(layers)])

    def __call__(self, feat0, feat1, pos0, pos1, hw0, hw1, m0=None, m1=None, ds0=(4, 4), ds1=(4, 4)) -> TransformerOutput:
        """feat = features + positional encoding [L, C], pos = the positional encoding [L, C],
        masks [L] (bool or float), ds = the global pooling per image."""
        p0, p1 = self.pos_transform(pos0), self.pos_transform(pos1)
        if m0 is not None:
            m0, m1 = jnp.asarray(m0, feat0.dtype), jnp.asarray(m1, feat1.dtype)
        init = self.ini_layer(feat0, feat1, p0, p1, hw0, hw1, m0, m1, ds0, ds1)
        x0, x1, ff0, ff1 = init[:4]
        f0s, f1s, per = [], [], []
        for layer in self.layers:
            out = layer(x0, x1, ff0, ff1, p0, p1, hw0, hw1, m0, m1, ds0, ds1)
            x0, x1, ff0, ff1, fl0, fl1, _ = out
            f0s.append(fl0)
            f1s.append(fl1)
            per.append(out)
        return TransformerOutput(x0, x1, jnp.stack(f0s), jnp.stack(f1s), init, per)


def global_pooling(hw, coarsest=(26, 26)):
    """ASpanFormer's global pooling factor of a 1/8 grid, per axis int(side / coarsest) (its
    `ASpanFormer.forward`), at least 1; where that does not divide the side (the released code
    then fails to concatenate the levels) the largest divisor of the side below it."""
    out = []
    for side, c in zip(hw, coarsest, strict=True):
        ds = max(int(side / c), 1)
        while side % ds:
            ds -= 1
        out.append(ds)
    return tuple(out)


def _nll(f, gt):
    """ASpanFormer's per-coordinate Gaussian NLL lv + exp(-lv) (gt - xy)^2: f [..., 4], gt [..., 2]."""
    return f[..., 2:] + jnp.exp(-f[..., 2:]) * (gt - f[..., :2]) ** 2


def _cell_xy(idx, w: int, dtype):
    """The flow target of a matched cell: its index (x = i % w, y = i // w), as the released loss
    (the flow itself is a pixel-edge coordinate: the half-cell offset of the released code)."""
    return jnp.stack([idx % w, idx // w], -1).astype(dtype)


def flow_nll(flow, valid, target, w_other: int):
    """One direction and layer of the flow loss on dense targets: flow [L, 4] (`decode_flow`),
    valid [L] bool (cells with a ground-truth match), target [L] (the matched cell of the other
    grid, width w_other). The mean over the valid cells and both axes; 0 without any."""
    nll = _nll(flow, _cell_xy(target, w_other, flow.dtype))
    return jnp.sum(jnp.where(valid[:, None], nll, 0.0)) / jnp.maximum(2 * jnp.sum(valid), 1)


def flow_loss(flows0, flows1, b_ids, i_ids, j_ids, hw0, hw1, flow_weight: float = 0.1, valid=None):
    """`ASpanLoss`'s flow loss: flows [layers, B, L, 4], the coarse ground-truth matches (b, i, j)
    (image-0 cell i matches image-1 cell j; `valid` [M] bool marks the real ones when the arrays are
    padded to a static size). Per layer and direction the mean of `_nll` over the matches and both
    axes times flow_weight; (dir0 + dir1) / 2 per layer, times flow_weight again (as the released
    code). Returns (total, per-layer [layers], (dir0 [layers], dir1 [layers]))."""
    valid = jnp.ones(b_ids.shape, bool) if valid is None else valid

    def one(flows, b, src, dst, w_other):
        nll = _nll(flows[:, b, src], _cell_xy(dst, w_other, flows.dtype)[None])  # [layers, M, 2]
        n = jnp.maximum(2 * jnp.sum(valid), 1)
        return jnp.sum(jnp.where(valid[None, :, None], nll, 0.0), (1, 2)) / n * flow_weight

    d0 = one(flows0, b_ids, i_ids, j_ids, hw1[1])
    d1 = one(flows1, b_ids, j_ids, i_ids, hw0[1])
    per_layer = (d0 + d1) / 2 * flow_weight
    return jnp.sum(per_layer), per_layer, (d0, d1)
