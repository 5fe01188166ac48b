"""The official AdaMatcher loss (spec section 13; `AdaMatcherLoss`), static-shape and differentiable,
and the one-to-one (LoFTR) objective of the assignment ablation (`one_to_one_loss`).

Every term is computed for one pair; `adamatcher_loss` returns the total and a dict of every term.
Batch it with `jax.vmap` (or the training step, which averages per-pair totals as the official
loss averages L_M over the batch -- identical at the official batch size of 1 per device).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .supervision import GroundTruth, one_to_one_targets

ALPHA = 0.25
GAMMA = 2.0
CAS_WEIGHT = 0.5
MATCH_WEIGHT = 1.0
FINE_WEIGHT = 1.0
WINDOW_RADIUS = 2  # 5 // 2


_EPS = 1e-6  # the probability clamp of the focal losses


def _focal_terms(x, alpha, gamma, neg_alpha=None):
    """Per-element focal terms of a positive and of a negative at (clamped) probability x."""
    lp = -alpha * (1.0 - x) ** gamma * jnp.log(x)
    ln = -(1.0 - alpha if neg_alpha is None else neg_alpha) * x**gamma * jnp.log(1.0 - x)
    return lp, ln


def focal(x, pos, neg, weight=None, alpha: float = ALPHA, gamma: float = GAMMA, neg_alpha: float | None = None):
    """Focal loss with separate means over positives and negatives (official `mask_focal_loss`).

    x: probabilities (clamped to [1e-6, 1 - 1e-6]); pos / neg: bool masks of the same shape;
    weight: optional multiplier of the per-element losses (weight-0 elements still count in the
    means). If one set is empty only the other mean is used. neg_alpha: factor of the negative
    term (default 1 - alpha, as AdaMatcher; LoFTR uses alpha for both).
    """
    lp, ln = _focal_terms(jnp.clip(x, _EPS, 1.0 - _EPS), alpha, gamma, neg_alpha)
    if weight is not None:
        lp = lp * weight
        ln = ln * weight
    n_pos = jnp.sum(pos)
    n_neg = jnp.sum(neg)
    mp = jnp.sum(jnp.where(pos, lp, 0.0)) / jnp.maximum(n_pos, 1).astype(x.dtype)
    mn = jnp.sum(jnp.where(neg, ln, 0.0)) / jnp.maximum(n_neg, 1).astype(x.dtype)
    return jnp.where((n_pos > 0) & (n_neg > 0), mp + mn, jnp.where(n_pos > 0, mp, mn))


def covisibility_loss(cas, target, mask):
    """Focal loss of the co-visibility probabilities [h, w] against the cell targets, on valid cells."""
    m = jnp.asarray(mask, bool)
    return focal(cas, (target == 1) & m, (target == 0) & m)


def matching_loss(p0, p1, gt: GroundTruth, mask0_d8, mask1_d8):
    """Focal loss on the dense probabilities of the direction with more ground-truth matches.

    p1 [L0, L1] (softmax over image-0 cells), p0 [L1, L0]; direction 1 iff num1 > num0.
    Weights are the products of the cell masks (1 without padding).
    """
    c = gt.coarse
    m0 = jnp.asarray(mask0_d8, jnp.float32).reshape(-1)
    m1 = jnp.asarray(mask1_d8, jnp.float32).reshape(-1)

    def dir1():
        pos = (jnp.arange(p1.shape[0])[:, None] == c.target1[None, :]) & c.valid1[None, :]
        return focal(p1, pos, ~pos, m0[:, None] * m1[None, :])

    def dir0():
        pos = (jnp.arange(p0.shape[0])[:, None] == c.target0[None, :]) & c.valid0[None, :]
        return focal(p0, pos, ~pos, m1[:, None] * m0[None, :])

    return jax.lax.cond(gt.num1 > gt.num0, dir1, dir0), (gt.num1 > gt.num0).astype(jnp.int32)


# --- the matching term from the logits: one fused pass forward and two backward ---
#
# `matching_loss` on P1 / P0 is the official formulation and the reference. Differentiated as written
# (a `lax.cond` over the two directions, the focal loss's intermediates and both softmaxes' reverse
# passes), XLA:CPU keeps about a dozen [L0, L1] residuals and runs some twenty element-wise passes
# over [L0, L1] (about 2.5 s of a 3.2 s backward at 640x640 for the tiny preset). The same value and
# gradient are computed here from the similarity logits with a custom VJP: the forward recomputes the
# chosen direction's softmax inside its reduction, the reverse pass recomputes it twice (the row /
# column dot product and the logit gradient), and only the logits and per-row / per-column max and
# sum are kept. Exact in real arithmetic; float32 reduction order differs (tested against autodiff
# of `matching_loss`).


def _focal_dense_parts(sim, axis: int, target, valid, w0, w1, mx, z):
    """p = softmax(sim, axis) from its max / sum, the positive mask (index along `axis` equals the
    target of the other axis' cell) and the weights, broadcast to [L0, L1]."""
    p = jnp.exp(sim - mx) / z
    if axis == 0:
        pos = (jnp.arange(sim.shape[0])[:, None] == target[None, :]) & valid[None, :]
    else:
        pos = (jnp.arange(sim.shape[1])[None, :] == target[:, None]) & valid[:, None]
    w = w0[:, None] * w1[None, :]
    return p, pos, w


def _softmax_focal_fwd_axis(sim, axis, target, valid, w0, w1, alpha, gamma):
    mx = jax.lax.stop_gradient(jnp.max(sim, axis=axis, keepdims=True))
    z = jnp.sum(jnp.exp(sim - mx), axis=axis, keepdims=True)
    p, pos, w = _focal_dense_parts(sim, axis, target, valid, w0, w1, mx, z)
    lp, ln = _focal_terms(jnp.clip(p, _EPS, 1.0 - _EPS), alpha, gamma)
    s_pos = jnp.sum(jnp.where(pos, lp * w, 0.0))
    s_neg = jnp.sum(jnp.where(pos, 0.0, ln * w))
    n_pos = jnp.sum(valid & (target >= 0) & (target < sim.shape[axis]))  # = jnp.sum(pos), one per valid cell
    return s_pos, s_neg, n_pos, mx, z


def _softmax_focal_bwd_axis(sim, axis, target, valid, w0, w1, alpha, gamma, mx, z, g_pos, g_neg):
    p, pos, w = _focal_dense_parts(sim, axis, target, valid, w0, w1, mx, z)
    x = jnp.clip(p, _EPS, 1.0 - _EPS)
    lx, l1x = jnp.log(x), jnp.log(1.0 - x)
    d_lp = -alpha * ((1.0 - x) ** gamma / x - gamma * (1.0 - x) ** (gamma - 1.0) * lx)
    d_ln = -(1.0 - alpha) * (gamma * x ** (gamma - 1.0) * l1x - x**gamma / (1.0 - x))
    inside = (p > _EPS) & (p < 1.0 - _EPS)
    gx = jnp.where(inside, jnp.where(pos, g_pos * d_lp, g_neg * d_ln) * w, 0.0)
    return p * (gx - jnp.sum(gx * p, axis=axis, keepdims=True))


@jax.custom_vjp
def softmax_focal_sums(sim, d1, target1, valid1, target0, valid0, w0, w1):
    """Sums of the weighted focal terms of the chosen direction's softmax of `sim` [L0, L1].

    d1: direction 1 (softmax over axis 0, P1; positives at (target1[j], j) for valid1[j]) or 0
    (softmax over axis 1, P0 transposed; positives at (i, target0[i]) for valid0[i]);
    w0 [L0], w1 [L1]: cell weights (their products weigh every element).
    Returns (sum over positives, sum over negatives, number of positives), alpha 0.25, gamma 2.
    """
    return _softmax_focal_fwd(sim, d1, target1, valid1, target0, valid0, w0, w1)[0]


def _softmax_focal_fwd(sim, d1, target1, valid1, target0, valid0, w0, w1):
    L0, L1 = sim.shape

    def dir1():
        s_pos, s_neg, n, mx, z = _softmax_focal_fwd_axis(sim, 0, target1, valid1, w0, w1, ALPHA, GAMMA)
        return s_pos, s_neg, n, mx, z, jnp.zeros((L0, 1), sim.dtype), jnp.ones((L0, 1), sim.dtype)

    def dir0():
        s_pos, s_neg, n, mx, z = _softmax_focal_fwd_axis(sim, 1, target0, valid0, w0, w1, ALPHA, GAMMA)
        return s_pos, s_neg, n, jnp.zeros((1, L1), sim.dtype), jnp.ones((1, L1), sim.dtype), mx, z

    s_pos, s_neg, n, mx1, z1, mx0, z0 = jax.lax.cond(d1, dir1, dir0)
    return (s_pos, s_neg, n), (sim, d1, target1, valid1, target0, valid0, w0, w1, mx1, z1, mx0, z0)


def _softmax_focal_bwd(res, g):
    sim, d1, target1, valid1, target0, valid0, w0, w1, mx1, z1, mx0, z0 = res
    g_pos, g_neg, _ = g
    ds = jax.lax.cond(
        d1,
        lambda: _softmax_focal_bwd_axis(sim, 0, target1, valid1, w0, w1, ALPHA, GAMMA, mx1, z1, g_pos, g_neg),
        lambda: _softmax_focal_bwd_axis(sim, 1, target0, valid0, w0, w1, ALPHA, GAMMA, mx0, z0, g_pos, g_neg),
    )
    return ds, None, None, None, None, None, None, None


softmax_focal_sums.defvjp(_softmax_focal_fwd, _softmax_focal_bwd)


def matching_loss_from_logits(sim, gt: GroundTruth, mask0_d8, mask1_d8):
    """`matching_loss` from the similarity logits sim [L0, L1] (P1 = softmax over axis 0, P0 =
    softmax over axis 1, transposed): same value and gradient, computed by `softmax_focal_sums`."""
    c = gt.coarse
    m0 = jnp.asarray(mask0_d8, jnp.float32).reshape(-1)
    m1 = jnp.asarray(mask1_d8, jnp.float32).reshape(-1)
    d1 = gt.num1 > gt.num0
    s_pos, s_neg, n_pos = softmax_focal_sums(sim, d1, c.target1, c.valid1, c.target0, c.valid0, m0, m1)
    n_neg = sim.size - n_pos
    mp = s_pos / jnp.maximum(n_pos, 1).astype(sim.dtype)
    mn = s_neg / jnp.maximum(n_neg, 1).astype(sim.dtype)
    loss = jnp.where((n_pos > 0) & (n_neg > 0), mp + mn, jnp.where(n_pos > 0, mp, mn))
    return loss, d1.astype(jnp.int32)


class FineRows(NamedTuple):
    """Fine-stage rows of one pair (all in the fine direction).

    direction [] int32: 1 if the query cells are in image 1 (refined points in image 0).
    query [M] int32: query cell (1/8 grid of the query image); centre [M, 2]: window centre in
        1/2-resolution pixels of the refined image (4 * partner cell);
    rel [M, 2]: predicted expectation in [-1, 1]; std [M]: heatmap std; valid [M] bool: row used.
    """

    direction: jax.Array
    query: jax.Array
    centre: jax.Array
    rel: jax.Array
    std: jax.Array
    valid: jax.Array


def refinement_loss(rows: FineRows, gt: GroundTruth, w0: int, w1: int, scale0, scale1):
    """Official fine loss of the rows' direction: squared error of the expectation against the GT
    offset, weighted by normalised 1/std, over rows whose query point equals its GT grid point and
    whose GT offset lies inside the window. Returns (loss, n_rows_kept, n_correct)."""
    c = gt.coarse
    d1 = rows.direction == 1
    s0 = 2.0 * jnp.asarray(scale0, jnp.float32)
    s1 = 2.0 * jnp.asarray(scale1, jnp.float32)
    wq = jnp.where(d1, w1, w0)
    grid_q = jnp.where(d1, c.grid1[jnp.minimum(rows.query, c.grid1.shape[0] - 1)], c.grid0[jnp.minimum(rows.query, c.grid0.shape[0] - 1)])
    warp_q = jnp.where(d1, c.warp1[jnp.minimum(rows.query, c.warp1.shape[0] - 1)], c.warp0[jnp.minimum(rows.query, c.warp0.shape[0] - 1)])
    s_q = jnp.where(d1, s1, s0)
    s_o = jnp.where(d1, s0, s1)
    gt_pt = jnp.round(grid_q / s_q)
    pt = 4.0 * jnp.stack([rows.query % wq, rows.query // wq], -1).astype(jnp.float32)
    keep = rows.valid & jnp.all(pt == gt_pt, -1)
    gt_rel = (warp_q / s_o - rows.centre) / WINDOW_RADIUS
    std = jnp.where(keep, rows.std, 1.0)
    inv = 1.0 / jnp.maximum(std, 1e-10)
    n_keep = jnp.sum(keep)
    weight = jax.lax.stop_gradient(inv / (jnp.sum(jnp.where(keep, inv, 0.0)) / jnp.maximum(n_keep, 1)))
    correct = keep & (jnp.max(jnp.abs(gt_rel), -1) < 1.0)
    rel = jnp.where(correct[:, None], rows.rel, 0.0)
    sq = jnp.sum((rel - jnp.where(correct[:, None], gt_rel, 0.0)) ** 2, -1)
    n_corr = jnp.sum(correct)
    loss = jnp.sum(jnp.where(correct, sq * weight, 0.0)) / jnp.maximum(n_corr, 1)
    return loss, n_keep, n_corr


class LossInputs(NamedTuple):
    """The predictions of one pair the loss reads.

    cas0 [h0, w0], cas1: co-visibility probabilities; p0 [L1, L0], p1 [L0, L1]: coarse softmaxes;
    rows: the fine rows (training matches); has_patches []: both images have a (predicted or GT)
    co-visible patch -- otherwise the total is L_cas alone (weight 1), as official.
    sim [L0, L1] (optional): the similarity logits p0 / p1 are the softmaxes of. When given,
    `adamatcher_loss` computes its matching term from them (`matching_loss_from_logits`: same
    value, a much cheaper reverse pass); p0 / p1 are then not read by it.
    """

    cas0: jax.Array
    cas1: jax.Array
    p0: jax.Array
    p1: jax.Array
    rows: FineRows
    has_patches: jax.Array
    sim: jax.Array | None = None
    # the interaction's extras (`LossOptions`): aspan's raw flow-head outputs [n, L0, 4] / [n, L1, 4]
    flows0: jax.Array | None = None
    flows1: jax.Array | None = None
    covisibility: bool = True  # False (LoFTR interaction): no co-visibility prediction, no L_cas
    flow_weight: float = 0.01


def adamatcher_loss(pred: LossInputs, gt: GroundTruth, mask0_d8=None, mask1_d8=None, scale0=None, scale1=None):
    """Total official loss of one pair and all its terms.

    pred: `LossInputs`; gt: `supervision.GroundTruth`; mask_d8 [h, w] bool: valid cells of padded
    inputs; scale0/1 [2]: input -> original pixels.
    Returns (total, terms) with terms cas0, cas1, cas, matching, matching_direction, refine,
    refine_dir0, refine_dir1, fine_rows, fine_kept, fine_correct, total.
    """

    def matching(p0, p1, m0, m1):
        if pred.sim is not None:
            l_m, m_dir = matching_loss_from_logits(pred.sim, gt, m0, m1)
        else:
            l_m, m_dir = matching_loss(p0, p1, gt, m0, m1)
        return l_m, m_dir, {}

    return _pair_loss(pred, gt, (mask0_d8, mask1_d8), (scale0, scale1), matching, gate_on_patches=True)


def _pair_loss(pred: LossInputs, gt: GroundTruth, masks, scales, matching, *, gate_on_patches: bool):
    """The total and terms of one pair: co-visibility terms, `matching(p0, p1, m0, m1) -> (loss,
    direction, extra terms)` and the refinement loss. gate_on_patches: without a co-visible patch
    in both images the total is L_cas alone (official)."""
    cas0, cas1, p0, p1, rows, has_patches = pred.cas0, pred.cas1, pred.p0, pred.p1, pred.rows, pred.has_patches
    h0, w0 = cas0.shape
    h1, w1 = cas1.shape
    m0 = jnp.ones((h0, w0), bool) if masks[0] is None else jnp.asarray(masks[0], bool)
    m1 = jnp.ones((h1, w1), bool) if masks[1] is None else jnp.asarray(masks[1], bool)
    sc0 = jnp.ones((2,), jnp.float32) if scales[0] is None else jnp.asarray(scales[0], jnp.float32)
    sc1 = jnp.ones((2,), jnp.float32) if scales[1] is None else jnp.asarray(scales[1], jnp.float32)
    if pred.covisibility:
        l_cas0 = covisibility_loss(cas0, gt.covis0, m0)
        l_cas1 = covisibility_loss(cas1, gt.covis1, m1)
    else:
        l_cas0 = l_cas1 = jnp.float32(0.0)
    l_cas = l_cas0 + l_cas1
    l_m, m_dir, extra = matching(p0, p1, m0, m1)
    l_ref, n_keep, n_corr = refinement_loss(rows, gt, w0, w1, sc0, sc1)
    d1 = rows.direction == 1
    total = CAS_WEIGHT * l_cas + MATCH_WEIGHT * l_m + FINE_WEIGHT * l_ref
    if pred.flows0 is not None:
        l_flow = flow_terms(pred.flows0, pred.flows1, gt, (h0, w0), (h1, w1))
        total = total + pred.flow_weight * l_flow
        extra = {**extra, "flow": l_flow}
    if gate_on_patches:
        total = jnp.where(jnp.asarray(has_patches, bool), total, l_cas)
    terms = {
        "cas0": l_cas0,
        "cas1": l_cas1,
        "cas": l_cas,
        "matching": l_m,
        "matching_direction": m_dir,
        "refine": l_ref,
        "refine_dir0": jnp.where(d1, 0.0, l_ref),
        "refine_dir1": jnp.where(d1, l_ref, 0.0),
        "fine_rows": jnp.sum(rows.valid),
        "fine_kept": n_keep,
        "fine_correct": n_corr,
        **extra,
        "total": total,
    }
    return total, terms


def flow_terms(flows0, flows1, gt: GroundTruth, hw0, hw1):
    """ASpanFormer's flow loss on AdaMatcher's coarse ground truth, before its weight
    (`LossInputs.flow_weight`, the released code's 0.1 applied twice): per span layer the mean of
    its two directions, each `aspanformer.flow_nll` over the cells with a ground-truth match
    (image-0 cells -> their image-1 targets, and back: each direction's many-to-one targets, where
    ASpanFormer uses its one-to-one matches for both), summed over the layers."""
    from .nn.aspanformer import flow_nll

    total = 0.0
    for f0, f1 in zip(flows0, flows1, strict=True):
        d0 = flow_nll(f0, gt.coarse.valid0, gt.coarse.target0, hw1[1])
        d1 = flow_nll(f1, gt.coarse.valid1, gt.coarse.target1, hw0[1])
        total = total + 0.5 * (d0 + d1)
    return total


# --- the one-to-one ablation (LoFTR's coarse objective; paper Tab. 2 baseline) ---


def dual_softmax_loss(p0, p1, gt: GroundTruth, mask0_d8, mask1_d8):
    """LoFTR's coarse loss: focal loss (alpha 0.25 on positives and negatives, gamma 2) on the
    dual-softmax confidence P1 * P0^T [L0, L1] against the mutual-nearest-cell ground truth, with
    the products of the cell masks as weights. Returns (loss, number of positives)."""
    valid, target = one_to_one_targets(gt.coarse)
    conf = p1 * p0.T
    m0 = jnp.asarray(mask0_d8, jnp.float32).reshape(-1)
    m1 = jnp.asarray(mask1_d8, jnp.float32).reshape(-1)
    pos = (jnp.arange(conf.shape[1])[None, :] == target[:, None]) & valid[:, None]
    return focal(conf, pos, ~pos, m0[:, None] * m1[None, :], neg_alpha=ALPHA), jnp.sum(valid)


def one_to_one_loss(pred: LossInputs, gt: GroundTruth, mask0_d8=None, mask1_d8=None, scale0=None, scale1=None):
    """Total loss of the one-to-one ablation for one pair: the co-visibility terms of AdaMatcher
    (the interaction module is shared), LoFTR's dual-softmax focal loss, and the refinement loss of
    the rows (direction 0, fixed window); no gating on co-visible patches (LoFTR has none). Same
    arguments and terms as `adamatcher_loss` (`matching` is the dual-softmax term,
    `matching_direction` 0) plus `one_to_one_positives`."""

    def matching(p0, p1, m0, m1):
        l_m, n_pos = dual_softmax_loss(p0, p1, gt, m0, m1)
        return l_m, jnp.int32(0), {"one_to_one_positives": n_pos}

    return _pair_loss(pred, gt, (mask0_d8, mask1_d8), (scale0, scale1), matching, gate_on_patches=False)
