"""The static-shape refinement: exact nW, canvas formulation equals the exact-size computation."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import xla_options
from adamatcher_jax.matching import refinement as R
from adamatcher_jax.nn.fine import FineModule, FinePair
from adamatcher_jax.nn.layers import group_norm


def test_window_size_matches_float64_floor():
    rng = np.random.default_rng(0)
    s = rng.uniform(1.0, 5.0, 20000).astype(np.float32)
    # values right around the integer boundaries k/5, where a float32 product would round up
    edges = np.array([k / 5 for k in range(5, 26)], np.float64)
    near = np.concatenate(
        [
            np.nextafter(edges.astype(np.float32), np.float32(0)),
            edges.astype(np.float32),
            np.nextafter(edges.astype(np.float32), np.float32(10)),
        ]
    )
    s = np.concatenate([s, near, np.float32([1.0, 1.2, 2.3, 5.0])])
    want = np.floor(5 * s.astype(np.float64)).astype(np.int32)
    got = np.asarray(jax.jit(jax.vmap(R.window_size))(jnp.asarray(s)))
    np.testing.assert_array_equal(got, np.maximum(want, 5))


def test_resample_matrix_identity_and_endpoints():
    np.testing.assert_allclose(R.resample_matrix(jnp.int32(5), 5), np.eye(5), atol=0)
    r = np.asarray(R.resample_matrix(jnp.int32(11), 16))
    assert np.allclose(r[11:], 0) and np.allclose(r[:11].sum(1), 1)
    assert r[0, 0] == 1 and r[10, 4] == 1  # align_corners: endpoints hit the corner samples


def _reference_head(params, sim):
    """The heatmap head at the exact size nW (no canvas), as the official code runs it."""
    w1, b1, scale, bias, w2, b2 = params
    h = jax.lax.conv_general_dilated(sim, w1, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")) + b1
    h = jax.nn.relu(group_norm(h, scale, bias, 4))
    return jnp.einsum("khwc,c->khw", h, w2) + b2


@pytest.mark.slow
@pytest.mark.parametrize("nw", [5, 6, 7, 11, 13, 25])
def test_canvas_equals_exact_size(nw):
    k, c = 6, 16
    keys = jax.random.split(jax.random.PRNGKey(nw), 8)
    params = (
        jax.random.normal(keys[0], (3, 3, c, c)) * 0.2,
        jax.random.normal(keys[1], (c,)) * 0.1,
        1 + 0.1 * jax.random.normal(keys[2], (c,)),
        0.1 * jax.random.normal(keys[3], (c,)),
        jax.random.normal(keys[4], (c,)),
        jnp.float32(0.3),
    )
    other = jax.random.normal(keys[5], (k, 25, c))
    centre = jax.random.normal(keys[6], (k, c)) * 0.3

    def head(sim, mask):
        w1, b1, scale, bias, w2, b2 = params
        h = jax.lax.conv_general_dilated(sim, w1, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")) + b1
        h = jax.nn.relu(group_norm(h, scale, bias, 4, mask))
        return jnp.einsum("khwc,c->khw", h, w2) + b2

    @functools.cache
    def expectation(canvas):  # one compiled program per canvas (eagerly: ~40 compiles each)
        return xla_options.jit(lambda o, c: R.heatmap_expectation(head, o, c, jnp.int32(nw), canvas))(other, centre)

    with jax.default_matmul_precision("highest"):
        exact = expectation(nw)
        for canvas in sorted({nw, min(nw + 3, 25), 25}):
            got = expectation(canvas)
            np.testing.assert_allclose(got[0], exact[0], atol=2e-5)  # rel
            # std compared as the variance: it is sqrt(E[x^2] - E[x]^2), and for a peaked heatmap
            # (std ~0.003) the canvas's other summation order moves the difference by ~1e-6,
            # which the square root turns into 1.4e-4 (measured on an AMD EPYC CPU)
            np.testing.assert_allclose(np.square(got[1]), np.square(exact[1]), atol=1e-5)
            np.testing.assert_allclose(np.asarray(got[2])[:, :nw, :nw], exact[2], atol=2e-6)
            assert np.all(np.asarray(got[2])[:, nw:, :] == 0) and np.all(np.asarray(got[2])[:, :, nw:] == 0)
        # and the exact-size run equals an unmasked head on the exact grid
        r = R.resample_matrix(jnp.int32(nw), nw)
        al = jnp.einsum("ua,vb,kabc->kuvc", r, r, other.reshape(k, 5, 5, c))
        sim = al * jnp.einsum("kuvc,kc->kuv", al, centre)[..., None]
        logits = _reference_head(params, sim).reshape(k, -1)
        np.testing.assert_allclose(np.asarray(exact[4]).reshape(k, -1), logits, rtol=1e-5, atol=1e-5)


def test_canvas_index():
    sizes = (5, 6, 7, 9, 12, 16, 20, 25)
    for nw in range(5, 26):
        i = int(R.canvas_index(jnp.int32(nw), sizes))
        assert sizes[i] >= nw and (i == 0 or sizes[i - 1] < nw)


def test_gather_windows_zero_padding():
    f2 = jnp.arange(8 * 12 * 1, dtype=jnp.float32).reshape(8, 12, 1) + 1
    win = np.asarray(R.gather_windows(f2, jnp.array([0, 5], jnp.int32), 3))  # 1/8 grid 2x3
    w0 = win[0, :, 0].reshape(5, 5)
    assert np.all(w0[:2] == 0) and np.all(w0[:, :2] == 0)  # above / left of the image
    assert w0[2, 2] == f2[0, 0, 0]
    w5 = win[1, :, 0].reshape(5, 5)  # cell (x=2, y=1): centre at 1/2-pixel (8, 4)
    assert w5[2, 2] == f2[4, 8, 0]


@pytest.mark.parametrize("stride", [1, 2])
def test_pointwise_conv_equals_the_convolution(stride):
    """1x1 convolutions run as a matmul (`layers.pointwise_conv`): same values and gradients as
    lax.conv_general_dilated, odd sizes and stride 2 included; other kernels are passed through."""
    from jax import lax

    from adamatcher_jax.nn.layers import pointwise_conv

    rng = np.random.default_rng(stride)
    x = jnp.asarray(rng.normal(size=(2, 9, 13, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(1, 1, 6, 5)), jnp.float32)
    dn = lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    args = ((stride, stride), ((0, 0), (0, 0)))

    def f(conv):
        return lambda x, w: jnp.sum(jnp.sin(conv(x, w, *args, dimension_numbers=dn, precision="highest")))

    ref = lax.conv_general_dilated(x, w, *args, dimension_numbers=dn, precision="highest")
    out = pointwise_conv(x, w, *args, dimension_numbers=dn, precision="highest")
    assert out.shape == ref.shape == (2, -(-9 // stride), -(-13 // stride), 5)
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-6)
    for a, b in zip(jax.grad(f(pointwise_conv), (0, 1))(x, w), jax.grad(f(lax.conv_general_dilated), (0, 1))(x, w), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    w3 = jnp.asarray(rng.normal(size=(3, 3, 6, 5)), jnp.float32)
    pad = ((stride, stride), ((1, 1), (1, 1)))
    np.testing.assert_array_equal(
        pointwise_conv(x, w3, *pad, dimension_numbers=dn), lax.conv_general_dilated(x, w3, *pad, dimension_numbers=dn)
    )


@pytest.mark.parametrize("k,size", [(7, (18, 23)), (3, (17, 12)), (3, (32, 32))])
def test_strided_conv_forward_is_the_convolution_and_its_weight_gradient_matches(k, size):
    """Stride-2 k x k convolutions (`layers.strided_conv`, the stem and the ResNet blocks' first
    convolutions): forward bitwise XLA's convolution; the weight gradient taken through the
    space-to-depth form equals autodiff's to float32 rounding, odd sizes included; the input
    gradient is XLA's; other strides / paddings are passed through."""
    from jax import lax

    from adamatcher_jax.nn.layers import conv, strided_conv

    rng = np.random.default_rng(k)
    x = jnp.asarray(rng.normal(size=(2, *size, 3)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, k, 3, 8)), jnp.float32)
    dn = lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    p = k // 2
    args = ((2, 2), ((p, p), (p, p)))

    def f(cv):
        return lambda x, w: jnp.sum(jnp.sin(cv(x, w, *args, dimension_numbers=dn, precision="highest")))

    ref = lax.conv_general_dilated(x, w, *args, dimension_numbers=dn, precision="highest")
    np.testing.assert_array_equal(strided_conv(x, w, *args, dimension_numbers=dn, precision="highest"), ref)
    gx, gw = jax.jit(jax.grad(f(strided_conv), (0, 1)))(x, w)
    rx, rw = jax.grad(f(lax.conv_general_dilated), (0, 1))(x, w)
    np.testing.assert_allclose(gx, rx, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gw, rw, rtol=0, atol=1e-5 * float(jnp.abs(rw).max()))
    assert float(jnp.abs(rw).max()) > 0
    for other in (((1, 1), ((p, p), (p, p))), ((2, 2), ((p, p + 1), (p, p)))):
        np.testing.assert_array_equal(
            strided_conv(x, w, *other, dimension_numbers=dn), lax.conv_general_dilated(x, w, *other, dimension_numbers=dn)
        )
    from flax import nnx

    assert conv(3, 8, k, 2, rngs=nnx.Rngs(0)).conv_general_dilated is strided_conv


