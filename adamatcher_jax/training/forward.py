"""Training-mode forward pass and loss (spec sections 11-13), static shapes throughout.

Differences from inference (as the official training path):
* BatchNorm uses batch statistics (`model.train()`); both images of all pairs go through the
  backbone as one batch when their sizes agree, so under a data-sharded `jax.jit` the statistics
  are over the global batch (the official SyncBatchNorm);
* dropout 0.1 in the co-visible query decoder (an explicit PRNG key);
* co-visible patches = predicted ones plus the ground-truth ones;
* proposals are every query cell whose patch-summed probability exceeds 0.5 (no top-5 limit);
* a fixed number of fine rows: the predictions (randomly sub-sampled with replacement when too
  many) followed by ground-truth pads (at least 200), drawn with `jax.random`.

The per-pair work after the backbone is unrolled over the pairs of the (per-device) batch: one
pair per device is the official setting, and the reverse pass of `lax.map` is slow on CPU.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from ..losses import FineRows, adamatcher_loss
from ..matching import assignment
from ..supervision import GroundTruth, depth_ground_truth, homography_ground_truth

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
    t = assignment.to_patches(jax.lax.stop_gradient(p), hw_rows)  # [K, 16, Lc]
    sub = jnp.take_along_axis(t, k_star[None, None, :], axis=0)[0] * cm[None, :]  # [16, Lc]
    p_star = jnp.argmax(sub, axis=0)
    score = jnp.max(sub, axis=0)
    h, w = hw_rows
    wp = w // assignment.PATCH
    x = (k_star % wp) * assignment.PATCH + p_star % assignment.PATCH
    y = (k_star // wp) * assignment.PATCH + p_star // assignment.PATCH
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


def sample_rows(key, proposals: TrainProposals, gt_valid, gt_target, n_train, rows: int):
    """Fixed-size fine rows: predictions then ground-truth pads (official sampling, `jax.random`).

    Predictions: all of them if n_pred <= n_train - 200, else n_train - 200 drawn with replacement;
    pads: n_train - (predictions kept) drawn with replacement from the GT matches of the direction.
    Returns (query [rows], partner [rows], valid [rows], is_pad [rows]).
    """
    n_pred = jnp.sum(proposals.valid).astype(jnp.int32)
    n_gt = jnp.sum(gt_valid).astype(jnp.int32)
    all_pred = n_pred <= n_train - MIN_GT_PADS
    n_keep = jnp.where(all_pred, n_pred, n_train - MIN_GT_PADS)
    k1, k2 = jax.random.split(key)
    s = jnp.arange(rows, dtype=jnp.int32)
    r_pred = jax.random.randint(k1, (rows,), 0, jnp.maximum(n_pred, 1))
    r_gt = jax.random.randint(k2, (rows,), 0, jnp.maximum(n_gt, 1))
    rank = jnp.where(all_pred, s, r_pred)
    pidx = jnp.searchsorted(jnp.cumsum(proposals.valid.astype(jnp.int32)), rank + 1, side="left")
    gidx = jnp.searchsorted(jnp.cumsum(gt_valid.astype(jnp.int32)), r_gt + 1, side="left")
    lq = proposals.valid.shape[0]
    pidx = jnp.minimum(pidx, lq - 1).astype(jnp.int32)
    gidx = jnp.minimum(gidx, lq - 1).astype(jnp.int32)
    is_pred = s < n_keep
    is_pad = (~is_pred) & (s < n_train) & (n_gt > 0)
    query = jnp.where(is_pred, pidx, gidx)
    partner = jnp.where(is_pred, proposals.partner[pidx], gt_target[gidx])
    return query, partner, is_pred | is_pad, is_pad


def _pad_to(x, n, value=0):
    return jnp.pad(x, (0, n - x.shape[0]), constant_values=value)


class PairOutputs(NamedTuple):
    """Training-mode outputs of one pair (what the loss needs, plus diagnostics)."""

    cas0: jax.Array
    cas1: jax.Array
    p0: jax.Array
    p1: jax.Array
    rows: FineRows
    has_patches: jax.Array
    direction: jax.Array
    scale: jax.Array
    overlap: jax.Array
    num_proposals: jax.Array


def pair_forward(model, f8_0, f2_0, f8_1, f2_1, mask0, mask1, gt: GroundTruth, key, n_rows: int) -> PairOutputs:
    """Everything after the backbone for one pair in training mode."""
    cfg = model.cfg
    (H0, W0), (H1, W1) = mask0.shape, mask1.shape
    hw0, hw1 = (H0 // 8, W0 // 8), (H1 // 8, W1 // 8)
    l0, l1 = hw0[0] * hw0[1], hw1[0] * hw1[1]
    m0_d8, m1_d8 = mask0[::8, ::8], mask1[::8, ::8]
    m0_l0, m1_l0 = mask0[::32, ::32], mask1[::32, ::32]
    k_drop, k_rows = jax.random.split(key)
    inter = model.interact(f8_0, f8_1, m0_d8, m1_d8, key=k_drop)
    scores = assignment.coarse_scores(inter.y0, inter.y1, cfg.temperature)
    _, pred0 = assignment.covisible_patches(inter.cas0, m0_l0, cfg.cas_threshold, cfg.patch_fraction_threshold)
    _, pred1 = assignment.covisible_patches(inter.cas1, m1_l0, cfg.cas_threshold, cfg.patch_fraction_threshold)
    train0 = (pred0 | gt.patches0).reshape(-1)
    train1 = (pred1 | gt.patches1).reshape(-1)
    m0, m1 = m0_d8.reshape(-1), m1_d8.reshape(-1)
    a1 = assignment.patch_probabilities(jax.lax.stop_gradient(scores.p1), hw0)
    a0 = assignment.patch_probabilities(jax.lax.stop_gradient(scores.p0), hw1)
    s1 = assignment.overlap_score(a1, train0, m1, cfg.conf_threshold)
    s0 = assignment.overlap_score(a0, train1, m0, cfg.conf_threshold)
    direction, scale = assignment.direction_and_scale(s0, s1, cfg.max_scale)
    lq = max(l0, l1)
    c = gt.coarse

    def direction_rows(p, a, hw_rows, train_rows, col_mask, gt_valid, gt_target):
        pr = training_proposals(p, a, hw_rows, train_rows, col_mask, cfg.conf_threshold)
        props = TrainProposals(_pad_to(pr.partner, lq), _pad_to(pr.score, lq), _pad_to(pr.valid, lq, False))
        return props, _pad_to(gt_valid, lq, False), _pad_to(gt_target, lq)

    def dir1():  # image-1 cells query image 0
        return direction_rows(scores.p1, a1, hw0, train0, m1, c.valid1, c.target1)

    def dir0():  # image-0 cells query image 1
        return direction_rows(scores.p0, a0, hw1, train1, m0, c.valid0, c.target0)

    props, gt_valid, gt_target = jax.lax.cond(direction == 1, dir1, dir0)
    n_train = jnp.minimum(candidate_rows(m0_d8, m1_d8), n_rows)
    query, partner, valid, _ = sample_rows(k_rows, props, gt_valid, gt_target, n_train, n_rows)
    d1 = direction == 1
    cell0 = jnp.where(d1, partner, query)
    cell1 = jnp.where(d1, query, partner)
    fine = model.fine_module.refine(
        f2_0,
        f2_1,
        inter.y0,
        inter.y1,
        jnp.minimum(cell0, l0 - 1),
        jnp.minimum(cell1, l1 - 1),
        hw0[1],
        hw1[1],
        direction,
        scale,
        jnp.sum(valid),
        canvas_sizes=cfg.fine_canvas_sizes,
        chunk=cfg.fine_chunk,
        differentiable=True,
    )
    w_o = jnp.where(d1, hw0[1], hw1[1])
    centre = 4.0 * jnp.stack([partner % w_o, partner // w_o], -1).astype(jnp.float32)
    rows = FineRows(direction, query, centre, fine.rel, fine.std, valid)
    has = jnp.any(train0) & jnp.any(train1)
    return PairOutputs(inter.cas0, inter.cas1, scores.p0, scores.p1, rows, has, direction, scale, jnp.stack([s0, s1]), jnp.sum(props.valid))


def ground_truth_for(batch: dict, i_hw0, i_hw1, padding: str = "exclude"):
    """Per-pair ground-truth function for the geometry in `batch` (homography or depth + pose)."""
    if "H_0to1" in batch:

        def both(b, i):
            m, v = b.get(f"mask{i}"), b.get(f"valid{i}")
            return v if m is None else (m if v is None else m & v)

        def fn(b):
            return homography_ground_truth(b["H_0to1"], i_hw0, i_hw1, both(b, 0), both(b, 1), padding=padding)

        keys = ["H_0to1", "mask0", "mask1", "valid0", "valid1"]
    elif "depth0" in batch:

        def fn(b):
            m0 = b.get("mask0")
            m1 = b.get("mask1")
            return depth_ground_truth(
                i_hw0,
                i_hw1,
                b["depth0"],
                b["depth1"],
                b["K0"],
                b["K1"],
                b["T_0to1"],
                b.get("T_1to0"),
                b.get("scale0"),
                b.get("scale1"),
                b.get("size0"),
                b.get("size1"),
                None if m0 is None else m0[::8, ::8],
                None if m1 is None else m1[::8, ::8],
                padding=padding,
            )

        keys = ["depth0", "depth1", "K0", "K1", "T_0to1", "T_1to0", "scale0", "scale1", "size0", "size1", "mask0", "mask1"]
    else:
        raise KeyError("batch needs ground-truth geometry: 'H_0to1' (homography) or 'depth0'/'depth1'/'K0'/'K1'/'T_0to1'")
    return fn, [k for k in keys if k in batch]


REQUIRED = ("image0", "image1")


def check_batch(batch: dict):
    """Shape checks of a training batch; raises ValueError / KeyError naming the key."""
    for k in REQUIRED:
        if k not in batch:
            raise KeyError(f"training batch is missing '{k}'")
    b, h0, w0, c0 = batch["image0"].shape
    b1, h1, w1, c1 = batch["image1"].shape
    if b != b1 or c0 != 3 or c1 != 3:
        raise ValueError(f"image0/image1 must be [B, H, W, 3] with the same B, got {batch['image0'].shape} / {batch['image1'].shape}")
    for name, (h, w) in (("image0", (h0, w0)), ("image1", (h1, w1))):
        if h % 32 or w % 32:
            raise ValueError(f"{name} is {h}x{w}: training sizes must be multiples of 32")
    for k, shape in (("mask0", (b, h0, w0)), ("mask1", (b, h1, w1)), ("scale0", (b, 2)), ("scale1", (b, 2)), ("H_0to1", (b, 3, 3))):
        if k in batch and tuple(batch[k].shape) != shape:
            raise ValueError(f"batch['{k}'] must have shape {shape}, got {tuple(batch[k].shape)}")


def training_loss(model, batch: dict, key, *, padding: str = "exclude", remat: bool = False, pair_offset=0):
    """Mean official loss over the pairs of `batch` in training mode, and per-pair diagnostics.

    model: `AdaMatcher` in training mode (`model.train()`: BatchNorm batch statistics are used
    and the running statistics updated in place). batch: image0/image1 [B, H, W, 3] float in
    [0, 1], optional mask0/mask1 [B, H, W] bool and scale0/scale1 [B, 2], and the geometry --
    'H_0to1' [B, 3, 3] (+ valid0/valid1 [B, H, W]: pixels with content, used by the ground truth
    only) or depth0/depth1/K0/K1/T_0to1 (+ T_1to0, size0/size1) per pair.
    Returns (loss, aux) with aux['terms'] (each [B]) and aux['direction'], aux['scale'], ...
    remat: recompute the backbone and the per-pair stages in the backward pass (less memory).
    pair_offset: global index of this batch's first pair. Pair i draws its random numbers from
    fold_in(key, pair_offset + i), so a batch split over devices (shard_map / pmap) draws exactly
    what the whole batch draws on one device.
    Matmul precision: call under `jax.default_matmul_precision(model.cfg.precision)` (the training
    step does); setting it here would put NNX's BatchNorm update in another trace context.
    """
    check_batch(batch)
    im0 = batch["image0"].astype(jnp.float32)
    im1 = batch["image1"].astype(jnp.float32)
    B, H0, W0, _ = im0.shape
    _, H1, W1, _ = im1.shape
    mask0 = batch.get("mask0", jnp.ones((B, H0, W0), bool)).astype(bool)
    mask1 = batch.get("mask1", jnp.ones((B, H1, W1), bool)).astype(bool)
    sc0 = batch.get("scale0", jnp.ones((B, 2), jnp.float32))
    sc1 = batch.get("scale1", jnp.ones((B, 2), jnp.float32))
    n_rows = num_train_rows(H0 * W0 // 64, H1 * W1 // 64)
    gt_fn, gt_keys = ground_truth_for(batch, (H0, W0), (H1, W1), padding)
    gts = jax.lax.map(lambda b: gt_fn(b), {k: batch[k] for k in gt_keys})
    backbone = nnx.remat(lambda bb, x: bb(x)) if remat else (lambda bb, x: bb(x))
    if im0.shape == im1.shape:
        f8, f2 = backbone(model.backbone, jnp.concatenate([im0, im1], 0))
        f8_0, f8_1, f2_0, f2_1 = f8[:B], f8[B:], f2[:B], f2[B:]
    else:
        f8_0, f2_0 = backbone(model.backbone, im0)
        f8_1, f2_1 = backbone(model.backbone, im1)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(pair_offset + jnp.arange(B))

    def one(xs):
        a, b_, c_, d, m0, m1, s0, s1, gt, k = xs
        out = pair_forward(model, a, b_, c_, d, m0, m1, gt, k, n_rows)
        total, terms = adamatcher_loss(
            out.cas0, out.cas1, out.p0, out.p1, out.rows, gt, out.has_patches, m0[::8, ::8], m1[::8, ::8], s0, s1
        )
        diag = {"direction": out.direction, "scale": out.scale, "overlap": out.overlap, "num_proposals": out.num_proposals}
        return total, terms, diag

    # Unrolled over the (small, per-device) batch: the reverse pass of lax.map / scan over the
    # pairs measured ~14x slower on CPU (tiny preset, 2 pairs: 7.0 s vs 0.5 s for the fine stage).
    body = jax.checkpoint(one) if remat else one
    outs = [body(jax.tree.map(lambda x, i=i: x[i], (f8_0, f2_0, f8_1, f2_1, mask0, mask1, sc0, sc1, gts, keys))) for i in range(B)]
    totals, terms, diag = jax.tree.map(lambda *x: jnp.stack(x), *outs)
    return jnp.mean(totals), {"terms": terms, "ground_truth": (gts.num0, gts.num1), **diag}
