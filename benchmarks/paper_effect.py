"""Adaptive vs one-to-one assignment by scale ratio (the paper-effect ablation; paper Tab. 2 at small scale).

    python benchmarks/paper_effect.py --model adaptive=runs/pe_adaptive --model one_to_one=runs/pe_one_to_one \
        [--per-bin 16] [--seed 7] [--photos ../shared/data/homography] [--real ../shared/data] [--resize 512]

Each --model is NAME=WEIGHTS (a model.npz, or a train.py run directory: its model.npz, with
--step N its checkpoint N, or RUN@N for this model's checkpoint N). Evaluates every model on
* synthetic pairs with controlled scale ratio from held-out photos (`ScaleBinnedPairs`; the
  default photos are the shared/data homography images, which no training config reads), bins
  [1, 1.5), [1.5, 2.5), [2.5, 3.5), [3.5, 5];
* the real homography pairs of shared/data, binned by the ratio of their ground truth.
Per bin: precision@3px, correct matches per pair, homography accuracy @3/5 px (corner error of the
RANSAC estimate) and mean reprojection error. Prints the tables, writes JSON (benchmarks/results/
paper_effect.json) and a plot per source (docs/figures/paper_effect_<source>.png: correct matches and
homography accuracy vs bin, one line per model). With run directories it also plots their
training curves (docs/figures/paper_effect[_TAG]_training.png; --per-hour: against compute
hours, --curve-terms: a sum of loss terms instead of the total) and reports their training
compute hours up to the evaluated checkpoint (log intervals / logged step rates: pauses between
sittings excluded).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(REPO))

from adamatcher_jax import xla_options  # noqa: E402 -- after the path setup


def _weights(spec: str, step: int | None):
    name, _, path = spec.partition("=")
    if not path:
        raise SystemExit(f"--model must be NAME=WEIGHTS, got {spec!r}")
    if "@" in path:  # RUN@STEP: this model's own checkpoint
        path, _, s = path.rpartition("@")
        step = int(s)
    p = Path(path)
    run = p if p.is_dir() else None
    if run is not None and step is not None:
        return name, run, _checkpoint_weights(run, step), step
    return name, run, (p / "model.npz" if run is not None else p), None


def _checkpoint_weights(run: Path, step: int) -> Path:
    """model.npz of checkpoint `step` of a run (written next to it once)."""
    out = run / f"model_step{step}.npz"
    if not out.exists():
        from adamatcher_jax.convert import save_npz
        from adamatcher_jax.training.checkpoint import checkpoint_model

        try:
            model = checkpoint_model(run, step)
        except FileNotFoundError as e:
            raise SystemExit(str(e)) from None
        save_npz(model, out)
    return out


def _thresholds(t: float | None) -> dict:
    """--threshold: the proposal threshold of both assignments (adaptive: cell probability;
    one-to-one: dual-softmax confidence); None keeps each model's own (official 0.5 / LoFTR 0.2)."""
    return {} if t is None else {"inference_conf_threshold": t, "one_to_one_threshold": t}


def _synthetic(models, pairs, overrides):
    import jax

    from adamatcher_jax.api import functional
    from adamatcher_jax.convert import load_official
    from adamatcher_jax.evaluation.scale_pairs import pair_metrics

    out = {}
    for name, weights in models.items():
        apply, variables = functional(load_official(weights, overrides=overrides))
        fn = xla_options.jit(apply)
        recs = []
        for i in range(len(pairs)):
            p = pairs[i]
            m = jax.device_get(fn(variables, p["image0"], p["image1"]))
            v = np.asarray(m.valid)
            r = pair_metrics(np.asarray(m.keypoints0)[v], np.asarray(m.keypoints1)[v], p["H_0to1"], p["image0"].shape[:2])
            recs.append({"pair": i, "bin": p["bin"], "ratio": p["ratio"], **r})
        out[name] = recs
    return out


def _real(models, root: Path, resize: int, overrides):
    import cv2

    from adamatcher_jax.evaluation.readers import homography_index
    from adamatcher_jax.evaluation.runner import AdaMatcherMatcher
    from adamatcher_jax.evaluation.scale_pairs import homography_scale, pair_metrics, scale_bin

    pairs = homography_index(root)
    out = {}
    for name, weights in models.items():
        matcher = AdaMatcherMatcher(weights, resize=resize, overrides=overrides)
        recs = []
        for p in pairs:
            h, w = cv2.imread(str(p.image0), cv2.IMREAD_GRAYSCALE).shape
            ratio = homography_scale(p.H_0to1, ((w - 1) / 2, (h - 1) / 2))
            b = scale_bin(min(ratio, 5.0))
            k0, k1, _ = matcher(p.image0, p.image1)
            recs.append({"pair": p.id, "bin": b, "ratio": ratio, **pair_metrics(k0, k1, p.H_0to1, (h, w))})
        out[name] = recs
    return out


