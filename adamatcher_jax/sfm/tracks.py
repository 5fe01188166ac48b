"""One keypoint set per image from the matches of all its pairs, so that tracks form.

A detector-free matcher gives the same physical point a slightly different position in every pair
(refined to sub-pixel on one side, on the 1/8 grid on the other), so matches must be merged per
image before COLMAP can chain them into tracks. The rule (`merge_keypoints`):

* All matched points of an image, from every pair, are visited in order of decreasing match
  confidence (ties: pair order, then match order, so the result is deterministic).
* A point joins the nearest existing keypoint within `radius` pixels; otherwise it founds a new
  keypoint at its own position. A keypoint does not move once founded, so every member lies
  within `radius` of it and chains of nearby points cannot drift into one (the weakness of
  single-linkage merging); unlike rounding to a grid (hloc's dense matching), two observations
  of one point are never split by a cell border.
* Per pair, matches that land on the same keypoint pair are merged, and each keypoint keeps at
  most one partner in the other image (the most confident), so a pair's matches stay one-to-one.

Neighbours are found through a hash grid of `radius`-sized cells (no KD-tree dependency).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PairMatches:
    """Matches of one pair in original-image pixels (OpenCV convention: (0, 0) is the centre of the
    top-left pixel)."""

    name0: str
    name1: str
    keypoints0: np.ndarray  # [N, 2] float32
    keypoints1: np.ndarray  # [N, 2] float32
    confidence: np.ndarray  # [N] float32


@dataclass
class MergedMatches:
    keypoints: dict[str, np.ndarray]  # image name -> [K, 2] float32 keypoints
    keypoint_scores: dict[str, np.ndarray]  # image name -> [K] confidence of the match that founded each keypoint
    matches: dict[tuple[str, str], np.ndarray]  # (name0, name1) -> [M, 2] int keypoint indices
    scores: dict[tuple[str, str], np.ndarray]  # (name0, name1) -> [M] float32 confidence


def merge_keypoints(pairs: list[PairMatches], radius: float | dict[str, float] = 2.0) -> MergedMatches:
    """Merge the matched points of every image (see the module docstring). `radius` in original
    pixels, one value or one per image name."""
    obs: dict[str, list[tuple[float, int, int, int, np.ndarray]]] = {}
    for p_i, pm in enumerate(pairs):
        n = len(pm.confidence)
        if pm.keypoints0.shape != (n, 2) or pm.keypoints1.shape != (n, 2):
            raise ValueError(f"pair {pm.name0} {pm.name1}: keypoints must be [N, 2] with N = {n} confidences")
        for side, (name, kps) in enumerate(((pm.name0, pm.keypoints0), (pm.name1, pm.keypoints1))):
            obs.setdefault(name, []).append((p_i, side, kps, pm.confidence))
    keypoints: dict[str, np.ndarray] = {}
    kp_scores: dict[str, np.ndarray] = {}
    assigned: dict[tuple[int, int], np.ndarray] = {}  # (pair, side) -> keypoint index per match
    for name, parts in obs.items():
        r = radius[name] if isinstance(radius, dict) else radius
        pts = np.concatenate([k for _, _, k, _ in parts]).astype(np.float64)
        conf = np.concatenate([c for _, _, _, c in parts]).astype(np.float64)
        order = np.lexsort((np.arange(len(conf)), -conf)).tolist()  # confidence descending, stable
        # plain Python floats and ints in the loop (float64 arithmetic, as numpy's scalars, but
        # faster than indexing arrays per point)
        xs, ys = pts[:, 0].tolist(), pts[:, 1].tolist()
        cells = np.floor(pts / max(r, 1e-9)).astype(np.int64)
        cxs, cys = cells[:, 0].tolist(), cells[:, 1].tolist()
        cf = conf.tolist()
        ids = [0] * len(cf)
        seed_x: list[float] = []
        seed_y: list[float] = []
        seed_conf: list[float] = []
        grid: dict[tuple[int, int], list[int]] = {}
        r2 = r * r
        for i in order:
            x, y, cx, cy = xs[i], ys[i], cxs[i], cys[i]
            best, best_d = -1, r2
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for k in grid.get((cx + dx, cy + dy), ()):
                        d = (seed_x[k] - x) ** 2 + (seed_y[k] - y) ** 2
                        if d <= best_d:
                            best, best_d = k, d
            if best < 0:
                best = len(seed_x)
                seed_x.append(x)
                seed_y.append(y)
                seed_conf.append(cf[i])
                grid.setdefault((cx, cy), []).append(best)
            ids[i] = best
        ids = np.asarray(ids, np.int64)
        keypoints[name] = np.stack([seed_x, seed_y], -1).astype(np.float32).reshape(-1, 2)
        kp_scores[name] = np.asarray(seed_conf, np.float32)
        start = 0
        for p_i, side, kps, _ in parts:
            assigned[(p_i, side)] = ids[start : start + len(kps)]
            start += len(kps)
    matches, scores = {}, {}
    for p_i, pm in enumerate(pairs):
        a, b, c = assigned[(p_i, 0)], assigned[(p_i, 1)], pm.confidence.astype(np.float32)
        m, s = _one_to_one(a, b, c)
        key = (pm.name0, pm.name1)
        if key in matches:  # the same pair twice: keep the union, one-to-one again
            m, s = _one_to_one(np.r_[matches[key][:, 0], m[:, 0]], np.r_[matches[key][:, 1], m[:, 1]], np.r_[scores[key], s])
        matches[key], scores[key] = m, s
    return MergedMatches(keypoints, kp_scores, matches, scores)


def _one_to_one(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Keypoint index pairs, each keypoint used once per side, the most confident kept."""
    order = np.lexsort((np.arange(len(c)), -c)).tolist()
    al, bl = np.asarray(a).tolist(), np.asarray(b).tolist()
    used_a, used_b, keep = set(), set(), []
    for i in order:
        if al[i] in used_a or bl[i] in used_b:
            continue
        used_a.add(al[i])
        used_b.add(bl[i])
        keep.append(i)
    keep = np.asarray(keep, np.int64)
    return np.stack([a[keep], b[keep]], -1).reshape(-1, 2).astype(np.int64), c[keep].astype(np.float32)


def tracks(merged: MergedMatches) -> list[set[tuple[str, int]]]:
    """Connected components of the match graph over (image, keypoint) nodes: what COLMAP's
    correspondence graph chains before triangulation (before its geometric verification)."""
    parent: dict[tuple[str, int], tuple[str, int]] = {}

    def find(x):
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for (n0, n1), m in merged.matches.items():
        for i, j in m:
            ra, rb = find((n0, int(i))), find((n1, int(j)))
            if ra != rb:
                parent[ra] = rb
    comps: dict[tuple[str, int], set] = {}
    for x in list(parent):
        comps.setdefault(find(x), set()).add(x)
    return list(comps.values())
