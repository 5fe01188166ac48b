"""Data parallelism: the sharded steps (shard_map, pmap) equal the single-device step, with one
collective per dtype for the averages. (The training runs: tests/test_parallel_runs.py.)

Each sharded step runs in a fresh process with 2 virtual CPU devices (global batch of 2 pairs,
tiny preset) beside the single-device step on the same state and batch. The single-device step
runs its two pairs vmapped (`make_train_step(pairs="vmap")`: it compiles in about the time of one
pair, 2.5x faster than the two unrolled copies) and the sharded steps their one pair per device
unrolled, as training runs them: the two pair loops are checked against each other here, the
loss of both at two pairs in tests/test_training.py.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from .conftest import DATA, REPO, primitives, require, xla_flags

TWO_DEVICES = xla_flags(2)

COMMON = """
# the step train.py compiles for configs/tiny_smoke.json with a global batch of 2 pairs (same
# optimizer, options and shapes): the shard_map program is the `one` run's, shared through the cache
import json, sys
import jax, numpy as np, optax
from flax import nnx
sys.path.insert(0, {repo!r})
from adamatcher_jax import AdaMatcher
from adamatcher_jax.training.data import SyntheticPairs, SyntheticConfig, batches, list_images
from adamatcher_jax.training.run_config import load_config
from adamatcher_jax.training.step import compiled_step, data_mesh, init_state, make_optimizer
from adamatcher_jax.training.step import pmap_batch, pmap_replicate, replicate, shard_batch
assert jax.device_count() == 2
cfg = load_config({config!r}, {overrides!r})
t = cfg.train
batch = next(batches(SyntheticPairs(list_images({images!r}), SyntheticConfig(size=cfg.data.size), seed=0), 2, num_threads=1))
tx = make_optimizer(cfg.optim)
kw = dict(precision=t.precision, padding=t.padding, remat=t.remat, trainable=cfg.optim.trainable)
gd, state = init_state(AdaMatcher(cfg.model_config(), rngs=nnx.Rngs(0)), tx)
host = jax.device_get(state)
key = jax.random.key(t.seed)
mesh = data_mesh()


