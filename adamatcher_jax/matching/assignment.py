"""Coarse adaptive assignment (paper section 3.3; spec section 8), as pure static-shape functions.

Grids are flattened row-major: cell i = y * w + x on the 1/8 grid, patch k = py * (w/4) + px on the
1/32 grid, sub-cell p = sy * 4 + sx inside a patch.

Static form of the official proposals. In direction 1 (image-1 cells look for image-0 cells) a
match (i, j) is proposed iff P1[i, j] > 0.5, the patch of i is co-visible and j is among the
`patch_limit` largest entries of row i. A column of P1 sums to one, so each image-1 cell j has at
most one such partner: the proposals have a dense form with one slot per query cell j
(`Proposals`). Direction 0 mirrors this with P0 and one slot per image-0 cell.

`coarse_stage` (scores, co-visibility, patch probabilities, overlap scores, direction, scale) is
shared by inference (`coarse_assignment`: top-k proposals) and training (`training_rows`:
proposals over predicted + ground-truth patches, then a fixed number of sampled fine rows).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..config import PATCH


class CoarseScores(NamedTuple):
    """Dense coarse scores of one pair.

    sim [L0, L1]: similarity logits.
    p1 [L0, L1]: softmax over image-0 cells (axis 0) -- per image-1 cell, where it lies in image 0.
    p0t [L0, L1]: softmax over image-1 cells (axis 1) -- per image-0 cell, where it lies in image 1.
    `p0` [L1, L0] is p0t transposed (the official layout), made only where it is read: XLA CPU
    pays a full pass over [L, L] for the transpose, and most readers take p0t as it is.
    """

    sim: jax.Array
    p1: jax.Array
    p0t: jax.Array

    @property
    def p0(self) -> jax.Array:
        return self.p0t.T


class Proposals(NamedTuple):
    """Dense proposals of the chosen direction, one slot per query cell (padded to max(L0, L1)).

    cell0, cell1 [Lq] int32: 1/8 cell indices in image 0 / image 1 (0 where invalid).
    score [Lq]: the coarse probability of the pair; valid [Lq] bool.
    """

    cell0: jax.Array
    cell1: jax.Array
    score: jax.Array
    valid: jax.Array


class CoarseStage(NamedTuple):
    """The part of the coarse module that inference and training share (spec 8.1-8.3).

    scores: `CoarseScores`.
    covis_cells0 [h0, w0], covis_cells1 bool: cas > cas_threshold.
    covis_patches0 [h0/4, w0/4], covis_patches1 bool: the co-visible 1/32 patches the overlap
        scores use -- predicted at inference, predicted or ground truth in training.
    patch_prob1 [K0, L1]: A1, P1 summed over the 16 sub-cells of each image-0 patch (clamped).
    patch_prob0 [K1, L0]: A0, the same for P0 over image-1 patches.
    overlap0, overlap1 []: s0, s1 (cells captured per matched patch).
    direction [] int32: 1 if image-1 cells query image 0 (image 1 is the larger-scale one), else 0.
    scale [] float32: clamp(ratio of overlap scores, 1, max_scale).
    """

    scores: CoarseScores
    covis_cells0: jax.Array
    covis_cells1: jax.Array
    covis_patches0: jax.Array
    covis_patches1: jax.Array
    patch_prob1: jax.Array
    patch_prob0: jax.Array
    overlap0: jax.Array
    overlap1: jax.Array
    direction: jax.Array
    scale: jax.Array


# the coarse module at inference: the fields of CoarseStage, then the proposals of the direction
CoarseResult = NamedTuple("CoarseResult", [*CoarseStage.__annotations__.items(), ("proposals", Proposals)])
CoarseResult.__doc__ = """Coarse stage of one pair at inference (spec 8.1-8.4): the fields of `CoarseStage`
(on the predicted co-visible patches) and `proposals`, the `Proposals` of the chosen direction."""


def coarse_scores(y0, y1, temperature: float) -> CoarseScores:
    """Similarity <y0/sqrt(C), y1/sqrt(C)> / temperature and both softmaxes (no masking, as official)."""
    c = y0.shape[-1]
    y0, y1 = y0.astype(jnp.float32), y1.astype(jnp.float32)  # float32 even under bf16 compute
    norm = jnp.float32(c**0.5)
    sim = jnp.einsum("ic,jc->ij", y0 / norm, y1 / norm) * jnp.float32(1.0 / temperature)
    p1 = jax.nn.softmax(sim, axis=0)
    p0t = jax.nn.softmax(sim, axis=1)
    return CoarseScores(sim, p1, p0t)


def to_patches(x, hw):
    """[L, ...] on an (h, w) grid -> [K, 16, ...] grouped by 1/32 patch and sub-cell."""
    h, w = hw
    rest = x.shape[1:]
    x = x.reshape(h // PATCH, PATCH, w // PATCH, PATCH, *rest)
    x = jnp.moveaxis(x, 2, 1)  # [hp, wp, 4, 4, ...]
    return x.reshape((h // PATCH) * (w // PATCH), PATCH * PATCH, *rest)


def patch_of_cell(hw):
    """Patch index of every cell [L] (static numpy-like int32 array)."""
    h, w = hw
    ys, xs = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    return ((ys // PATCH) * (w // PATCH) + xs // PATCH).reshape(-1).astype(jnp.int32)


def covisible_patches(cas, mask_l0, cas_threshold: float, fraction_threshold: float):
    """Cells with cas > threshold, and patches with more than `fraction` of their 16 cells co-visible."""
    cells = cas > cas_threshold
    h, w = cas.shape
    count = to_patches(cells.reshape(-1, 1).astype(jnp.float32), (h, w))[..., 0].sum(axis=1)
    count = count * mask_l0.reshape(-1).astype(jnp.float32)
    patches = (count / 16.0) > fraction_threshold
    return cells, patches.reshape(h // PATCH, w // PATCH)


def patch_probabilities(p, hw_rows):
    """A[k, j] = min(sum over the 16 sub-cells of patch k of p[cell, j], 1 - 1e-6); p is [L_rows, L_cols].

    Summed over the sub-cell axes of p reshaped in place ([h/4, 4, w/4, 4, L_cols]): the same sums
    as `to_patches(p).sum(1)`, without the copy that regrouping the sub-cells would make."""
    h, w = hw_rows
    a = p.reshape(h // PATCH, PATCH, w // PATCH, PATCH, p.shape[1]).sum(axis=(1, 3))
    return jnp.minimum(a.reshape(-1, p.shape[1]), 1.0 - 1e-6)


def patch_probabilities_t(pt, hw_rows):
    """`patch_probabilities(pt.T, hw_rows)` [K, L_cols] from pt [L_cols, L_rows] without the
    transpose of the [L, L] matrix (only the small result is transposed)."""
    h, w = hw_rows
    a = pt.reshape(pt.shape[0], h // PATCH, PATCH, w // PATCH, PATCH).sum(axis=(2, 4))
    return jnp.minimum(a.reshape(pt.shape[0], -1), 1.0 - 1e-6).T


def overlap_score(patch_prob, covis_rows, col_mask, threshold: float):
    """s = #{columns captured by a co-visible row patch} / max(#{row patches capturing any}, 1)."""
    b = (patch_prob * col_mask[None, :].astype(patch_prob.dtype) > threshold) & covis_rows[:, None]
    covered = jnp.sum(jnp.any(b, axis=0)).astype(jnp.float32)
    npatch = jnp.maximum(jnp.sum(jnp.any(b, axis=1)), 1).astype(jnp.float32)
    return covered / npatch


