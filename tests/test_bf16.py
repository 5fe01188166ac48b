"""bfloat16 compute (config `compute_dtype`): the layers really run in bf16, parameters and
BatchNorm statistics stay float32, the outputs track the float32 model and training works."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher, tiny, xla_options
from adamatcher_jax.api import functional
from adamatcher_jax.bundled import DEFAULT_MODEL
from adamatcher_jax.convert import load_official
from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
from adamatcher_jax.training.step import OptimConfig, compiled_step, init_state, make_optimizer

from .conftest import DATA, require


def _pair(size):
    src = SyntheticPairs(list_images(require(DATA / "natural")), SyntheticConfig(size=size, max_zoom=1.5), seed=7)
    return next(batches(src, 1, num_threads=1))


@pytest.fixture(scope="module")
def pair():
    return _pair(128)


def _models():
    f32 = load_official(DEFAULT_MODEL)
    bf16 = load_official(DEFAULT_MODEL, dataclasses.replace(f32.cfg, compute_dtype="bfloat16"))
    return f32, bf16


def test_bad_compute_dtype_is_refused():
    with pytest.raises(ValueError, match="compute_dtype must be 'float32' or 'bfloat16'"):
        tiny(compute_dtype="float16")


@pytest.mark.slow
def test_bf16_layers_compute_in_bf16_and_track_float32(pair):
    f32, bf16 = _models()
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(nnx.state(bf16)) if jnp.issubdtype(x.dtype, jnp.floating))
    im0, im1 = pair["image0"][0], pair["image1"][0]
    a32, v32 = functional(f32, return_intermediates=True)
    a16, v16 = functional(bf16, return_intermediates=True)
    jaxpr = str(jax.make_jaxpr(a16)(v16, im0, im1))
    convs = [ln for ln in jaxpr.splitlines() if "conv_general_dilated" in ln]
    dots = [ln for ln in jaxpr.splitlines() if "dot_general" in ln]
    assert convs and all("bf16" in ln for ln in convs)  # every convolution
    assert sum("bf16" in ln for ln in dots) > len(dots) // 2  # the layers' matmuls (similarities stay f32)
    assert "bf16" not in str(jax.make_jaxpr(a32)(v32, im0, im1))  # the parity path has no bf16 at all
    m32, i32 = xla_options.jit(a32)(v32, im0, im1)
    m16, i16 = xla_options.jit(a16)(v16, im0, im1)
    for out in (m16.covisibility0, i16.coarse.scores.p0, m16.keypoints0):
        assert out.dtype == jnp.float32
    y32, y16 = np.asarray(i32.interaction.y0), np.asarray(i16.interaction.y0, np.float32)
    assert np.linalg.norm(y16 - y32) / np.linalg.norm(y32) < 0.05
    assert np.max(np.abs(np.asarray(m16.covisibility0) - np.asarray(m32.covisibility0))) < 0.1


@pytest.mark.slow
def test_bf16_training_step():
    """One training step of the tiny preset in bf16: finite loss close to the float32 loss, float32
    gradients (the update of float32 parameters)."""
    pair = _pair(256)  # training needs >= 256x256
    tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
    losses = []
    for dt in ("float32", "bfloat16"):
        gd, st = init_state(AdaMatcher(tiny(compute_dtype=dt), rngs=nnx.Rngs(0)), tx)
        step = compiled_step(gd, tx, None)  # float32: the compiled step of test_training (from the cache)
        new, m = step(st, pair, jax.random.key(0))
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(new.params))
        assert np.isfinite(float(m["loss"])) and float(m["grad_norm"]) > 0
        losses.append(float(m["loss"]))
    assert abs(losses[1] - losses[0]) < 0.05 * abs(losses[0]), losses
