"""How far the official float32 gradient norms are from the same step in float64.

The training-parity fixtures (`../shared/reference/supervision`) hold the official model's
gradient norms, computed in float32 on a saturated network. This script runs the training-parity
test's own teacher-forced step (`tests/test_training_parity.compute`: the same inputs, weights,
recorded draws, BatchNorm grouping, loss-input gradients and compile options) in float64
(`--dtype float64`: `jax_enable_x64`; the weights, the batch and every `jnp.float32` cast of the
library widened to float64 -- only the bilinear resampling weights of the backbone's upsampling,
numpy float32 constants, stay float32) or in float32 (`--dtype float32`, the test's program as it
is). It then runs every check of the test module on the result (which pass, which fail and how) and
compares each parameter's gradient norm with the official one (those at or above 1e-6 of the total
norm, as the test does).

    python benchmarks/investigations/training_parity/float64.py --dtype float64 [--cases plane_zoom ...]

Writes `float64.json` / `float32.json` beside this file (with `--cases`, `<dtype>_<cases>.json`),
unless `--out`. An investigation, not a library feature: `jnp.float32` is replaced by float64 in
the jax.numpy module for this process only.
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
CHECKS = [
    "test_discrete_decisions_equal_official",
    "test_fine_outputs_equal_official",
    "test_loss_terms_equal_official",
    "test_batchnorm_statistics_after_the_step",
    "test_parameter_gradients_equal_official",
    "test_gradients_at_the_loss_inputs_equal_official",
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--cases", nargs="+", default=None, choices=CASES)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    cases = a.cases or CASES
    # the test suite's compiles (tests/conftest.py), set before jax is imported
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_backend_optimization_level=0").strip()
    os.environ["ADAMATCHER_JAX_FAST_COMPILE"] = "1"
    # tests/conftest.py makes a compilation-cache folder unless given one: a temporary one, removed at the end
    cache = tempfile.TemporaryDirectory(prefix="float64-investigation-")
    os.environ.setdefault("ADAMATCHER_TEST_JAX_CACHE", cache.name)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["ADAMATCHER_TEST_JAX_CACHE"])
    import jax

    wide = a.dtype == "float64"
    if wide:
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        jnp.float32 = jnp.float64  # every cast of the library to float32 goes to float64 (this process)
    import numpy as np
    from flax import nnx

    sys.path.insert(0, str(REPO))
    from adamatcher_jax.convert import load_official, torch_key
    from tests import test_training_parity as T

    weights = T.REFERENCE / "weights.npz"
    missing = [p for p in [weights] + [T.SUP / f"{k}_{c}.npz" for c in cases for k in ("supervision", "loss")] if not p.exists()]
    if missing:
        sys.exit(f"missing fixture(s): {', '.join(map(str, missing))} (the shared reference folder)")
    dt = np.float64 if wide else np.float32

    def cast(tree):
        return jax.tree.map(lambda x: np.asarray(x, dt) if np.asarray(x).dtype.kind == "f" else x, tree)

    batch_of = T._batch
    T._batch = lambda z: cast(batch_of(z))  # the test's batch, widened
    rows = []
    for case in cases:
        t0 = time.perf_counter()
        model = load_official(weights)
        nnx.update(model, cast(nnx.state(model)))
        r = T.compute(case, model)
        checks = {}
        for name in CHECKS:
            try:
                getattr(T, name)(r)
                checks[name] = "pass"
            except AssertionError as e:
                checks[name] = "FAIL: " + " ".join(str(e).split())[:400]
        lz = r["lz"]
        ours = {torch_key(p): float(np.linalg.norm(np.asarray(v.get_value(), np.float64))) for p, v in nnx.to_flat_state(r["grads"])}
        total = float(lz["grad.total_norm"])
        rel = {str(n): (ours[n] - ref) / ref for n, ref in zip(lz["grad.param_names"], lz["grad.param_norms"]) if ref >= 1e-6 * total}
        branch = [v for n, v in rel.items() if not n.startswith(T.DOWNSTREAM)]
        down = {n: v for n, v in rel.items() if n.startswith(T.DOWNSTREAM)}
        worst = sorted(rel.items(), key=lambda kv: -abs(kv[1]))
        terms = r["aux"]["terms"]
        row = {
            "case": case,
            "dtype": a.dtype,
            "parameter_dtypes": sorted({f"f{np.dtype(x.dtype).itemsize * 8}" for x in jax.tree.leaves(nnx.state(model, nnx.Param))}),
            "checks": checks,
            "loss_rel": float(r["loss"]) / float(lz["loss.total"]) - 1,
            "loss_terms_rel": {
                k: float(terms[k][0]) / float(lz[f"loss.{k}"]) - 1
                for k in ("cas0", "cas1", "refine_dir0", "refine_dir1")
                if float(lz[f"loss.{k}"]) != 0
            }
            | {"matching": float(terms["matching"][0]) / float(lz["loss.matching_per_element"][0]) - 1},
            "total_norm_rel": float(np.sqrt(sum(v * v for v in ours.values()))) / total - 1,
            "worst": [[n, v] for n, v in worst[:3]],
            "worst_downstream": max(down.items(), key=lambda kv: abs(kv[1])),
            "rms_branch": float(np.sqrt(np.mean(np.square(branch)))),
            "parameters_over_1e-3": int(sum(abs(v) > 1e-3 for v in rel.values())),
            "parameters_compared": len(rel),
            "relative_error": rel,  # every compared parameter: (ours - official) / official
            "seconds": round(time.perf_counter() - t0, 1),
        }
        print(json.dumps({k: v for k, v in row.items() if k != "relative_error"}), flush=True)
        rows.append(row)
    out = a.out or HERE / (f"{a.dtype}.json" if a.cases is None else f"{a.dtype}_{'_'.join(cases)}.json")
    out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "jax": jax.__version__, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    cache.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
