#!/usr/bin/env python3
"""Training-step throughput on this machine: `python benchmarks/train_throughput.py PRESET BATCH SIZE`
(e.g. `tiny 2 256`, `outdoor 1 256`); synthetic pairs from ../shared/data/natural; median of 3 steps."""

from __future__ import annotations

import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import jax  # noqa: E402
from flax import nnx  # noqa: E402

from adamatcher_jax import AdaMatcher, outdoor, tiny  # noqa: E402
from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images  # noqa: E402
from adamatcher_jax.training.step import OptimConfig, init_state, make_optimizer, make_train_step  # noqa: E402


def main(preset: str = "tiny", batch: str = "2", size: str = "256") -> int:
    B, S = int(batch), int(size)
    it = batches(
        SyntheticPairs(list_images(REPO.parent / "shared" / "data" / "natural"), SyntheticConfig(size=S), seed=0), B, num_threads=1
    )
    tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
    gd, st = init_state(AdaMatcher(outdoor() if preset == "outdoor" else tiny(), rngs=nnx.Rngs(0)), tx)
    step = jax.jit(make_train_step(gd, tx), donate_argnums=0)
    t = time.time()
    st, m = step(st, next(it), jax.random.key(0))
    jax.block_until_ready(m)
    first = time.time() - t
    times = []
    for _ in range(3):
        b = next(it)
        t = time.time()
        st, m = step(st, b, jax.random.key(0))
        jax.block_until_ready(m)
        times.append(time.time() - t)
    med = sorted(times)[1]
    print(f"{preset} B={B} {S}x{S}: first call {first:.1f} s, step {med:.2f} s -> {1 / med:.3f} steps/s, {B / med:.3f} pairs/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:4]))
