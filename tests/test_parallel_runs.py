"""Data-parallel training runs: `train.py` in one process holding 2 devices equals 2
`jax.distributed` processes with one device each, resume included (global batch of 2 pairs,
tiny preset, configs/tiny_smoke.json). The steps themselves: tests/test_parallel.py."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from .conftest import DATA, REPO, require, xla_flags

TWO_DEVICES = xla_flags(2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


TWO_PROCESS_TIMEOUT = 300  # s; a 4-step run takes ~40-90 s on the 2-core CI machine


def _train(out, steps, *, processes=1, extra=()):
    """train.py on the smoke config with a global batch of 2 pairs: one process with 2 devices, or
    `processes` processes with 1 device each talking through jax.distributed on localhost."""
    images = str(require(DATA / "natural"))
    args = [
        sys.executable,
        str(REPO / "train.py"),
        "--config",
        str(REPO / "configs" / "tiny_smoke.json"),
        "--out",
        str(out),
        "--no-progress",
        "--set",
        f'data.images=["{images}"]',
        f"train.steps={steps}",
        "train.batch_size=2",
        "train.ckpt_every=2",
        *extra,
    ]
    if processes == 1:
        p = subprocess.run(args, capture_output=True, text=True, env=dict(os.environ, XLA_FLAGS=TWO_DEVICES))
        assert p.returncode == 0, p.stderr[-3000:]
        return json.loads(p.stdout[p.stdout.index('{\n  "step"') :])  # the summary train.py prints last
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS=xla_flags(1))
    procs = [
        subprocess.Popen(
            args + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes), "--process-id", str(i)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(processes)
    ]
    try:
        outs = [p.communicate(timeout=TWO_PROCESS_TIMEOUT) for p in procs]
    except subprocess.TimeoutExpired:  # a stuck collective: fail with what each process said, do not hang CI
        for p in procs:
            p.kill()
        tails = [p.communicate()[1][-1500:] for p in procs]
        pytest.fail(f"the {processes}-process run did not finish in {TWO_PROCESS_TIMEOUT} s; stderr tails: {tails}")
    for p, (_, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]


def _losses(run):
    return [json.loads(x)["loss"] for x in (run / "metrics.jsonl").read_text().splitlines() if '"loss"' in x]


def _params(run):
    with np.load(run / "model.npz") as z:
        return {k: z[k] for k in z.files if z[k].dtype.kind == "f"}


def _same_params(pa, pb):
    assert pa.keys() == pb.keys()
    top = max(float(np.max(np.abs(v))) for v in pa.values())
    assert max(float(np.max(np.abs(pa[k] - pb[k]))) for k in pa) <= 1e-5 * top


def _params_at(run, step):
    """Parameters (official names) of a run's checkpoint at `step`."""
    from flax import nnx

    from adamatcher_jax.convert import export_official
    from adamatcher_jax.nn.model import AdaMatcher
    from adamatcher_jax.training.checkpoint import Checkpointer
    from adamatcher_jax.training.run_config import RunConfig
    from adamatcher_jax.training.step import init_state, make_optimizer

    saved = json.loads((run / "checkpoints" / str(step) / "config.json").read_text())  # the resolved config
    cfg = RunConfig.from_dict(saved)
    assert cfg.to_dict() == saved  # the saved JSON is the typed config exactly
    tx = make_optimizer(cfg.optim)
    gd, like = init_state(AdaMatcher(cfg.model_config(), rngs=nnx.Rngs(0)), tx)
    state, _, _ = Checkpointer(run / "checkpoints").restore(like, saved, step=step)
    model = nnx.merge(gd, state.params, state.rest)
    return {k: v for k, v in export_official(model).items() if v.dtype.kind == "f"}


@pytest.fixture(scope="module")
def one(tmp_path_factory):
    """A global batch of 2 pairs: 4 steps of one process holding both devices (checkpoints at 2 and 4)."""
    run = tmp_path_factory.mktemp("one")
    return run, _train(run, 4)


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """2 steps of 2 processes (1 CPU device each, gloo collectives), each reading its own pair of
    every batch. (Each 2-process run compiles its step on process 1 again: on CPU its persistent
    cache key differs from process 0's, and only process 0 writes the cache; distributed.py.)"""
    run = tmp_path_factory.mktemp("two")
    _train(run, 2, processes=2)
    return run


@pytest.mark.slow
def test_one_process_splits_the_batch_over_its_devices(one):
    run, summary = one
    assert summary["devices"] == 2 and summary["processes"] == 1 and summary["step"] == 4
    assert len(_losses(run)) == 4 and np.isfinite(_losses(run)).all()
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4]


@pytest.mark.slow
def test_two_processes_equal_one_process_with_two_devices(one, two):
    one, _ = one
    assert len(_losses(one)) == 4 and len(_losses(two)) == 2
    np.testing.assert_allclose(_losses(two), _losses(one)[:2], rtol=1e-5)
    _same_params(_params_at(one, 2), _params(two))


@pytest.mark.slow
def test_two_process_run_resumes_the_same_stream(one, two):
    """The 2-process run resumes at step 2 from its checkpoint (restored by every process; the
    data iterator state is the same on both) and continues exactly as the straight run."""
    one, _ = one
    _train(two, 4, processes=2)
    assert len(_losses(two)) == 4
    np.testing.assert_allclose(_losses(two), _losses(one), rtol=1e-5)
    _same_params(_params(one), _params(two))


def test_processes_read_disjoint_shares_of_every_global_batch():
    """Each process's pairs of a global batch: together exactly the batch, in order, none twice
    (what makes the 2-process run equal the one-process run above)."""
    from adamatcher_jax.training.distributed import ProcessShard

    source, b, n = list(range(23)), 2, 3  # 23 items: 3 whole global batches of 6, 5 left over
    shards = [ProcessShard(source, b, p, n) for p in range(n)]
    assert all(len(s) == 3 * b for s in shards)
    for step in range(3):
        got = [s[step * b + j] for s in shards for j in range(b)]
        assert got == source[step * n * b : (step + 1) * n * b]


@pytest.mark.parametrize(
    "args, msg",
    [
        (("127.0.0.1:1", 2, None), "needs the coordinator address, the process count and this process's index"),
        (("127.0.0.1:1", 2, 2), r"process id 2 must be in \[0, 2\)"),
    ],
)
def test_incomplete_multi_process_arguments_are_refused(args, msg):
    from adamatcher_jax.training import distributed

    with pytest.raises(ValueError, match=msg):
        distributed.initialize(*args)
