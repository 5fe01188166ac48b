"""The static-shape refinement: exact nW, canvas formulation equals the exact-size computation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax.matching import refinement as R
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

    with jax.default_matmul_precision("highest"):
        exact = R.heatmap_expectation(head, other, centre, jnp.int32(nw), nw)
        for canvas in sorted({nw, min(nw + 3, 25), 25}):
            got = R.heatmap_expectation(head, other, centre, jnp.int32(nw), canvas)
            np.testing.assert_allclose(got[0], exact[0], atol=2e-5)  # rel
            np.testing.assert_allclose(got[1], exact[1], atol=2e-5)  # std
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
