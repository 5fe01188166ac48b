#!/usr/bin/env python3
"""OpenCV SIFT against SIFT + Ada (AdaMatcher's refinement of SIFT's matches) in one run.

    python benchmarks/refine_sift.py [--weights W] [--resize 640] [--scale-from matches] [--synthetic-per-bin 8] [--limit N]

Sets: the shared/data homography pairs (acc@1/3/5 px, MMA, also per pair type), the Strecha pose
pairs (AUC@5/10/20), and synthetic homography pairs of held-out photos (`ScaleBinnedPairs`, the
paper-effect set: the distribution the synthetic-trained refinement was trained on) by scale bin.
Both methods read the same SIFT matches (8000 features, ratio 0.8, 1024 kept); Ada moves one
keypoint of each match (`refiner.Refiner`). Median times per pair: SIFT matching, refinement
(the model call; with image preparation and compilations of new slot counts as
`refinement_total`) and RANSAC. Predictions are cached per set (eval/refine_sift/); --overwrite
recomputes them. Prints the tables and writes
benchmarks/results/refine_sift.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(REPO))

from adamatcher_jax.bundled import DEFAULT_MODEL  # noqa: E402
from adamatcher_jax.evaluation import pipelines as P  # noqa: E402

H_KEYS = ["acc@1px", "acc@3px", "acc@5px", "mma@1", "mma@3", "mma@5", "mean_matches"]
P_KEYS = ["auc@5", "auc@10", "auc@20", "mean_matches"]


def _times(summary) -> dict:
    """Median seconds per pair: matching, refinement (the model call; `refinement_total` adds the
    image preparation and the compilations of new slot counts) and RANSAC."""
    rows = summary["per_pair"]
    out = {"ransac": float(np.median([r.get("ransac_seconds", np.nan) for r in rows]))}
    if rows and "split" in rows[0]:
        out["matching"] = float(np.median([r["split"]["matching"] for r in rows]))
        out["refinement"] = float(np.median([r["split"]["refine_model"] for r in rows]))
        out["refinement_total"] = float(np.median([r["split"]["refinement"] for r in rows]))
    else:
        out["matching"] = float(np.median([r["seconds"] for r in rows]))
    return out


def _synthetic_index(root: Path, photos: Path, per_bin: int, size: int) -> Path:
    """ScaleBinnedPairs written as a shared/data-style homography index (images + H files)."""
    import cv2

    from adamatcher_jax.evaluation.scale_pairs import SCALE_BINS, ScaleBinnedPairs, ScaleSetConfig

    d = root / "homography"
    d.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, pair in enumerate(ScaleBinnedPairs(photos, ScaleSetConfig(size=size, per_bin=per_bin, seed=7))):
        for j, im in enumerate((pair["image0"], pair["image1"])):
            cv2.imwrite(str(d / f"{i}_{j}.png"), cv2.cvtColor((np.asarray(im) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
        np.savetxt(d / f"{i}_H.txt", np.asarray(pair["H_0to1"], np.float64))
        lo, hi = SCALE_BINS[int(pair["bin"])]
        entries.append(
            {"scene": f"bin{lo}-{hi}", "image0": f"homography/{i}_0.png", "image1": f"homography/{i}_1.png",
             "H_0to1": f"homography/{i}_H.txt", "type": f"scale {lo}-{hi}"}
        )  # fmt: skip
    (d / "index.json").write_text(json.dumps(entries, indent=1))
    return root


def _by_type(summary, pairs) -> dict:
    types = {p.id: (p.meta or {}).get("type") or "?" for p in pairs}
    groups: dict = {}
    for r in summary["per_pair"]:
        groups.setdefault(types.get(r["id"], "?"), []).append(r)
    out = {}
    for t, rows in sorted(groups.items()):
        err = np.asarray([r.get("corner_error", np.inf) for r in rows], float)
        out[t] = {
            "pairs": len(rows),
            "acc@1px": float(np.mean(err <= 1)),
            "acc@3px": float(np.mean(err <= 3)),
            "acc@5px": float(np.mean(err <= 5)),
        }
        out[t]["mma@3"] = float(np.mean([r.get("mma@3", 0.0) for r in rows]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(SHARED / "data"))
    ap.add_argument("--weights", default=str(DEFAULT_MODEL))
    ap.add_argument("--resize", type=int, default=640)
    ap.add_argument("--scale-from", default="matches", choices=["matches", "coarse"])
    ap.add_argument("--synthetic-per-bin", type=int, default=8, help="0: no synthetic set")
    ap.add_argument("--photos", default=str(SHARED / "data" / "homography"), help="held-out photos of the synthetic set")
    ap.add_argument("--limit", type=int, default=None, help="the first N pairs of each set (quick runs)")
    ap.add_argument("--overwrite", action="store_true", help="recompute cached predictions (default: reuse those of the same settings)")
    ap.add_argument("--out", default=str(REPO / "eval" / "refine_sift"))
    ap.add_argument("--output", default=str(REPO / "benchmarks" / "results" / "refine_sift.json"))
    a = ap.parse_args()
    out = Path(a.out)
    sets = {
        "homography": P.homography_index(a.data),
        "strecha": P.pose_pairs(Path(a.data) / "pose" / "strecha" / "pairs.json"),
    }
    if a.synthetic_per_bin:
        sets["synthetic"] = P.homography_index(_synthetic_index(out / "synthetic_data", Path(a.photos), a.synthetic_per_bin, 256))
    if a.limit:
        sets = {k: v[: a.limit] for k, v in sets.items()}
    sift = P.SIFTMatcher()
    ada = P.RefinedMatcher(P.SIFTMatcher(), a.weights, resize=a.resize, scale_from=a.scale_from)
    results = {}
    for name, pairs in sets.items():
        t = time.time()
        resize = min(256, a.resize) if name == "synthetic" else a.resize
        ada.resize = resize
        base = P.evaluate(pairs, sift, out / f"{name}_sift", benchmark=name, overwrite=a.overwrite, progress=False)
        ref = P.evaluate(pairs, ada, out / f"{name}_sift_ada", benchmark=name, overwrite=a.overwrite, progress=False)
        keys = P_KEYS if name == "strecha" else H_KEYS
        results[name] = {
            "pairs": len(pairs),
            "resize": resize,
            "sift": {k: base["metrics"].get(k) for k in keys} | {"times": _times(base)},
            "sift_ada": {k: ref["metrics"].get(k) for k in keys} | {"times": _times(ref)},
        }
        if name != "strecha":
            results[name]["by_type"] = {"sift": _by_type(base, pairs), "sift_ada": _by_type(ref, pairs)}
        print(f"\n{name} ({len(pairs)} pairs, {time.time() - t:.0f} s)")
        print(f"{'':>10} " + " ".join(f"{k:>10}" for k in keys) + f" {'match s':>8} {'refine s':>8} {'ransac s':>8}")
        for m in ("sift", "sift_ada"):
            r = results[name][m]
            ts = r["times"]
            vals = " ".join(f"{r[k]:10.3f}" if isinstance(r[k], float) else f"{r[k]!s:>10}" for k in keys)
            print(f"{m:>10} {vals} {ts['matching']:8.3f} {ts.get('refinement', 0.0):8.3f} {ts['ransac']:8.3f}")
        for t_, row in results[name].get("by_type", {}).get("sift_ada", {}).items():
            b = results[name]["by_type"]["sift"][t_]
            acc, mma = f"{b['acc@3px']:.3f} -> {row['acc@3px']:.3f}", f"{b['mma@3']:.3f} -> {row['mma@3']:.3f}"
            print(f"   {t_:<28} acc@3px {acc}, mma@3 {mma} ({row['pairs']} pairs)")
    import jax

    meta = {
        "benchmark": "refine_sift",
        "weights": str(a.weights),
        "scale_from": a.scale_from,
        "jax": jax.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    Path(a.output).parent.mkdir(parents=True, exist_ok=True)
    Path(a.output).write_text(json.dumps({"meta": meta, "results": results}, indent=2, default=float))
    print(f"wrote {a.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
