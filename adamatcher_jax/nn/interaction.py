"""Co-visible feature interaction (FICAS, the paper's CFI module) and co-visible area
segmentation (paper section 3.2; spec section 7).

Per pair, tokens are [L, C] (flattened row-major 1/8 grid); masks are [L] bool.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from ..matching.position import sine_position_table
from .aspanformer import ASpanLayer, ASpanOptions, ASpanTransformer, FlowInitializer, global_pooling
from .attention import AttentionOptions, EncoderLayer, TransformerDecoder, split_key
from .layers import conv, linear
from .quadtree import QuadtreeBlock


class InteractionOutput(NamedTuple):
    """FICAS results for one pair.

    y0 [L0, C], y1 [L1, C]: output tokens (coarse matching, fine coarse features).
    cas0 [h0, w0], cas1 [h1, w1]: co-visibility probabilities of the 1/8 cells.
    x0_mid, x1_mid [L, C]: tokens after the stage-2 cross layer (CAS input).
    hs0, hs1 [1, C]: co-visible queries after stage 2.
    query0, query1 [1, C]: decoded co-visible queries (before stage 2).
    cas_logit0/1 [h, w]: CAS conv-head logits; attn_mask0/1 [h, w]: sigmoid(<hs, x_mid>) (* mask).
    mem0, mem1 [L, C]: tokens after stage 1 (the decoder memory).
    flows0, flows1 [n, L, 4] (aspan attention only, else None): the flows of the n span layers
        (x, y in the other grid's pixel-edge coordinates, log-variances; `aspanformer.decode_flow`),
        for the flow loss.
    """

    y0: jax.Array
    y1: jax.Array
    cas0: jax.Array
    cas1: jax.Array
    x0_mid: jax.Array
    x1_mid: jax.Array
    hs0: jax.Array
    hs1: jax.Array
    query0: jax.Array
    query1: jax.Array
    cas_logit0: jax.Array
    cas_logit1: jax.Array
    attn_mask0: jax.Array
    attn_mask1: jax.Array
    mem0: jax.Array
    mem1: jax.Array
    flows0: jax.Array | None = None
    flows1: jax.Array | None = None


class CASHead(nnx.Module):
    """conv3x3(d -> d/2) + ReLU + conv3x3(d/2 -> 1), both with bias (`cas_module.block.{0,2}`)."""

    def __init__(self, d: int, *, rngs: nnx.Rngs):
        self.block_0 = conv(d, d // 2, 3, bias=True, rngs=rngs)
        self.block_2 = conv(d // 2, 1, 3, bias=True, rngs=rngs)

    def __call__(self, x):
        return self.block_2(jax.nn.relu(self.block_0(x)))[..., 0]


class SpanState(NamedTuple):
    """What ASpanFormer's span layers carry besides the tokens: the flow features [L, F] of both
    images, the projected positional encodings [L, F], float masks and the global pooling."""

    ff0: jax.Array
    ff1: jax.Array
    pos0: jax.Array
    pos1: jax.Array
    m0: jax.Array
    m1: jax.Array
    ds0: tuple
    ds1: tuple


def _self_cross(layers, x0, x1, m0, m1, hw0, hw1, span: SpanState | None = None):
    """Pairs of (self, cross) layers, both images updated simultaneously by each. A cross layer
    that is an `ASpanLayer` reads and updates the flow features of `span`. Returns (x0, x1, [flows
    of image 0 per span layer], [... image 1], span)."""
    f0, f1 = [], []
    for sa, ca in zip(layers[::2], layers[1::2], strict=True):
        x0 = sa(x0, x0, m0, m0, grids=(hw0, hw0))
        x1 = sa(x1, x1, m1, m1, grids=(hw1, hw1))
        if isinstance(ca, ASpanLayer):
            x0, x1, ff0, ff1, fl0, fl1, _ = ca(
                x0, x1, span.ff0, span.ff1, span.pos0, span.pos1, hw0, hw1, span.m0, span.m1, span.ds0, span.ds1
            )
            span = span._replace(ff0=ff0, ff1=ff1)
            f0.append(fl0)
            f1.append(fl1)
        else:
            x0, x1 = ca(x0, x1, m0, m1, grids=(hw0, hw1)), ca(x1, x0, m1, m0, grids=(hw1, hw0))
    return x0, x1, f0, f1, span


def _pairs(d, nhead, n, opts, rngs, aspan: ASpanOptions | None = None, last_updates_flow: bool = True):
    """n (self, cross) pairs. With `aspan` the cross layers are ASpanFormer's span layers and the
    self layers the official linear-attention layers (ASpanFormer has no self layers)."""
    if aspan is None:
        return nnx.List([EncoderLayer(d, nhead, rngs=rngs, attention=opts) for _ in range(2 * n)])
    out = []
    for i in range(n):
        out.append(EncoderLayer(d, nhead, rngs=rngs))
        out.append(ASpanLayer(d, d // 2, nhead, rngs=rngs, update_flow=last_updates_flow or i < n - 1, opts=aspan))
    return nnx.List(out)


def _span_start(init, pos_transform, x0, x1, hw0, hw1, m0, m1, opts: ASpanOptions):
    """ASpanFormer's start of the span layers: the projected positional encodings and the flow
    initializer's features (x0, x1 updated, flow features). Returns (x0, x1, SpanState)."""
    c = x0.shape[-1]
    p0 = pos_transform(sine_position_table(*hw0, c).reshape(-1, c).astype(x0.dtype))
    p1 = pos_transform(sine_position_table(*hw1, c).reshape(-1, c).astype(x1.dtype))
    f0, f1 = m0.astype(x0.dtype), m1.astype(x1.dtype)
    ds0, ds1 = global_pooling(hw0, opts.coarsest), global_pooling(hw1, opts.coarsest)
    x0, x1, ff0, ff1, _, _ = init(x0, x1, p0, p1, hw0, hw1, f0, f1, ds0, ds1)
    return x0, x1, SpanState(ff0, ff1, p0, p1, f0, f1, ds0, ds1)


def _stack(flows):
    return jnp.stack(flows) if flows else None


class FeatureInteraction(nnx.Module):
    """The CFI module. attention: the `AttentionOptions` of the grid layers (stages 1 and 3); the
    layers that attend to or from the single co-visible query token (the decoder and stage 2) run
    softmax attention for `full` and the official linear attention otherwise (with one source
    token every variant gives the same message; a single query has no grid to build a pyramid or
    a span on).

    AdaMatcher-ASpan (`aspan`: the options of the span layers): ASpanFormer's flow initializer
    and positional-encoding projection before stage 1, its span layers as the cross layers of
    stages 1 and 3 (the flow features pass through stage 2 unchanged; the last span layer does not
    update them), the official linear-attention layers as the self layers."""

    def __init__(
        self,
        d: int,
        nhead: int,
        num_decoder_layers: int,
        *,
        rngs: nnx.Rngs,
        attention: AttentionOptions | None = None,
        aspan: ASpanOptions | None = None,
    ):
        opts = attention or AttentionOptions()
        token = AttentionOptions(kind="full" if opts.kind == "full" else "linear")
        self.aspan = aspan
        if aspan is not None:
            self.pos_transform = linear(d, d // 2, rngs=rngs)
            self.flow_init = FlowInitializer(d, d // 2, nhead, 2, rngs=rngs)
        self.layers1 = _pairs(d, nhead, 1, opts, rngs, aspan)
        self.feature_embed = nnx.Param(jax.random.normal(rngs.params(), (1, d), jnp.float32) * 0.01)
        self.decoder = TransformerDecoder(d, nhead, num_decoder_layers, rngs=rngs, full=opts.kind == "full")
        self.layers2 = nnx.List([EncoderLayer(d, nhead, rngs=rngs, attention=token)])
        self.layers3 = _pairs(d, nhead, 1, opts, rngs, aspan, last_updates_flow=False)
        self.cas_module = CASHead(d, rngs=rngs)

    def __call__(self, x0, x1, hw0, hw1, m0, m1, key=None) -> InteractionOutput:
        """x0 [L0, C], x1 [L1, C] (features + PE); hw = (h, w) of the 1/8 grids; m = [L] bool masks.
        key: PRNG key of the training-mode dropout in the query decoder (None = evaluation), or
        `attention.DropoutMasks` [2 images, decoder layers, 2 sites, ...] replaying recorded masks."""
        x0, x1, fa0, fa1, q0, q1, x0_mid, x1_mid, hs0, hs1, span = self._stages12(x0, x1, hw0, hw1, m0, m1, key)
        y0, y1, fb0, fb1, _ = _self_cross(self.layers3, x0_mid, x1_mid, m0, m1, hw0, hw1, span)

        cas0, logit0, att0 = self._cas(x0_mid, hs0, hw0, m0)
        cas1, logit1, att1 = self._cas(x1_mid, hs1, hw1, m1)
        return InteractionOutput(
            y0, y1, cas0, cas1, x0_mid, x1_mid, hs0, hs1, q0, q1, logit0, logit1, att0, att1, x0, x1, _stack(fa0 + fb0), _stack(fa1 + fb1)
        )

    def _stages12(self, x0, x1, hw0, hw1, m0, m1, key):
        """Stage 1 (self, cross), the co-visible query decoder and stage 2 (query <-> tokens)."""
        k0, k1 = split_key(key, 2)
        span = None
        if self.aspan is not None:
            x0, x1, span = _span_start(self.flow_init, self.pos_transform, x0, x1, hw0, hw1, m0, m1, self.aspan)
        x0, x1, fa0, fa1, span = _self_cross(self.layers1, x0, x1, m0, m1, hw0, hw1, span)
        pos = self.feature_embed[...]
        tgt = jnp.zeros_like(pos)
        q0, _ = self.decoder(tgt, x0, pos, m0, k0)
        q1, _ = self.decoder(tgt, x1, pos, m1, k1)
        (enc2,) = self.layers2
        x0_mid = enc2(x0, q1, m0, None)
        hs1 = enc2(q1, x0, None, m0)
        x1_mid = enc2(x1, q0, m1, None)
        hs0 = enc2(q0, x1, None, m1)
        return x0, x1, fa0, fa1, q0, q1, x0_mid, x1_mid, hs0, hs1, span

    def covisibility(self, x0, x1, hw0, hw1, m0, m1):
        """Only the co-visibility maps (cas0 [h0, w0], cas1 [h1, w1]) of `__call__` (evaluation
        mode): the stages they depend on (1, the decoder, 2 and the CAS head), without stage 3."""
        _, _, _, _, _, _, x0_mid, x1_mid, hs0, hs1, _ = self._stages12(x0, x1, hw0, hw1, m0, m1, None)
        return self._cas(x0_mid, hs0, hw0, m0)[0], self._cas(x1_mid, hs1, hw1, m1)[0]

    def _cas(self, x_mid, hs, hw, mask):
        h, w = hw
        x = x_mid.reshape(h, w, -1)
        m = mask.reshape(h, w).astype(x.dtype)
        attn = jax.nn.sigmoid(jnp.einsum("qc,hwc->qhw", hs, x)[0]) * m
        logit = self.cas_module(x * attn[..., None] + x).astype(jnp.float32)
        return jax.nn.sigmoid(logit) * m.astype(jnp.float32), logit, attn


class LoFTRInteraction(nnx.Module):
    """LoFTR's coarse transformer (`interaction="loftr"`, the ablation's baseline row): `layers`
    (self, cross) pairs of the configured attention and no co-visibility decoder, so every valid
    cell counts as co-visible (cas = the cell mask; the loss has no co-visibility terms). The
    outputs keep `InteractionOutput`'s fields: the stage-2 tokens are the final ones, the query
    fields are zeros, the CAS logits +30 on valid cells (sigmoid 1).

    With `aspan` it is ASpanFormer's coarse transformer itself (`aspanformer.ASpanTransformer`:
    the flow initializer and `layers` span layers, no self layers); `convert.load_aspanformer`
    loads the released model's `loftr_coarse` weights into it. With quadtree attention its layers
    are QuadTree-LoFTR's (`quadtree.QuadtreeBlock`; `convert.load_quadtree_loftr`)."""

    def __init__(
        self,
        d: int,
        nhead: int,
        *,
        rngs: nnx.Rngs,
        attention: AttentionOptions | None = None,
        layers: int = 4,
        aspan: ASpanOptions | None = None,
    ):
        self.aspan = aspan
        opts = attention or AttentionOptions()
        if aspan is not None:
            self.transformer = ASpanTransformer(d, d // 2, nhead, rngs=rngs, init_layers=2, layers=layers, opts=aspan)
        elif opts.kind == "quadtree":  # QuadTree-LoFTR's layers
            self.layers = nnx.List([QuadtreeBlock(d, nhead, opts.quadtree_topk, rngs=rngs) for _ in range(2 * layers)])
        else:
            self.layers = _pairs(d, nhead, layers, opts, rngs)

    def __call__(self, x0, x1, hw0, hw1, m0, m1, key=None) -> InteractionOutput:
        del key  # no dropout
        if self.aspan is not None:
            c = x0.shape[-1]
            pe0, pe1 = (sine_position_table(*hw, c).reshape(-1, c).astype(x0.dtype) for hw in (hw0, hw1))
            ds0, ds1 = global_pooling(hw0, self.aspan.coarsest), global_pooling(hw1, self.aspan.coarsest)
            out = self.transformer(x0, x1, pe0, pe1, hw0, hw1, m0, m1, ds0, ds1)
            y0, y1, f0, f1 = out.feat0, out.feat1, list(out.flows0), list(out.flows1)
        else:
            y0, y1, f0, f1, _ = _self_cross(self.layers, x0, x1, m0, m1, hw0, hw1)
        c0, c1 = m0.reshape(hw0).astype(jnp.float32), m1.reshape(hw1).astype(jnp.float32)
        z = jnp.zeros((1, x0.shape[-1]), x0.dtype)
        return InteractionOutput(y0, y1, c0, c1, y0, y1, z, z, z, z, 30.0 * c0, 30.0 * c1, c0, c1, y0, y1, _stack(f0), _stack(f1))