@pytest.mark.parametrize("xla_weight_grad", [False, True], ids=["taps", "xla"])
@pytest.mark.parametrize("k,shape", [(3, (3, 9, 7, 5)), (3, (1, 1, 1, 4)), (5, (2, 8, 11, 3))])
def test_same_conv_forward_is_the_convolution_and_its_weight_gradient_matches(k, shape, xla_weight_grad, monkeypatch):
    """Stride-1 k x k convolutions (`layers.same_conv`, the 3x3 convolutions of the backbone, FPN,
    CAS head and fine heatmap): forward and input gradient bitwise XLA's; the weight gradient from
    the k^2 tap matmuls (or XLA's own, the choice at LLVM level 0) equals autodiff's to float32
    rounding, on grids smaller than the kernel and odd sizes; other paddings are passed through."""
    from flax import nnx
    from jax import lax

    from adamatcher_jax.nn import layers
    from adamatcher_jax.nn.layers import conv, same_conv

    monkeypatch.setattr(layers, "_xla_weight_grad", lambda: xla_weight_grad)
    calls = []
    taps = layers._taps_weight_grad
    monkeypatch.setattr(layers, "_taps_weight_grad", lambda *a: calls.append(1) or taps(*a))

    rng = np.random.default_rng(k + shape[0])
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, k, shape[-1], 6)), jnp.float32)
    dn = lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    p = k // 2
    args = ((1, 1), ((p, p), (p, p)))

    def f(cv):
        return lambda x, w: jnp.sum(jnp.sin(cv(x, w, *args, dimension_numbers=dn, precision="highest")))

    ref = lax.conv_general_dilated(x, w, *args, dimension_numbers=dn, precision="highest")
    np.testing.assert_array_equal(same_conv(x, w, *args, dimension_numbers=dn, precision="highest"), ref)
    gx, gw = jax.jit(jax.grad(f(same_conv), (0, 1)))(x, w)
    rx, rw = jax.jit(jax.grad(f(lax.conv_general_dilated), (0, 1)))(x, w)
    np.testing.assert_array_equal(gx, rx)
    assert float(jnp.abs(rw).max()) > 0
    np.testing.assert_allclose(gw, rw, rtol=0, atol=1e-5 * float(jnp.abs(rw).max()))
    assert bool(calls) != xla_weight_grad  # the path under test is the one taken
    other = ((1, 1), ((p, p + 1), (p, p)))
    np.testing.assert_array_equal(
        same_conv(x, w, *other, dimension_numbers=dn), lax.conv_general_dilated(x, w, *other, dimension_numbers=dn)
    )
    assert conv(3, 8, k, 1, rngs=nnx.Rngs(0)).conv_general_dilated is same_conv


