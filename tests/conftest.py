import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest


def _fusion_emitters_flag() -> str:
    """`--xla_cpu_use_fusion_emitters=false` where the installed XLA knows it (an unknown XLA flag
    aborts the process), for the multi-device processes (`xla_flags`); the library's jitted
    functions get it from `ADAMATCHER_JAX_FAST_COMPILE` (below) in every process."""
    from adamatcher_jax import xla_options

    return " --xla_cpu_use_fusion_emitters=false" if xla_options.supported({"xla_cpu_use_fusion_emitters": False}) else ""


def xla_flags(devices: int = 1) -> str:
    """The XLA flags of the tests (and of the processes they start) with `devices` host devices.

    LLVM's backend optimisation level 0: the suite is compile bound (each test compiles a model or
    a training step and runs it a few times), and at level 0 XLA CPU compiles ~2x faster but runs
    generated loops slower (on one core of the 2-core CI machine, tiny training step at 256 px:
    compile 71 s -> 37.5 s, step 953 -> 1705 ms; level 1: 48 s and 922 ms). Measured per module
    from a cold cache, default -> level 0: test_one_to_one + test_parity 324 -> 238 s,
    test_transforms + test_bf16 + test_cli 622 -> 450 s (level 1: 302 s for the first two). No
    fast-math setting: float semantics stay IEEE, so every tolerance and bit-identity test applies;
    users' programs (the default level) are the ones the benchmarks time.

    Processes with several devices (the data-parallel runs, one of them a `jax.pmap`, which takes
    no compile options) also compile their eager operations without fusion emitters
    (`_fusion_emitters_flag`): the same flags for all of them, so they share compiled programs."""
    flags = f"--xla_force_host_platform_device_count={devices} --xla_backend_optimization_level=0"
    return flags + (_fusion_emitters_flag() if devices > 1 else "")


os.environ.setdefault("XLA_FLAGS", xla_flags(1))
# The library's fast compiles (`adamatcher_jax.xla_options`: no XLA:CPU fusion emitters) for its
# jitted programs: tiny training step at 256 px on one core of the 2-core CI machine, compile
# 39.0 -> 17.3 s, the step 2.25 -> 3.05 s (the tests run each program a few times); fresh-clone
# suite 29.4 -> 22.7 min wall (2026-12-24, with a SIFT feature cache and a jitted ground-truth
# fixture). Eager operations keep XLA's default
# emitters: the teacher-forced parity of the fine stage runs eagerly, and its heatmap logits are
# 8e-6 from the official ones with them (1.1e-5 without, above the 1e-5 the fixtures' README sets).
os.environ.setdefault("ADAMATCHER_JAX_FAST_COMPILE", "1")
# Compilation cache of the test run: training steps take ~1 min to compile on 2 CPU cores, and the
# tests (their two xdist workers and the subprocesses they start) compile the same programs several
# times. One fresh temporary folder per run, made by the first process that loads this file (the
# xdist controller) and inherited through the environment by the workers and subprocesses: every
# run starts cold, as CI's fresh clone does, so local timings are CI's, and nothing stale is read.
CACHE_ENV = "ADAMATCHER_TEST_JAX_CACHE"
_OWN_CACHE = CACHE_ENV not in os.environ
if _OWN_CACHE:
    os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="adamatcher-jax-test-cache-")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ[CACHE_ENV])
# every executable, also the many small ones of eager model initialisation (~10 s per fresh process)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
REFERENCE = SHARED / "reference"
DATA = SHARED / "data"

PAIRS = ["tiny_full_128x160", "padded_masked_320", "scannet_shift_480x640", "mixed_480x640_384x512"]


# Module order for `-n 2 --dist loadfile` (pytest's options in pyproject.toml): the heavy modules
# first, so each worker starts on a long one and the short ones fill the gaps -- except the
# data-parallel training runs, which start two training processes at once: they come last, when the
# other worker runs out of modules, so that they do not compete with another heavy module for the
# cores. (The sharded-step checks of test_parallel.py run one process each: they go early.)
HEAVY_FIRST = [
    "test_training.py",
    "test_parallel.py",
    "test_transforms.py",
    "test_notebooks.py",
    "test_cli.py",
    "test_bf16.py",
    "test_datasets.py",
]
LAST = ["test_parallel_runs.py"]


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    rank.update({name: len(HEAVY_FIRST) + 1 + i for i, name in enumerate(LAST)})
    items.sort(key=lambda item: rank.get(item.path.name, len(HEAVY_FIRST)))  # stable: module order kept


