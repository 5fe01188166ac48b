"""Sine positional encoding of the 1/8 features (spec section 5), with the official quirks.

Positions start at 1, and the frequency term keeps LoFTR's operator-precedence bug:
`exp(2k * (-(ln 10000 / d) // 2))` = exp(-2k), so only the first few frequencies vary.
"""

from __future__ import annotations

import math

import jax.numpy as jnp


def sine_position_table(h: int, w: int, d_model: int):
    """PE table [h, w, d_model] (channels last), float32; channel 4k..4k+3 = sin x, cos x, sin y, cos y."""
    factor = -math.log(10000.0) / d_model // 2  # the official precedence: ((-ln 1e4) / d) // 2 = -1.0
    k2 = jnp.arange(0, d_model // 2, 2, dtype=jnp.float32)  # 2k
    div = jnp.exp(k2 * jnp.float32(factor))  # [d/4]
    xs = jnp.arange(1, w + 1, dtype=jnp.float32)[None, :, None] * div  # [1, w, d/4]
    ys = jnp.arange(1, h + 1, dtype=jnp.float32)[:, None, None] * div  # [h, 1, d/4]
    sx = jnp.broadcast_to(jnp.sin(xs), (h, w, div.shape[0]))
    cx = jnp.broadcast_to(jnp.cos(xs), (h, w, div.shape[0]))
    sy = jnp.broadcast_to(jnp.sin(ys), (h, w, div.shape[0]))
    cy = jnp.broadcast_to(jnp.cos(ys), (h, w, div.shape[0]))
    return jnp.stack([sx, cx, sy, cy], axis=-1).reshape(h, w, d_model)