def direction_and_scale(s0, s1, max_scale: float):
    """Direction 1 iff s1 > s0 (ties -> 0); scale = clamp(ratio, 1, max) or max if the divisor is 0."""
    d1 = s1 > s0
    num = jnp.where(d1, s1, s0)
    den = jnp.where(d1, s0, s1)
    ratio = jnp.clip(num / jnp.where(den > 0, den, 1.0), 1.0, max_scale)
    scale = jnp.where(den > 0, ratio, jnp.float32(max_scale))
    return d1.astype(jnp.int32), scale.astype(jnp.float32)


def first_argmax(x, axis: int):
    """`jnp.argmax(x, axis)` (lowest index among equal maxima) in the form XLA CPU runs fast on
    [L, L] matrices: its variadic (value, index) reduction is 3-4x slower than a max reduction
    followed by a min over the indices of the maxima (axis 0; float32 indices, exact below 2^24,
    1.2-1.4x faster there than int32 ones), or than top-1 (axis -1: top_k keeps the lower index
    first among equal values). Not for NaN inputs."""
    if axis in (-1, x.ndim - 1):
        return jax.lax.top_k(x, 1)[1][..., 0].astype(jnp.int32)
    n = x.shape[axis]
    m = jnp.max(x, axis=axis, keepdims=True)
    if n < 2**24:
        idx = jax.lax.broadcasted_iota(jnp.float32, x.shape, axis)
        return jnp.min(jnp.where(x == m, idx, jnp.float32(n)), axis=axis).astype(jnp.int32)
    idx = jax.lax.broadcasted_iota(jnp.int32, x.shape, axis)
    return jnp.min(jnp.where(x == m, idx, n), axis=axis).astype(jnp.int32)