MISSING_REASON = "shared fixtures live beside the repository"
STRICT_ENV = "ADAMATCHER_REQUIRE_SHARED"  # =1: a missing fixture fails its test instead of skipping it


def require(path: Path):
    if not path.exists():
        msg = f"{path} not present ({MISSING_REASON}; ADAMATCHER_SHARED names another folder)"
        if os.environ.get(STRICT_ENV, "") not in ("", "0"):
            pytest.fail(f"{msg}; {STRICT_ENV} is set", pytrace=False)
        pytest.skip(msg)
    return path


TIME_LOG_ENV = "ADAMATCHER_TEST_TIME_LOG"  # =FILE: where each test's time goes (CONTRIBUTING.md)
_jax_time: dict = {}


def _jax_event(event, seconds, **kw):
    kind = event.rsplit("/", 1)[-1].replace("_duration", "")
    name = kw.get("fun_name", "?")
    entry = _jax_time.setdefault(kind, {}).setdefault(name, [0, 0.0])
    entry[0] += 1
    entry[1] += seconds


def listen_to_jax():
    """Register `_jax_event` for JAX's duration events, once per process."""
    global _listening
    if not _listening:
        import jax

        jax.monitoring.register_event_duration_secs_listener(_jax_event)
        _listening = True


_listening = False


