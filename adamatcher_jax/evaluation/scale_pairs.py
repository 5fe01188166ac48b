"""Matching accuracy binned by the scale ratio between the two images (paper Tab. 2 style).

Two sources of pairs, both with a homography as ground truth:
* `ScaleBinnedPairs`: synthetic pairs from held-out photos with a controlled zoom per bin
  (deterministic in the seed; the measured ratio of every pair lies in its bin);
* real pairs (e.g. `shared/data/homography`) binned by the ratio of their ground-truth homography.

The scale ratio of a pair is the local zoom of its homography at the centre of image 0,
sqrt(|det J|), folded to >= 1 (which image is the zoomed-in one does not matter).
`pair_metrics` gives per pair: matches, correct matches (reprojection error < 3 px), precision,
corner error of the RANSAC homography and the mean reprojection error; `summarize` groups them
by bin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import metrics

SCALE_BINS = ((1.0, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 5.0))


def bin_label(b) -> str:
    return f"[{b[0]:g}, {b[1]:g}{']' if b == SCALE_BINS[-1] else ')'}"


def homography_scale(H, point) -> float:
    """Local zoom of H at `point` (x, y): sqrt(|det J|), folded to >= 1."""
    H = np.asarray(H, np.float64)
    x, y = float(point[0]), float(point[1])
    eps = 1e-3
    f = lambda u, v: metrics.warp_points(np.array([[u, v]]), H)[0]  # noqa: E731
    jx = (f(x + eps, y) - f(x - eps, y)) / (2 * eps)
    jy = (f(x, y + eps) - f(x, y - eps)) / (2 * eps)
    s = math.sqrt(abs(jx[0] * jy[1] - jx[1] * jy[0]))
    return max(s, 1.0 / s) if s > 0 else float("inf")


def scale_bin(ratio: float, bins=SCALE_BINS) -> int | None:
    """Index of the bin holding `ratio` (the last bin includes its upper edge), None outside."""
    for i, (lo, hi) in enumerate(bins):
        if lo <= ratio < hi or (i == len(bins) - 1 and ratio == hi):
            return i
    return None


@dataclass(frozen=True)
class ScaleSetConfig:
    size: int = 256
    per_bin: int = 16
    seed: int = 7
    max_rotation: float = 15.0
    max_perspective: float = 0.1
    photometric: bool = True
    max_noise: float = 0.03  # photometric noise std, uniform in [0, max_noise] per image (training's default)
    tries: int = 20  # redraws until the measured ratio falls in the bin


class ScaleBinnedPairs:
    """`per_bin` synthetic pairs per scale bin from `photos` (never the training photos).

    Item i is bin i // per_bin; its zoom is drawn log-uniformly in the bin (training's
    `make_pair`, with smaller rotation and perspective so that the measured ratio stays near the
    zoom) and redrawn until the measured ratio lies in the bin. Items are dicts of training's
    synthetic pairs plus `bin` and `ratio`.
    """

    def __init__(self, photos, cfg: ScaleSetConfig = ScaleSetConfig(), bins=SCALE_BINS):
        from ..training.data import list_images

        self.paths = list_images(photos) if isinstance(photos, (str, Path)) else [Path(p) for p in photos]
        if not self.paths:
            raise ValueError("ScaleBinnedPairs needs at least one photo")
        self.cfg, self.bins = cfg, tuple(bins)
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self):
        return self.cfg.per_bin * len(self.bins)

    def _photo(self, k: int) -> np.ndarray:
        from ..training.data import _load

        if k not in self._cache:
            self._cache[k] = _load(self.paths[k], 720)
        return self._cache[k]

    def __getitem__(self, i: int) -> dict:
        from ..training.data import SyntheticConfig, make_pair

        if not 0 <= i < len(self):
            raise IndexError(f"pair {i} out of range (0..{len(self) - 1})")
        b = i // self.cfg.per_bin
        lo, hi = self.bins[b]
        c = self.cfg
        syn = SyntheticConfig(
            size=c.size,
            min_zoom=lo,
            max_zoom=hi,
            max_rotation=c.max_rotation,
            max_perspective=c.max_perspective,
            max_shift=0.1,
            photometric=c.photometric,
            max_noise=c.max_noise,
        )
        centre = ((c.size - 1) / 2, (c.size - 1) / 2)
        for t in range(c.tries):
            rng = np.random.default_rng([c.seed, i, t])
            pair = make_pair(self._photo(int(rng.integers(len(self.paths)))), rng, syn)
            ratio = homography_scale(pair["H_0to1"], centre)
            if scale_bin(ratio, self.bins) == b:
                return {**pair, "bin": b, "ratio": ratio}
        raise RuntimeError(f"no pair with a scale ratio in {bin_label(self.bins[b])} after {c.tries} draws (pair {i})")


def pair_metrics(k0, k1, H, hw0, threshold: float = 3.0) -> dict:
    """Per-pair figures of matches k0 -> k1 [N, 2] under the ground-truth homography H."""
    k0 = np.asarray(k0, np.float64).reshape(-1, 2)
    k1 = np.asarray(k1, np.float64).reshape(-1, 2)
    err = metrics.reprojection_errors(k0, k1, H)
    return {
        "matches": int(len(k0)),
        "correct": int(np.sum(err < threshold)),
        "precision": float(np.mean(err < threshold)) if len(err) else 0.0,
        "corner_error": metrics.corner_error(metrics.estimate_homography(k0, k1, threshold), H, hw0),
        "mean_reprojection_error": float(np.mean(err)) if len(err) else float("nan"),
    }


def summarize(records, bins=SCALE_BINS) -> list[dict]:
    """records: dicts with `bin` and the `pair_metrics` keys -> one row per bin (empty bins: pairs 0)."""
    rows = []
    for b, edges in enumerate(bins):
        rs = [r for r in records if r["bin"] == b]
        errs = np.array([r["corner_error"] for r in rs], np.float64)
        reproj = np.array([r["mean_reprojection_error"] for r in rs if np.isfinite(r["mean_reprojection_error"])])
        rows.append(
            {
                "bin": bin_label(edges),
                "pairs": len(rs),
                "precision@3px": float(np.mean([r["precision"] for r in rs])) if rs else float("nan"),
                "correct_per_pair": float(np.mean([r["correct"] for r in rs])) if rs else float("nan"),
                "matches_per_pair": float(np.mean([r["matches"] for r in rs])) if rs else float("nan"),
                "homography_acc@3px": float(np.mean(errs <= 3)) if rs else float("nan"),
                "homography_acc@5px": float(np.mean(errs <= 5)) if rs else float("nan"),
                # the corner-error AUC of the real-pair protocol: less tied to the proposal threshold
                # than correct_per_pair (RANSAC keeps the best matches), finer than the accuracies
                **{f"homography_{k}px": (v if rs else float("nan")) for k, v in metrics.error_auc(errs, (3, 5, 10)).items()},
                "mean_reprojection_error": float(np.mean(reproj)) if len(reproj) else float("nan"),
            }
        )
    return rows