def dense_proposals(p, row_covis_cells, col_mask, k: int, threshold: float, *, transposed: bool = False):
    """Many-to-one proposals of one direction in dense per-column form.

    p [Lr, Lc]: probabilities whose columns are the query cells (P1 for direction 1), or with
    transposed=True the same matrix given as p.T [Lc, Lr] (P0 as `CoarseScores.p0t`).
    row_covis_cells [Lr] bool: row cell lies in a co-visible patch; col_mask [Lc] bool.
    Returns (partner [Lc] int32 row index, score [Lc], valid [Lc] bool): column j is matched to row
    partner[j] iff p[partner, j] > threshold and j is among the k largest entries of that row.

    A column of p sums to one, so with threshold >= 0.5 (official: 0.5) at most one row of it
    exceeds the threshold: its maximum. The entries of row i above the threshold are then exactly
    the columns whose maximum lies in row i and exceeds it, and all entries ranking before one of
    them do too; so column j is among the k largest entries of its partner's row iff fewer than k
    such columns of that row rank before it (larger value, or equal and lower index: `lax.top_k`'s
    order). That needs one pass over [Lr, Lc] (the index of the entry above the threshold, a max
    reduction) and a sort of the Lc candidates (`_rank_within_rows`) instead of the rows' top-k
    lists (and, transposed, the transpose they needed): on XLA:CPU at L = 4800 / 10816 1.7x / 1.2x
    faster for P1, 3.2x / 2.7x for P0 (docs/history/measurement_log.md, 2026-12-20). Invalid columns get partner 0.
    Below 0.5 several rows may qualify: the partner is then the column's argmax (one slot per
    query cell; the official code would propose every qualifying pair), valid iff it passes the
    threshold and the column is in the top-k list (above the threshold) of some co-visible row.
    A column holds fewer than 1/t entries above t, so in the transposed layout the candidates are
    each query cell's floor(1/t) largest entries (a top-k along the last axis) ranked in their rows
    as above: no transpose of [L, L] (the bundled model's coarse stage 0.67x at 640x640 in
    direction 0; docs/history/measurement_log.md, 2026-12-20). Otherwise the rows' top-k lists are read directly.
    """
    sg = jax.lax.stop_gradient
    lc = col_mask.shape[0]
    red = 1 if transposed else 0  # the axis over the row cells (the partners)
    pm = p * jnp.expand_dims(col_mask, red).astype(p.dtype)

    def at(rows):
        return jnp.take_along_axis(pm, jnp.expand_dims(rows, red), axis=red).squeeze(red)

    if threshold >= 0.5:
        rows = jax.lax.broadcasted_iota(jnp.int32, pm.shape, red)
        found = jnp.max(jnp.where(sg(pm) > threshold, rows, -1), axis=red)  # the row above it, or -1
        best = jnp.maximum(found, 0)
        cand = (found >= 0) & row_covis_cells[best]
        valid = cand & (_rank_within_rows(best, at(best), cand) < k)
        partner = jnp.where(valid, best, 0)
        return partner, at(partner), valid
    n_above = math.floor(1.0 / threshold) if threshold > 0 else lc  # >= the entries above it per column (< 1/t)
    if transposed and n_above <= MAX_CANDIDATES:
        # Transposed layout: the n_above largest entries of each query cell come from a top-k along
        # the last axis (no transpose of [L, L]); every entry above the threshold is among them,
        # and so is everything ranking before one of them in its row. The barrier keeps XLA:CPU
        # from rewriting this top-k into a full sort of every row when its outputs feed the sort
        # below (7.5 s instead of 0.1 s at L = 6400).
        vals, rows = jax.lax.optimization_barrier(jax.lax.top_k(sg(pm), min(n_above, pm.shape[1])))  # [Lc, n]
        cand = vals > threshold
        rank = _rank_within_rows(rows.reshape(-1), vals.reshape(-1), cand.reshape(-1)).reshape(cand.shape)
        in_topk = jnp.any(cand & row_covis_cells[rows] & (rank < k), axis=1)
        partner = rows[:, 0].astype(jnp.int32)  # top_k: the lowest index among equal maxima
        return partner, at(partner), in_topk & (vals[:, 0] > threshold)
    vals, inds = jax.lax.top_k(sg(pm).T if transposed else sg(pm), k)  # [Lr, k]
    keep = (vals > threshold) & row_covis_cells[:, None]
    in_topk = jnp.zeros((lc,), jnp.int32).at[inds.reshape(-1)].max(keep.reshape(-1).astype(jnp.int32))
    partner = first_argmax(sg(pm), axis=red)
    score = at(partner)
    return partner, score, (in_topk > 0) & (score > threshold)


