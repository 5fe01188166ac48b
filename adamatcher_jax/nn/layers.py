"""Small building blocks with PyTorch-identical numerics (padding, eps, variance formulas).

Flax defaults differ from PyTorch in ways that matter for parity: LayerNorm eps 1e-6 and the
"fast" E[x^2]-E[x]^2 variance. Everything here uses eps 1e-5 and the two-pass variance.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

# Compute dtype of the layers built inside `compute_dtype(...)` (None: float32 everywhere, the
# parity path). Parameters and BatchNorm statistics stay float32 either way (flax `param_dtype`);
# the layers cast inputs and weights to the compute dtype.
_COMPUTE = contextvars.ContextVar("adamatcher_compute_dtype", default=None)


@contextlib.contextmanager
def compute_dtype(dtype):
    """Layers constructed in this block compute in `dtype` (e.g. jnp.bfloat16; None = float32)."""
    token = _COMPUTE.set(dtype)
    try:
        yield
    finally:
        _COMPUTE.reset(token)


def conv(cin: int, cout: int, k: int, stride: int = 1, *, bias: bool = False, rngs: nnx.Rngs) -> nnx.Conv:
    """PyTorch-style Conv2d (symmetric zero padding k//2) on NHWC tensors; 1x1 convolutions run
    as matmuls (`pointwise_conv`), the weight gradients of the others through `strided_conv` /
    `same_conv`."""
    p = k // 2
    fn = pointwise_conv if k == 1 else strided_conv if stride == 2 else same_conv if stride == 1 else None
    kw = {"conv_general_dilated": fn} if fn is not None else {}
    return nnx.Conv(cin, cout, (k, k), strides=stride, padding=((p, p), (p, p)), use_bias=bias, dtype=_COMPUTE.get(), rngs=rngs, **kw)


def _plain(kw) -> bool:
    """No dilation, one feature group, no output sharding: the case the rewrites below handle."""
    unit = all(kw.get(d) in (None, 1) or tuple(kw[d]) == (1, 1) for d in ("lhs_dilation", "rhs_dilation"))
    return unit and kw.get("feature_group_count", 1) == 1 and kw.get("out_sharding") is None


def pointwise_conv(lhs, rhs, window_strides, padding, **kw):
    """`lax.conv_general_dilated` (same arguments) of a 1x1 kernel (NHWC x HWIO, no padding or
    dilation) as a strided slice and one matmul. Same values as XLA CPU's convolution (bitwise in
    our tests), 1.3x faster forward and 2-2.4x faster reverse pass on this CPU (docs/history/measurement_log.md);
    other cases go to the convolution."""
    no_pad = not isinstance(padding, str) and all(tuple(q) == (0, 0) for q in padding)
    if rhs.shape[:2] != (1, 1) or lhs.ndim != 4 or not no_pad or not _plain(kw):
        return lax.conv_general_dilated(lhs, rhs, window_strides, padding, **kw)
    sy, sx = window_strides
    x = lhs[:, ::sy, ::sx] if (sy, sx) != (1, 1) else lhs
    return lax.dot_general(
        x, rhs[0, 0], (((3,), (0,)), ((), ())), precision=kw.get("precision"), preferred_element_type=kw.get("preferred_element_type")
    )


def _space_to_depth_conv(x, w, padding, precision, preferred_element_type):
    """A stride-2 k x k convolution (k odd, symmetric zero padding p) of x [N, H, W, C] as a
    stride-1 (k+1)/2 convolution over the 2x2 space-to-depth rearrangement of x [N, H', W', 4C],
    with w [k, k, C, O] padded by one zero tap in front to (k+1) x (k+1). Same output as the
    direct form up to float32 summation order."""
    n, h_in, w_in, c = x.shape
    k = w.shape[0]
    big, q = k + 1, padding + 1
    h = (h_in + 2 * padding - k) // 2 + 1
    wd = (w_in + 2 * padding - k) // 2 + 1
    xp = jnp.pad(x, ((0, 0), (q, 2 * h + big - 2 - h_in - q), (q, 2 * wd + big - 2 - w_in - q), (0, 0)))
    hp, wp = xp.shape[1] // 2, xp.shape[2] // 2
    s2d = xp.reshape(n, hp, 2, wp, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, hp, wp, 4 * c)
    w2 = jnp.pad(w, ((1, 0), (1, 0), (0, 0), (0, 0))).reshape(big // 2, 2, big // 2, 2, c, -1)
    w2 = w2.transpose(0, 2, 1, 3, 4, 5).reshape(big // 2, big // 2, 4 * c, -1)
    return lax.conv_general_dilated(
        s2d,
        w2,
        (1, 1),
        "VALID",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=precision,
        preferred_element_type=preferred_element_type,
    )


def _direct(x, w, stride, padding, precision, preferred_element_type):
    return lax.conv_general_dilated(
        x,
        w,
        (stride, stride),
        ((padding, padding), (padding, padding)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=precision,
        preferred_element_type=preferred_element_type,
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _conv(x, w, stride, padding, precision, preferred_element_type):
    """XLA's convolution and input gradient; the weight gradient of `strided_conv` / `same_conv`."""
    return _direct(x, w, stride, padding, precision, preferred_element_type)