def _table(rows_by_model: dict) -> str:
    cols = [
        "precision@3px",
        "correct_per_pair",
        "matches_per_pair",
        "homography_acc@3px",
        "homography_acc@5px",
        "homography_auc@5px",
        "mean_reprojection_error",
    ]
    head = "| bin | pairs | model | " + " | ".join(cols) + " |\n|" + "---|" * (len(cols) + 3) + "\n"
    lines = []
    names = list(rows_by_model)
    for b in range(len(rows_by_model[names[0]])):
        for n in names:
            r = rows_by_model[n][b]
            vals = " | ".join(f"{r[c]:.3f}" if c.startswith(("precision", "homography")) else f"{r[c]:.1f}" for c in cols)
            lines.append(f"| {r['bin']} | {r['pairs']} | {n} | {vals} |")
    return head + "\n".join(lines)


def _plot(rows_by_model: dict, path: Path, title: str):
    from adamatcher_jax.viz import line_plot, save_rgb

    x = np.arange(len(next(iter(rows_by_model.values()))))
    left = line_plot({n: (x, [r["correct_per_pair"] for r in rows]) for n, rows in rows_by_model.items()},
                     xlabel="scale bin (0: [1,1.5) .. 3: [3.5,5])", ylabel="correct matches / pair", title=title)  # fmt: skip
    right = line_plot({n: (x, [r["homography_acc@5px"] for r in rows]) for n, rows in rows_by_model.items()},
                      xlabel="scale bin", ylabel="homography acc@5px", title=title, ylim=(0, 1))  # fmt: skip
    save_rgb(path, np.concatenate([left, right], 1))


def _records(run: Path) -> tuple[list, list]:
    """Training and validation records of a run, one per step (`read_metrics`), sorted by step."""
    from adamatcher_jax.training.loop import read_metrics

    train, val = read_metrics(run)
    return [train[s] for s in sorted(train)], [{"step": s, "val": val[s]} for s in sorted(val)]


def training_hours(records: list, upto: int | None = None) -> float:
    """Hours of training compute up to step `upto` (None: the whole log): each log interval's
    steps divided by its logged step rate, so pauses between sittings (and evaluations) do not
    count. `records`: the training records of `_records`."""
    hours, prev = 0.0, 0
    for r in records:
        if upto is not None and r["step"] > upto:
            break
        if r.get("steps_per_s"):
            hours += (r["step"] - prev) / r["steps_per_s"] / 3600
        prev = r["step"]
    return hours


def _hours_at(records: list) -> dict:
    """Step -> training compute hours up to it (the accounting of `training_hours`)."""
    out, hours, prev = {}, 0.0, 0
    for r in records:
        if r.get("steps_per_s"):
            hours += (r["step"] - prev) / r["steps_per_s"] / 3600
        prev = r["step"]
        out[r["step"]] = hours
    return out


