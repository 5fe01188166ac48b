#!/usr/bin/env python3
"""One check of an accelerator machine: device, parity with the official model, speed, compile times.

    python benchmarks/gpu_check.py [--platform gpu|cpu] [--quick] [--out DIR] [--budget-gib 16] [--time-limit 470]

For a machine with an NVIDIA GPU and a CUDA build of JAX already installed (`pip install
'jax[cuda12]'` from wheels you brought; this script installs nothing and needs no network). It
reads the parity fixtures from ../shared/reference (ADAMATCHER_SHARED elsewhere) and runs, in order,
writing its JSON after every section so that a run cut short keeps what it measured:

1. **device**: jax / jaxlib versions, the devices, their memory, the host's CPU count.
2. **parity** with the official PyTorch model on the fixture pairs, twice: with float32 matmuls
   (`precision="highest"`: no TF32, the setting the parity tolerances apply to) and with the
   backend's default precision (TF32 on NVIDIA Ampere and later; reported separately, no
   tolerance claimed). Per pair: relative error of the 1/8 backbone features and of the
   interaction module's output, co-visibility score error, discrete decisions (direction, scale
   window), official matches missing from ours, keypoint error on the official matches. Then the
   suite's parity tests (`tests/test_parity.py`) on the device, as pytest runs them.
3. **forward**: the official outdoor configuration (fixture weights) at 480x640, 640x640 and
   832x832 (the last two zero-padded squares with masks, as `benchmarks/inference.py`): compile
   time and median ms per pair at batch 1, and at the largest batch whose compiled program fits
   in `--budget-gib` (found from `compiled.memory_analysis()` of batches 1 and 2, then checked).
4. **train**: the training step of the outdoor preset at 640x640 (synthetic pairs of
   ../shared/data/natural), batch 1, 2 and 4 per device: compile time, median ms per step,
   pairs/s and the compiled program's memory.

`--quick` (with `--platform cpu`, what the test suite runs): the tiny fixture pair only, float32
matmuls only (a CPU computes both precisions alike), the tiny preset for the forward (batch up to
2) and for one training step at 256 px (the suite's one-pair step, so a test run compiles it once),
no pytest run. Writes
`gpu_check_<platform>.json` and `gpu_check_<platform>.md` (a Markdown table) in --out (default
benchmarks/results/). Anchor: the paper reports 157 ms per 640x640 pair on its GPU.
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
PAIRS = ["tiny_full_128x160", "padded_masked_320", "scannet_shift_480x640", "mixed_480x640_384x512"]
FEAT_RTOL, PROB_ATOL, KPT_ATOL = 1e-5, 1e-3, 5e-4  # shared/reference/README.md, as tests/test_parity.py
PAPER_MS_640 = 157.0


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--platform", default="gpu", choices=["gpu", "cuda", "cpu"], help="JAX platform to check (default gpu)")
    ap.add_argument("--quick", action="store_true", help="small shapes and the tiny preset (the suite's CPU check)")
    ap.add_argument("--out", default=None, help="folder for the JSON and the Markdown table (default benchmarks/results)")
    ap.add_argument("--budget-gib", type=float, default=16.0, help="memory budget for the largest forward batch")
    ap.add_argument("--repeats", type=int, default=None, help="timed repetitions (default 10, --quick 2)")
    ap.add_argument("--time-limit", type=float, default=470.0, help="seconds; later sections are skipped once past it")
    ap.add_argument("--sections", default="device,parity,forward,train", help="comma-separated subset to run")
    return ap.parse_args(argv)


class Report:
    """The JSON (rewritten after each section) and the Markdown lines."""

    def __init__(self, out: Path, platform_name: str, meta: dict):
        self.json_path = out / f"gpu_check_{platform_name}.json"
        self.md_path = out / f"gpu_check_{platform_name}.md"
        self.data = {"benchmark": "gpu_check", **meta, "sections": {}, "skipped": {}}
        self.t0 = time.perf_counter()
        out.mkdir(parents=True, exist_ok=True)

    def put(self, name, value):
        self.data["sections"][name] = value
        self.data["elapsed_s"] = time.perf_counter() - self.t0
        self.json_path.write_text(json.dumps(self.data, indent=2, default=str))

    def skip(self, name, why):
        self.data["skipped"][name] = why
        self.put(name, None)
        self.data["sections"].pop(name)
        print(f"[{name}] skipped: {why}", flush=True)


# ----------------------------------------------------------------------------------------------
# device


def device_section() -> dict:
    import jax
    import jaxlib

    devs = jax.devices()
    info = {
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devs],
        "device_kind": devs[0].device_kind,
        "host": platform.node(),
        "host_cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
    }
    try:
        stats = devs[0].memory_stats() or {}
        info["memory_gib"] = stats.get("bytes_limit", 0) / 2**30 or None
    except Exception:  # noqa: BLE001 -- not every backend reports memory
        info["memory_gib"] = None
    return info


# ----------------------------------------------------------------------------------------------
# parity


def _rel(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


def _at(z, key, ours, sel):
    """Our [H*W, C] tensor against the fixture's full or selected storage of `key`."""
    import numpy as np

    ours = np.asarray(ours).reshape(-1, np.asarray(ours).shape[-1])
    if key in z:
        ref = z[key][0]
        if ref.ndim == 3 and key.startswith("backbone"):
            ref = ref.transpose(1, 2, 0)
        return ours.reshape(ref.shape), ref
    return ours[z[sel]], z[key + "@sel"]


