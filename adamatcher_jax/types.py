"""Result pytrees. Coordinates are (x, y) pixels of the original (unresized) images, OpenCV
convention: (0, 0) is the centre of the top-left pixel. A coarse match sits at the top-left
corner of its 8x8 cell (8x, 8y), as in the official code; the refined side moves by up to 4 px.
"""

from __future__ import annotations

from typing import NamedTuple

import jax


class Matches(NamedTuple):
    """Matches of one pair in `K = max_matches` fixed slots (valid ones first, most confident first).

    keypoints0, keypoints1 [K, 2] float32: matched points in image 0 / image 1 (0 where invalid).
    confidence [K] float32: coarse match probability (> 0.5 when valid, 0 otherwise).
    valid [K] bool: slot holds a match; a valid slot never holds NaN.
    std [K] float32: spread of the refinement heatmap (sum of x and y standard deviations, in
        units of half the 5x5 window); small = confident refinement.
    cell0, cell1 [K] int32: 1/8-grid cell indices (y * w + x) of the match, -1 where invalid.
    num_proposals [] int32: proposals before truncation to K slots.
    truncated [] bool: more proposals than slots (the least confident were dropped).
    direction [] int32: 1 if image-1 cells were matched into image 0 (image 1 at larger scale).
    scale [] float32: estimated scale between the images, in [1, max_scale].
    overlap_scores [2] float32: (s0, s1), cells captured per matched patch in each direction.
    covisibility0 [H0/8, W0/8], covisibility1 [H1/8, W1/8] float32: co-visibility probabilities.
    """

    keypoints0: jax.Array
    keypoints1: jax.Array
    confidence: jax.Array
    valid: jax.Array
    std: jax.Array
    cell0: jax.Array
    cell1: jax.Array
    num_proposals: jax.Array
    truncated: jax.Array
    direction: jax.Array
    scale: jax.Array
    overlap_scores: jax.Array
    covisibility0: jax.Array
    covisibility1: jax.Array


class Features(NamedTuple):
    """Backbone outputs of one pair: f8 [H/8, W/8, 256] and f2 [H/2, W/2, 128] per image."""

    f8_0: jax.Array
    f2_0: jax.Array
    f8_1: jax.Array
    f2_1: jax.Array


class Intermediates(NamedTuple):
    """Everything between input and `Matches`, for inspection (see notebooks/02)."""

    features: Features
    interaction: object  # nn.interaction.InteractionOutput
    coarse: object  # matching.assignment.CoarseResult
    slots: object  # matching.assignment.Proposals of the K slots
    fine: object  # nn.fine.FineOutput
