"""Training-mode forward pass and loss (spec sections 11-13), static shapes throughout: the glue
between the ground truth (`supervision`), the model's stages and the loss (`losses`). The coarse
stage is the one inference uses (`matching.assignment.coarse_stage`), with the training policy
next to it (`training_rows`: proposals over predicted + ground-truth patches, sampled rows).

Differences from inference (as the official training path):
* BatchNorm uses batch statistics (`model.train()`); both images of all pairs go through the
  backbone as one batch when their sizes agree, so under a data-sharded `jax.jit` the statistics
  are over the global batch (the official SyncBatchNorm);
* dropout 0.1 in the co-visible query decoder (an explicit PRNG key);
* co-visible patches = predicted ones plus the ground-truth ones;
* proposals are every query cell whose patch-summed probability exceeds 0.5 (no top-5 limit);
* a fixed number of fine rows: the predictions (randomly sub-sampled with replacement when too
  many) followed by ground-truth pads (at least 200), drawn with `jax.random`.

`model.cfg.assignment == "one_to_one"` trains the LoFTR ablation instead (same backbone,
interaction module and co-visibility terms): mutual-nearest-cell targets, the dual-softmax focal
loss, rows from the mutual nearest neighbours padded with ground truth, direction 0, and (with
`scale_alignment=False`) the fixed 5x5 refinement window.

The per-pair work after the backbone is unrolled over the pairs of the (per-device) batch: one
pair per device is the official setting, and the reverse pass of `lax.map` is slow on CPU.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from ..losses import FineRows, LossInputs, adamatcher_loss, one_to_one_loss
from ..matching import assignment, refinement
from ..nn.attention import DropoutMasks
from ..nn.fine import FinePair
from ..supervision import DepthView, GroundTruth, depth_ground_truth, homography_ground_truth, one_to_one_targets


class ForcedDraws(NamedTuple):
    """Recorded random draws that replace those of the training forward's key (teacher forcing:
    the training-parity tests replay the official code's dropout masks and `torch.randint` results
    through it; the training step never passes one). Per pair, batched on axis 0 in
    `training_loss`.

    dropout_keep [B, 2 images, decoder layers, 2 sites, 1, d_model] bool: the query decoder's keep
    masks (image 0's decoder first; per layer, after the self- then the cross-attention);
    pred_query / pad_rank [B, rows] int: the sampled rows (`assignment.ForcedRows`)."""

    dropout_keep: jax.Array
    pred_query: jax.Array
    pad_rank: jax.Array


class PairOutputs(NamedTuple):
    """Training-mode outputs of one pair (what the loss needs, plus diagnostics)."""

    loss: LossInputs
    direction: jax.Array
    scale: jax.Array
    overlap: jax.Array
    num_proposals: jax.Array


class PairDetails(NamedTuple):
    """The intermediate results of one pair (`training_loss(..., details=True)`): the interaction
    module's output, the coarse stage, the fine rows, the refinement and the loss's inputs."""

    interaction: object
    stage: object
    rows: object
    fine: object
    loss_inputs: LossInputs


def pair_forward(
    model, f8_0, f2_0, f8_1, f2_1, mask0, mask1, gt: GroundTruth, key, n_rows: int, *, masked: bool = True, forced=None, details=False
):
    """Everything after the backbone for one pair in training mode: the interaction module, the
    shared coarse stage on predicted + ground-truth patches, the training rows and the refinement.
    masked: the batch has image masks (the official row budget differs); forced: this pair's
    `ForcedDraws` (then `key` is not used). Returns `PairOutputs` (and `PairDetails` if details)."""
    cfg = model.cfg
    (H0, W0), (H1, W1) = mask0.shape, mask1.shape
    hw0, hw1 = (H0 // 8, W0 // 8), (H1 // 8, W1 // 8)
    l0, l1 = hw0[0] * hw0[1], hw1[0] * hw1[1]
    m0_d8, m1_d8 = mask0[::8, ::8], mask1[::8, ::8]
    m0_l0, m1_l0 = mask0[::32, ::32], mask1[::32, ::32]
    if forced is None:
        k_drop, k_rows = jax.random.split(key)
    else:
        k_drop, k_rows = DropoutMasks(forced.dropout_keep), assignment.ForcedRows(forced.pred_query, forced.pad_rank)
    inter = model.interact(f8_0, f8_1, m0_d8, m1_d8, key=k_drop)
    st = assignment.coarse_stage(
        inter.y0, inter.y1, inter.cas0, inter.cas1, m0_d8, m1_d8, m0_l0, m1_l0, cfg, extra_patches=(gt.patches0, gt.patches1)
    )
    if cfg.assignment == "one_to_one":
        gt_valid, gt_target = one_to_one_targets(gt.coarse)
        r = assignment.one_to_one_training_rows(
            st.scores, gt_valid, gt_target, m0_d8, m1_d8, k_rows, n_rows, cfg.one_to_one_threshold, masked=masked
        )
        st = st._replace(direction=r.direction)
    else:
        r = assignment.training_rows(st, gt.coarse, m0_d8, m1_d8, k_rows, n_rows, cfg, masked=masked)
    d1 = st.direction == 1
    cell0 = jnp.where(d1, r.partner, r.query)
    cell1 = jnp.where(d1, r.query, r.partner)
    fine = model.fine_module.refine(
        FinePair(f2_0, f2_1, inter.y0, inter.y1, hw0[1], hw1[1]),
        jnp.minimum(cell0, l0 - 1),
        jnp.minimum(cell1, l1 - 1),
        st.direction,
        refinement.refine_scale(st.scale, cfg),
        jnp.sum(r.valid),
        canvas_sizes=refinement.refine_canvases(cfg),
        chunk=cfg.fine_chunk,
        differentiable=True,
    )
    w_o = jnp.where(d1, hw0[1], hw1[1])
    centre = 4.0 * jnp.stack([r.partner % w_o, r.partner // w_o], -1).astype(jnp.float32)
    rows = FineRows(st.direction, r.query, centre, fine.rel, fine.std, r.valid)
    has = jnp.any(st.covis_patches0) & jnp.any(st.covis_patches1)
    overlap = jnp.stack([st.overlap0, st.overlap1])
    pred = LossInputs(
        inter.cas0, inter.cas1, st.scores.p0, st.scores.p1, rows, has, sim=st.scores.sim,
        flows0=inter.flows0, flows1=inter.flows1, covisibility=cfg.interaction == "cfi", flow_weight=cfg.aspan_flow_weight,
    )  # fmt: skip
    out = PairOutputs(pred, st.direction, st.scale, overlap, r.num_proposals)
    return (out, PairDetails(inter, st, r, fine, pred)) if details else out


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
            view0 = DepthView(b["depth0"], b["K0"], b.get("scale0"), b.get("size0"), None if m0 is None else m0[::8, ::8])
            view1 = DepthView(b["depth1"], b["K1"], b.get("scale1"), b.get("size1"), None if m1 is None else m1[::8, ::8])
            return depth_ground_truth(i_hw0, i_hw1, view0, view1, b["T_0to1"], b.get("T_1to0"), padding=padding)

        keys = ["depth0", "depth1", "K0", "K1", "T_0to1", "T_1to0", "scale0", "scale1", "size0", "size1", "mask0", "mask1"]
    else:
        raise KeyError("batch needs ground-truth geometry: 'H_0to1' (homography) or 'depth0'/'depth1'/'K0'/'K1'/'T_0to1'")
    return fn, [k for k in keys if k in batch]


REQUIRED = ("image0", "image1")
PAIR_LOOPS = ("unroll", "vmap")  # `training_loss(pairs=...)`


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


def training_loss(
    model,
    batch: dict,
    key,
    *,
    padding: str = "exclude",
    remat: bool = False,
    pair_offset=0,
    forced: ForcedDraws | None = None,
    details: bool = False,
    pairs: str = "unroll",
):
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
    forced: recorded draws replacing the key's (`ForcedDraws`, teacher forcing); details: also
    return each pair's intermediate results, aux['details'] (a list of `PairDetails`).
    pairs: how the per-pair stages run over the B pairs -- "unroll" (one copy of the program per
    pair; the fastest steps on a CPU, where the copies run on different cores) or "vmap" (one
    batched copy: compiles in about the time of one pair whatever B is, but runs slower on a CPU;
    the same loss and gradients to float32 rounding). Measured on the tiny smoke step at 256 px,
    2-core AMD EPYC, LLVM level 0: batch 2 compile 46.0 -> 20.9 s, step 2.0 -> 2.3-2.6 s; batch 4
    compile 112.7 -> 25.3 s, step 4.9 -> 7.5 s (docs/history/measurement_log.md).
    Matmul precision: call under `jax.default_matmul_precision(model.cfg.precision)` (the training
    step does); setting it here would put NNX's BatchNorm update in another trace context.
    """
    if pairs not in PAIR_LOOPS:
        raise ValueError(f"pairs must be one of {', '.join(PAIR_LOOPS)}, got {pairs!r}")
    if details and pairs != "unroll":
        raise ValueError("training_loss(details=True) returns each pair's details: it needs pairs='unroll'")
    check_batch(batch)
    im0 = batch["image0"].astype(jnp.float32)
    im1 = batch["image1"].astype(jnp.float32)
    B, H0, W0, _ = im0.shape
    _, H1, W1, _ = im1.shape
    # the official row budget differs without masks (ScanNet's all-ones masks: equal sizes, same budget)
    masked = "mask0" in batch or "mask1" in batch
    mask0 = batch.get("mask0", jnp.ones((B, H0, W0), bool)).astype(bool)
    mask1 = batch.get("mask1", jnp.ones((B, H1, W1), bool)).astype(bool)
    sc0 = batch.get("scale0", jnp.ones((B, 2), jnp.float32))
    sc1 = batch.get("scale1", jnp.ones((B, 2), jnp.float32))
    n_rows = assignment.num_train_rows(H0 * W0 // 64, H1 * W1 // 64)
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
    loss_fn = one_to_one_loss if model.cfg.assignment == "one_to_one" else adamatcher_loss

    def one(xs, f):
        a, b_, c_, d, m0, m1, s0, s1, gt, k = xs
        out = pair_forward(model, a, b_, c_, d, m0, m1, gt, k, n_rows, masked=masked, forced=f, details=details)
        out, extra = out if details else (out, None)
        total, terms = loss_fn(out.loss, gt, m0[::8, ::8], m1[::8, ::8], s0, s1)
        diag = {"direction": out.direction, "scale": out.scale, "overlap": out.overlap, "num_proposals": out.num_proposals}
        return total, terms, diag, extra

    # Unrolled over the (small, per-device) batch: the reverse pass of lax.map / scan over the
    # pairs measured ~14x slower on CPU (tiny preset, 2 pairs: 7.0 s vs 0.5 s for the fine stage).
    body = jax.checkpoint(one) if remat else one
    pick = lambda t, i: jax.tree.map(lambda x: x[i], t)  # noqa: E731
    xs = (f8_0, f2_0, f8_1, f2_1, mask0, mask1, sc0, sc1, gts, keys)
    if pairs == "vmap":
        totals, terms, diag = jax.vmap(lambda a, f: body(a, f)[:3])(xs, forced)
    else:
        outs = [body(pick(xs, i), None if forced is None else pick(forced, i)) for i in range(B)]
        totals, terms, diag = jax.tree.map(lambda *x: jnp.stack(x), *[o[:3] for o in outs])
    aux = {"terms": terms, "ground_truth": (gts.num0, gts.num1), **diag}
    if details:
        aux["details"] = [o[3] for o in outs]
    return jnp.mean(totals), aux