MAX_CANDIDATES = 16  # below 1/16 the transposed proposals use the rows' top-k lists


def _rank_within_rows(row, value, cand):
    """rank[j] = #{candidates j' with row[j'] == row[j] and (value[j'] > value[j] or (equal and
    j' < j))} for candidates j (anything for the others): a lexicographic sort of the candidates
    by (row, -value, index) and each one's position after the first of its row."""
    n = row.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    key = jnp.where(cand, row.astype(jnp.int32), jnp.iinfo(jnp.int32).max)  # others sort last
    key_s, _, idx_s = jax.lax.sort((key, -value, idx), num_keys=3)
    first = jnp.concatenate([jnp.ones((1,), bool), key_s[1:] != key_s[:-1]])
    start = jax.lax.cummax(jnp.where(first, idx, 0))
    return jnp.zeros((n,), jnp.int32).at[idx_s].set(idx - start)


def _pad(x, n, value=0):
    return jnp.pad(x, (0, n - x.shape[0]), constant_values=value)


def coarse_stage(y0, y1, cas0, cas1, mask0_d8, mask1_d8, mask0_l0, mask1_l0, cfg, *, extra_patches=None) -> CoarseStage:
    """Scores, co-visible cells and patches, patch probabilities, overlap scores, direction and
    scale of one pair. y0 [L0, C], y1 [L1, C]; cas [h, w]; mask_d8 [h, w] bool; mask_l0 [h/4, w/4].
    extra_patches: (patches0, patches1) bool [h/4, w/4] added to the predicted co-visible patches
    (training: the ground-truth ones)."""
    hw0, hw1 = cas0.shape, cas1.shape
    scores = coarse_scores(y0, y1, cfg.temperature)
    cells0, patches0 = covisible_patches(cas0, mask0_l0, cfg.cas_threshold, cfg.patch_fraction_threshold)
    cells1, patches1 = covisible_patches(cas1, mask1_l0, cfg.cas_threshold, cfg.patch_fraction_threshold)
    if extra_patches is not None:
        patches0, patches1 = patches0 | extra_patches[0], patches1 | extra_patches[1]
    m0 = mask0_d8.reshape(-1)
    m1 = mask1_d8.reshape(-1)
    a1 = patch_probabilities(jax.lax.stop_gradient(scores.p1), hw0)  # [K0, L1]
    a0 = patch_probabilities_t(jax.lax.stop_gradient(scores.p0t), hw1)  # [K1, L0]
    s1 = overlap_score(a1, patches0.reshape(-1), m1, cfg.conf_threshold)
    s0 = overlap_score(a0, patches1.reshape(-1), m0, cfg.conf_threshold)
    direction, scale = direction_and_scale(s0, s1, cfg.max_scale)
    return CoarseStage(scores, cells0, cells1, patches0, patches1, a1, a0, s0, s1, direction, scale)