def _conv_fwd(x, w, stride, padding, precision, preferred_element_type):
    return _conv(x, w, stride, padding, precision, preferred_element_type), (x, w)


def _conv_bwd(stride, padding, precision, preferred_element_type, res, g):
    x, w = res
    _, vjp_x = jax.vjp(lambda x_: _direct(x_, w, stride, padding, precision, preferred_element_type), x)  # XLA's own
    if stride == 2:  # linear in w: the vjp at any point is the weight gradient
        _, vjp_w = jax.vjp(lambda w_: _space_to_depth_conv(x, w_, padding, precision, preferred_element_type), w)
        dw = vjp_w(g)[0]
    elif _xla_weight_grad():
        _, vjp_w = jax.vjp(lambda w_: _direct(x, w_, stride, padding, precision, preferred_element_type), w)
        dw = vjp_w(g)[0]
    else:
        dw = _taps_weight_grad(x, g, w.shape[0], padding, precision, preferred_element_type)
    return vjp_x(g)[0], dw.astype(w.dtype)


_conv.defvjp(_conv_fwd, _conv_bwd)


def strided_conv(lhs, rhs, window_strides, padding, **kw):
    """`lax.conv_general_dilated` (same arguments) of a stride-2 k x k kernel (k odd, NHWC x HWIO,
    padding k // 2): the same forward (XLA's convolution, bitwise), with the weight gradient taken
    through the space-to-depth form (`_space_to_depth_conv`), which XLA CPU runs 2-4x faster than
    its own weight gradient for few input channels (the 7x7 stem on RGB: 76 -> 22 ms for 4 x 256^2
    images, forward included; docs/history/measurement_log.md, 2026-12-18). Other cases go to the convolution."""
    k = rhs.shape[0]
    p = k // 2
    sym = not isinstance(padding, str) and all(tuple(q) == (p, p) for q in padding)
    if lhs.ndim != 4 or rhs.shape[1] != k or k % 2 == 0 or tuple(window_strides) != (2, 2) or not sym or not _plain(kw):
        return lax.conv_general_dilated(lhs, rhs, window_strides, padding, **kw)
    return _conv(lhs, rhs, 2, p, kw.get("precision"), kw.get("preferred_element_type"))


