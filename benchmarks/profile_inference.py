"""Inference profile per stage: wall time, XLA cost-model FLOPs and bytes, achieved FLOP/s.

    python benchmarks/profile_inference.py [--cases 480x640,640pad,832pad] [--repeats 5] [--weights W | --preset tiny]
    python benchmarks/profile_inference.py --variants linear,full,quadtree,aspan,loftr [--cases ...]

Each stage is its own jitted function fed with the previous stage's outputs (eval mode, the
model's matmul precision): backbone (both images), interaction (position encoding + co-visible
feature interaction), coarse (adaptive assignment + slot selection), fine (scale-aligned
refinement, the inference loop), assembly (keypoints); plus the whole forward as one program.
The float32 matmul rate of this machine is measured in the same run (a jitted 2048x2048 matmul
chain), and every stage's cost-model FLOP/s is given as a fraction of it. The inputs are those of
`benchmarks/inference.py` (default weights: the fixture weights = the official outdoor config).
Prints a table per case and writes benchmarks/results/profile_inference_<device>.json.

--variants: the cost of each interaction variant instead (`AdaMatcherConfig.attention` linear /
full / quadtree / aspan, and `loftr` = the LoFTR interaction with linear attention), each in the
outdoor config with the official weights wherever its parameters have their names and shapes (the
rest random; the cost does not depend on the values, the match count and the refinement canvas do
a little): cost-model GFLOPs and ms of the interaction module and of the whole forward pass, and
XLA's buffer assignment of the whole forward (arguments + outputs + temporaries: the peak memory
of the program); with --preset, random weights of that preset instead (quick runs);
--cost-only VARIANT@CASE compiles without timing. Writes
benchmarks/results/profile_variants_<device>.json (after every case).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(HERE))

from adamatcher_jax import xla_options  # noqa: E402 -- after the path setup

STAGES = ("backbone", "interaction", "coarse", "fine", "assembly")


def _cost(compiled) -> dict:
    ca = compiled.cost_analysis()
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return {"flops": float(ca.get("flops", 0.0)), "bytes": float(ca.get("bytes accessed", 0.0))}


def _stage_functions(model):
    """Pure functions of (state, inputs) for each stage, wired as `AdaMatcher._forward`."""
    import jax.numpy as jnp
    from flax import nnx

    from adamatcher_jax.matching import assignment
    from adamatcher_jax.nn.model import assemble_matches
    from adamatcher_jax.types import Intermediates

    graphdef, _ = nnx.split(model)
    cfg = model.cfg

    def masks(mask0, mask1):
        return mask0[::8, ::8], mask1[::8, ::8], mask0[::32, ::32], mask1[::32, ::32]

    def backbone(state, im0, im1):
        return nnx.merge(graphdef, state).features(im0, im1)

    def interaction(state, feats, mask0, mask1):
        m0, m1, _, _ = masks(mask0, mask1)
        return nnx.merge(graphdef, state).interact(feats.f8_0, feats.f8_1, m0, m1)

    def coarse(state, inter, mask0, mask1):
        m0, m1, l0, l1 = masks(mask0, mask1)
        c = assignment.coarse_assignment(inter.y0, inter.y1, inter.cas0, inter.cas1, m0, m1, l0, l1, cfg)
        slots, num = assignment.select_slots(c.proposals, cfg.max_matches)
        return c, slots, num

    def fine(state, feats, inter, c, slots, num, w0: int, w1: int):
        return nnx.merge(graphdef, state).refine_slots(feats, inter, c, slots, num, (w0, w1))

    def assembly(state, feats, inter, c, slots, fine_out, num, w0: int, w1: int):
        one = jnp.ones((2,), jnp.float32)
        return assemble_matches(Intermediates(feats, inter, c, slots, fine_out), num, (w0, w1), (one, one), cfg.max_matches)

    def whole(state, im0, im1, mask0, mask1):
        return nnx.merge(graphdef, state)(im0, im1, mask0, mask1)

    return {"backbone": backbone, "interaction": interaction, "coarse": coarse, "fine": fine, "assembly": assembly, "whole": whole}


def profile_case(model, im0, im1, mask0, mask1, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp
    from flax import nnx
    from train_throughput import _median_ms

    fns = _stage_functions(model)
    _, state = nnx.split(model)
    im0, im1 = jnp.asarray(im0, jnp.float32), jnp.asarray(im1, jnp.float32)
    mask0 = jnp.ones(im0.shape[:2], bool) if mask0 is None else jnp.asarray(mask0, bool)
    mask1 = jnp.ones(im1.shape[:2], bool) if mask1 is None else jnp.asarray(mask1, bool)
    w0, w1 = im0.shape[1] // 8, im1.shape[1] // 8
    out, res = {}, {}

    def run(name, fn, *args):
        t = time.perf_counter()
        compiled = xla_options.jit(fn).lower(state, *args).compile()
        compile_s = time.perf_counter() - t
        value = jax.block_until_ready(compiled(state, *args))
        ms = _median_ms(lambda: compiled(state, *args), repeats)
        res[name] = {"ms": ms, "compile_s": compile_s, **_cost(compiled)}
        return value

    with jax.default_matmul_precision(model.cfg.precision):
        feats = run("backbone", fns["backbone"], im0, im1)
        inter = run("interaction", fns["interaction"], feats, mask0, mask1)
        c, slots, num = run("coarse", fns["coarse"], inter, mask0, mask1)
        fine_fn = lambda st, f, i, c_, s, n: fns["fine"](st, f, i, c_, s, n, w0, w1)  # noqa: E731
        fine_out = run("fine", fine_fn, feats, inter, c, slots, num)
        asm = lambda st, f, i, c_, s, fo, n: fns["assembly"](st, f, i, c_, s, fo, n, w0, w1)  # noqa: E731
        matches = run("assembly", asm, feats, inter, c, slots, fine_out, num)
        run("whole", fns["whole"], im0, im1, mask0, mask1)
    out["stages"] = res
    out["matches"] = int(jnp.sum(matches.valid))
    out["scale"] = float(c.scale)
    out["canvas"] = int(refinement_canvas(model.cfg, c.scale))
    return out


VARIANTS = {
    "linear": {},
    "full": {"attention": "full"},
    "quadtree": {"attention": "quadtree"},
    "aspan": {"attention": "aspan"},
    "loftr": {"interaction": "loftr"},
}


def variant_model(name: str, weights: Path):
    """The outdoor model of a variant, with the official weights of every parameter it shares."""
    import dataclasses

    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from adamatcher_jax.convert import _expected_torch_shape, _to_ours, read_state_dict, strip_prefixes, torch_key
    from adamatcher_jax.nn.model import AdaMatcher

    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r}: choose from {', '.join(VARIANTS)}")
    base = __import__("adamatcher_jax.convert", fromlist=["load_official"]).load_official(weights)
    model = AdaMatcher(dataclasses.replace(base.cfg, **VARIANTS[name]), rngs=nnx.Rngs(0))
    sd = strip_prefixes(read_state_dict(weights))
    state = nnx.state(model)
    shared = 0
    for path, var in nnx.to_flat_state(state):
        key, leaf = torch_key(path), str(path[-1])
        if key in sd and tuple(np.shape(sd[key])) == _expected_torch_shape(leaf, var.shape):
            var.set_value(jnp.asarray(_to_ours(leaf, np.asarray(sd[key])), jnp.float32))
            shared += 1
    nnx.update(model, state)
    model.eval()
    return model, shared


def profile_variant(model, im0, im1, mask0, mask1, repeats: int, timed: bool = True) -> dict:
    """Interaction and whole-forward cost of one model (see --variants); timed=False: compile
    only (cost model and buffer assignment, no run: ms and matches None)."""
    import jax
    import jax.numpy as jnp
    from flax import nnx
    from train_throughput import _median_ms

    fns = _stage_functions(model)
    _, state = nnx.split(model)
    im0, im1 = jnp.asarray(im0, jnp.float32), jnp.asarray(im1, jnp.float32)
    mask0 = jnp.ones(im0.shape[:2], bool) if mask0 is None else jnp.asarray(mask0, bool)
    mask1 = jnp.ones(im1.shape[:2], bool) if mask1 is None else jnp.asarray(mask1, bool)
    res = {}
    with jax.default_matmul_precision(model.cfg.precision):
        feats = xla_options.jit(fns["backbone"])(state, im0, im1)
        for name, fn, args in (
            ("interaction", fns["interaction"], (feats, mask0, mask1)),
            ("whole", fns["whole"], (im0, im1, mask0, mask1)),
        ):
            t = time.perf_counter()
            compiled = xla_options.jit(fn).lower(state, *args).compile()
            compile_s = time.perf_counter() - t
            value, ms = None, None
            if timed:
                value = jax.block_until_ready(compiled(state, *args))
                ms = _median_ms(lambda c=compiled, a=args: c(state, *a), repeats)
            mem = compiled.memory_analysis()
            peak = None if mem is None else int(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes)
            res[name] = {"ms": ms, "compile_s": compile_s, "peak_bytes": peak, **_cost(compiled)}
    return {"stages": res, "matches": None if value is None else int(jnp.sum(value.valid))}


def main_variants(a) -> int:
    import jax
    from inference import _inputs

    w = Path(a.weights) if a.weights else SHARED / "reference" / "weights.npz"
    meta = {
        "benchmark": "profile_variants",
        "weights": str(w),
        "repeats": a.repeats,
        "cost_only": a.cost_only,
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpus_used": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    results = []
    print(
        f"{'variant':>9} {'case':>8} {'inter GFLOP':>11} {'inter ms':>9} {'whole GFLOP':>11} {'whole ms':>9} {'peak MB':>8} {'matches':>7}"
    )
    for name in a.variants.split(","):
        if a.preset:  # random weights of a preset (quick runs): the cost does not depend on the values
            import dataclasses

            from adamatcher_jax.config import PRESETS
            from adamatcher_jax.nn.model import AdaMatcher

            model, shared = AdaMatcher(dataclasses.replace(PRESETS[a.preset](), **VARIANTS[name])), 0
            model.eval()
        else:
            model, shared = variant_model(name, w)
        for case in a.cases.split(","):
            im0, im1, kw = _case_inputs(case, _inputs)
            r = {"variant": name, "case": case, "hw0": list(im0.shape[:2]), "official_leaves": shared, "preset": a.preset}
            timed = f"{name}@{case}" not in (a.cost_only or "").split(",")
            r.update(profile_variant(model, im0, im1, kw.get("mask0"), kw.get("mask1"), a.repeats, timed))
            results.append(r)
            i, wh = r["stages"]["interaction"], r["stages"]["whole"]
            peak = wh["peak_bytes"] / 1e6 if wh["peak_bytes"] else float("nan")
            ms = [f"{x:9.1f}" if x is not None else f"{'-':>9}" for x in (i["ms"], wh["ms"])]
            cost = f"{i['flops'] / 1e9:11.2f} {ms[0]} {wh['flops'] / 1e9:11.2f} {ms[1]}"
            print(f"{name:>9} {case:>8} {cost} {peak:8.0f} {r['matches'] if r['matches'] is not None else '-':>7}", flush=True)
            _write_variants(a, meta, results)  # after every case: a long run keeps what it measured
    _write_variants(a, meta, results)
    print(f"wrote {_variants_path(a)}")
    return 0


def _variants_path(a) -> Path:
    import jax

    return Path(a.output or REPO / "benchmarks" / "results" / f"profile_variants_{jax.devices()[0].platform}.json")


def _write_variants(a, meta, results) -> None:
    out = _variants_path(a)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))


def refinement_canvas(cfg, scale):
    from adamatcher_jax.matching import refinement

    sizes = refinement.refine_canvases(cfg)
    return sizes[int(refinement.canvas_index(refinement.window_size(refinement.refine_scale(scale, cfg)), sizes))]


def _case_inputs(case: str, inputs):
    """The cases of benchmarks/inference.py, or HxW: its 480x640 pair resized (quick runs)."""
    import re

    if re.fullmatch(r"\d+x\d+", case) and case != "480x640":
        import cv2

        h, w = (int(v) for v in case.split("x"))
        if h % 32 or w % 32:
            raise SystemExit(f"case {case}: sides must be multiples of 32")
        im0, im1, _ = inputs("480x640")
        return cv2.resize(im0, (w, h)), cv2.resize(im1, (w, h)), {}
    return inputs(case)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="480x640,640pad,832pad")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--weights", default=None, help="default: shared/reference/weights.npz (official outdoor config)")
    ap.add_argument("--preset", default=None, help="random weights of a preset instead (e.g. tiny, for a quick run)")
    ap.add_argument("--output", default=None)
    ap.add_argument("--variants", default=None, help="comma list of interaction variants to cost: " + ",".join(VARIANTS))
    ap.add_argument("--cost-only", default=None, help="VARIANT@CASE,...: compile only (cost model, memory), no timed run")
    a = ap.parse_args(argv)
    if a.variants:
        return main_variants(a)
    import jax
    from flax import nnx
    from inference import _inputs
    from train_throughput import matmul_rate

    from adamatcher_jax.config import PRESETS
    from adamatcher_jax.convert import load_official
    from adamatcher_jax.nn.model import AdaMatcher

    if a.preset:
        model = AdaMatcher(PRESETS[a.preset](), rngs=nnx.Rngs(0))
        model.eval()
        source = f"random {a.preset}"
    else:
        w = Path(a.weights) if a.weights else SHARED / "reference" / "weights.npz"
        model = load_official(w)
        source = str(w)
    rate = matmul_rate()
    print(f"float32 matmul rate: {rate:.1f} GFLOP/s ({jax.devices()[0].platform})")
    results = []
    for case in a.cases.split(","):
        im0, im1, kw = _case_inputs(case, _inputs)
        r = {"case": case, "hw0": list(im0.shape[:2]), **profile_case(model, im0, im1, kw.get("mask0"), kw.get("mask1"), a.repeats)}
        for s in r["stages"].values():
            s["gflops_per_s"] = s["flops"] / (s["ms"] / 1e3) / 1e9 if s["ms"] > 0 else 0.0
            s["fraction_of_matmul_rate"] = s["gflops_per_s"] / rate
        results.append(r)
        print(f"\n{case} {r['hw0'][0]}x{r['hw0'][1]}: {r['matches']} matches, scale {r['scale']:.3f}, fine canvas {r['canvas']}")
        print(f"{'stage':>12} {'ms':>9} {'GFLOP':>9} {'MB moved':>9} {'GFLOP/s':>8} {'of matmul':>9}")
        for name in (*STAGES, "whole"):
            s = r["stages"][name]
            print(
                f"{name:>12} {s['ms']:9.1f} {s['flops'] / 1e9:9.2f} {s['bytes'] / 1e6:9.1f} {s['gflops_per_s']:8.1f} "
                f"{s['fraction_of_matmul_rate']:9.3f}"
            )
        total = sum(r["stages"][n]["ms"] for n in STAGES)
        print(f"{'sum':>12} {total:9.1f}")
    meta = {
        "benchmark": "profile_inference",
        "weights": source,
        "matmul_rate_gflops": rate,
        "repeats": a.repeats,
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    out = Path(a.output or REPO / "benchmarks" / "results" / f"profile_inference_{jax.devices()[0].platform}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