def coarse_assignment(y0, y1, cas0, cas1, mask0_d8, mask1_d8, mask0_l0, mask1_l0, cfg, *, force_direction=None) -> CoarseResult:
    """The coarse module at inference (spec 8.1-8.4) for one pair: `coarse_stage` on the predicted
    co-visible patches, then the proposals (top `patch_limit` per row, threshold) of the direction.
    """
    st = coarse_stage(y0, y1, cas0, cas1, mask0_d8, mask1_d8, mask0_l0, mask1_l0, cfg)
    hw0, hw1 = cas0.shape, cas1.shape
    l0, l1 = hw0[0] * hw0[1], hw1[0] * hw1[1]
    m0 = mask0_d8.reshape(-1)
    m1 = mask1_d8.reshape(-1)
    if getattr(cfg, "assignment", "adaptive") == "one_to_one":
        proposals = mutual_nearest_proposals(st.scores, m0, m1, cfg.one_to_one_threshold, max(l0, l1))
        return CoarseResult(*st._replace(direction=jnp.int32(0)), proposals)
    direction = st.direction if force_direction is None else jnp.asarray(force_direction, jnp.int32)

    row_cov0 = st.covis_patches0.reshape(-1)[patch_of_cell(hw0)]
    row_cov1 = st.covis_patches1.reshape(-1)[patch_of_cell(hw1)]
    lq = max(l0, l1)
    k = cfg.patch_limit
    thr = cfg.inference_conf_threshold

    def dir1():  # query = image-1 cell j, partner = image-0 cell
        partner, score, valid = dense_proposals(st.scores.p1, row_cov0, m1, k, thr)
        cell1 = jnp.arange(l1, dtype=jnp.int32)
        return Proposals(_pad(partner, lq), _pad(cell1, lq), _pad(score, lq), _pad(valid, lq, False))

    def dir0():  # query = image-0 cell i, partner = image-1 cell
        partner, score, valid = dense_proposals(st.scores.p0t, row_cov1, m0, k, thr, transposed=True)
        cell0 = jnp.arange(l0, dtype=jnp.int32)
        return Proposals(_pad(cell0, lq), _pad(partner, lq), _pad(score, lq), _pad(valid, lq, False))

    proposals = jax.lax.cond(direction == 1, dir1, dir0)
    return CoarseResult(*st._replace(direction=direction), proposals)


def mutual_nearest_proposals(scores: CoarseScores, mask0, mask1, threshold: float, lq: int) -> Proposals:
    """LoFTR-style one-to-one assignment: conf = P1 * P0^T (dual softmax), mutual nearest
    neighbours above threshold; one slot per image-0 cell (direction 0)."""
    conf = jax.lax.stop_gradient(scores.p1 * scores.p0t) * (mask0[:, None] & mask1[None, :]).astype(scores.p1.dtype)
    j = first_argmax(conf, axis=1)
    i_back = first_argmax(conf, axis=0)
    score = jnp.take_along_axis(conf, j[:, None], axis=1)[:, 0]
    l0 = conf.shape[0]
    valid = (score > threshold) & (i_back[j] == jnp.arange(l0))
    return Proposals(_pad(jnp.arange(l0, dtype=jnp.int32), lq), _pad(j, lq), _pad(score, lq), _pad(valid, lq, False))


def select_slots(proposals: Proposals, max_matches: int):
    """Keep the `max_matches` most confident valid proposals (valid first, by descending score).

    Returns (Proposals with min(max_matches, Lq) slots, num_proposals [] int32).
    """
    lq = proposals.valid.shape[0]
    k = min(max_matches, lq)
    key = jnp.where(proposals.valid, jax.lax.stop_gradient(proposals.score), -1.0)
    _, idx = jax.lax.top_k(key, k)
    sel = Proposals(*(x[idx] for x in proposals))
    return sel, jnp.sum(proposals.valid).astype(jnp.int32)


# --- the training policy (spec 11): proposals over predicted + ground-truth patches, fixed rows ---

TRAIN_FRACTION_NUM, TRAIN_FRACTION_DEN = 3, 10  # 0.3 of the candidates (integer arithmetic, exact)
MAX_TRAIN_ROWS = 2500
MIN_GT_PADS = 200


class TrainProposals(NamedTuple):
    """Dense training proposals of one direction: per query cell, its partner and validity."""

    partner: jax.Array
    score: jax.Array
    valid: jax.Array