def _training(runs: dict, path: Path, *, per_hour: bool = False, terms: tuple[str, ...] = ()) -> None:
    """Loss and validation curves of the runs (name -> run directory) -> PNG. per_hour: against
    training compute hours instead of steps; terms: plot the sum of these loss terms (e.g. the
    ones every compared variant has) instead of the total."""
    from adamatcher_jax.viz import line_plot, save_rgb

    loss, val = {}, {}
    for name, run in runs.items():
        tr, vr = _records(run)
        at = _hours_at(tr)
        x_of = (lambda st, at=at: at.get(st, np.nan)) if per_hour else (lambda st: st)
        if tr:
            s = np.array([x_of(r["step"]) for r in tr])
            y = np.array([sum(r.get(t, np.nan) for t in terms) if terms else r["loss"] for r in tr])
            k = min(20, max(1, len(y) // 5))  # short runs: a shorter window keeps their start
            loss[name] = (s[k - 1 :], np.convolve(y, np.ones(k) / k, mode="valid"))
        if vr:
            val[name] = ([x_of(r["step"]) for r in vr], [r["val"].get("precision@3px", np.nan) for r in vr])
    xlabel = "training compute hours" if per_hour else "step"
    what = " + ".join(terms) if terms else "training loss"
    if loss:
        panels = [line_plot(loss, xlabel=xlabel, ylabel=f"{what} (running mean)", title="training")]
        if val:
            panels.append(line_plot(val, xlabel=xlabel, ylabel="val precision@3px", title="validation", ylim=(0, 1)))
        save_rgb(path, np.concatenate(panels, 1))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", required=True, metavar="NAME=WEIGHTS")
    ap.add_argument("--step", type=int, default=None, help="use this checkpoint of run directories")
    ap.add_argument("--photos", default=str(SHARED / "data" / "homography"), help="held-out photos of the synthetic set")
    ap.add_argument("--per-bin", type=int, default=16)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--max-rotation", type=float, default=15.0, help="synthetic pairs: rotation per view (degrees)")
    ap.add_argument("--max-noise", type=float, default=0.03, help="synthetic pairs: photometric noise std (up to)")
    ap.add_argument("--real", default=str(SHARED / "data"), help="shared/data root (real homography pairs); '' to skip")
    ap.add_argument("--resize", type=int, default=512, help="longest side of the real pairs")
    ap.add_argument("--threshold", type=float, default=None, help="one proposal threshold for both assignments")
    ap.add_argument(
        "--max-matches",
        type=int,
        default=None,
        help="match slots of every model (default: each model's own; the tiny preset's 512 truncates "
        "near pairs, the bundled model and the CLI keep 4096)",
    )
    ap.add_argument("--tag", default="", help="suffix of the output names (e.g. one run per threshold)")
    ap.add_argument("--per-hour", action="store_true", help="training curves against compute hours instead of steps")
    ap.add_argument("--curve-terms", default="", help="comma list of loss terms the training curve sums (default: the total)")
    ap.add_argument("--output", default=None, help="JSON (default benchmarks/results/paper_effect[_TAG].json)")
    ap.add_argument("--plots", default=str(REPO / "docs" / "figures"), help="folder of the plots")
    a = ap.parse_args(argv)
    from adamatcher_jax.evaluation.scale_pairs import ScaleBinnedPairs, ScaleSetConfig, summarize

    specs = [_weights(m, a.step) for m in a.model]
    models = {n: w for n, _, w, _ in specs}
    runs = {}  # training curves: one per run directory (two checkpoints of one run share it)
    for n, r, _, _ in specs:
        if r is not None and r not in runs.values():
            runs[n] = r
    t0 = time.time()
    pairs = ScaleBinnedPairs(
        a.photos,
        ScaleSetConfig(size=a.size, per_bin=a.per_bin, seed=a.seed, max_rotation=a.max_rotation, max_noise=a.max_noise),
    )
    over = _thresholds(a.threshold) | ({} if a.max_matches is None else {"max_matches": a.max_matches})
    res = {"synthetic": _synthetic(models, pairs, over)}
    if a.real:
        res["real"] = _real(models, Path(a.real), a.resize, over)
    tag = f"_{a.tag}" if a.tag else ""
    plots = Path(a.plots)
    plots.mkdir(parents=True, exist_ok=True)
    summary = {}
    for source, by_model in res.items():
        rows = {n: summarize(recs) for n, recs in by_model.items()}
        summary[source] = rows
        print(f"\n## {source} pairs\n\n{_table(rows)}")
        _plot(rows, plots / f"paper_effect{tag}_{source}.png", source + (f" ({a.threshold=})" if a.threshold is not None else ""))
    if runs:
        terms = tuple(t for t in (a.curve_terms or "").split(",") if t)
        _training(runs, plots / f"paper_effect{tag}_training.png", per_hour=a.per_hour, terms=terms)
    # compute hours of each evaluated run model up to its checkpoint (the whole log for model.npz)
    hours = {n: training_hours(_records(r)[0], st) for n, r, _, st in specs if r is not None}
    meta = {
        "models": {n: str(w) for n, w in models.items()},
        "step": a.step,
        "threshold": a.threshold,
        "max_matches": a.max_matches,
        "synthetic": {
            "photos": a.photos,
            "per_bin": a.per_bin,
            "seed": a.seed,
            "size": a.size,
            "max_rotation": a.max_rotation,
            "max_noise": a.max_noise,
        },
        "real": {"root": a.real, "resize": a.resize},
        "training_compute_hours": hours,  # up to each evaluated checkpoint, pauses excluded
        "eval_seconds": time.time() - t0,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    out = Path(a.output or REPO / "benchmarks" / "results" / f"paper_effect{tag}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "summary": summary, "pairs": res}, indent=1, default=float))
    print(f"\ntraining compute hours (to the evaluated checkpoints): {hours}\nwrote {out} and {plots}/paper_effect{tag}_*.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
