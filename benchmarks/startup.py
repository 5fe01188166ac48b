"""What a new process pays before its first match: loading the bundled model, then the forward
pass's program for the bundled pair (640 px) (traced, or read from the program cache; the
executable from the persistent compilation cache, warmed first), each in fresh processes.

    python benchmarks/startup.py [--repeats 3] [--resize 640] [--out benchmarks/results/startup.json]

Modes, interleaved in one cache folder: `traced` (the program cache emptied before the process:
it traces the model, as every process did before the program cache) and `read` (the next process
reads the program the previous one wrote). Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
jax.devices()
from adamatcher_jax import Matcher, bundled, io
from adamatcher_jax.convert import load_official
t1 = time.perf_counter()
model = load_official(bundled.default_weights())
t2 = time.perf_counter()
m = Matcher(model)
assets = bundled.DEFAULT_MODEL.parent
_, _, p0, p1 = m.prepare(str(assets / "st_pauls_0.jpg"), str(assets / "st_pauls_1.jpg"), resize=int(sys.argv[1]))
prog = m.compile(p0, p1)
t3 = time.perf_counter()
r = m.match_prepared(p0, p1)
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "compile_s": t3 - t2, "cached": prog.cached, "matches": len(r)}))
"""


def child(cache: Path, resize: int) -> dict:
    env = dict(os.environ, ADAMATCHER_JAX_CACHE_DIR=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", CHILD, str(resize)], capture_output=True, text=True, env=env, cwd=REPO)
    if p.returncode != 0:
        raise SystemExit(p.stderr[-3000:])
    r = json.loads(p.stdout.strip().splitlines()[-1])
    r["process_s"] = time.perf_counter() - t
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resize", type=int, default=640, help="longest side of the model input")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "startup.json"))
    a = ap.parse_args(argv)
    cache = Path(tempfile.mkdtemp(prefix="adamatcher-startup-"))
    runs = {"traced": [], "read": []}
    try:
        child(cache, a.resize)  # warms the compilation cache (the same executable serves both modes)
        for _ in range(a.repeats):  # interleaved, so that both modes see the same machine
            shutil.rmtree(cache / "programs", ignore_errors=True)
            runs["traced"].append(child(cache, a.resize))  # traces, writes the program
            runs["read"].append(child(cache, a.resize))  # reads it
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    rows = {}
    for mode, rs in runs.items():
        want = "written" if mode == "traced" else "read"
        if any(r["cached"] != want for r in rs):
            raise SystemExit(f"{mode}: the program was {[r['cached'] for r in rs]}, not {want}")
        rows[mode] = {k: statistics.median(r[k] for r in rs) for k in ("import_s", "load_s", "compile_s", "process_s")}
        rows[mode]["matches"] = rs[0]["matches"]
    print("| program | import s | model load s | compile s | whole process s | matches |")
    print("|---|---|---|---|---|---|")
    for mode, r in rows.items():
        print(f"| {mode} | {r['import_s']:.2f} | {r['load_s']:.2f} | {r['compile_s']:.2f} | {r['process_s']:.2f} | {r['matches']} |")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "repeats": a.repeats, "resize": a.resize, "modes": rows}, indent=1))
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