def pytest_configure(config):
    if os.environ.get(TIME_LOG_ENV):
        listen_to_jax()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With ADAMATCHER_TEST_TIME_LOG=FILE, append one JSON line per test: its wall time and, per
    JAX event (tracing, lowering, XLA compilation or cache retrieval), the count and seconds of each
    function (this process only: the time of the subprocesses a test starts is the rest)."""
    path = os.environ.get(TIME_LOG_ENV)
    if not path:
        return (yield)
    import json
    import time

    _jax_time.clear()
    start = time.perf_counter()
    try:
        return (yield)
    finally:
        line = {"test": item.nodeid, "wall": round(time.perf_counter() - start, 3), "jax": _jax_time}
        with open(path, "a") as f:
            f.write(json.dumps(line) + "\n")


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the process that made the folder removes it
        shutil.rmtree(os.environ[CACHE_ENV], ignore_errors=True)


def pytest_report_header(config):
    state = "found" if REFERENCE.exists() and DATA.exists() else "NOT FOUND: the parity and data tests will be skipped"
    return f"adamatcher-jax shared fixtures: {SHARED} ({state})"


def pytest_terminal_summary(terminalreporter):
    """Say loudly how many tests skipped for missing fixtures (a quiet `s` hides lost coverage)."""
    skipped = terminalreporter.stats.get("skipped", [])
    n = sum(MISSING_REASON in str(getattr(r, "longrepr", "")) for r in skipped)
    if n:
        terminalreporter.write_line(
            f"WARNING: {n} test(s) skipped because {SHARED} lacks fixtures; set ADAMATCHER_SHARED "
            f"to the shared folder, or {STRICT_ENV}=1 to fail them",
            yellow=True,
            bold=True,
        )


@pytest.fixture(scope="session")
def official_model():
    from adamatcher_jax.convert import load_official

    return load_official(require(REFERENCE / "weights.npz"))


def load_pair(name):
    z = np.load(require(REFERENCE / f"pair_{name}.npz"))
    return {k: z[k] for k in z.files}


def official_matches(z):
    """The official match list of fixture `z` as (cells in image 0, cells in image 1)."""
    c0 = np.concatenate([z["out.i_ids1_l1"], z["out.j_ids0_l1"]])
    c1 = np.concatenate([z["out.j_ids1_l1"], z["out.i_ids0_l1"]])
    return c0, c1


def assert_matches_official(out, z, *, kpt_atol: float, prob_atol: float):
    """Our matches `out` (one pair) against the official ones of fixture `z`: every official match
    outside an ambiguous row (a row whose top scores tie) is ours, ours has no other match but from
    such rows, and the matched keypoints, confidences and stds agree (`kpt_atol`, `prob_atol`, 1e-4)."""
    oc0, oc1 = official_matches(z)
    amb = z["out.match_in_ambiguous_row"]
    v = np.asarray(out.valid)
    assert not bool(out.truncated)
    ours = {(a, b): i for i, (a, b) in enumerate(zip(np.asarray(out.cell0)[v], np.asarray(out.cell1)[v]))}
    theirs = {(a, b): i for i, (a, b) in enumerate(zip(oc0, oc1))}
    firm = {k for k, i in theirs.items() if not amb[i]}
    assert firm <= set(ours), f"{len(firm - set(ours))} official matches missing"
    # every extra match of ours must come from a tie row (same query cell as an ambiguous official match)
    extra = set(ours) - set(theirs)
    assert len(extra) <= int(amb.sum())
    assert abs(len(ours) - len(theirs)) <= int(amb.sum())
    k0, k1 = np.asarray(out.keypoints0)[v], np.asarray(out.keypoints1)[v]
    conf, std = np.asarray(out.confidence)[v], np.asarray(out.std)[v]
    std_ref = np.concatenate([z["out.std0"], z["out.std1"]]).astype(np.float32)
    idx_o = np.array([theirs[k] for k in firm])
    idx_u = np.array([ours[k] for k in firm])
    np.testing.assert_allclose(k0[idx_u], z["out.mkpts0_f"][idx_o].astype(np.float32), atol=kpt_atol)
    np.testing.assert_allclose(k1[idx_u], z["out.mkpts1_f"][idx_o].astype(np.float32), atol=kpt_atol)
    np.testing.assert_allclose(conf[idx_u], z["out.scores"][idx_o], atol=prob_atol)
    np.testing.assert_allclose(std[idx_u], std_ref[idx_o], atol=1e-4)
    assert np.isfinite(k0).all() and np.isfinite(k1).all()


def pair_inputs(z):
    im0 = z["input.image0_rgb_u8"].astype(np.float32) / 255
    im1 = z["input.image1_rgb_u8"].astype(np.float32) / 255
    kw = {}
    if "input.mask0" in z:
        kw = dict(mask0=z["input.mask0"], mask1=z["input.mask1"], scale0=z["input.scale0"][0], scale1=z["input.scale1"][0])
    return im0, im1, kw


def assert_same_matches(k0, k1, r0, r1, atol=1e-3):
    """The same set of matches (slots with equal confidence may come in another order)."""

    def order(a, b):
        return np.lexsort(np.round(np.concatenate([a, b], 1), 1).T[::-1])

    i, j = order(k0, k1), order(r0, r1)
    np.testing.assert_allclose(k0[i], r0[j], atol=atol)
    np.testing.assert_allclose(k1[i], r1[j], atol=atol)


def steps_on_one_pair(model_cfg, images, steps: int = 4):
    """`steps` AdamW steps (lr 1e-3, no warm-up) of the jitted training step on ONE synthetic pair
    of `images`; asserts finite, non-zero gradients, a lower loss at the end and finite parameters.
    Returns (graphdef, state, batch, last metrics)."""
    import jax
    from flax import nnx

    from adamatcher_jax import AdaMatcher
    from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
    from adamatcher_jax.training.step import OptimConfig, compiled_step, init_state, make_optimizer

    src = SyntheticPairs(list_images(images), SyntheticConfig(size=256), seed=0)
    batch = next(batches(src, 1, num_threads=1))
    tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
    gd, state = init_state(AdaMatcher(model_cfg, rngs=nnx.Rngs(0)), tx)
    # the step `train()` compiles for configs/tiny_smoke.json (same program and compiler options):
    # for the tiny preset it comes from the persistent compilation cache once a train() ran
    step = compiled_step(gd, tx, None)
    losses, norms = [], []
    for _ in range(steps):
        state, m = step(state, batch, jax.random.key(0))
        losses.append(float(m["loss"]))
        norms.append(float(m["grad_norm"]))
    assert all(np.isfinite(norms)) and min(norms) > 0, norms
    assert all(np.isfinite(losses)) and losses[-1] < losses[0], losses
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.params))
    return gd, state, batch, m


def primitives(jaxpr):
    """Names of the primitives of a jaxpr, with those of its sub-jaxprs (scan, cond, pjit, ...)."""
    import jax

    for e in jaxpr.eqns:
        yield e.primitive.name
        for v in e.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    yield from primitives(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    yield from primitives(sub)