def first_moment(s):
    # Adam's first moment after one step from zero is (1 - b1) * the (clipped) gradient: the
    # gradients compare through it (the parameters after an Adam step would not: round-off-sized
    # gradients legitimately flip the sign of their update)
    adam = [x for x in jax.tree.leaves(s.opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
            if isinstance(x, optax.ScaleByAdamState)]
    assert len(adam) == 1
    return [np.asarray(x) for x in jax.tree.leaves(adam[0].mu)]



def stats(s):
    return [np.asarray(x, np.float64) for x in jax.tree.leaves(s.rest) if np.asarray(x).dtype.kind == "f"]


def compare(name, new, m, lead=False):
    # `new`: the sharded step's state; against the single-device reference (`single`, `m1`)
    g1, r1 = first_moment(single), stats(single)
    new = jax.device_get(new)
    pick = (lambda x: np.asarray(x)[0]) if lead else np.asarray
    g = [pick(x) for x in first_moment(new)]
    r = [pick(x).astype(np.float64) for x in jax.tree.leaves(new.rest) if pick(x).dtype.kind == "f"]
    assert len(g) == len(g1) and len(r) == len(r1)
    print(json.dumps({{
        "name": name,
        "loss": [float(m1["loss"]), float(np.asarray(m["loss"]).reshape(-1)[0])],
        "grad_norm": [float(m1["grad_norm"]), float(np.asarray(m["grad_norm"]).reshape(-1)[0])],
        "grad_rel_diff": max(float(np.max(np.abs(a - b))) for a, b in zip(g1, g)) / max(float(np.max(np.abs(a))) for a in g1),
        "stats_abs_diff": max(float(np.max(np.abs(a - b))) for a, b in zip(r1, r)),
    }}))
"""

REFERENCE = """
single, m1 = compiled_step(gd, tx, None, pairs="vmap", **kw)(jax.device_put(host), batch, key)  # one device
single, m1 = jax.device_get(single), jax.device_get(m1)
"""

SHARD_MAP = """
new, m = compiled_step(gd, tx, mesh, mode="shard_map", **kw)(replicate(host, mesh), shard_batch(batch, mesh), key)
compare("shard_map", new, m)
"""

PMAP = """
new, m = compiled_step(gd, tx, mesh, mode="pmap", **kw)(pmap_replicate(host, 2), pmap_batch(batch, 2), key)
compare("pmap", new, m, lead=True)
"""


def _run(tmp_path_factory, mode: str, body: str) -> dict:
    """The single-device step on the global batch, then the `mode` step compared with it, in a
    fresh 2-device process; the comparison's figures."""
    folder = tmp_path_factory.mktemp(mode)
    script = folder / f"{mode}.py"
    images, config = str(require(DATA / "natural")), str(REPO / "configs" / "tiny_smoke.json")
    overrides = [f'data.images=["{images}"]', "train.batch_size=2"]  # as tests/test_parallel_runs.py
    common = COMMON.format(repo=str(REPO), images=images, config=config, overrides=overrides)
    script.write_text(common + textwrap.dedent(REFERENCE) + textwrap.dedent(body))
    env = dict(os.environ, XLA_FLAGS=TWO_DEVICES)
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    (out,) = [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]
    assert out.pop("name") == mode
    return out


# (the second process reads the single-device step from the compilation cache of the test run)
@pytest.fixture(scope="module")
def shard_map_result(tmp_path_factory):
    return _run(tmp_path_factory, "shard_map", SHARD_MAP)


@pytest.fixture(scope="module")
def pmap_result(tmp_path_factory):
    return _run(tmp_path_factory, "pmap", PMAP)


def _check(r):
    """Loss within 1e-5 relative, the gradient norm within 1e-4; gradients (Adam's first moment)
    within 3e-3 of the largest (float32 reduction order); BatchNorm statistics (global-batch) within
    1e-5. Measured on configs/tiny_smoke.json at 256 px against the vmapped single-device step
    (2026-12-25): loss 2e-7, gradient norm 6.5e-6, gradients 7.1e-4 (shard_map) and 7.2e-5 (pmap),
    statistics 8e-7. The differences come from
    the backbone's convolution kernels, whose gradients pass BatchNorm's batch statistics: with XLA's
    YNNPACK reductions (its default) one device and two agree to 6e-5, with the library's compile
    options (YNNPACK fusions off, `adamatcher_jax.xla_options`) to 1.9e-3 (224 px, SGD step,
    docs/history/measurement_log.md, 2026-12-18). A shard_map step that does not average the
    gradients over the devices fails: gradient norm 27.9 vs 21.8 (checked 2026-12-25)."""
    for (a, b), tol in zip((r["loss"], r["grad_norm"]), (1e-5, 1e-4)):
        assert abs(a - b) <= tol * abs(a), r
    assert r["grad_rel_diff"] <= 3e-3 and r["stats_abs_diff"] <= 1e-5, r


@pytest.mark.slow
def test_shard_map_step_equals_single_device(shard_map_result):
    """The `axis_name` step (gradients, metrics and BatchNorm statistics averaged over the axis;
    per-pair random draws by global pair index) under shard_map ..."""
    _check(shard_map_result)


@pytest.mark.slow
def test_pmap_step_equals_single_device(pmap_result):
    """... and under jax.pmap."""
    _check(pmap_result)


def test_packed_pmean_is_the_per_leaf_mean_in_one_collective_per_dtype():
    """`packed_pmean` gives exactly the per-leaf `pmean` (bitwise, shapes and dtypes kept) with
    one collective per dtype: across processes each collective is a synchronising round trip."""
    import jax
    import jax.numpy as jnp

    from adamatcher_jax.training.step import packed_pmean

    r = np.random.default_rng(0)
    tree = {
        "w": jnp.asarray(r.normal(size=(2, 3, 4)), jnp.float32),
        "b": jnp.asarray(r.normal(size=(2, 5)), jnp.float32),
        "loss": jnp.asarray(r.normal(size=(2,)), jnp.float32),
        "h": jnp.asarray(r.normal(size=(2, 7)), jnp.bfloat16),
    }
    packed = jax.vmap(lambda t: packed_pmean(t, "i"), axis_name="i")(tree)
    plain = jax.vmap(lambda t: jax.lax.pmean(t, "i"), axis_name="i")(tree)
    for k in tree:
        assert packed[k].shape == tree[k].shape and packed[k].dtype == tree[k].dtype, k
        np.testing.assert_array_equal(np.asarray(packed[k], np.float32), np.asarray(plain[k], np.float32), err_msg=k)
    one = {k: v[0] for k, v in tree.items()}
    jaxpr = jax.make_jaxpr(lambda t: packed_pmean(t, "i"), axis_env=[("i", 2)])(one)
    assert [e.primitive.name for e in jaxpr.jaxpr.eqns].count("psum") == 2  # float32 + bfloat16


def test_data_parallel_step_collectives_do_not_grow_with_the_parameter_leaves():
    """The `axis_name` step averages gradients, loss and metrics in one packed collective; the
    rest are BatchNorm's synchronised statistics (one per layer call and pass). A per-leaf mean
    (one collective per parameter leaf) made the 2-process step 1.7x slower."""
    import jax
    from flax import nnx

    from adamatcher_jax import AdaMatcher, tiny
    from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
    from adamatcher_jax.training.step import OptimConfig, init_state, make_optimizer, make_train_step

    require(DATA / "natural")
    batch = next(batches(SyntheticPairs(list_images(DATA / "natural"), SyntheticConfig(size=256), seed=0), 1, num_threads=1))
    tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
    model = AdaMatcher(tiny(), rngs=nnx.Rngs(0))
    n_bn = sum(isinstance(m, nnx.BatchNorm) for _, m in nnx.iter_graph(model))
    gd, state = init_state(model, tx)
    jaxpr = jax.make_jaxpr(make_train_step(gd, tx, axis_name="data"), axis_env=[("data", 2)])(state, batch, jax.random.key(0))
    n_psum = list(primitives(jaxpr.jaxpr)).count("psum")
    n_leaves = len(jax.tree.leaves(state.params))
    # forward + reverse pass of each BatchNorm's statistics (layers may be called more than once) + 1
    assert n_psum < n_leaves / 2 and n_psum <= 4 * n_bn + 1, (n_psum, n_bn, n_leaves)