def _xla_weight_grad() -> bool:
    """Whether `same_conv` takes XLA's own weight gradient instead of the taps: in programs compiled
    at LLVM level 0 (`xla_options.unoptimised_codegen`, the fast compiles of notebooks and tests),
    where the taps' k^2 row-window slices become unvectorised copy loops. Tiny preset's training
    step at 256 px there (2-core AMD EPYC Zen 5, 2026-12-24, back to back): taps 1.22-1.34 s per
    step and 12.6-13.2 s to compile, XLA's 0.66-0.87 s and 11.2-11.7 s; at the default level the
    taps are the faster (`same_conv`)."""
    from adamatcher_jax import xla_options

    return xla_options.unoptimised_codegen()


def _taps_weight_grad(x, g, k: int, padding: int, precision, preferred_element_type):
    """The weight gradient of a stride-1 k x k convolution (NHWC x HWIO, symmetric zero padding)
    as k^2 matmuls. On the flattened padded input [N*Hp*Wp, C], tap (i, j) is the contiguous row
    window starting at i*Wp + j, contracted over the rows with the output cotangent laid out on the
    same padded grid (zeros outside the output, so no window row wraps into the next image row).
    Returns [k, k, C, O]."""
    n, h, w, o = g.shape
    c = x.shape[-1]
    hp, wp = h + 2 * padding, w + 2 * padding
    xf = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0))).reshape(n * hp * wp, c)
    rows = n * hp * wp - (k - 1) * (wp + 1)
    gf = jnp.pad(g, ((0, 0), (0, hp - h), (0, wp - w), (0, 0))).reshape(n * hp * wp, o)[:rows]
    dims = (((0,), (0,)), ((), ()))
    taps = [
        lax.dot_general(
            lax.slice_in_dim(xf, i * wp + j, i * wp + j + rows),
            gf,
            dims,
            precision=precision,
            preferred_element_type=preferred_element_type,
        )
        for i in range(k)
        for j in range(k)
    ]
    return jnp.stack(taps).reshape(k, k, c, o)


def same_conv(lhs, rhs, window_strides, padding, **kw):
    """`lax.conv_general_dilated` (same arguments) of a stride-1 k x k kernel (k odd, NHWC x HWIO,
    padding k // 2): the same forward (XLA's convolution, bitwise) and input gradient, with the
    weight gradient taken as k^2 tap matmuls (`_taps_weight_grad`). XLA CPU expresses that gradient
    as a convolution whose window is the whole image; its YNNPACK kernel runs it far below the
    machine's matmul rate when the batch is large and the image small: the fine heatmap conv of the
    official model in training (384 windows of 25x25, 128 channels) took 7.0 s of an 18-20 s step,
    the taps 0.4 s (docs/history/measurement_log.md, 2026-12-24). Programs compiled at LLVM level 0
    take XLA's weight gradient (`_xla_weight_grad`). Other cases go to the convolution."""
    k = rhs.shape[0]
    p = k // 2
    sym = not isinstance(padding, str) and all(tuple(q) == (p, p) for q in padding)
    if lhs.ndim != 4 or rhs.shape[1] != k or k % 2 == 0 or tuple(window_strides) != (1, 1) or not sym or not _plain(kw):
        return lax.conv_general_dilated(lhs, rhs, window_strides, padding, **kw)
    return _conv(lhs, rhs, 1, p, kw.get("precision"), kw.get("preferred_element_type"))


