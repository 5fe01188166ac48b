"""The AdaMatcher model (NNX): backbone -> feature interaction -> adaptive assignment ->
scale-aligned refinement, for one image pair with static shapes.

`AdaMatcher.__call__` works on one pair (no batch axis); use `adamatcher_jax.functional` for a
pure (variables, images) -> Matches function that jits, vmaps over pairs and differentiates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ..config import DF, AdaMatcherConfig
from ..matching import assignment, refinement
from ..matching.position import sine_position_table
from ..types import Features, Intermediates, Matches
from .backbone import ResNetFPN
from .fine import FineModule, FinePair
from .interaction import FeatureInteraction, LoFTRInteraction
from .layers import compute_dtype


def check_image(name: str, image, mask=None, scale=None):
    """Shape/dtype checks of the low-level API; raises ValueError naming the problem."""
    shape = getattr(image, "shape", None)
    if shape is None or len(shape) != 3:
        raise ValueError(f"{name} must be an [H, W, 3] RGB array, got shape {shape}")
    h, w, c = shape
    if c != 3:
        raise ValueError(f"{name} must have 3 channels (RGB) in the last axis, got shape {tuple(shape)}")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise ValueError(f"{name} must be floating point in [0, 1] (uint8 / 255), got dtype {image.dtype}")
    if h % DF or w % DF or h == 0 or w == 0:
        raise ValueError(
            f"{name} is {h}x{w}; height and width must be positive multiples of {DF} at this level "
            "(use adamatcher_jax.match_images, which pads or resizes)"
        )
    if mask is not None and tuple(mask.shape) != (h, w):
        raise ValueError(f"mask for {name} must have shape {(h, w)}, got {tuple(mask.shape)}")
    if scale is not None and tuple(jnp.shape(scale)) != (2,):
        raise ValueError(f"scale for {name} must have shape (2,) = (sx, sy), got {tuple(jnp.shape(scale))}")


class AdaMatcher(nnx.Module):
    def __init__(self, cfg: AdaMatcherConfig | None = None, *, rngs: nnx.Rngs | None = None):
        cfg = cfg or AdaMatcherConfig()
        rngs = rngs or nnx.Rngs(0)
        self.cfg = cfg
        with compute_dtype(None if cfg.compute_dtype == "float32" else jnp.dtype(cfg.compute_dtype)):
            self.backbone = ResNetFPN(cfg.initial_dim, cfg.block_dims, rngs=rngs)
            opts = cfg.attention_options
            aspan = cfg.aspan_options if cfg.attention == "aspan" else None
            if cfg.interaction == "loftr":
                self.feature_interaction = LoFTRInteraction(cfg.d_model, cfg.nhead, rngs=rngs, attention=opts, aspan=aspan)
            else:
                self.feature_interaction = FeatureInteraction(
                    cfg.d_model, cfg.nhead, cfg.num_decoder_layers, rngs=rngs, attention=opts, aspan=aspan
                )
            self.fine_module = FineModule(cfg.d_model, cfg.d_fine, cfg.nhead, cfg.fine_groups, rngs=rngs)

    # ---------------------------------------------------------------- stages
    def features(self, image0, image1) -> Features:
        """Backbone on both images (batched together when the sizes agree)."""
        if image0.shape == image1.shape:
            f8, f2 = self.backbone(jnp.stack([image0, image1]))
            return Features(f8[0], f2[0], f8[1], f2[1])
        f8_0, f2_0 = self.backbone(image0[None])
        f8_1, f2_1 = self.backbone(image1[None])
        return Features(f8_0[0], f2_0[0], f8_1[0], f2_1[0])

    def interact(self, f8_0, f8_1, mask0_d8, mask1_d8, key=None):
        h0, w0, c = f8_0.shape
        h1, w1, _ = f8_1.shape
        x0 = (f8_0 + sine_position_table(h0, w0, c)).reshape(h0 * w0, c)
        x1 = (f8_1 + sine_position_table(h1, w1, c)).reshape(h1 * w1, c)
        return self.feature_interaction(x0, x1, (h0, w0), (h1, w1), mask0_d8.reshape(-1), mask1_d8.reshape(-1), key)

    def covisibility_features(self, f8_0, f8_1, mask0=None, mask1=None):
        """The co-visibility maps of a pair from `image_features`' coarse features: (cas0
        [H0/8, W0/8], cas1 [H1/8, W1/8]), each cell's probability of being seen in the other image,
        as `__call__` computes them, at the cost of the interaction's first two stages (no stage 3,
        assignment or refinement). mask0/1 [H, W] bool: the images' valid pixels (None = all).
        Needs the co-visibility decoder (`interaction="cfi"`)."""
        if not isinstance(self.feature_interaction, FeatureInteraction):
            raise ValueError("covisibility needs a model with the co-visibility decoder (interaction='cfi'); this one predicts none")
        h0, w0, c = f8_0.shape
        h1, w1, _ = f8_1.shape
        m0 = jnp.ones((h0, w0), bool) if mask0 is None else jnp.asarray(mask0, bool)[::8, ::8]
        m1 = jnp.ones((h1, w1), bool) if mask1 is None else jnp.asarray(mask1, bool)[::8, ::8]
        x0 = (f8_0 + sine_position_table(h0, w0, c)).reshape(h0 * w0, c)
        x1 = (f8_1 + sine_position_table(h1, w1, c)).reshape(h1 * w1, c)
        with jax.default_matmul_precision(self.cfg.precision):
            return self.feature_interaction.covisibility(x0, x1, (h0, w0), (h1, w1), m0.reshape(-1), m1.reshape(-1))

    def refine_slots(self, feats, inter, coarse, slots, num, widths, *, differentiable=False, batch_axis=None):
        """The fine stage at inference: refine the selected slots (the first min(num, K) valid) in
        the window of the estimated scale (or the fixed one without scale alignment)."""
        cfg = self.cfg
        return self.fine_module.refine(
            FinePair(feats.f2_0, feats.f2_1, inter.y0, inter.y1, *widths),
            slots.cell0,
            slots.cell1,
            coarse.direction,
            refinement.refine_scale(coarse.scale, cfg),
            jnp.minimum(num, slots.valid.shape[0]),
            canvas_sizes=refinement.refine_canvases(cfg),
            chunk=cfg.fine_chunk,
            differentiable=differentiable,
            batch_axis=batch_axis,
        )

    # ---------------------------------------------------------------- forward
    def __call__(
        self,
        image0,
        image1,
        mask0=None,
        mask1=None,
        scale0=None,
        scale1=None,
        *,
        differentiable: bool = False,
        return_intermediates: bool = False,
        batch_axis: str | None = None,
    ):
        """Match one pair.

        image0 [H0, W0, 3], image1 [H1, W1, 3]: RGB float in [0, 1], sides multiples of 32.
        mask0/1 [H, W] bool: valid pixels of padded images (None = all valid).
        scale0/1 [2]: (w_orig / w_input, h_orig / h_input) to express keypoints in original pixels.
        differentiable: refine every slot in one static pass (reverse-mode differentiable)
            instead of the inference loop that skips empty chunks.
        batch_axis: the axis name of an enclosing `jax.vmap(..., axis_name=...)` over pairs: the
            refinement then runs on one canvas for the whole batch (the largest any pair needs; a
            larger canvas is exact, masked to each pair's window) instead of evaluating every
            canvas per pair, which is what vmap makes of a per-pair `lax.switch`.
        Returns `Matches` (and `Intermediates` if return_intermediates).
        """
        cfg = self.cfg
        check_image("image0", image0, mask0, scale0)
        check_image("image1", image1, mask1, scale1)
        with jax.default_matmul_precision(cfg.precision):
            return self._forward(image0, image1, mask0, mask1, scale0, scale1, differentiable, return_intermediates, batch_axis)

    def _forward(self, image0, image1, mask0, mask1, scale0, scale1, differentiable, return_intermediates, batch_axis=None):
        image0 = image0.astype(jnp.float32)
        image1 = image1.astype(jnp.float32)
        feats = self.features(image0, image1)
        return self._pair_stages(feats, mask0, mask1, scale0, scale1, differentiable, return_intermediates, batch_axis)

    # ------------------------------------------------- features once per image
    def image_features(self, image):
        """The backbone on one image [H, W, 3] (sides multiples of 32): (f8 [H/8, W/8, d_model],
        f2 [H/2, W/2, d_fine]). Features belong to one image, so a matcher of many pairs computes
        them once per image and runs only `match_features` per pair."""
        check_image("image", image)
        with jax.default_matmul_precision(self.cfg.precision):
            f8, f2 = self.backbone(image.astype(jnp.float32)[None])
        return f8[0], f2[0]

    def match_features(self, f8_0, f2_0, f8_1, f2_1, mask0=None, mask1=None, scale0=None, scale1=None, *, batch_axis=None):
        """Everything after the backbone for one pair of `image_features` outputs: the same
        interaction, assignment and refinement as `__call__`, returning `Matches`."""
        if f2_0.shape[:2] != (4 * f8_0.shape[0], 4 * f8_0.shape[1]) or f2_1.shape[:2] != (4 * f8_1.shape[0], 4 * f8_1.shape[1]):
            raise ValueError(f"match_features: f2 must be 4x f8 per side, got {f8_0.shape} / {f2_0.shape} and {f8_1.shape} / {f2_1.shape}")
        feats = Features(f8_0, f2_0, f8_1, f2_1)
        with jax.default_matmul_precision(self.cfg.precision):
            return self._pair_stages(feats, mask0, mask1, scale0, scale1, False, False, batch_axis)

    def _pair_stages(self, feats: Features, mask0, mask1, scale0, scale1, differentiable, return_intermediates, batch_axis=None):
        cfg = self.cfg
        (H0, W0), (H1, W1) = (8 * feats.f8_0.shape[0], 8 * feats.f8_0.shape[1]), (8 * feats.f8_1.shape[0], 8 * feats.f8_1.shape[1])
        mask0 = jnp.ones((H0, W0), bool) if mask0 is None else jnp.asarray(mask0, bool)
        mask1 = jnp.ones((H1, W1), bool) if mask1 is None else jnp.asarray(mask1, bool)
        scale0 = jnp.ones((2,), jnp.float32) if scale0 is None else jnp.asarray(scale0, jnp.float32)
        scale1 = jnp.ones((2,), jnp.float32) if scale1 is None else jnp.asarray(scale1, jnp.float32)
        m0_d8, m1_d8 = mask0[::8, ::8], mask1[::8, ::8]  # nearest: mask[8y, 8x]
        m0_l0, m1_l0 = mask0[::32, ::32], mask1[::32, ::32]

        inter = self.interact(feats.f8_0, feats.f8_1, m0_d8, m1_d8)
        coarse = assignment.coarse_assignment(inter.y0, inter.y1, inter.cas0, inter.cas1, m0_d8, m1_d8, m0_l0, m1_l0, cfg)
        slots, num = assignment.select_slots(coarse.proposals, cfg.max_matches)
        w0, w1 = W0 // 8, W1 // 8
        fine = self.refine_slots(feats, inter, coarse, slots, num, (w0, w1), differentiable=differentiable, batch_axis=batch_axis)
        stages = Intermediates(feats, inter, coarse, slots, fine)
        matches = assemble_matches(stages, num, (w0, w1), (scale0, scale1), cfg.max_matches)
        if return_intermediates:
            return matches, stages
        return matches


def cell_xy(cells, w: int):
    return jnp.stack([cells % w, cells // w], axis=-1).astype(jnp.float32)


def assemble_matches(stages: Intermediates, num, widths: tuple[int, int], scales, max_matches: int) -> Matches:
    """Final keypoints (spec section 10): the query keeps 8 * cell, the refined side gets
    (4 * cell + 2 * rel) * 2, both times scale0/1; padded to `max_matches` slots.

    stages: the pair's stage results (slots, fine, coarse, interaction); num: number of proposals;
    widths: the 1/8 grid widths (w0, w1); scales: (scale0, scale1), each [2] (x, y).
    """
    slots, fine, coarse, inter = stages.slots, stages.fine, stages.coarse, stages.interaction
    (w0, w1), (scale0, scale1) = widths, scales
    d1 = coarse.direction == 1
    p0 = cell_xy(slots.cell0, w0)
    p1 = cell_xy(slots.cell1, w1)
    ref0 = (4.0 * p0 + 2.0 * fine.rel) * 2.0
    ref1 = (4.0 * p1 + 2.0 * fine.rel) * 2.0
    k0 = jnp.where(d1, ref0, 8.0 * p0) * scale0
    k1 = jnp.where(d1, 8.0 * p1, ref1) * scale1
    valid = slots.valid & jnp.all(jnp.isfinite(k0), -1) & jnp.all(jnp.isfinite(k1), -1)
    valid = valid & jnp.isfinite(fine.std) & jnp.isfinite(slots.score)
    v2 = valid[:, None]
    pad = max_matches - valid.shape[0]

    def fit(x, fill=0):
        return jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1), constant_values=fill) if pad > 0 else x

    return Matches(
        keypoints0=fit(jnp.where(v2, k0, 0.0)),
        keypoints1=fit(jnp.where(v2, k1, 0.0)),
        confidence=fit(jnp.where(valid, slots.score, 0.0)),
        valid=fit(valid, False),
        std=fit(jnp.where(valid, fine.std, 0.0)),
        cell0=fit(jnp.where(valid, slots.cell0, -1), -1),
        cell1=fit(jnp.where(valid, slots.cell1, -1), -1),
        num_proposals=num,
        truncated=num > valid.shape[0],
        direction=coarse.direction,
        scale=coarse.scale,
        overlap_scores=jnp.stack([coarse.overlap0, coarse.overlap1]),
        covisibility0=inter.cas0,
        covisibility1=inter.cas1,
    )