def training_proposals(p, patch_prob, hw_rows, row_patches, col_mask, threshold: float) -> TrainProposals:
    """Proposals (k, j) with patch probability > threshold over the training patches of the row image.

    p [Lr, Lc] cell probabilities (columns = query cells); patch_prob [K, Lc] (clamped patch sums);
    row_patches [K] bool: training patches of the row image; col_mask [Lc].
    A column sums to one, so at most one patch exceeds 0.5 and the dense form is exact; the
    partner cell is the most probable of the patch's 16 sub-cells (official max over sub-cells).
    """
    cm = col_mask.astype(patch_prob.dtype)
    a = jnp.where(row_patches[:, None], patch_prob * cm[None, :], 0.0)
    k_star = jnp.argmax(a, axis=0)
    valid = jnp.max(a, axis=0) > threshold
    t = to_patches(jax.lax.stop_gradient(p), hw_rows)  # [K, 16, Lc]
    sub = jnp.take_along_axis(t, k_star[None, None, :], axis=0)[0] * cm[None, :]  # [16, Lc]
    p_star = jnp.argmax(sub, axis=0)
    score = jnp.max(sub, axis=0)
    h, w = hw_rows
    wp = w // PATCH
    x = (k_star % wp) * PATCH + p_star % PATCH
    y = (k_star // wp) * PATCH + p_star // PATCH
    return TrainProposals((y * w + x).astype(jnp.int32), score, valid)


def num_train_rows(l0: int, l1: int) -> int:
    """Static number of fine rows: min(int(0.3 * max(L0, L1)), 2500) (the official bound without masks)."""
    n = min(max(l0, l1) * TRAIN_FRACTION_NUM // TRAIN_FRACTION_DEN, MAX_TRAIN_ROWS)
    if n <= MIN_GT_PADS:
        raise ValueError(
            f"images too small for training: {n} fine rows (0.3 x {max(l0, l1)} cells) must exceed the "
            f"{MIN_GT_PADS} ground-truth pads (official assertion); use inputs of at least 256x256"
        )
    return n


def candidate_rows(mask0_d8, mask1_d8):
    """Traced row budget with masks: min(int(0.3 * min(valid area 0, valid area 1)), 2500), where
    the valid area is (max column count) x (max row count) of the cell mask (official)."""

    def area(m):
        m = m.astype(jnp.int32)
        return jnp.max(jnp.sum(m, 0)) * jnp.max(jnp.sum(m, 1))

    n = jnp.minimum(area(mask0_d8), area(mask1_d8))
    return jnp.minimum(n * TRAIN_FRACTION_NUM // TRAIN_FRACTION_DEN, MAX_TRAIN_ROWS)


class ForcedRows(NamedTuple):
    """Recorded sampling draws given in place of the PRNG key of `sample_rows` (teacher forcing, as
    the training-parity tests replay the official code's `torch.randint` results).

    pred_query [rows] int: the query cell of each prediction row (rows < n_keep); pad_rank [rows]
    int: for each pad row (n_keep <= row < n_train), the rank of its match among the direction's
    ground-truth matches in ascending query-cell order (the official list's order)."""

    pred_query: jax.Array
    pad_rank: jax.Array


def sample_rows(key, proposals: TrainProposals, gt_valid, gt_target, n_train, rows: int):
    """Fixed-size fine rows: predictions then ground-truth pads (official sampling, `jax.random`).

    Predictions: all of them if n_pred <= n_train - 200, else n_train - 200 drawn with replacement;
    pads: n_train - (predictions kept) drawn with replacement from the GT matches of the direction.
    key: a PRNG key, or `ForcedRows` (recorded draws). Returns (query [rows], partner [rows],
    valid [rows], is_pad [rows]).
    """
    n_pred = jnp.sum(proposals.valid).astype(jnp.int32)
    n_gt = jnp.sum(gt_valid).astype(jnp.int32)
    all_pred = n_pred <= n_train - MIN_GT_PADS
    n_keep = jnp.where(all_pred, n_pred, n_train - MIN_GT_PADS)
    s = jnp.arange(rows, dtype=jnp.int32)
    lq = proposals.valid.shape[0]
    if isinstance(key, ForcedRows):
        pidx, r_gt = jnp.asarray(key.pred_query, jnp.int32), jnp.asarray(key.pad_rank, jnp.int32)
    else:
        k1, k2 = jax.random.split(key)
        r_pred = jax.random.randint(k1, (rows,), 0, jnp.maximum(n_pred, 1))
        r_gt = jax.random.randint(k2, (rows,), 0, jnp.maximum(n_gt, 1))
        rank = jnp.where(all_pred, s, r_pred)
        pidx = jnp.searchsorted(jnp.cumsum(proposals.valid.astype(jnp.int32)), rank + 1, side="left")
    gidx = jnp.searchsorted(jnp.cumsum(gt_valid.astype(jnp.int32)), r_gt + 1, side="left")
    pidx = jnp.minimum(pidx, lq - 1).astype(jnp.int32)
    gidx = jnp.minimum(gidx, lq - 1).astype(jnp.int32)
    is_pred = s < n_keep
    is_pad = (~is_pred) & (s < n_train) & (n_gt > 0)
    query = jnp.where(is_pred, pidx, gidx)
    partner = jnp.where(is_pred, proposals.partner[pidx], gt_target[gidx])
    return query, partner, is_pred | is_pad, is_pad


class TrainingRows(NamedTuple):
    """The fine rows of one pair in training: direction, query and partner cells, validity; the
    proposals they were drawn from (dense over the query cells, `TrainProposals`) and n_train."""

    direction: jax.Array
    query: jax.Array
    partner: jax.Array
    valid: jax.Array
    num_proposals: jax.Array
    proposals: TrainProposals | None = None
    n_train: jax.Array | None = None


def train_row_budget(mask0_d8, mask1_d8, n_rows: int, masked: bool):
    """n_train of one pair: min(int(0.3 * n_cand), 2500) with the official n_cand -- max(L0, L1)
    without masks (`n_rows`, static), the smaller valid area with masks (`candidate_rows`)."""
    return jnp.minimum(candidate_rows(mask0_d8, mask1_d8), n_rows) if masked else jnp.int32(n_rows)


def training_rows(st: CoarseStage, gt_coarse, mask0_d8, mask1_d8, key, n_rows: int, cfg, masked: bool = True) -> TrainingRows:
    """Training proposals of the stage's direction (patch probability > conf_threshold over the
    training patches, `training_proposals`), then `n_rows` rows of predictions and ground-truth
    pads (`sample_rows`; key: a PRNG key or `ForcedRows`). gt_coarse: `supervision.CoarseTargets`
    (valid0/1, target0/1). masked: whether the batch has image masks (the official row budget
    differs, `train_row_budget`)."""
    hw0, hw1 = mask0_d8.shape, mask1_d8.shape
    l0, l1 = hw0[0] * hw0[1], hw1[0] * hw1[1]
    m0, m1 = mask0_d8.reshape(-1), mask1_d8.reshape(-1)
    train0, train1 = st.covis_patches0.reshape(-1), st.covis_patches1.reshape(-1)
    lq = max(l0, l1)
    c = gt_coarse

    def direction_rows(p, pa, hw_rows, train_rows, col_mask, gt_valid, gt_target):
        pr = training_proposals(p, pa, hw_rows, train_rows, col_mask, cfg.conf_threshold)
        props = TrainProposals(_pad(pr.partner, lq), _pad(pr.score, lq), _pad(pr.valid, lq, False))
        return props, _pad(gt_valid, lq, False), _pad(gt_target, lq)

    def dir1():  # image-1 cells query image 0
        return direction_rows(st.scores.p1, st.patch_prob1, hw0, train0, m1, c.valid1, c.target1)

    def dir0():  # image-0 cells query image 1
        return direction_rows(st.scores.p0, st.patch_prob0, hw1, train1, m0, c.valid0, c.target0)

    props, gt_valid, gt_target = jax.lax.cond(st.direction == 1, dir1, dir0)
    n_train = train_row_budget(mask0_d8, mask1_d8, n_rows, masked)
    query, partner, valid, _ = sample_rows(key, props, gt_valid, gt_target, n_train, n_rows)
    return TrainingRows(st.direction, query, partner, valid, jnp.sum(props.valid), props, n_train)


def one_to_one_training_rows(
    scores: CoarseScores, gt_valid, gt_target, mask0_d8, mask1_d8, key, n_rows: int, threshold: float, masked: bool = True
) -> TrainingRows:
    """The training rows of the one-to-one ablation (LoFTR): the mutual nearest neighbours of the
    dual softmax above `threshold` (image-0 cells query, direction 0), then ground-truth pads drawn
    from the mutual-nearest-cell targets (`supervision.one_to_one_targets`: gt_valid / gt_target
    [L0]) with the same sampling as AdaMatcher (`sample_rows`)."""
    m0, m1 = mask0_d8.reshape(-1), mask1_d8.reshape(-1)
    p = mutual_nearest_proposals(scores, m0, m1, threshold, m0.shape[0])
    props = TrainProposals(p.cell1, p.score, p.valid)
    n_train = train_row_budget(mask0_d8, mask1_d8, n_rows, masked)
    query, partner, valid, _ = sample_rows(key, props, gt_valid, gt_target, n_train, n_rows)
    return TrainingRows(jnp.int32(0), query, partner, valid, jnp.sum(props.valid), props, n_train)
