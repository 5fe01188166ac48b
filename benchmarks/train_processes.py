#!/usr/bin/env python3
"""Training speed of `train.py` in one process or in N `jax.distributed` processes on this machine.

    python benchmarks/train_processes.py [--config configs/synthetic_tiny.json] [--processes 1 2]
        [--steps 150] [--skip 30] [--pin] [--out J]

For each process count it runs `train.py --stop-after STEPS` in a fresh run directory (N > 1:
N processes on localhost with a coordinator, process i pinned to core i with `--pin`; one
process is never pinned), then reads
process 0's metrics.jsonl: steps per second between step `--skip` (after the compile) and the last
logged step, and the loss there. The global batch is the config's in every case, so the figures
compare like for like. Prints one line per count and writes JSON (default
benchmarks/results/train_processes.json).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "synthetic_tiny.json"))
    ap.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--skip", type=int, default=30, help="first logged step of the timing (after the compile)")
    ap.add_argument("--pin", action="store_true", help="pin process i to core i (taskset)")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "train_processes.json"))
    return ap.parse_args(argv)


def commands(config, out, n: int, steps: int, pin: bool, port: int) -> list[list[str]]:
    """The train.py command of each process; with `pin` and N > 1, process i runs on core i."""
    base = [sys.executable, str(REPO / "train.py"), "--config", str(config), "--out", str(out), "--stop-after", str(steps), "--no-progress"]
    cmds = []
    for i in range(n):
        c = base + ([] if n == 1 else ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n), "--process-id", str(i)])
        if pin and n > 1 and shutil.which("taskset"):
            c = ["taskset", "-c", str(i % os.cpu_count()), *c]
        cmds.append(c)
    return cmds


def rate(metrics_path, skip: int) -> dict:
    """Steps per second between the first logged step >= skip and the last one, and the loss there."""
    rows = [json.loads(line) for line in Path(metrics_path).read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "loss" in r and "time" in r]
    after = [r for r in rows if r["step"] >= skip]
    if len(after) < 2:
        raise ValueError(f"{metrics_path}: fewer than two logged steps at or after step {skip}")
    a, b = after[0], after[-1]
    steps_per_s = (b["step"] - a["step"]) / (b["time"] - a["time"])
    return {"from_step": a["step"], "to_step": b["step"], "steps_per_s": steps_per_s, "loss": b["loss"]}


def main(argv=None):
    a = parse(argv)
    res = {"config": a.config, "steps": a.steps, "pin": a.pin, "cpu_count": os.cpu_count(), "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        for n in a.processes:
            out = Path(tmp) / f"p{n}"
            cmds = commands(a.config, out, n, a.steps, a.pin, random.randint(20000, 29999))
            procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT) for c in cmds]
            codes = [p.wait() for p in procs]
            if any(codes):
                raise SystemExit(f"train.py with {n} process(es) exited with {codes}")
            r = {"processes": n, **rate(out / "metrics.jsonl", a.skip)}
            res["runs"].append(r)
            print(f"{n} process(es): {r['steps_per_s']:.3f} steps/s (steps {r['from_step']}-{r['to_step']}), loss {r['loss']:.4f}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2))
    print("->", a.out)


if __name__ == "__main__":
    main()
