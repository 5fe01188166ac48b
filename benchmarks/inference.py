"""Inference benchmark: ms/pair (median after warm-up), compile time and peak memory.

Cases follow the official timing in shared/reference/README.md: a 480x640 pair (fixture pair a),
and MegaDepth-style shifted crops of st_pauls_cathedral resized to the longest side 640 / 832
(sides floored to multiples of 32) and zero-padded to squares with masks. Each case runs in its own
process so that the peak resident memory belongs to that case alone.

    python benchmarks/inference.py [--repeats 5] [--threads 2] [--cases 480x640,640pad,832pad] [--batch 4]

`--batch N` also times N pairs (the case's pair and its swap, alternating) in one call: `jax.vmap`
with the batch axis named (`functional(..., batch_axis=...)`, one refinement canvas per batch, as
`Matcher.match_batch`) and a plain `jax.vmap`, reported as ms per pair next to the single call.

Prints a table and writes benchmarks/results/inference_<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
CASES = ["480x640", "640pad", "832pad"]
sys.path.insert(0, str(REPO))

from adamatcher_jax import xla_options  # noqa: E402 -- after the path setup


def _inputs(case: str):
    import cv2
    import numpy as np

    if case == "480x640":
        z = np.load(SHARED / "reference" / "pair_scannet_shift_480x640.npz")
        im0 = z["input.image0_rgb_u8"].astype(np.float32) / 255
        im1 = z["input.image1_rgb_u8"].astype(np.float32) / 255
        return im0, im1, {}
    longest = {"640pad": 640, "832pad": 832}[case]
    src = SHARED / "data" / "natural" / "phototourism_loftr" / "st_pauls_cathedral_30776973_2635313996.jpg"
    rgb = cv2.cvtColor(cv2.imread(str(src)), cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    s = (longest + 48) / max(h, w)
    big = cv2.resize(rgb, (int(round(w * s)), int(round(h * s))))
    hh, ww = big.shape[:2]
    ch, cw = (hh - 48) // 32 * 32, (ww - 48) // 32 * 32
    crops = [big[:ch, :cw], big[16 : 16 + ch, 24 : 24 + cw]]  # shift by multiples of 8 px
    ims, masks = [], []
    side = max(ch, cw)
    for c in crops:
        pad = np.zeros((side, side, 3), np.float32)
        pad[:ch, :cw] = c.astype(np.float32) / 255
        m = np.zeros((side, side), bool)
        m[:ch, :cw] = True
        ims.append(pad)
        masks.append(m)
    return ims[0], ims[1], {"mask0": masks[0], "mask1": masks[1]}


def _time(fn, repeats):
    import jax
    import numpy as np

    out = jax.block_until_ready(fn())  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append((time.perf_counter() - t) * 1000)
    return out, float(np.median(times)), times


def _batched(model, variables, im0, im1, kw, batch: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from adamatcher_jax.api import functional

    pairs = [
        (im0, im1, kw.get("mask0"), kw.get("mask1")) if i % 2 == 0 else (im1, im0, kw.get("mask1"), kw.get("mask0")) for i in range(batch)
    ]
    args = [np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])]
    if kw:
        args += [np.stack([p[2] for p in pairs]), np.stack([p[3] for p in pairs])]
    axes = (None,) + (0,) * len(args)
    res = {"batch": batch}
    for name, (apply, vm_kw) in {
        "named_axis": (functional(model, batch_axis="pairs")[0], {"axis_name": "pairs"}),
        "plain": (functional(model)[0], {}),
    }.items():
        t = time.perf_counter()
        compiled = xla_options.jit(jax.vmap(apply, in_axes=axes, **vm_kw)).lower(variables, *args).compile()
        res[f"{name}_compile_s"] = time.perf_counter() - t
        _, med, _ = _time(lambda c=compiled: c(variables, *args), repeats)
        res[f"{name}_ms_per_pair"] = med / batch
    return res


def run_case(case: str, repeats: int, batch: int | None = None) -> dict:
    import resource

    import jax
    import numpy as np

    from adamatcher_jax.api import functional
    from adamatcher_jax.convert import load_official

    model = load_official(SHARED / "reference" / "weights.npz")
    apply, variables = functional(model)
    im0, im1, kw = _inputs(case)
    t = time.perf_counter()
    compiled = xla_options.jit(apply).lower(variables, im0, im1, **kw).compile()
    compile_s = time.perf_counter() - t
    out, med, times = _time(lambda: compiled(variables, im0, im1, **kw), repeats)
    res = {
        "case": case,
        "hw0": list(im0.shape[:2]),
        "hw1": list(im1.shape[:2]),
        "masks": bool(kw),
        "n_matches": int(np.asarray(out.valid).sum()),
        "scale": float(out.scale),
        "ms_median": med,
        "ms_all": times,
        "compile_s": compile_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "compiler_options": xla_options.compiler_options(),
    }
    if batch:
        res["batched"] = _batched(model, variables, im0, im1, kw, batch, repeats)
        res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def _has_taskset(threads: int) -> bool:
    """Pin the run to `threads` cores (XLA's CPU thread pool follows the affinity mask)."""
    import shutil

    return shutil.which("taskset") is not None and (os.cpu_count() or 1) >= threads


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--output", default=None)
    ap.add_argument("--batch", type=int, default=None, help="also time batches of this many pairs (vmap)")
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child:
        print(json.dumps(run_case(a._child, a.repeats, a.batch)))
        return 0
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(a.threads)
    cmd_prefix = ["taskset", "-c", ",".join(str(i) for i in range(a.threads))] if _has_taskset(a.threads) else []
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    results = []
    for case in a.cases.split(","):
        p = subprocess.run(
            [*cmd_prefix, sys.executable, __file__, "--_child", case, "--repeats", str(a.repeats)]
            + (["--batch", str(a.batch)] if a.batch else []),
            env=env,
            capture_output=True,
            text=True,
        )
        if p.returncode:
            print(p.stderr[-3000:], file=sys.stderr)
            raise SystemExit(f"case {case} failed")
        results.append(json.loads(p.stdout.strip().splitlines()[-1]))
        r = results[-1]
        print(
            f"{r['case']:>8} {r['hw0'][0]}x{r['hw0'][1]}  matches {r['n_matches']:5d}  scale {r['scale']:.3f}  "
            f"{r['ms_median']:8.0f} ms/pair  compile {r['compile_s']:5.1f} s  peak {r['peak_rss_mb']:6.0f} MB",
            flush=True,
        )
        if "batched" in r:
            b = r["batched"]
            print(
                f"{'':>8} batch of {b['batch']}: named axis {b['named_axis_ms_per_pair']:8.0f} ms/pair "
                f"({b['named_axis_ms_per_pair'] / r['ms_median']:.2f}x single), plain vmap {b['plain_ms_per_pair']:8.0f} ms/pair "
                f"({b['plain_ms_per_pair'] / r['ms_median']:.2f}x)",
                flush=True,
            )
    import jax

    from adamatcher_jax.config import AdaMatcherConfig

    device = jax.devices()[0].platform
    meta = {
        "benchmark": "inference",
        "threads": a.threads,
        "repeats": a.repeats,
        "warmup": 1,
        "precision": "float32 (highest)",
        "weights": "shared/reference/weights.npz (fixture weights)",
        "config": AdaMatcherConfig().to_dict(),
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "official_reference_ms": {"480x640": 5202, "640pad": 7965, "832pad": 20450},
    }
    out = Path(a.output or REPO / "benchmarks" / "results" / f"inference_{device}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