@pytest.mark.slow
def test_both_weight_gradient_forms_agree_through_the_backbone(monkeypatch):
    """The two forms `same_conv` chooses between (the k^2 taps at the default level, XLA's own at
    LLVM level 0) give the same weight gradients through the tiny preset's whole backbone in
    training mode (BatchNorm with batch statistics; 14 stride-1 convolutions), to float32 rounding."""
    from adamatcher_jax.config import tiny
    from adamatcher_jax.nn import layers
    from adamatcher_jax.nn.model import AdaMatcher

    model = AdaMatcher(tiny(), rngs=nnx.Rngs(0))
    model.train()
    gd, params, rest = nnx.split(model.backbone, nnx.Param, ...)
    x = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (2, 64, 64, 3)), jnp.float32)

    def loss(bb):
        f8, f2 = bb(x)
        return jnp.sum(f8 * f8) + jnp.sum(jnp.sin(f2))

    @jax.jit
    def weight_grads(p, r):  # the statistics' update stays inside the trace
        return nnx.grad(loss)(nnx.merge(gd, p, r))

    grads, calls, taps_fn = {}, [], layers._taps_weight_grad
    monkeypatch.setattr(layers, "_taps_weight_grad", lambda *a: calls.append(1) or taps_fn(*a))
    for form in (False, True):
        monkeypatch.setattr(layers, "_xla_weight_grad", lambda form=form: form)
        with jax.default_matmul_precision("highest"):
            grads[form] = jax.tree.leaves(weight_grads(params, rest))
        weight_grads.clear_cache()  # the form is chosen at trace time
        if not form:
            n_taps, calls[:] = len(calls), []
    assert n_taps >= 10 and not calls, (n_taps, len(calls))  # each form ran where it was asked for
    taps, xla = grads[False], grads[True]
    assert len(taps) == len(xla) > 20
    for a, b in zip(taps, xla):
        a, b = np.asarray(a), np.asarray(b)
        assert np.abs(a).max() > 0
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * np.abs(a).max())


