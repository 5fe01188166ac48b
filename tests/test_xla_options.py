"""The library's XLA compile options (adamatcher_jax.xla_options): YNNPACK fusions off on CPU."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import io, xla_options
from adamatcher_jax.api import functional
from adamatcher_jax.config import tiny
from adamatcher_jax.matcher import Matcher
from adamatcher_jax.nn.model import AdaMatcher


def test_options_follow_platform_opt_out_and_user_flags(monkeypatch):
    monkeypatch.delenv(xla_options.OPT_OUT, raising=False)
    monkeypatch.delenv(xla_options.FAST_COMPILE, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    assert xla_options.compiler_options("cpu") == {xla_options.OPTION: ""}
    assert xla_options.compiler_options("gpu") == {}
    monkeypatch.setenv(xla_options.OPT_OUT, "1")
    assert xla_options.compiler_options("cpu") == {}
    monkeypatch.setenv(xla_options.OPT_OUT, "0")
    assert xla_options.compiler_options("cpu") == {xla_options.OPTION: ""}
    monkeypatch.setenv("XLA_FLAGS", f"--{xla_options.OPTION}=LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT")
    assert xla_options.compiler_options("cpu") == {}  # the user's own setting wins


def test_fast_compile_adds_its_options_on_cpu_only(monkeypatch):
    """ADAMATCHER_JAX_FAST_COMPILE=1 (the test suite sets it): LLVM level 0, no fusion emitters and
    one codegen module on the CPU (where this XLA knows them), nothing elsewhere; a level the user
    set in XLA_FLAGS wins."""
    monkeypatch.delenv(xla_options.OPT_OUT, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "")
    for off in ("", "0", "no"):
        monkeypatch.setenv(xla_options.FAST_COMPILE, off)
        assert xla_options.compiler_options("cpu") == {xla_options.OPTION: ""}
        assert xla_options.fast_compile_options("cpu") == {}
    monkeypatch.setenv(xla_options.FAST_COMPILE, "1")
    assert xla_options.fast_compile_options("cpu") == xla_options.FAST_COMPILE_OPTIONS
    assert xla_options.fast_compile_options("gpu") == {}
    opts = xla_options.compiler_options("cpu")
    assert opts == {xla_options.OPTION: "", **xla_options.FAST_COMPILE_OPTIONS}, opts  # this JAX knows both
    assert xla_options.compiler_options("gpu") == {}
    monkeypatch.setenv(xla_options.OPT_OUT, "1")
    assert xla_options.compiler_options("cpu") == xla_options.FAST_COMPILE_OPTIONS
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=2")
    not_level = {k: v for k, v in xla_options.FAST_COMPILE_OPTIONS.items() if k != "xla_backend_optimization_level"}
    assert not_level and xla_options.compiler_options("cpu") == not_level
    # the options compile, and the program computes what the default compile does
    x = jax.numpy.linspace(-3.0, 3.0, 4096).reshape(64, 64)

    def f(x):
        return jax.nn.gelu(x @ x.T, approximate=False).sum(axis=1) / jax.numpy.linalg.norm(x, axis=1)

    seen, real = [], jax.jit

    def spy(fn, **kw):
        seen.append(kw.get("compiler_options"))
        return real(fn, **kw)

    monkeypatch.setattr(jax, "jit", spy)
    fast = xla_options.jit(f)
    monkeypatch.setattr(jax, "jit", real)
    assert seen == [not_level]
    np.testing.assert_allclose(np.asarray(fast(x)), np.asarray(jax.jit(f)(x)), rtol=1e-6)


@pytest.fixture(scope="module")
def model():
    return AdaMatcher(tiny(max_matches=32, fine_chunk=16), rngs=nnx.Rngs(0))


@pytest.mark.slow
def test_matcher_compiles_without_ynn_fusions(model):
    rng = np.random.default_rng(0)
    img = (rng.random((64, 64, 3)) * 255).astype(np.uint8)
    p = io.prepare(img, None, square=True)
    m = Matcher(model, compilation_cache=False)
    ours = m.compile(p, p).as_text()
    apply, variables = functional(model)
    args = (p.image, p.image, p.mask, p.mask, p.scale, p.scale)
    plain = jax.jit(apply).lower(variables, *args).compile().as_text()
    if "__ynn_fusion" not in plain:  # an XLA whose defaults offload nothing to YNNPACK
        pytest.skip("this XLA's default compile has no YNNPACK fusions: nothing to compare")
    assert "__ynn_fusion" not in ours
    out_ours = m.compile(p, p)(m.variables, *args)
    out_plain = jax.jit(apply)(variables, *args)
    np.testing.assert_array_equal(np.asarray(out_ours.valid), np.asarray(out_plain.valid))
    v = np.asarray(out_ours.valid)
    np.testing.assert_allclose(np.asarray(out_ours.keypoints1)[v], np.asarray(out_plain.keypoints1)[v], atol=1e-3)


def test_training_step_and_validation_jit_through_the_options(model, monkeypatch):
    """compiled_step (one device and shard_map) and the loop's validation use xla_options.jit."""
    from adamatcher_jax.training import loop, step

    seen = []
    real = xla_options.jit

    def spy(fn, **kw):
        seen.append(kw.get("platform", "default"))
        return real(fn, **kw)

    monkeypatch.setattr(xla_options, "jit", spy)
    tx = step.make_optimizer(step.OptimConfig(lr=1e-3, warmup_steps=0))
    gd, state = step.init_state(model, tx)
    step.compiled_step(gd, tx, None)
    step.compiled_step(gd, tx, step.data_mesh(jax.devices()[:1]), mode="shard_map")
    assert seen == ["default", "cpu"]

    class Stop(Exception):
        pass

    def stop(fn, **kw):
        raise Stop

    monkeypatch.setattr(xla_options, "jit", stop)
    with pytest.raises(Stop):
        loop.validate(gd, state, [])


def test_unoptimised_codegen_follows_fast_compiles_and_the_flags(monkeypatch):
    """LLVM level 0 where fast compiles ask for it or `XLA_FLAGS` sets it (the flag wins over fast
    compiles), on the CPU only: what `layers.same_conv` asks to pick its weight gradient."""
    cases = [
        ("", "0", False),
        ("", "1", True),
        ("--xla_backend_optimization_level=0", "0", True),
        ("--xla_backend_optimization_level=2", "1", False),
        ("--xla_foo=1 --xla_backend_optimization_level=0", "", True),
        ('--xla_backend_optimization_level="0"', "", True),
        ("--xla_backend_optimization_level=0 --xla_backend_optimization_level=3", "1", False),  # the last one
    ]
    for flags, fast, expect in cases:
        monkeypatch.setenv("XLA_FLAGS", flags)
        monkeypatch.setenv(xla_options.FAST_COMPILE, fast)
        assert xla_options.unoptimised_codegen("cpu") is expect, (flags, fast)
        assert xla_options.unoptimised_codegen("gpu") is False
    # what `same_conv` asks at trace time
    from adamatcher_jax.nn import layers

    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    assert layers._xla_weight_grad() is (jax.default_backend() == "cpu")
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=2")
    assert layers._xla_weight_grad() is False