def parity_pair(name: str, precision: str) -> dict:
    """Our outputs on fixture pair `name` under `precision`, against the official ones."""
    import jax
    import numpy as np

    from adamatcher_jax import xla_options
    from adamatcher_jax.api import functional
    from adamatcher_jax.convert import load_official
    from adamatcher_jax.matching import refinement as R

    z = dict(np.load(SHARED / "reference" / f"pair_{name}.npz"))
    model = load_official(SHARED / "reference" / "weights.npz", overrides={"precision": precision})
    apply, variables = functional(model, return_intermediates=True)
    im0 = z["input.image0_rgb_u8"].astype(np.float32) / 255
    im1 = z["input.image1_rgb_u8"].astype(np.float32) / 255
    kw = {}
    if "input.mask0" in z:
        kw = dict(mask0=z["input.mask0"], mask1=z["input.mask1"], scale0=z["input.scale0"][0], scale1=z["input.scale1"][0])
    t = time.perf_counter()
    out, inter = jax.device_get(xla_options.jit(apply)(variables, im0, im1, **kw))
    seconds = time.perf_counter() - t
    f, I = inter.features, inter.interaction
    feat = max(_rel(*_at(z, f"backbone.feat_d8_{i}", getattr(f, f"f8_{i}"), f"sel.l8_img{i}_flat")) for i in (0, 1))
    y = max(_rel(*_at(z, f"ficas.stage3.1_cross.x{i}", getattr(I, f"y{i}"), f"sel.l8_img{i}_flat")) for i in (0, 1))
    cas = max(float(np.abs(np.asarray(getattr(I, f"cas{i}")) - z[f"ficas.cas_score{i}"][0]).max()) for i in (0, 1))
    direction_ok = int(out.direction) == (1 if len(z["out.b_ids1_l1"]) else 0)
    window_ok = int(R.window_size(out.scale)) == int(np.floor(5 * np.float64(z["out.scales"][0])))
    oc0 = np.concatenate([z["out.i_ids1_l1"], z["out.j_ids0_l1"]])
    oc1 = np.concatenate([z["out.j_ids1_l1"], z["out.i_ids0_l1"]])
    amb = z["out.match_in_ambiguous_row"]
    v = np.asarray(out.valid)
    ours = {(a, b): i for i, (a, b) in enumerate(zip(np.asarray(out.cell0)[v], np.asarray(out.cell1)[v]))}
    theirs = {(a, b): i for i, (a, b) in enumerate(zip(oc0, oc1))}
    firm = [k for k, i in theirs.items() if not amb[i]]
    found = [k for k in firm if k in ours]
    kpt = 0.0
    if found:
        io, iu = np.array([theirs[k] for k in found]), np.array([ours[k] for k in found])
        k0, k1 = np.asarray(out.keypoints0)[v], np.asarray(out.keypoints1)[v]
        kpt = float(max(np.abs(k0[iu] - z["out.mkpts0_f"][io]).max(), np.abs(k1[iu] - z["out.mkpts1_f"][io]).max()))
    res = {
        "pair": name,
        "precision": precision,
        "seconds_incl_compile": seconds,
        "matches": int(v.sum()),
        "official_matches": len(theirs),
        "missing_official_matches": len(firm) - len(found),
        "feature_rel_err": feat,
        "interaction_rel_err": y,
        "covisibility_abs_err": cas,
        "keypoint_abs_err_px": kpt,
        "direction_ok": direction_ok,
        "window_ok": window_ok,
    }
    res["within_tolerance"] = bool(
        feat < FEAT_RTOL
        and y < FEAT_RTOL
        and cas < PROB_ATOL
        and kpt < KPT_ATOL
        and direction_ok
        and window_ok
        and res["missing_official_matches"] == 0
    )
    return res


