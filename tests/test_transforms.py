"""jit == eager, vmap == loop, no retracing, gradients finite and flowing through the expectation."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import xla_options
from adamatcher_jax.api import functional
from adamatcher_jax.config import tiny
from adamatcher_jax.nn.model import AdaMatcher

from .conftest import assert_matches_official, load_pair, pair_inputs


@pytest.fixture(scope="module")
def tiny_model():
    return AdaMatcher(tiny(max_matches=64, fine_chunk=16, fine_canvas_sizes=(5, 12, 25)), rngs=nnx.Rngs(3))


@pytest.fixture(scope="module")
def jitted(tiny_model):
    apply, var = functional(tiny_model)
    return apply, xla_options.jit(apply), var


def _images(seed, h=64, w=96):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 1, (h + 16, w + 16, 3)).astype(np.float32)
    return base[:h, :w], base[8 : h + 8, 16 : w + 16]  # image 1 is a shifted crop


def _assert_tree_close(a, b, atol=1e-5):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype == bool or np.issubdtype(x.dtype, np.integer):
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, atol=atol, rtol=1e-5)


@pytest.mark.slow
def test_jit_equals_eager(jitted):
    apply, f, var = jitted
    im0, im1 = _images(0)
    eager = apply(var, im0, im1)
    _assert_tree_close(eager, f(var, im0, im1))
    assert eager.keypoints0.shape == (64, 2) and eager.valid.dtype == jnp.bool_


@pytest.mark.slow
def test_vmap_equals_loop(jitted):
    apply, f, var = jitted
    a0, a1 = _images(1)
    b0, b1 = _images(2)
    batched = xla_options.jit(jax.vmap(apply, in_axes=(None, 0, 0)))(var, np.stack([a0, b0]), np.stack([a1, b1]))
    for i, single in enumerate((f(var, a0, a1), f(var, b0, b1))):
        _assert_tree_close(jax.tree.map(lambda x, i=i: x[i], batched), single)


@pytest.mark.slow
def test_vmap_with_batch_axis_keeps_one_canvas_and_equals_loop(tiny_model, jitted):
    """With `batch_axis`, the canvas switch of the refinement stays a switch under vmap (vmap turns
    a per-pair switch into a select over every canvas), and the results are the single-pair ones."""
    _, f, var = jitted
    apply_b, _ = functional(tiny_model, batch_axis="pairs")
    apply, _ = functional(tiny_model)
    a0, a1 = _images(1)
    b0, b1 = _images(2)
    x0, x1 = np.stack([a0, b0]), np.stack([a1, b1])
    with_axis = jax.vmap(apply_b, in_axes=(None, 0, 0), axis_name="pairs")
    plain = jax.vmap(apply, in_axes=(None, 0, 0))
    n_cond = lambda fn: str(jax.make_jaxpr(fn)(var, x0, x1)).count("cond[")
    assert n_cond(with_axis) > n_cond(plain)
    batched = xla_options.jit(with_axis)(var, x0, x1)
    for i, single in enumerate((f(var, a0, a1), f(var, b0, b1))):
        _assert_tree_close(jax.tree.map(lambda x, i=i: x[i], batched), single)


def test_different_sizes(jitted):
    _, f, var = jitted
    im0, _ = _images(0, 64, 96)
    _, im1 = _images(0, 96, 64)
    out = f(var, im0, im1)
    assert out.covisibility0.shape == (8, 12) and out.covisibility1.shape == (12, 8)
    assert out.keypoints0.shape == (64, 2)


def test_no_retrace_for_same_shapes(tiny_model):
    apply, var = functional(tiny_model)
    traces = []

    @functools.wraps(apply)  # the same program as `jitted` (its name too): the executables of the
    def counted(v, a, b):  # tests above come from the persistent compilation cache
        traces.append(1)
        return apply(v, a, b)

    f = xla_options.jit(counted)  # with the compile options of `jitted`: the same cache keys
    for seed in range(3):
        jax.block_until_ready(f(var, *_images(seed)))
    assert len(traces) == 1
    im0, _ = _images(0, 64, 96)
    _, im1 = _images(0, 96, 64)
    jax.block_until_ready(f(var, im0, im1))  # the shapes of test_different_sizes
    assert len(traces) == 2  # a new shape traces (and compiles) once more


@pytest.mark.slow
def test_gradients_finite_tiny(tiny_model):
    apply, (params, rest) = functional(tiny_model, differentiable=True)
    im0, im1 = _images(4)

    def loss(p, a):
        out = apply((p, rest), a, im1)
        cas = jnp.mean(out.covisibility0) + jnp.mean(out.covisibility1)
        return cas + jnp.sum(jnp.where(out.valid, out.confidence, 0.0))

    gp, gi = xla_options.jit(jax.grad(loss, argnums=(0, 1)))(params, jnp.asarray(im0))
    leaves = jax.tree.leaves(gp)
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert any(np.abs(np.asarray(x)).max() > 0 for x in leaves)
    assert np.isfinite(np.asarray(gi)).all() and np.abs(np.asarray(gi)).max() > 0


@pytest.mark.slow
def test_refined_keypoints_carry_gradients(official_model):
    """With the fixture weights (pair d has 191 matches), the refined side of every valid match
    has a finite, non-zero gradient with respect to the fine head and the input image, and the
    differentiable path computes the official matches (as inference does, tests/test_parity.py)."""
    z = load_pair("tiny_full_128x160")
    im0, im1, _ = pair_inputs(z)
    apply, (params, rest) = functional(official_model, differentiable=True)

    def refined(p, a):
        out = apply((p, rest), a, im1)
        kp = jnp.where(out.direction == 1, out.keypoints0, out.keypoints1)
        return jnp.sum(jnp.where(out.valid[:, None], kp, 0.0)), out

    (val, out), (gp, gi) = xla_options.jit(jax.value_and_grad(refined, argnums=(0, 1), has_aux=True))(params, jnp.asarray(im0))
    assert_matches_official(out, z, kpt_atol=5e-4, prob_atol=1e-3)  # test_parity.py's tolerances
    assert int(out.valid.sum()) == 191
    head = gp["fine_module"]["heatmap_conv_3"]["kernel"][...]
    assert np.isfinite(np.asarray(head)).all() and np.abs(np.asarray(head)).max() > 0
    assert np.isfinite(np.asarray(gi)).all() and np.abs(np.asarray(gi)).max() > 0
    for x in jax.tree.leaves(gp):
        assert np.isfinite(np.asarray(x)).all()


@pytest.mark.slow
def test_one_to_one_assignment_is_mutual():
    """The LoFTR-style ablation: every cell appears in at most one match, on both sides."""
    import dataclasses

    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (128, 128, 3)).astype(np.float32)
    model = AdaMatcher(dataclasses.replace(tiny(), assignment="one_to_one", one_to_one_threshold=0.0), rngs=nnx.Rngs(0))
    m = xla_options.jit(lambda a, b: model(a, b))(img, img)
    v = np.asarray(m.valid)
    assert v.sum() > 0 and int(m.direction) == 0
    c0, c1 = np.asarray(m.cell0)[v], np.asarray(m.cell1)[v]
    assert len(np.unique(c0)) == len(c0) and len(np.unique(c1)) == len(c1)
    with pytest.raises(ValueError, match="assignment"):
        tiny(assignment="greedy")
