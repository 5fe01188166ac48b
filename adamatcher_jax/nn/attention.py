"""Attention functions and the encoder / decoder layers of AdaMatcher (spec section 6).

The official model uses linear attention everywhere; `full_attention` and QuadTree attention
(`quadtree.quadtree_attention`) are the swappable alternatives of the interaction module's layers
(`AdaMatcherConfig.attention`); ASpanFormer's span layers are their own modules
(`aspanformer.ASpanLayer`), which the interaction uses for attention="aspan". All functions accept
any number of leading batch axes: tokens are [..., L, C] (grid variants: one grid per call,
leading axes vmapped).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

from . import quadtree
from .layers import layer_norm, linear

ATTENTIONS = ("linear", "full", "quadtree", "aspan")
LAYER_ATTENTIONS = ("linear", "full", "quadtree")  # what an EncoderLayer runs


class AttentionOptions(NamedTuple):
    """Which attention a layer runs and its settings (`AdaMatcherConfig.attention_options`)."""

    kind: str = "linear"
    quadtree_topk: tuple[int, ...] = (16, 8)


def full_attention(q, k, v, q_mask=None, kv_mask=None):
    """Softmax (scaled dot-product) attention through `jax.nn.dot_product_attention` (XLA here, the
    fused cuDNN kernel where JAX picks it). q [..., L, H, D]; k, v [..., S, H, D]; masks [..., L] /
    [..., S] bool. A masked key gets no weight; a masked query gets 0."""
    lead = q.shape[:-3]
    b = int(np.prod(lead)) if lead else 1
    qb, kb, vb = (x.reshape(b, *x.shape[-3:]) for x in (q, k, v))
    mask = None
    if kv_mask is not None:
        mask = jnp.asarray(kv_mask, bool).reshape(b, 1, 1, -1)
    out = jax.nn.dot_product_attention(qb, kb, vb, mask=mask).reshape(q.shape)
    if q_mask is not None:
        out = out * q_mask[..., :, None, None].astype(out.dtype)
    return out


def linear_attention(q, k, v, q_mask=None, kv_mask=None, eps: float = 1e-6, *, short: bool = False):
    """Linear attention (Katharopoulos et al.) with the elu+1 feature map.

    q: [..., L, H, D]; k, v: [..., S, H, D]; masks [..., L] / [..., S] (bool). A masked query gets 0.
    `V / S ... * S` mirrors the official code (they cancel except for rounding and eps).
    The default form runs the per-head contractions as block-diagonal full-width matmuls
    (`_block_diagonal`). short: contract with broadcast products and sums instead. For many short
    sequences (the fine stage's 5x5 windows) XLA CPU runs small matmuls slowly: the forward is
    several times faster this way at the outdoor fine shapes (512 windows, 8 heads of 16: 7 ms,
    against 43 for the block-diagonal form and 29 with V scaled before the sums), equal up to summation
    order (~3e-7 relative); its reverse pass is slower, so differentiated code keeps the matmul
    form (docs/history/measurement_log.md, 2026-12-15 and 2026-12-20).
    """
    qf = jax.nn.elu(q) + 1.0
    kf = jax.nn.elu(k) + 1.0
    if q_mask is not None:
        qf = qf * q_mask[..., :, None, None].astype(qf.dtype)
    if kv_mask is not None:
        m = kv_mask[..., :, None, None].astype(kf.dtype)
        kf = kf * m
        v = v * m
    s = v.shape[-3]
    if not short:
        out, z = _block_diagonal(qf, kf, v / s, eps)
        return out * z[..., None] * s
    ksum = jnp.sum(kf, axis=-3)
    # V / S applied to the sums, not to V: XLA CPU recomputes a scaled operand inside this
    # reduction for every output (19 vs 2 ms at the outdoor fine shapes); rounding differs only
    kv = jnp.sum(kf[..., :, :, :, None] * v[..., :, :, None, :], axis=-4) / s  # [..., H, D, V]
    z = 1.0 / (jnp.sum(qf * ksum[..., None, :, :], axis=-1) + eps)
    out = jnp.sum(qf[..., :, :, :, None] * kv[..., None, :, :, :], axis=-2)
    return out * z[..., None] * s


def _block_diagonal(qf, kf, v, eps):
    """The per-head contractions of `linear_attention` as full-width matmuls over all heads.

    KV of every (head, other head) pair is one [H*D, H*V] matmul over the tokens, masked to its
    block diagonal (the products of one head); the output and the normaliser are matmuls of the
    queries' [L, H*D] rows with that matrix and with the block-diagonal key sums. H times the
    FLOPs of the per-head form, but no [..., H, D, S] transposes and no batch of tiny matmuls:
    XLA CPU runs it faster for the model's head counts (docs/history/measurement_log.md, 2026-12-20). The masked
    products are exact zeros, so only the summation order differs from the per-head einsums.
    Returns (out [..., L, H, V], z [..., L, H])."""
    *_, h, d = qf.shape
    vd = v.shape[-1]
    lead = qf.ndim - 3
    batch = (tuple(range(lead)),) * 2
    qf = qf.reshape(*qf.shape[:-2], h * d)
    kf = kf.reshape(*kf.shape[:-2], h * d)
    v = v.reshape(*v.shape[:-2], h * vd)
    heads = np.kron(np.eye(h, dtype=np.float32), np.ones((d, 1), np.float32))  # [H*D, H]: row -> its head
    kv = lax.dot_general(kf, v, (((lead,), (lead,)), batch))  # [..., H*D, H*V]
    kv = kv * jnp.asarray(np.kron(np.eye(h, dtype=np.float32), np.ones((d, vd), np.float32)), kv.dtype)  # same-head blocks
    ksum = jnp.sum(kf, axis=-2)[..., :, None] * jnp.asarray(heads, kf.dtype)  # [..., H*D, H]
    z = 1.0 / (lax.dot_general(qf, ksum, (((lead + 1,), (lead,)), batch)) + eps)
    out = lax.dot_general(qf, kv, (((lead + 1,), (lead,)), batch))
    return out.reshape(*out.shape[:-1], h, vd), z


def _heads(x, nhead):
    return x.reshape(*x.shape[:-1], nhead, x.shape[-1] // nhead)


def _merge_heads(x):
    return x.reshape(*x.shape[:-2], x.shape[-2] * x.shape[-1])


class EncoderLayer(nnx.Module):
    """Pre-norm attention layer with separate query/source norms and a 2x GELU FFN.

    attention: `AttentionOptions` (default: the official linear attention). The grid variants need
    the two token grids at call time (`grids=((hq, wq), (hk, wk))`). quadtree adds the level
    weights and a bias on the output projection (QuadTree's `QuadtreeAttention`).
    """

    def __init__(self, d: int, nhead: int, *, rngs: nnx.Rngs, attention: AttentionOptions | None = None):
        self.nhead = nhead
        self.opts = attention or AttentionOptions()
        if self.opts.kind not in LAYER_ATTENTIONS:
            raise ValueError(f"an EncoderLayer's attention must be one of {', '.join(LAYER_ATTENTIONS)}, got {self.opts.kind!r}")
        self.q_proj = linear(d, d, rngs=rngs)
        self.k_proj = linear(d, d, rngs=rngs)
        self.v_proj = linear(d, d, rngs=rngs)
        # QuadTree's output projection has a bias (`QuadtreeAttention.proj`), the others none
        self.merge = linear(d, d, bias=self.opts.kind == "quadtree", rngs=rngs)
        self.mlp_0 = linear(d, 2 * d, rngs=rngs)
        self.mlp_2 = linear(2 * d, d, rngs=rngs)
        self.pre_norm_q = layer_norm(d, rngs=rngs)
        self.pre_norm_kv = layer_norm(d, rngs=rngs)
        self.norm2 = layer_norm(d, rngs=rngs)
        if self.opts.kind == "quadtree":
            # coarsest level first, N(0, 1) as the original's `torch.randn(scale)`
            self.level_weights = nnx.Param(jax.random.normal(rngs.params(), (len(self.opts.quadtree_topk) + 1,), jnp.float32))

    def __call__(self, x, source, x_mask=None, source_mask=None, *, short: bool = False, grids=None):
        x = x + self.attend(self.pre_norm_q(x), self.pre_norm_kv(source), x_mask, source_mask, short=short, grids=grids)
        h = jax.nn.gelu(self.mlp_0(self.norm2(x)), approximate=False)
        return x + self.mlp_2(h)

    def attend(self, q, kv, x_mask=None, source_mask=None, *, short: bool = False, grids=None):
        """The attention block on normalised tokens: projections, attention, output projection
        (QuadTree's `QuadtreeAttention` module for `quadtree`). Returns the message [L, C]."""
        qh, kh, vh = _heads(self.q_proj(q), self.nhead), _heads(self.k_proj(kv), self.nhead), _heads(self.v_proj(kv), self.nhead)
        kind = self.opts.kind
        if kind == "quadtree" and grids is None:
            raise ValueError(f"{kind} attention needs the token grids: grids=((hq, wq), (hk, wk))")
        if kind == "linear":
            msg = self.merge(_merge_heads(linear_attention(qh, kh, vh, x_mask, source_mask, short=short)))
        elif kind == "full":
            msg = self.merge(_merge_heads(full_attention(qh, kh, vh, x_mask, source_mask)))
        elif kind == "quadtree":
            o = quadtree.quadtree_attention(
                qh, kh, vh, *grids, x_mask, source_mask, topk=self.opts.quadtree_topk, level_weights=self.level_weights[...]
            )
            msg = self.merge(_merge_heads(o))
        return msg


class MultiHeadAttention(nnx.Module):
    """Decoder attention: biased projections, linear attention, bias-free merge, no norms."""

    def __init__(self, d: int, nhead: int, *, rngs: nnx.Rngs, full: bool = False):
        self.nhead = nhead
        self.full = full  # softmax attention (the `full` variant) instead of linear
        self.q_proj = linear(d, d, bias=True, rngs=rngs)
        self.k_proj = linear(d, d, bias=True, rngs=rngs)
        self.v_proj = linear(d, d, bias=True, rngs=rngs)
        self.merge = linear(d, d, rngs=rngs)

    def __call__(self, q, k, v, kv_mask=None):
        attend = full_attention if self.full else linear_attention
        msg = attend(
            _heads(self.q_proj(q), self.nhead), _heads(self.k_proj(k), self.nhead), _heads(self.v_proj(v), self.nhead), None, kv_mask
        )
        return self.merge(_merge_heads(msg))


class DropoutMasks(NamedTuple):
    """Keep masks given in place of a dropout PRNG key, to replay recorded draws (teacher forcing,
    as the training-parity tests do with the official code's masks). The leading axes follow the
    splits the key would go through (`split_key`), the trailing ones are the dropped tensor's."""

    keep: jax.Array


def split_key(key, n: int) -> list:
    """`jax.random.split(key, n)` as a list; None stays None, `DropoutMasks` splits its leading axis."""
    if key is None:
        return [None] * n
    if isinstance(key, DropoutMasks):
        if key.keep.shape[0] != n:
            raise ValueError(f"DropoutMasks: leading axis {key.keep.shape[0]} where the key splits into {n}")
        return [DropoutMasks(key.keep[i]) for i in range(n)]
    return list(jax.random.split(key, n))


def dropout(x, rate: float, key):
    """Inverted dropout; identity when key is None (evaluation). key: a PRNG key, or the keep mask
    itself (`DropoutMasks`, reshaped to x)."""
    if key is None or rate == 0.0:
        return x
    if isinstance(key, DropoutMasks):
        keep = key.keep.reshape(x.shape).astype(bool)
    else:
        keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0)


class DecoderLayer(nnx.Module):
    """DETR-like pre-norm decoder layer with a ReLU FFN (spec 6.4); dropout 0.1 after both
    attentions in training (the official dropout3 is never applied)."""

    def __init__(self, d: int, nhead: int, *, rngs: nnx.Rngs, dropout_rate: float = 0.1, full: bool = False):
        self.dropout_rate = dropout_rate
        self.self_attn = MultiHeadAttention(d, nhead, rngs=rngs, full=full)
        self.multihead_attn = MultiHeadAttention(d, nhead, rngs=rngs, full=full)
        self.mlp_0 = linear(d, 2 * d, rngs=rngs)
        self.mlp_2 = linear(2 * d, d, rngs=rngs)
        self.norm1 = layer_norm(d, rngs=rngs)
        self.norm2 = layer_norm(d, rngs=rngs)
        self.norm3 = layer_norm(d, rngs=rngs)

    def __call__(self, tgt, memory, pos, memory_mask=None, key=None):
        k1, k2 = split_key(key, 2)
        t2 = self.norm1(tgt)
        qk = t2 + pos
        tgt = tgt + dropout(self.self_attn(qk, qk, t2), self.dropout_rate, k1)
        t2 = self.norm2(tgt)
        tgt = tgt + dropout(self.multihead_attn(t2 + pos, memory, memory, memory_mask), self.dropout_rate, k2)
        return tgt + self.mlp_2(jax.nn.relu(self.mlp_0(self.norm3(tgt))))


class TransformerDecoder(nnx.Module):
    def __init__(self, d: int, nhead: int, num_layers: int, *, rngs: nnx.Rngs, full: bool = False):
        self.layers = nnx.List([DecoderLayer(d, nhead, rngs=rngs, full=full) for _ in range(num_layers)])

    def __call__(self, tgt, memory, pos, memory_mask=None, key=None):
        """key: PRNG key for training-mode dropout (None = evaluation; `DropoutMasks` [layers, 2, ...]:
        recorded keep masks)."""
        outs = []
        keys = split_key(key, len(self.layers))
        for layer, k in zip(self.layers, keys):
            tgt = layer(tgt, memory, pos, memory_mask, k)
            outs.append(tgt)
        return tgt, outs