def pytest_parity(platform_name: str) -> dict:
    """tests/test_parity.py on the checked platform, in its own process."""
    import tempfile

    junit = Path(tempfile.mkdtemp()) / "parity.xml"
    env = dict(os.environ, JAX_PLATFORMS=platform_name)
    t = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", f"--junitxml={junit}", "tests/test_parity.py"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
    )
    res = {"returncode": p.returncode, "seconds": time.perf_counter() - t, "tail": p.stdout.strip().splitlines()[-1:] or [""]}
    if junit.exists():
        import xml.etree.ElementTree as ET

        s = ET.parse(junit).getroot()
        s = s if s.tag == "testsuite" else s.find("testsuite")
        res.update({k: int(s.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")})
    return res


# ----------------------------------------------------------------------------------------------
# forward


def _bench():
    sys.path.insert(0, str(REPO / "benchmarks"))
    import inference
    import train_throughput

    return inference, train_throughput


def _mem_bytes(compiled) -> int | None:
    _, tt = _bench()
    m = tt.memory(compiled)
    if not m:
        return None
    return sum(m.get(k, 0) for k in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes"))


def _compile(fn, *args):
    t = time.perf_counter()
    c = fn.lower(*args).compile()
    return c, time.perf_counter() - t


def largest_batch(mem1: int, mem2: int, budget: float, max_batch: int | None = None) -> int:
    """The largest batch whose memory, extrapolated linearly from batches 1 and 2 (bytes), fits in
    `budget` bytes; at least 1, at most `max_batch`."""
    per = max(mem2 - mem1, 1)
    b = max(1, int((budget - (mem1 - per)) // per))
    return min(b, max_batch) if max_batch else b


def forward_case(model, case: str, inputs, repeats: int, budget: float, max_batch: int | None) -> dict:
    import jax
    import numpy as np

    from adamatcher_jax import xla_options
    from adamatcher_jax.api import functional

    _, tt = _bench()
    im0, im1, kw = inputs
    apply, variables = functional(model)
    c1, s1 = _compile(xla_options.jit(apply), variables, im0, im1, *kw)
    ms1 = tt._median_ms(lambda: c1(variables, im0, im1, *kw), repeats)
    res = {"case": case, "hw": list(im0.shape[:2]), "compile_s": s1, "ms_batch1": ms1, "memory_batch1_gib": (_mem_bytes(c1) or 0) / 2**30}
    res["matches"] = int(np.asarray(jax.device_get(c1(variables, im0, im1, *kw).valid)).sum())
    apply_b, _ = functional(model, batch_axis="pairs")
    vm = xla_options.jit(jax.vmap(apply_b, in_axes=(None,) + (0,) * (2 + len(kw)), axis_name="pairs"))

    def args(b):
        return [np.stack([x] * b) for x in (im0, im1, *kw)]

    # batch 1's memory from the plain program where it is below batch 2's (the plain program
    # evaluates each refinement canvas, the vmapped ones share one, so it can be larger: then the
    # vmapped batch 1 is compiled as well); the extrapolated batch is checked on its own program
    compiled = {2: _compile(vm, variables, *args(2))[0]}
    mem = {1: _mem_bytes(c1), 2: _mem_bytes(compiled[2])}
    if mem[1] and mem[2] and mem[1] >= mem[2]:
        compiled[1] = _compile(vm, variables, *args(1))[0]
        mem[1] = _mem_bytes(compiled[1])
    if not mem[1] or not mem[2]:
        res["largest_batch"] = None
        return res
    b = largest_batch(mem[1], mem[2], budget, max_batch)
    sb = 0.0
    while True:  # check the extrapolation on the compiled program itself
        if b not in compiled:
            compiled[b], sb = _compile(vm, variables, *args(b))
        used = _mem_bytes(compiled[b]) or 0
        if used <= budget or b == 1:
            break
        b = max(1, min(b - 1, int(b * budget / used)))
    c, a = compiled[b], args(b)
    ms = tt._median_ms(lambda: c(variables, *a), max(2, repeats // 2))
    res.update({"largest_batch": b, "compile_s_largest": sb, "ms_per_pair_largest": ms / b, "memory_largest_gib": used / 2**30})
    return res


def forward_inputs(case: str, quick: bool):
    import numpy as np

    inference, _ = _bench()
    if quick:
        z = np.load(SHARED / "reference" / "pair_tiny_full_128x160.npz")
        return z["input.image0_rgb_u8"].astype(np.float32) / 255, z["input.image1_rgb_u8"].astype(np.float32) / 255, ()
    im0, im1, kw = inference._inputs({"480x640": "480x640", "640x640": "640pad", "832x832": "832pad"}[case])
    return im0, im1, tuple(kw[k] for k in ("mask0", "mask1")) if kw else ()


# ----------------------------------------------------------------------------------------------
# train


def train_case(preset: str, size: int, batch: int, repeats: int) -> dict:
    import jax
    import numpy as np
    from flax import nnx

    from adamatcher_jax.config import PRESETS
    from adamatcher_jax.nn.model import AdaMatcher
    from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
    from adamatcher_jax.training.step import OptimConfig, compiled_step, init_state, make_optimizer

    _, tt = _bench()
    src = SyntheticPairs(list_images(SHARED / "data" / "natural"), SyntheticConfig(size=size), seed=0)
    host = next(batches(src, batch, num_threads=1))
    tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
    gd, state = init_state(AdaMatcher(PRESETS[preset](), rngs=nnx.Rngs(0)), tx)
    step = compiled_step(gd, tx, None)
    b = jax.device_put(host)
    key = jax.random.key(0)
    c, s = _compile(step, state, b, key)
    holder = {"s": state}

    def run():
        holder["s"], m = c(holder["s"], b, key)
        return m

    ms = tt._median_ms(run, repeats)
    loss = float(np.asarray(run()["loss"]))
    return {
        "preset": preset,
        "size": size,
        "batch": batch,
        "compile_s": s,
        "ms_per_step": ms,
        "pairs_per_s": batch / (ms / 1e3),
        "memory_gib": (_mem_bytes(c) or 0) / 2**30,
        "loss_finite": bool(np.isfinite(loss)),
    }


# ----------------------------------------------------------------------------------------------


def markdown(data: dict) -> str:
    s = data["sections"]
    dev = s.get("device") or {}
    lines = [
        f"# gpu_check on {dev.get('device_kind', '?')} ({dev.get('backend', '?')}), jax {dev.get('jax', '?')}, {data.get('date', '')}",
        "",
    ]
    if s.get("parity"):
        lines += [
            "| pair | precision | matches (official) | missing | features rel | interaction rel | cas abs | keypoints px | within tol |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in s["parity"]["pairs"]:
            lines.append(
                f"| {r['pair']} | {r['precision']} | {r['matches']} ({r['official_matches']}) | {r['missing_official_matches']} | "
                f"{r['feature_rel_err']:.1e} | {r['interaction_rel_err']:.1e} | {r['covisibility_abs_err']:.1e} | "
                f"{r['keypoint_abs_err_px']:.1e} | {'yes' if r['within_tolerance'] else 'no'} |"
            )
        pt = s["parity"].get("pytest")
        if pt:
            n, bad = pt.get("tests", "?"), pt.get("failures", "?")
            lines += ["", f"tests/test_parity.py on the device: {n} tests, {bad} failed ({pt['seconds']:.0f} s)"]
        lines.append("")
    if s.get("forward"):
        lines += [
            "| forward | compile s | ms/pair (batch 1) | largest batch in budget | ms/pair there | memory GiB |",
            "|---|---|---|---|---|---|",
        ]
        for r in s["forward"]["cases"]:
            lines.append(
                f"| {r['case']} ({r['hw'][0]}x{r['hw'][1]}) | {r['compile_s']:.1f} | {r['ms_batch1']:.1f} | {r.get('largest_batch')} | "
                f"{r.get('ms_per_pair_largest', float('nan')):.1f} | {r.get('memory_largest_gib', float('nan')):.2f} |"
            )
        lines += ["", f"The paper: {PAPER_MS_640:.0f} ms per 640x640 pair on its GPU.", ""]
    if s.get("train"):
        lines += ["| train step | batch | compile s | ms/step | pairs/s | memory GiB |", "|---|---|---|---|---|---|"]
        for r in s["train"]["cases"]:
            if "error" in r:
                lines.append(f"| {r['preset']} {r['size']}px | {r['batch']} | failed: {r['error'][:80]} | | | |")
                continue
            lines.append(
                f"| {r['preset']} {r['size']}px | {r['batch']} | {r['compile_s']:.1f} | {r['ms_per_step']:.1f} | {r['pairs_per_s']:.2f} | "
                f"{r['memory_gib']:.2f} |"
            )
        lines.append("")
    for k, why in data["skipped"].items():
        lines.append(f"- {k}: skipped ({why})")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    a = parse(argv)
    plat = "cuda" if a.platform in ("gpu", "cuda") else "cpu"
    os.environ["JAX_PLATFORMS"] = plat  # before jax is imported
    sys.path.insert(0, str(REPO))
    try:
        import jax
    except ImportError as e:
        raise SystemExit(f"error: jax is not installed ({e})") from None
    try:
        jax.devices()
    except RuntimeError as e:
        why = str(e).splitlines()[0]
        raise SystemExit(f"error: no {plat} device for JAX ({why}); install a CUDA build of jax, or --platform cpu") from None
    if not (SHARED / "reference" / "weights.npz").exists():
        raise SystemExit(f"error: {SHARED / 'reference'} has no weights.npz (parity fixtures; ADAMATCHER_SHARED names another folder)")
    repeats = a.repeats or (2 if a.quick else 10)
    budget = a.budget_gib * 2**30
    out = Path(a.out) if a.out else REPO / "benchmarks" / "results"
    rep = Report(out, plat, {"date": time.strftime("%Y-%m-%d"), "quick": a.quick, "budget_gib": a.budget_gib, "repeats": repeats})
    sections = set(a.sections.split(","))

    def late(name) -> bool:
        if time.perf_counter() - rep.t0 > a.time_limit:
            rep.skip(name, f"past --time-limit {a.time_limit:.0f} s")
            return True
        return False

    if "device" in sections:
        rep.put("device", device_section())
        d = rep.data["sections"]["device"]
        print(f"[device] {d['device_kind']} x{len(d['devices'])} ({d['backend']}), jax {d['jax']}, {d['memory_gib']} GiB", flush=True)
    if "parity" in sections and not late("parity"):
        pairs = PAIRS[:1] if a.quick else PAIRS
        rows = []
        # (on a CPU both precisions compute float32 matmuls: --quick checks the first only)
        for precision in ("highest",) if a.quick else ("highest", "default"):
            for name in pairs:
                rows.append(parity_pair(name, precision))
                r = rows[-1]
                print(
                    f"[parity] {name:>24} {precision:>7}: {r['matches']} matches ({r['official_matches']} official, "
                    f"{r['missing_official_matches']} missing), features {r['feature_rel_err']:.1e}, Y {r['interaction_rel_err']:.1e}, "
                    f"cas {r['covisibility_abs_err']:.1e}, kpts {r['keypoint_abs_err_px']:.1e} px -> "
                    f"{'within' if r['within_tolerance'] else 'OUTSIDE'} tolerance",
                    flush=True,
                )
                rep.put("parity", {"pairs": rows})
        res = {"pairs": rows, "float32_within_tolerance": all(r["within_tolerance"] for r in rows if r["precision"] == "highest")}
        if not a.quick and not late("parity_pytest"):
            res["pytest"] = pytest_parity(plat)
            print(f"[parity] tests/test_parity.py: {res['pytest']}", flush=True)
        rep.put("parity", res)
    if "forward" in sections and not late("forward"):
        from flax import nnx

        from adamatcher_jax.config import tiny
        from adamatcher_jax.convert import load_official
        from adamatcher_jax.nn.model import AdaMatcher

        if a.quick:
            model = AdaMatcher(tiny(), rngs=nnx.Rngs(0))
            model.eval()
            cases = ["128x160"]
        else:
            model = load_official(SHARED / "reference" / "weights.npz")
            cases = ["480x640", "640x640", "832x832"]
        rows = []
        for case in cases:
            if late(f"forward {case}"):
                break
            rows.append(forward_case(model, case, forward_inputs(case, a.quick), repeats, budget, 2 if a.quick else None))
            r = rows[-1]
            print(
                f"[forward] {case}: compile {r['compile_s']:.1f} s, {r['ms_batch1']:.1f} ms/pair; largest batch {r.get('largest_batch')}"
                f" at {r.get('ms_per_pair_largest', float('nan')):.1f} ms/pair ({r.get('memory_largest_gib', float('nan')):.2f} GiB)",
                flush=True,
            )
            rep.put("forward", {"model": "tiny" if a.quick else "outdoor (fixture weights)", "cases": rows})
    if "train" in sections and not late("train"):
        preset, size, batch_list = ("tiny", 256, (1,)) if a.quick else ("outdoor", 640, (1, 2, 4))
        rows = []
        for b in batch_list:
            if late(f"train batch {b}"):
                break
            try:
                rows.append(train_case(preset, size, b, repeats))
            except Exception as e:  # noqa: BLE001 -- out of memory is a result, not a crash of the check
                rows.append({"preset": preset, "size": size, "batch": b, "error": str(e).splitlines()[0][:300]})
                print(f"[train] {preset} {size}px batch {b}: {rows[-1]['error']}", flush=True)
                rep.put("train", {"cases": rows})
                break
            r = rows[-1]
            print(
                f"[train] {preset} {size}px batch {b}: compile {r['compile_s']:.1f} s, {r['ms_per_step']:.1f} ms/step, "
                f"{r['pairs_per_s']:.2f} pairs/s, {r['memory_gib']:.2f} GiB",
                flush=True,
            )
            rep.put("train", {"cases": rows})
    rep.data["elapsed_s"] = time.perf_counter() - rep.t0
    rep.json_path.write_text(json.dumps(rep.data, indent=2, default=str))
    rep.md_path.write_text(markdown(rep.data))
    print(markdown(rep.data))
    print(f"-> {rep.json_path}, {rep.md_path} ({rep.data['elapsed_s']:.0f} s)")
    parity = rep.data["sections"].get("parity")
    return 0 if parity is None or parity.get("float32_within_tolerance", True) else 1


if __name__ == "__main__":
    raise SystemExit(main())
