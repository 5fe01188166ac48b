#!/usr/bin/env python3
"""How far the refinement moves a match, against how far it should: the fine stage's calibration.

    python benchmarks/fine_calibration.py [--weights W] [--size 256] [--per-bin 12]
        [--photos ../shared/data/homography] [--real ../shared/data] [--resize 832] [--out J]

For every match on the refined side (direction 0: image 1, direction 1: image 0) it takes the
predicted offset from the window centre (the refined point minus 8 * cell) and the true one (the
ground-truth homography), in model pixels, for matches whose true point lies in the +-4 px window
(`metrics.refinement_offsets`). The least-squares slope of predicted on true offsets
(`metrics.offset_slope`) is 1 for an unbiased refinement and below 1 when it shrinks toward the
window centre; it is reported for all matches and by quartile of the fine spread `std`, with the
median offset error. Two sets: the held-out synthetic pairs of `paper_effect.py` (scale bins,
`--size` px, photos that no training config reads) and the real homography pairs of shared/data,
where the RANSAC accuracy with the refined points is also compared with the coarse cell centres
alone (what the refinement adds). Prints a table and writes JSON
(default benchmarks/results/fine_calibration.json).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(REPO))


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=None, help="weights (default: the bundled model)")
    ap.add_argument("--size", type=int, default=256, help="side of the synthetic pairs")
    ap.add_argument("--per-bin", type=int, default=12, help="synthetic pairs per scale bin")
    ap.add_argument("--photos", default=str(SHARED / "data" / "homography"), help="held-out photos of the synthetic set")
    ap.add_argument("--real", default=str(SHARED / "data"), help="shared/data root for the real pairs ('' = skip)")
    ap.add_argument("--resize", type=int, default=832, help="resize of the real pairs")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "fine_calibration.json"))
    return ap.parse_args(argv)


def raw_matches(matcher, im0, im1, resize):
    """Valid matches of one pair with their cells (the `Matches` fields MatchResult drops)."""
    import jax

    _, _, p0, p1 = matcher.prepare(im0, im1, resize=resize)
    out = jax.device_get(matcher.compile(p0, p1)(matcher.variables, p0.image, p1.image, p0.mask, p1.mask, p0.scale, p1.scale))
    v = np.asarray(out.valid)
    pick = {k: np.asarray(getattr(out, k))[v] for k in ("keypoints0", "keypoints1", "cell0", "cell1", "std")}
    return pick, int(out.direction), p0.image.shape[1] // 8, p0.scale, p1.scale, p0.hw_orig


def pair_offsets(matcher, im0, im1, H, resize):
    from adamatcher_jax.evaluation import metrics

    m, direction, w8, s0, s1, hw0 = raw_matches(matcher, im0, im1, resize)
    pred, true, keep = metrics.refinement_offsets(m["keypoints0"], m["keypoints1"], m["cell0"], m["cell1"], direction, w8, s0, s1, H)
    std = m["std"][keep]
    return pred, true, std, (m, direction, w8, s0, s1), hw0


def summary(pred, true, std) -> dict:
    from adamatcher_jax.evaluation import metrics

    out = {"matches_in_window": len(pred), "slope_xy": metrics.offset_slope(pred, true)}
    if len(pred):
        out["median_offset_error_px"] = float(np.median(np.linalg.norm(pred - true, axis=1)))
        edges = np.quantile(std, [0, 0.25, 0.5, 0.75, 1])
        rows = []
        for i in range(4):
            k = (std >= edges[i]) & (std <= edges[i + 1])
            rows.append(
                {
                    "std": [float(edges[i]), float(edges[i + 1])],
                    "slope_xy": metrics.offset_slope(pred[k], true[k]),
                    "median_offset_error_px": float(np.median(np.linalg.norm(pred[k] - true[k], axis=1))),
                }
            )
        out["by_std_quartile"] = rows
    return out


def coarse_only(m, direction, w8, s0, s1):
    """The matches with the refined side put back on its cell centre (original pixels)."""
    from adamatcher_jax.evaluation.metrics import cell_centres

    k0, k1 = m["keypoints0"].astype(np.float64), m["keypoints1"].astype(np.float64)
    if direction == 0:
        k1 = cell_centres(m["cell1"], w8) * np.asarray(s1)
    else:
        k0 = cell_centres(m["cell0"], w8) * np.asarray(s0)
    return k0, k1


def main(argv=None):
    a = parse(argv)
    from adamatcher_jax.bundled import default_weights
    from adamatcher_jax.config import AdaMatcherConfig
    from adamatcher_jax.convert import load_official
    from adamatcher_jax.evaluation import metrics
    from adamatcher_jax.evaluation.readers import homography_index
    from adamatcher_jax.evaluation.scale_pairs import ScaleBinnedPairs, ScaleSetConfig
    from adamatcher_jax.matcher import Matcher

    weights = a.weights or str(default_weights())
    matcher = Matcher(load_official(weights, AdaMatcherConfig(max_matches=4096)))
    res = {"weights": weights, "size": a.size, "per_bin": a.per_bin, "resize": a.resize, "sets": {}}

    ds = ScaleBinnedPairs(a.photos, ScaleSetConfig(size=a.size, per_bin=a.per_bin))
    acc = [([], [], []) for _ in ds.bins]
    for i in range(len(ds)):
        p = ds[i]
        u8 = [(np.clip(p[k], 0, 1) * 255).round().astype(np.uint8) for k in ("image0", "image1")]
        pred, true, std, *_ = pair_offsets(matcher, u8[0], u8[1], p["H_0to1"], None)
        for lst, x in zip(acc[p["bin"]], (pred, true, std)):
            lst.append(x)
    for b, (P, T, S) in zip(ds.bins, acc):
        res["sets"][f"synthetic {b[0]:g}-{b[1]:g}"] = summary(np.concatenate(P), np.concatenate(T), np.concatenate(S))

    if a.real:
        P, T, S, fine_err, coarse_err = [], [], [], [], []
        for pair in homography_index(a.real):
            pred, true, std, (m, d, w8, s0, s1), hw = pair_offsets(matcher, str(pair.image0), str(pair.image1), pair.H_0to1, a.resize)
            P.append(pred), T.append(true), S.append(std)
            fine_err.append(metrics.corner_error(metrics.estimate_homography(m["keypoints0"], m["keypoints1"]), pair.H_0to1, hw))
            c0, c1 = coarse_only(m, d, w8, s0, s1)
            coarse_err.append(metrics.corner_error(metrics.estimate_homography(c0, c1), pair.H_0to1, hw))
        r = summary(np.concatenate(P), np.concatenate(T), np.concatenate(S))
        r["acc@1/3/5px refined"] = [float(np.mean(np.asarray(fine_err) <= t)) for t in (1, 3, 5)]
        r["acc@1/3/5px coarse centres only"] = [float(np.mean(np.asarray(coarse_err) <= t)) for t in (1, 3, 5)]
        res["sets"][f"shared/data homography @{a.resize}"] = r

    print(f"fine calibration of {Path(weights).name}: slope of predicted on true offset (1 = unbiased), model px")
    print("| set | matches | slope x / y | median error | slope by std quartile (x) |")
    print("|---|---|---|---|---|")
    for name, r in res["sets"].items():
        q = " / ".join(f"{x['slope_xy'][0]:.2f}" for x in r.get("by_std_quartile", []))
        print(
            f"| {name} | {r['matches_in_window']} | {r['slope_xy'][0]:.3f} / {r['slope_xy'][1]:.3f} | "
            f"{r.get('median_offset_error_px', float('nan')):.2f} | {q} |"
        )
        if "acc@1/3/5px refined" in r:
            print(f"  acc@1/3/5px refined {r['acc@1/3/5px refined']}, coarse centres only {r['acc@1/3/5px coarse centres only']}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2))
    print("->", a.out)


if __name__ == "__main__":
    main()