def linear(cin: int, cout: int, *, bias: bool = False, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(cin, cout, use_bias=bias, dtype=_COMPUTE.get(), rngs=rngs)


def layer_norm(d: int, *, rngs: nnx.Rngs) -> nnx.LayerNorm:
    return nnx.LayerNorm(d, epsilon=1e-5, use_fast_variance=False, dtype=_COMPUTE.get(), rngs=rngs)


def batch_norm(d: int, *, rngs: nnx.Rngs) -> nnx.BatchNorm:
    # PyTorch momentum 0.1 on the new statistic == flax momentum 0.9 on the old one.
    return nnx.BatchNorm(d, use_running_average=True, momentum=0.9, epsilon=1e-5, use_fast_variance=False, dtype=_COMPUTE.get(), rngs=rngs)


class GroupNorm(nnx.Module):
    """GroupNorm parameters; the (optionally masked) normalisation is `group_norm` below."""

    def __init__(self, num_groups: int, num_channels: int):
        self.num_groups = num_groups
        self.scale = nnx.Param(jnp.ones((num_channels,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_channels,), jnp.float32))

    def __call__(self, x, mask=None):
        return group_norm(x, self.scale[...], self.bias[...], self.num_groups, mask)


def group_norm(x, scale, bias, num_groups: int, mask=None, eps: float = 1e-5):
    """GroupNorm over the spatial axes of x [..., H, W, C]; `mask` [H, W] restricts the statistics.

    Two-pass biased variance as torch.nn.GroupNorm (values reach 1e5 in the heatmap head, where the
    one-pass formula loses precision). The masked sums over the H*W positions are float32 matmuls
    against the mask (highest precision whatever the default): on CPU 2x faster forward and
    backward than reductions over the non-adjacent (H, W, channels-of-group) axes
    (docs/DESIGN.md), same values up to summation order.
    """
    *lead, h, w, c = x.shape
    out_dtype = x.dtype
    x = x.astype(jnp.promote_types(x.dtype, jnp.float32))  # statistics in float32 (bf16 compute)
    cg = c // num_groups
    xf = x.reshape(*lead, h * w, c)
    m = jnp.ones((h * w,), x.dtype) if mask is None else mask.reshape(h * w).astype(x.dtype)
    n = jnp.sum(m) * cg

    def group_mean(t):  # [..., P, C] -> masked mean per group, broadcast back to [..., 1, C]
        s = jnp.einsum("...pc,p->...c", t, m, precision=lax.Precision.HIGHEST)
        s = jnp.sum(s.reshape(*lead, num_groups, cg), axis=-1, keepdims=True) / n
        return jnp.broadcast_to(s, (*lead, num_groups, cg)).reshape(*lead, 1, c)

    d = xf - group_mean(xf)
    var = group_mean(d * d)
    y = d * (1.0 / jnp.sqrt(var + eps))
    return (y.reshape(x.shape) * scale + bias).astype(out_dtype)


def _align_corners_taps(n_in: int, n_out: int):
    """Source taps of PyTorch bilinear interpolation with align_corners=True (float32 arithmetic)."""
    if n_out > 1:
        ratio = np.float32(n_in - 1) / np.float32(n_out - 1)
    else:
        ratio = np.float32(0)
    src = (ratio * np.arange(n_out, dtype=np.float32)).astype(np.float32)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    lam1 = np.clip(src - i0.astype(np.float32), 0, 1).astype(np.float32)
    lam0 = (np.float32(1) - lam1).astype(np.float32)
    i1 = i0 + (i0 < n_in - 1)
    return i0, i1, lam0, lam1


def resize_bilinear_align_corners(x, out_h: int, out_w: int):
    """Bilinear resize of x [..., H, W, C] with align_corners=True (`jax.image.resize` uses
    half-pixel centres and cannot reproduce PyTorch here)."""
    h, w = x.shape[-3], x.shape[-2]
    y0, y1, ly0, ly1 = _align_corners_taps(h, out_h)
    x0, x1, lx0, lx1 = _align_corners_taps(w, out_w)
    r0 = jnp.take(x, y0, axis=-3)
    r1 = jnp.take(x, y1, axis=-3)
    lx0 = jnp.asarray(lx0)[:, None]
    lx1 = jnp.asarray(lx1)[:, None]
    top = lx0 * jnp.take(r0, x0, axis=-2) + lx1 * jnp.take(r0, x1, axis=-2)
    bot = lx0 * jnp.take(r1, x0, axis=-2) + lx1 * jnp.take(r1, x1, axis=-2)
    return jnp.asarray(ly0)[:, None, None] * top + jnp.asarray(ly1)[:, None, None] * bot
