"""How far the official float32 gradient norms are from the same step in float64.

The training-parity fixtures (`../shared/reference/supervision`) hold the official model's
gradient norms, computed in float32 on a saturated network. This script runs our teacher-forced
training step of `tests/test_training_parity.py` (same inputs, weights, recorded draws, BatchNorm
grouping) in float64 (`--dtype float64`: `jax_enable_x64`, the weights, images and every cast the
library makes to float32 widened to float64) or in float32 (`--dtype float32`, the test's program
at the default fusions), and compares each of the 199 parameter gradient norms with the official
ones. If the float64 step is as far from the official norms as our float32 step, the official
norms carry that much float32 rounding and no port can be certified tighter against them.

    python benchmarks/investigations/training_parity/float64.py --dtype float64 [--cases plane_zoom ...]

Writes `float64.json` (or `float32.json`) beside this file, unless `--out`. An investigation,
not a library feature: widening `jnp.float32` to float64 is done by replacing the attribute for
this process only.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
CASES = ["plane_zoom", "plane_zoom_swapped", "two_planes_megadepth"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--cases", nargs="+", default=CASES, choices=CASES)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")  # the test suite's level
    cache = tempfile.TemporaryDirectory(prefix="float64-investigation-")  # the tests' compilation cache (conftest.py)
    os.environ.setdefault("ADAMATCHER_TEST_JAX_CACHE", cache.name)
    import jax

    wide = a.dtype == "float64"
    if wide:
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        jnp.float32 = jnp.float64  # every cast of the library to float32 goes to float64 (this process)
    import numpy as np
    from flax import nnx

    sys.path.insert(0, str(REPO))
    from adamatcher_jax import xla_options
    from adamatcher_jax.convert import load_official, torch_key
    from adamatcher_jax.matching import assignment
    from adamatcher_jax.training.forward import training_loss
    from tests import test_training_parity as T  # the fixtures' batch and recorded draws

    dt = np.float64 if wide else np.float32
    rows = []
    for case in a.cases:
        t0 = time.perf_counter()
        model = load_official(T.REFERENCE / "weights.npz")
        z, lz = T._load(f"supervision_{case}"), T._load(f"loss_{case}")
        batch = T._batch(z)
        cfg = model.cfg
        (H0, W0), (H1, W1) = batch["image0"].shape[1:3], batch["image1"].shape[1:3]
        n_rows = assignment.num_train_rows(H0 * W0 // 64, H1 * W1 // 64)
        forced = T._forced(lz, n_rows, cfg.num_decoder_layers, cfg.d_model)
        model.train()
        gd, params, rest = nnx.split(model, nnx.Param, ...)
        cast = lambda t: jax.tree.map(lambda x: np.asarray(x, dt) if np.asarray(x).dtype.kind == "f" else x, t)  # noqa: E731
        params, rest, batch = cast(params), cast(rest), cast(batch)

        def step(params, rest, batch, forced, gd=gd):
            m = nnx.merge(gd, params, rest)

            def loss_fn(m):
                return training_loss(m, batch, jax.random.key(0), padding="official", forced=forced)

            with jax.default_matmul_precision("highest"):
                (loss, _), grads = nnx.value_and_grad(loss_fn, has_aux=True)(m)
            return loss, grads

        text = str(jax.make_jaxpr(step)(params, rest, batch, forced))
        # the test's program: XLA's default fusions, the suite's fast compiles
        jitted = jax.jit(step, compiler_options=xla_options.fast_compile_options())
        loss, grads = jax.device_get(jitted(params, rest, batch, forced))
        ours = {torch_key(p): float(np.linalg.norm(np.asarray(v.get_value(), np.float64))) for p, v in nnx.to_flat_state(grads)}
        total = float(lz["grad.total_norm"])
        rel = {n: (ours[n] - r) / r for n, r in zip(lz["grad.param_names"], lz["grad.param_norms"]) if r >= 1e-6 * total}
        branch = [v for n, v in rel.items() if not n.startswith(T.DOWNSTREAM)]
        down = {n: v for n, v in rel.items() if n.startswith(T.DOWNSTREAM)}
        worst = sorted(rel.items(), key=lambda kv: -abs(kv[1]))
        row = {
            "case": case,
            "dtype": a.dtype,
            # values of the program's jaxpr typed float32 (numpy constants of the resampling weights)
            "f32_values_in_program": text.count("f32["),
            "f64_values_in_program": text.count("f64["),
            "loss_rel": float(loss) / float(lz["loss.total"]) - 1,
            "total_norm_rel": float(np.sqrt(sum(v * v for v in ours.values()))) / total - 1,
            "worst": [[str(n), v] for n, v in worst[:3]],
            "worst_downstream": max(down.items(), key=lambda kv: abs(kv[1])),
            "rms_branch": float(np.sqrt(np.mean(np.square(branch)))),
            "parameters_over_1e-3": int(sum(abs(v) > 1e-3 for v in rel.values())),
            "parameters_compared": len(rel),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    out = a.out or HERE / f"{a.dtype}.json"
    out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "jax": jax.__version__, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    cache.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
