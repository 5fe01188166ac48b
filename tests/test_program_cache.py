"""The traced-program cache (`adamatcher_jax.program_cache`): a second matcher reads the program
instead of tracing the model and matches bit for bit; the key follows what tracing reads; a bad
file, a foreign module class and the opt-out fall back to tracing."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher, Matcher, io, program_cache, tiny
from adamatcher_jax.sfm.matching import CollectionMatcher

from .conftest import REPO


@pytest.fixture
def programs(tmp_path, monkeypatch):
    """A program folder of this test's own."""
    folder = tmp_path / "programs"
    monkeypatch.setattr(program_cache, "directory", lambda: folder)
    return folder


@pytest.fixture(scope="module")
def model():
    # an untrained model: a low proposal threshold so that it proposes matches at all
    m = AdaMatcher(tiny(max_matches=64, inference_conf_threshold=0.05), rngs=nnx.Rngs(1))
    m.eval()
    return m


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(0)
    a = (rng.random((64, 96, 3)) * 255).astype(np.uint8)
    return a, np.ascontiguousarray(a[:, ::-1])


def _traces(monkeypatch):
    """Counts the model's forward passes traced (any call of AdaMatcher.__call__)."""
    calls = []
    real = AdaMatcher.__call__
    monkeypatch.setattr(AdaMatcher, "__call__", lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    return calls


def _same(r, s):
    for f in ("keypoints0", "keypoints1", "confidence", "std", "covisibility0", "covisibility1"):
        np.testing.assert_array_equal(getattr(r, f), getattr(s, f), err_msg=f)


def test_a_second_matcher_reads_the_traced_program_and_matches_bit_for_bit(programs, model, pair, monkeypatch):
    traces = _traces(monkeypatch)
    first = Matcher(model)
    r1 = first.match(*pair, resize=96)
    (prog,) = first._compiled.values()
    assert prog.cached == "written" and len(list(programs.iterdir())) == 1 and len(traces) == 1
    second = Matcher(model)  # a new matcher, as a new process has: nothing compiled in memory
    r2 = second.match(*pair, resize=96)
    (prog,) = second._compiled.values()
    assert prog.cached == "read" and len(traces) == 1, "the program came from the file, the model was not traced"
    assert len(r1) > 0
    _same(r1, r2)
    # the batch program is a program of its own (float32 rounding apart, the same matches), and
    # so is a plain jit of the single-pair function
    both = second.match_batch([pair, pair[::-1]], resize=96)
    assert len(list(programs.iterdir())) == 2
    np.testing.assert_allclose(both[0].keypoints1, r1.keypoints1, atol=1e-4)
    plain = Matcher(model, compilation_cache=False).match(*pair, resize=96)
    assert len(list(programs.iterdir())) == 2, "the opt-out writes no program"
    np.testing.assert_allclose(plain.keypoints1, r1.keypoints1, atol=1e-4)


def test_the_collection_matcher_reads_its_programs(programs, model, pair):
    prep = {"a": io.prepare(pair[0], 96), "b": io.prepare(pair[1], 96)}
    r1 = CollectionMatcher(model, prep.__getitem__).match([("a", "b")])
    cm = CollectionMatcher(model, prep.__getitem__)
    r2 = cm.match([("a", "b")])
    assert sorted(p.cached for p in cm._compiled.values()) == ["read", "read"]  # the backbone and the pair stages
    _same(r1[("a", "b")], r2[("a", "b")])


def test_the_key_follows_what_tracing_reads(model, monkeypatch):
    import dataclasses

    leaves, tree = jax.tree.flatten((np.zeros((64, 96, 3), np.float32),))

    def key(m=model, name="f", leaves=leaves, opts=None):
        return program_cache.key(name, program_cache.graph_id(m), leaves, tree, opts)

    base = key()
    assert key() == base
    other = AdaMatcher(dataclasses.replace(model.cfg, inference_conf_threshold=0.06), rngs=nnx.Rngs(1))
    assert key(other) != base, "a config field"
    assert key(name="g") != base
    assert key(leaves=[np.zeros((64, 128, 3), np.float32)]) != base, "a shape"
    assert key(leaves=[np.zeros((64, 96, 3), np.float16)]) != base, "a dtype"
    assert key(opts={"xla_backend_optimization_level": 0}) != base
    monkeypatch.setenv("ADAMATCHER_JAX_FAST_COMPILE", "0" if os.environ.get("ADAMATCHER_JAX_FAST_COMPILE") == "1" else "1")
    assert key() != base, "a switch that tracing reads"
    monkeypatch.undo()
    monkeypatch.setattr(program_cache, "source_hash", lambda: "edited")
    assert key() != base, "the library's code"
    monkeypatch.undo()
    other = "bfloat16" if str(jax.config.jax_default_matmul_precision) == "highest" else "highest"  # (another module sets it)
    with jax.default_matmul_precision(other):
        assert key() != base, "JAX's matmul precision"
    assert key() == base


def test_the_key_is_the_graph_the_matcher_took(model):
    """A model changed after its matcher was made (`train()`, a new config) keeps its matcher's
    programs under the graph that matcher traces, not under the model's new one."""
    m = Matcher(model)
    before = program_cache.graph_id(model)
    model.train()
    try:
        assert program_cache.graph_id(model) != before and m._graph == before
    finally:
        model.eval()
    assert program_cache.graph_id(model) == before


def test_the_program_folder_follows_the_compilation_cache(monkeypatch):
    monkeypatch.delenv("ADAMATCHER_JAX_NO_CACHE", raising=False)
    folder = program_cache.directory()
    assert folder is not None and folder.parent == Path(jax.config.jax_compilation_cache_dir) and folder.name == "programs"
    monkeypatch.setenv("ADAMATCHER_JAX_NO_CACHE", "1")
    assert program_cache.directory() is None


def test_the_key_is_the_same_in_another_process(model):
    """Function objects in the graph's static fields print with their address: the key drops it."""
    leaves, tree = jax.tree.flatten((np.zeros((64, 96, 3), np.float32),))
    here = program_cache.key("f", program_cache.graph_id(AdaMatcher(tiny(), rngs=nnx.Rngs(0))), leaves, tree, None)
    code = (
        "import jax, numpy as np; from flax import nnx; from adamatcher_jax import AdaMatcher, program_cache, tiny; "
        "leaves, tree = jax.tree.flatten((np.zeros((64, 96, 3), np.float32),)); "
        "print(program_cache.key('f', program_cache.graph_id(AdaMatcher(tiny(), rngs=nnx.Rngs(0))), leaves, tree, None))"
    )
    env = dict(os.environ)  # the same JAX settings as this process (a test module sets the precision at import)
    precision = jax.config.jax_default_matmul_precision
    if precision is not None:
        env["JAX_DEFAULT_MATMUL_PRECISION"] = str(precision)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == here


def test_an_unreadable_program_is_traced_again_and_rewritten(programs, model, pair, monkeypatch):
    r1 = Matcher(model).match(*pair, resize=96)
    (f,) = programs.iterdir()
    f.write_bytes(f.read_bytes()[:100])  # truncated
    traces = _traces(monkeypatch)
    m = Matcher(model)
    r2 = m.match(*pair, resize=96)
    (prog,) = m._compiled.values()
    assert prog.cached == "written" and len(traces) == 1
    _same(r1, r2)
    third = Matcher(model)
    third.match(*pair, resize=96)
    assert [p.cached for p in third._compiled.values()] == ["read"], "the rewritten file is read"


class Foreign(nnx.Module):  # a module class from outside the library: code the key does not cover
    def __init__(self):
        self.w = nnx.Param(np.ones(3, np.float32))


def test_a_model_with_a_module_from_elsewhere_is_traced_as_usual(programs, pair):
    m = AdaMatcher(tiny(max_matches=64), rngs=nnx.Rngs(1))
    m.eval()
    m.extra = Foreign()
    assert not program_cache.library_model(m) and program_cache.graph_id(m) is None
    matcher = Matcher(m)
    matcher.match(*pair, resize=96)
    assert [p.cached for p in matcher._compiled.values()] == [None] and not programs.exists()


def test_the_program_folder_keeps_the_newest(programs, monkeypatch):
    monkeypatch.setattr(program_cache, "KEEP", 2)
    for i in range(4):
        program_cache._write(programs / f"{i}{program_cache.SUFFIX}", b"x")
        os.utime(programs / f"{i}{program_cache.SUFFIX}", (i, i))
    program_cache._write(programs / f"4{program_cache.SUFFIX}", b"x")
    # the newest two, and no temporary file left behind
    assert sorted(p.name for p in programs.iterdir()) == [f"3{program_cache.SUFFIX}", f"4{program_cache.SUFFIX}"]
