#!/usr/bin/env python3
"""Training throughput, per stage, on this machine (CPU or an accelerator, unchanged).

    python benchmarks/train_throughput.py PRESET BATCH SIZE [--devices N] [--repeats 5] [--threads T]
        e.g. `tiny 2 256`, `small 2 256`, `outdoor 1 832 --bf16 --remat`

Synthetic pairs of ../shared/data/natural. Prints a table and writes
benchmarks/results/train_throughput_<preset>_b<batch>_<size>_<devices>dev_<platform>.json with:
* ms per step of each stage, each its own jitted function, median of `--repeats` after a warm-up:
  data (the grain iterator's next batch), host->device copy, forward (loss), forward + backward
  (value and gradients), optimizer (update + apply), and the whole step as train.py runs it
  (donated state, data-sharded over the devices);
* the XLA cost model's FLOPs of the compiled step (`compiled.cost_analysis()`), per pair, and the
  achieved fraction of this machine's float32 matmul rate, measured in the same run (a jitted
  2048x2048 matmul loop);
* compile time and `compiled.memory_analysis()` of the step.

`--devices N` splits the batch over N devices: on a CPU, N virtual host devices
(`--xla_force_host_platform_device_count`, set before jax is imported), which lets XLA run the
pairs of the batch at the same time on different cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(REPO))

from adamatcher_jax import xla_options  # noqa: E402 -- after the path setup


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("preset", nargs="?", default="tiny")
    ap.add_argument("batch", nargs="?", type=int, default=2)
    ap.add_argument("size", nargs="?", type=int, default=256)
    ap.add_argument("--devices", type=int, default=None, help="devices to split the batch over (CPU: virtual host devices)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="grain reader threads")
    ap.add_argument("--bf16", action="store_true", help="compute_dtype bfloat16")
    ap.add_argument("--remat", action="store_true", help="rematerialise backbone + per-pair stages")
    ap.add_argument("--compile-only", action="store_true", help="compile the step and report its cost and memory; do not run it")
    ap.add_argument("--no-stages", action="store_true", help="only the whole step (faster)")
    ap.add_argument("--trainable", default="", help="parameter path prefixes the step trains, comma-separated (optim.trainable)")
    ap.add_argument("--out", default=None, help="JSON path (default benchmarks/results/...)")
    return ap.parse_args(argv)


def _median_ms(fn, repeats):
    import jax

    jax.block_until_ready(fn())  # warm-up (and compile)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return 1e3 * sorted(ts)[len(ts) // 2]


def matmul_rate(n: int = 2048, reps: int = 10) -> float:
    """float32 GFLOP/s of a jitted n x n matmul chain on the default device (highest precision)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32) / n**0.5

    @jax.jit
    def chain(x):
        def body(_, y):
            return jnp.dot(y, a, precision="highest")

        return jax.lax.fori_loop(0, reps, body, x)

    ms = _median_ms(lambda: chain(a), 3)
    return 2 * n**3 * reps / (ms / 1e3) / 1e9


def cost_flops(compiled) -> float | None:
    ca = compiled.cost_analysis()
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    return float(ca.get("flops", 0.0)) if ca else None


def memory(compiled) -> dict | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 -- not every backend implements it
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "generated_code_size_in_bytes")
    return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


