"""Model configuration: one frozen dataclass whose defaults are the released outdoor model.

Presets are plain functions (`outdoor`, `tiny`); override fields with `dataclasses.replace`.
Every constant the official code hard-codes is a field here, with the official value as default
(spec sections 1, 7-9).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

DF = 32  # image sides must be multiples of the 1/32 patch size
PATCH = 4  # 1/8 cells per 1/32 patch side (RESOLUTION 32 / 8)


@dataclass(frozen=True)
class AdaMatcherConfig:
    # --- backbone (ResNet-FPN, spec section 4) ---
    initial_dim: int = 128  # stem width (conv1 7x7/2)
    block_dims: tuple[int, int, int] = (128, 196, 256)  # widths of layer1/2/3 (1/2, 1/4, 1/8)
    # --- feature interaction (FICAS / CFI, spec sections 5-7) ---
    d_model: int = 256  # coarse token width (= block_dims[2])
    nhead: int = 8  # heads of every attention layer (coarse and fine)
    num_decoder_layers: int = 2  # co-visible query decoder depth
    pe_max_shape: tuple[int, int] = (512, 512)  # positional-encoding table at 1/8 (images <= 4096 px)
    # attention of the interaction module's self / cross layers between the two token grids:
    # "linear" (official), "full" (softmax, jax.nn.dot_product_attention), "quadtree" (QuadTree-B,
    # Tang et al. 2022) or "aspan" (ASpanFormer's global-local span, Chen et al. 2022); see
    # docs/ATTENTION.md. Only "linear" has official weights.
    attention: str = "linear"
    # "cfi": the co-visible feature interaction (AdaMatcher); "loftr": LoFTR's four (self, cross)
    # layer pairs without the co-visibility decoder, every valid cell counting as co-visible (the
    # ablation's baseline row; no co-visibility loss terms)
    interaction: str = "cfi"
    quadtree_topk: tuple[int, ...] = (16, 8)  # keys kept per pyramid level, coarsest first (levels = len + 1)
    # ASpanFormer (`nn.aspanformer`): global attention at 1/ds of the 1/8 grid with
    # ds = int(side / aspan_coarsest) per axis (its COARSEST_LEVEL; the largest divisor of the side
    # not above it where it does not divide, and at least 1); each 2x2 query block reads
    # aspan_samples^2 samples around its flow, spread by sigma = radius * exp(log_var / 2) cells
    aspan_coarsest: tuple[int, int] = (26, 26)
    aspan_samples: int = 8
    aspan_radius: float = 5.0  # ASpanFormer's radius_scale
    # "fixed": local-level messages written back to their own cells; "released": in the 2x2-block
    # order the released code leaves them in (reproduces its outputs)
    aspan_block_order: str = "fixed"
    # weight of the flow loss (per span layer, summed): the released ASpanFormer code applies its
    # FLOW_WEIGHT 0.1 twice (in the worker and on the sum), 0.01 in effect
    aspan_flow_weight: float = 0.01
    # --- coarse adaptive assignment (spec section 8) ---
    temperature: float = 0.1  # similarity temperature: sim = <f0, f1> / d_model / temperature
    cas_threshold: float = 0.2  # a 1/8 cell is co-visible if cas > this
    patch_fraction_threshold: float = 0.2  # a 1/32 patch is co-visible if (#co-visible cells)/16 > this
    conf_threshold: float = 0.5  # overlap-score counting threshold on patch-summed probabilities
    inference_conf_threshold: float = 0.5  # proposal threshold on the cell probability
    patch_limit: int = 5  # many-to-one: each cell keeps at most this many partners (top-k)
    max_scale: float = 5.0  # clamp of the estimated scale between the images
    # "adaptive" (AdaMatcher) or "one_to_one": LoFTR-style mutual nearest neighbours of the dual
    # softmax P1 * P0^T above `one_to_one_threshold` (ablation of adaptive assignment; image-0 cells
    # query, image-1 points are refined). Training follows the choice: many-to-one targets and loss,
    # or LoFTR's mutual-nearest-cell targets with the focal loss on the dual softmax.
    assignment: str = "adaptive"
    one_to_one_threshold: float = 0.2
    # refine in a window scaled by the estimated scale (AdaMatcher's scale-aligned refinement); False:
    # the fixed 5x5 window of LoFTR (the one-to-one ablation)
    scale_alignment: bool = True
    # --- fine refinement (spec section 9) ---
    d_fine: int = 128  # 1/2-resolution feature width (= block_dims[0])
    fine_groups: int = 32  # GroupNorm groups of the heatmap head
    # --- static-shape execution (ours; no effect on the numbers) ---
    max_matches: int = 4096  # match slots per pair; the most confident proposals are kept
    # Heatmap canvas sizes: the refinement resamples the 5x5 window to nW = floor(5*scale) in [5, 25]
    # samples (data dependent); it runs on the smallest canvas >= nW with masks, so the result is exact
    # for every scale and the cost follows the scale. Must start at 5 and reach floor(5*max_scale).
    fine_canvas_sizes: tuple[int, ...] = (5, 6, 7, 9, 12, 16, 20, 25)
    fine_chunk: int = 128  # matches refined per step of the inference loop (only chunks holding
    # valid matches are computed, so up to chunk - 1 padding slots are refined); the differentiable
    # path refines every slot at once. Bitwise the same matches for any chunk; 128 instead of 512:
    # outdoor forward 2-5 % faster at 480x640 to 832x832 (docs/history/measurement_log.md, 2026-12-20).
    precision: str = "highest"  # jax.default_matmul_precision for every matmul/conv (parity needs f32)
    # "float32" (parity) or "bfloat16": convolutions, linear layers and norms compute in bf16
    # (parameters and BatchNorm statistics stay float32); similarities, softmaxes, the co-visibility
    # sigmoid, GroupNorm statistics, the heatmap expectation and the losses stay float32
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.d_model != self.block_dims[2]:
            raise ValueError(f"d_model ({self.d_model}) must equal block_dims[2] ({self.block_dims[2]})")
        if self.d_fine != self.block_dims[0]:
            raise ValueError(f"d_fine ({self.d_fine}) must equal block_dims[0] ({self.block_dims[0]})")
        if self.d_model % self.nhead or self.d_fine % self.nhead:
            raise ValueError("d_model and d_fine must be divisible by nhead")
        if self.d_fine % self.fine_groups:
            raise ValueError("d_fine must be divisible by fine_groups")
        sizes = tuple(self.fine_canvas_sizes)
        if not sizes or sizes[0] != 5 or list(sizes) != sorted(set(sizes)):
            raise ValueError(f"fine_canvas_sizes must be increasing and start at 5, got {sizes}")
        if sizes[-1] < int(5 * self.max_scale):
            raise ValueError(f"fine_canvas_sizes must reach floor(5*max_scale) = {int(5 * self.max_scale)}, got {sizes}")
        if self.assignment not in ("adaptive", "one_to_one"):
            raise ValueError(f"assignment must be 'adaptive' or 'one_to_one', got {self.assignment!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.attention not in ("linear", "full", "quadtree", "aspan"):
            raise ValueError(f"attention must be 'linear', 'full', 'quadtree' or 'aspan', got {self.attention!r}")
        if self.interaction not in ("cfi", "loftr"):
            raise ValueError(f"interaction must be 'cfi' or 'loftr', got {self.interaction!r}")
        topk = tuple(self.quadtree_topk)
        if not topk or any(not isinstance(k, int) or k < 1 for k in topk):
            raise ValueError(f"quadtree_topk must be whole numbers >= 1 (coarsest level first), got {self.quadtree_topk!r}")
        if self.aspan_samples < 1:
            raise ValueError(f"aspan_samples must be >= 1, got {self.aspan_samples}")
        if len(tuple(self.aspan_coarsest)) != 2 or any(not isinstance(c, int) or c < 1 for c in self.aspan_coarsest):
            raise ValueError(f"aspan_coarsest must be two whole numbers >= 1 (rows, columns), got {self.aspan_coarsest!r}")
        if self.aspan_block_order not in ("fixed", "released"):
            raise ValueError(f"aspan_block_order must be 'fixed' or 'released', got {self.aspan_block_order!r}")
        for name in ("max_matches", "fine_chunk"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {getattr(self, name)!r}")

    @property
    def attention_options(self):
        from .nn.attention import AttentionOptions

        return AttentionOptions(self.attention, tuple(self.quadtree_topk))

    @property
    def aspan_options(self):
        from .nn.aspanformer import ASpanOptions

        return ASpanOptions((2, int(self.aspan_samples)), float(self.aspan_radius), self.aspan_block_order, tuple(self.aspan_coarsest))

    @property
    def cas_hidden(self) -> int:
        return self.d_model // 2

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AdaMatcherConfig:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if {"aspan_pool", "aspan_group"} & set(unknown):
            raise ValueError(
                "this config is of the earlier 'aspan' attention (aspan_pool / aspan_group), whose layers differ from "
                "ASpanFormer's; 'aspan' now computes what ASpanFormer's released code does and those weights do not load"
            )
        if unknown:
            raise ValueError(f"unknown AdaMatcherConfig keys: {unknown}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


def outdoor(**overrides) -> AdaMatcherConfig:
    """The released outdoor model (`configs/loftr/outdoor/loftr_ds_dense.py`)."""
    return dataclasses.replace(AdaMatcherConfig(), **overrides)


def tiny(**overrides) -> AdaMatcherConfig:
    """A small network with the same structure, for tests and quick experiments."""
    base = AdaMatcherConfig(
        initial_dim=16,
        block_dims=(16, 24, 32),
        d_model=32,
        nhead=4,
        d_fine=16,
        fine_groups=4,
        max_matches=512,
        fine_chunk=128,
        fine_canvas_sizes=(5, 12, 25),  # fewer canvases: faster compiles, same results
    )
    return dataclasses.replace(base, **overrides)


def small(**overrides) -> AdaMatcherConfig:
    """Between tiny and outdoor (about 4x tiny's parameters): the CPU-trainable middle size."""
    base = AdaMatcherConfig(
        initial_dim=32,
        block_dims=(32, 48, 64),
        d_model=64,
        nhead=4,
        d_fine=32,
        fine_groups=8,
        max_matches=1024,
        fine_chunk=256,
        fine_canvas_sizes=(5, 12, 25),
    )
    return dataclasses.replace(base, **overrides)


PRESETS = {"outdoor": outdoor, "small": small, "tiny": tiny}
