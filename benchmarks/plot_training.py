#!/usr/bin/env python3
"""Training curves of a run directory -> PNG: `python benchmarks/plot_training.py runs/bundled docs/training_curve.png`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from adamatcher_jax.viz import line_plot, save_rgb  # noqa: E402


def main(run: str, out: str) -> int:
    rows = [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines() if x.strip()]
    train = {}
    for r in rows:  # a resumed run may log a step twice: keep the last
        if "loss" in r:
            train[r["step"]] = r
    val = {r["step"]: r["val"] for r in rows if "val" in r}
    steps = np.array(sorted(train))
    loss = np.array([train[s]["loss"] for s in steps])
    k = max(1, len(loss) // 20)
    smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
    left = line_plot({"loss": (steps, loss), f"mean of {k}": (steps[k - 1 :], smooth)}, xlabel="step", ylabel="loss", title="training loss")
    vs = np.array(sorted(val))
    right = line_plot(
        {
            "match precision @3px": (vs, [val[s]["precision@3px"] for s in vs]),
            "homography acc @5px": (vs, [val[s]["homography_acc@5px"] for s in vs]),
        },
        xlabel="step",
        ylabel="fraction",
        title="validation (held-out synthetic pairs)",
        ylim=(0, 1),
    )
    save_rgb(out, np.concatenate([left, right], 1))
    print(f"{len(steps)} logged steps (last {steps[-1]}), {len(vs)} validations -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:3]))