def main(argv=None) -> int:
    a = parse(argv)
    if a.devices and a.devices > 1 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={a.devices}").strip()
    import jax
    import numpy as np
    from flax import nnx

    from adamatcher_jax.config import PRESETS
    from adamatcher_jax.nn.model import AdaMatcher
    from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
    from adamatcher_jax.training.forward import training_loss
    from adamatcher_jax.training.step import (
        OptimConfig,
        check_trainable,
        compiled_step,
        data_mesh,
        init_state,
        make_optimizer,
        replicate,
        shard_batch,
    )

    jax.config.update("jax_default_matmul_precision", "highest")  # the training step's default precision
    n_dev = a.devices or 1
    devices = jax.devices()[:n_dev]
    if len(devices) < n_dev:
        raise SystemExit(f"error: --devices {n_dev} but only {len(devices)} {jax.default_backend()} devices")
    if a.batch % n_dev:
        raise SystemExit(f"error: batch {a.batch} is not divisible by --devices {n_dev}")
    over = {"compute_dtype": "bfloat16"} if a.bf16 else {}
    if a.preset not in PRESETS:
        raise SystemExit(f"error: unknown preset {a.preset!r} (known: {', '.join(PRESETS)})")
    cfg = PRESETS[a.preset](**over)
    src = SyntheticPairs(list_images(SHARED / "data" / "natural"), SyntheticConfig(size=a.size), seed=0)
    it = batches(src, a.batch, num_threads=a.threads)
    tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
    gd, state = init_state(AdaMatcher(cfg, rngs=nnx.Rngs(0)), tx)
    n_params = int(sum(np.size(x) for x in jax.tree.leaves(state.params)))
    key = jax.random.key(0)
    host = next(it)
    mesh = data_mesh(devices) if n_dev > 1 else None

    def put(b):
        return shard_batch(b, mesh) if mesh is not None else jax.device_put(b, devices[0])

    rate = matmul_rate()
    res = {
        "preset": a.preset,
        "params": n_params,
        "batch": a.batch,
        "size": a.size,
        "devices": n_dev,
        "platform": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "cpu_cores": os.cpu_count(),
        "jax": jax.__version__,
        "compute_dtype": cfg.compute_dtype,
        "remat": a.remat,
        "parallel": "shard_map" if n_dev > 1 else None,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "compiler_options": xla_options.compiler_options(jax.default_backend()),
        "matmul_gflops": rate,
        "ms": {},
    }

    # data and host -> device
    res["ms"]["data"] = _median_ms(lambda: next(it)["image0"], a.repeats)
    res["ms"]["host_to_device"] = _median_ms(lambda: put(host), a.repeats)
    batch = put(host)

    trainable = tuple(p for p in a.trainable.split(",") if p)
    try:
        check_trainable(state.params, trainable)
    except ValueError as e:
        raise SystemExit(f"error: --trainable: {e}") from None
    res["trainable"] = list(trainable)
    step = compiled_step(gd, tx, mesh, mode="shard_map", remat=a.remat, trainable=trainable)
    st = replicate(state, mesh) if mesh is not None else jax.tree.map(lambda x: x.copy(), state)  # donated
    t = time.perf_counter()
    compiled = step.lower(st, batch, key).compile()
    res["compile_s"] = time.perf_counter() - t
    flops = cost_flops(compiled)
    res["memory"] = memory(compiled)
    if a.compile_only:
        res["step_flops_per_pair"] = flops * (n_dev if mesh is not None else 1) / a.batch if flops else None
        out = (
            Path(a.out)
            if a.out
            else REPO
            / "benchmarks"
            / "results"
            / (
                f"train_compile_{a.preset}_b{a.batch}_{a.size}_{n_dev}dev_{res['platform']}"
                + ("_bf16" if a.bf16 else "")
                + ("_remat" if a.remat else "")
                + ".json"
            )
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2))
        mem = res["memory"] or {}
        gib = sum(mem.get(k, 0) for k in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes")) / 2**30
        print(
            f"{a.preset} B={a.batch} {a.size}x{a.size} {cfg.compute_dtype} remat={a.remat}: compile {res['compile_s']:.1f} s, "
            f"{(res['step_flops_per_pair'] or 0) / 1e9:.1f} GFLOP per pair per step, memory {mem} (~{gib:.2f} GiB) -> {out}"
        )
        return 0
    holder = {"s": st}

    def run_step():
        holder["s"], m = compiled(holder["s"], batch, key)
        return m

    res["ms"]["step"] = _median_ms(run_step, a.repeats)

    if not a.no_stages:
        params, rest = state.params, state.rest

        def loss_of(p, r, b, k):  # the step's precision: "highest", set for the process below
            return training_loss(nnx.merge(gd, p, r), b, k, remat=a.remat)[0]

        def value_and_grads(p, r, b, k):  # as the step differentiates: nnx.value_and_grad of the model
            def loss(m):
                return training_loss(m, b, k, remat=a.remat)[0]

            return nnx.value_and_grad(loss)(nnx.merge(gd, p, r))

        fwd = xla_options.jit(loss_of)
        fwd_bwd = xla_options.jit(value_and_grads)
        res["ms"]["forward"] = _median_ms(lambda: fwd(params, rest, batch, key), a.repeats)
        res["ms"]["forward_backward"] = _median_ms(lambda: fwd_bwd(params, rest, batch, key), a.repeats)
        res["ms"]["backward"] = res["ms"]["forward_backward"] - res["ms"]["forward"]
        grads = nnx.state(fwd_bwd(params, rest, batch, key)[1], nnx.Param)
        import optax

        @xla_options.jit
        def opt(g, o, p):
            u, o = tx.update(g, o, p)
            return optax.apply_updates(p, u), o

        res["ms"]["optimizer"] = _median_ms(lambda: opt(grads, state.opt_state, params), a.repeats)
        fl = cost_flops(fwd.lower(params, rest, batch, key).compile())
        res["forward_flops_per_pair"] = fl / a.batch if fl else None

    step_s = res["ms"]["step"] / 1e3
    res["pairs_per_s"] = a.batch / step_s
    res["steps_per_s"] = 1 / step_s
    if flops:
        # cost_analysis of an SPMD program counts one device's share
        total = flops * (n_dev if mesh is not None else 1)
        res["step_flops_per_pair"] = total / a.batch
        res["achieved_gflops"] = total / step_s / 1e9
        res["fraction_of_matmul_rate"] = res["achieved_gflops"] / rate
    out = (
        Path(a.out)
        if a.out
        else REPO / "benchmarks" / "results" / (f"train_throughput_{a.preset}_b{a.batch}_{a.size}_{n_dev}dev_{res['platform']}.json")
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    ms = res["ms"]
    print(
        f"{a.preset} ({n_params:,} params) B={a.batch} {a.size}x{a.size} on {n_dev} {res['platform']} device(s), "
        f"{platform.node()}: step {ms['step']:.0f} ms -> {res['pairs_per_s']:.2f} pairs/s, {res['steps_per_s']:.3f} steps/s; "
        f"compile {res['compile_s']:.1f} s"
    )
    print("stage ms: " + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()))
    if flops:
        print(
            f"cost model: {res['step_flops_per_pair'] / 1e9:.2f} GFLOP per pair per step"
            + (f" (forward {res['forward_flops_per_pair'] / 1e9:.2f})" if res.get("forward_flops_per_pair") else "")
            + f"; achieved {res['achieved_gflops']:.1f} GFLOP/s = {res['fraction_of_matmul_rate']:.2f} of the matmul rate "
            f"({rate:.1f} GFLOP/s, 2048x2048 float32)"
        )
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