def _group_norm_reference(x, scale, bias, groups, mask, eps=1e-5):
    """torch.nn.GroupNorm's two-pass statistics in float64, restricted to the mask's positions."""
    x = np.asarray(x, np.float64)
    k, h, w, c = x.shape
    g = x.reshape(k, h * w, groups, c // groups)
    sel = np.asarray(mask).reshape(h * w)
    mean = g[:, sel].mean(axis=(1, 3), keepdims=True)
    var = ((g[:, sel] - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    y = (g - mean) / np.sqrt(var + eps)
    return y.reshape(x.shape) * np.asarray(scale) + np.asarray(bias)


@pytest.mark.parametrize("masked", [False, True])
def test_group_norm_matches_float64_two_pass(masked):
    rng = np.random.default_rng(3)
    k, s, c, groups = 5, 9, 16, 4
    # heatmap-head-like values: a large per-channel offset on top of the spread (1e5 in the model)
    x = (rng.normal(size=(k, s, s, c)) * 50 + rng.normal(size=(1, 1, 1, c)) * 1e5).astype(np.float32)
    scale = (1 + 0.1 * rng.normal(size=c)).astype(np.float32)
    bias = (0.1 * rng.normal(size=c)).astype(np.float32)
    valid = np.arange(s) < (6 if masked else s)
    mask = valid[:, None] & valid[None, :]
    want = _group_norm_reference(x, scale, bias, groups, mask)
    # the statistics are float32 at highest precision even under a lower default matmul precision
    with jax.default_matmul_precision("bfloat16"):
        got = np.asarray(jax.jit(lambda x: group_norm(x, scale, bias, groups, jnp.asarray(mask) if masked else None))(x))
    np.testing.assert_allclose(got[:, mask], want[:, mask], atol=2e-3)
    # (a CPU computes float32 dots in float32 whatever the setting: check the requested precision)
    jaxpr = jax.make_jaxpr(lambda x: group_norm(x, scale, bias, groups, jnp.asarray(mask)))(x)
    dots = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "dot_general"]
    assert dots and all(e.params["precision"] == (jax.lax.Precision.HIGHEST,) * 2 for e in dots)

    # gradients agree with the plain-reduction formulation
    def plain(x):
        g = x.reshape(k, s, s, groups, c // groups)
        m = jnp.asarray(mask, x.dtype)[:, :, None, None]
        n = jnp.sum(m) * (c // groups)
        mean = jnp.sum(g * m, axis=(1, 2, 4), keepdims=True) / n
        var = jnp.sum(((g - mean) * m) ** 2, axis=(1, 2, 4), keepdims=True) / n
        return ((g - mean) / jnp.sqrt(var + 1e-5)).reshape(x.shape) * scale + bias

    xs = jnp.asarray(x / 1e4)
    cot = jnp.asarray(rng.normal(size=x.shape).astype(np.float32)) * jnp.asarray(mask, jnp.float32)[:, :, None]
    g_new = jax.vjp(lambda x: group_norm(x, scale, bias, groups, jnp.asarray(mask)), xs)[1](cot)[0]
    g_old = jax.vjp(plain, xs)[1](cot)[0]
    np.testing.assert_allclose(np.asarray(g_new), np.asarray(g_old), rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(g_old))))


@pytest.mark.parametrize("shape", [(7, 25, 4, 4), (3, 25, 8, 16), (2, 40, 4, 8)])
def test_linear_attention_short_form_equals_matmul_form(shape):
    from adamatcher_jax.nn.attention import linear_attention

    kq, kk, kv, km = jax.random.split(jax.random.PRNGKey(len(shape) + shape[0]), 4)
    q, k, v = (jax.random.normal(kx, shape) * 2 for kx in (kq, kk, kv))
    qm = jax.random.bernoulli(km, 0.8, shape[:2])
    km_ = jax.random.bernoulli(kq, 0.7, shape[:2])
    for masks in ((None, None), (qm, km_)):
        want = linear_attention(q, k, v, *masks)
        got = linear_attention(q, k, v, *masks, short=True)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-6, atol=2e-6 * float(jnp.max(jnp.abs(want))))


@pytest.mark.parametrize("scale", [1.0, 2.3])
def test_inference_loop_is_independent_of_the_chunk_size(scale):
    """The inference loop refines chunk by chunk and stops after the last chunk holding valid
    slots: every chunk size gives the same offsets on the valid slots (the default changed
    512 -> 128 on this), and chunks past the valid ones stay unrefined (zeros)."""
    d, dc, k, n_valid = 16, 32, 64, 37
    fine = FineModule(dc, d, 4, 4, rngs=nnx.Rngs(0))
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    pair = FinePair(
        jax.random.normal(keys[0], (24, 32, d)),
        jax.random.normal(keys[1], (24, 32, d)),
        jax.random.normal(keys[2], (48, dc)),
        jax.random.normal(keys[3], (48, dc)),
        8,
        8,
    )
    cell0 = jax.random.randint(keys[4], (k,), 0, 48)
    cell1 = jax.random.randint(keys[5], (k,), 0, 48)

    def run(chunk):
        out = fine.refine(pair, cell0, cell1, jnp.int32(1), jnp.float32(scale), jnp.int32(n_valid), canvas_sizes=(5, 12), chunk=chunk)
        return np.asarray(out.rel), np.asarray(out.std)

    rel8, std8 = run(8)
    rel64, std64 = run(64)
    np.testing.assert_allclose(rel8[:n_valid], rel64[:n_valid], rtol=1e-5, atol=1e-6)  # summation order only
    np.testing.assert_allclose(std8[:n_valid], std64[:n_valid], rtol=1e-5, atol=1e-6)
    assert np.all(rel8[40:] == 0) and np.all(std8[40:] == 0)  # 5 chunks of 8 hold the 37 valid slots
    assert np.all(std64 > 0)  # one chunk of 64: all slots refined
