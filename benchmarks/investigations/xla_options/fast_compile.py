"""ADAMATCHER_JAX_FAST_COMPILE on or off: compile and run times of the tiny preset's training step
(256 px, one pair) and of the bundled model's forward pass (480x640), each mode in a fresh process
pinned to one core (as in a test run on a 2-core machine, where the other core runs the other
test worker), with an empty compilation cache.

    python benchmarks/investigations/xla_options/fast_compile.py [--out fast_compile.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))

CHILD = r"""
import json, os, sys, time
os.sched_setaffinity(0, {0})
import jax, numpy as np
from flax import nnx
from adamatcher_jax import AdaMatcher, Matcher, io, tiny, bundled, xla_options
from adamatcher_jax.convert import load_official
from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
from adamatcher_jax.training.step import OptimConfig, compiled_step, init_state, make_optimizer
res = {"compiler_options": xla_options.compiler_options()}
src = SyntheticPairs(list_images([sys.argv[1]]), SyntheticConfig(size=256), seed=0)
batch = next(batches(src, 1, num_threads=1))
tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
gd, state = init_state(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), tx)
step = compiled_step(gd, tx, None)
t = time.perf_counter(); low = step.lower(state, batch, jax.random.key(0)); res["train_trace_s"] = time.perf_counter() - t
t = time.perf_counter(); c = low.compile(); res["train_compile_s"] = time.perf_counter() - t
state, m = c(state, batch, jax.random.key(0)); jax.block_until_ready(m)
ts = []
for _ in range(3):
    t = time.perf_counter(); state, m = c(state, batch, jax.random.key(0)); jax.block_until_ready(m); ts.append(time.perf_counter() - t)
res["train_step_s"] = float(np.median(ts)); res["train_loss"] = float(m["loss"])
model = load_official(bundled.default_weights())
rng = np.random.default_rng(0)
img = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
p = io.prepare(img, None, square=False)
mt = Matcher(model, compilation_cache=False)
t = time.perf_counter(); fwd = mt.compile(p, p); res["forward_compile_s"] = time.perf_counter() - t
args = (p.image, p.image, p.mask, p.mask, p.scale, p.scale)
jax.block_until_ready(fwd(mt.variables, *args))
ts = []
for _ in range(3):
    t = time.perf_counter(); jax.block_until_ready(fwd(mt.variables, *args)); ts.append(time.perf_counter() - t)
res["forward_s"] = float(np.median(ts))
print(json.dumps(res))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("fast_compile.json")))
    a = ap.parse_args(argv)
    rows = {}
    for mode in ("default", "fast"):
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR", "ADAMATCHER_JAX_FAST_COMPILE")}
        env["ADAMATCHER_JAX_HUGE_PAGES"] = "0"
        if mode == "fast":
            env["ADAMATCHER_JAX_FAST_COMPILE"] = "1"
        t = time.perf_counter()
        p = subprocess.run(
            [sys.executable, "-c", CHILD, str(SHARED / "data" / "natural")], env=env, capture_output=True, text=True, cwd=REPO
        )
        if p.returncode:
            raise SystemExit(p.stderr[-3000:])
        rows[mode] = json.loads(p.stdout.strip().splitlines()[-1]) | {"process_s": time.perf_counter() - t}
        r = rows[mode]
        print(
            f"{mode:>7}: training step compile {r['train_compile_s']:.1f} s, step {r['train_step_s']:.2f} s; "
            f"bundled forward 480x640 compile {r['forward_compile_s']:.1f} s, {r['forward_s']:.2f} s; process {r['process_s']:.0f} s",
            flush=True,
        )
    out = {"date": time.strftime("%Y-%m-%d"), "cpu": _cpu(), "one_core": True, "modes": rows}
    Path(a.out).write_text(json.dumps(out, indent=2))
    print(f"-> {a.out}")


def _cpu() -> str:
    try:
        return next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        return "unknown"


if __name__ == "__main__":
    main()
