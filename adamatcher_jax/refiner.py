"""AdaMatcher as a refinement stage for another matcher's matches (the paper's SP+SG+Ada).

Another matcher (SIFT, SuperPoint + SuperGlue / LightGlue, ...) gives either matched keypoint
pairs, or keypoints of both images with a score matrix. In the second form the paper's adaptive
assignment replaces mutual nearest neighbours: row matches (every image-0 keypoint with its best
image-1 partner) and column matches (every image-1 keypoint with its best image-0 partner) are
taken separately above a threshold (`matches_from_scores`), so one keypoint can take several
partners. Each match is then refined by AdaMatcher's own scale-aligned refinement
(`nn.fine.FineModule.refine`, the same windows, window attention, heatmap expectation and std):
the keypoint of the larger-scale image (the matcher's query side) stays, the other moves to the
expectation of its heatmap in a window sized by the scale between the images. The scale comes
from the matches themselves (`scale_from_matches`) or from AdaMatcher's coarse stage.

`refine_matches` is the pure function (static shapes: N match slots with a valid mask; jit, vmap,
grad: the refined keypoints are differentiable with respect to the input keypoints); `Refiner`
wraps it for paths / arrays in original pixels, with input checks and one compile per size.
Fed the matcher's own coarse matches (keypoints 8 * cell) with the coarse stage's scale, it gives
the matcher's own refined keypoints.
"""

from __future__ import annotations

import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import io, xla_options
from .matching import assignment, refinement
from .nn.fine import FinePair
from .nn.model import AdaMatcher, check_image

SCALE_SOURCES = ("matches", "coarse")
MIN_SPREAD = 8.0  # px: match pairs closer than this in image 0 do not vote for the scale


class RefinedMatches(NamedTuple):
    """N slots (the input matches, or N0 + N1 from a score matrix), in original pixels.

    keypoints0, keypoints1 [N, 2]; std [N] (the heatmap's spread, as `Matches.std`); valid [N];
    index0, index1 [N] int32: the input keypoints of each slot (-1 where invalid); refined [N] int32:
    which image's keypoint was moved (1 - direction: 0 means image 0 was refined); direction [],
    scale []: the matcher's convention (direction 1: image 1 is the larger-scale image and image 0
    is refined; scale >= 1 sizes the window)."""

    keypoints0: jax.Array
    keypoints1: jax.Array
    std: jax.Array
    valid: jax.Array
    index0: jax.Array
    index1: jax.Array
    direction: jax.Array
    scale: jax.Array


def matches_from_scores(scores, threshold: float, valid0=None, valid1=None):
    """The paper's adaptive assignment of another matcher's score matrix [N0, N1].

    Row matches (i, argmax_j s[i, j]) and column matches (argmax_i s[i, j], j) are taken
    separately where the maximum exceeds `threshold`; a pair that is both (mutual) is kept once,
    as a row match. Returns (index0, index1, valid), each [N0 + N1]: slots 0..N0-1 the row matches,
    then the column matches. valid0 [N0] / valid1 [N1]: keypoints to use (default all)."""
    n0, n1 = scores.shape
    v0 = jnp.ones((n0,), bool) if valid0 is None else jnp.asarray(valid0, bool)
    v1 = jnp.ones((n1,), bool) if valid1 is None else jnp.asarray(valid1, bool)
    s = jnp.where(v0[:, None] & v1[None, :] & jnp.isfinite(scores), scores, -jnp.inf)
    j = jnp.argmax(s, axis=1).astype(jnp.int32)
    i = jnp.argmax(s, axis=0).astype(jnp.int32)
    row_ok = jnp.max(s, axis=1) > threshold
    col_ok = jnp.max(s, axis=0) > threshold
    mutual = row_ok[i] & (j[i] == jnp.arange(n1))
    return (
        jnp.concatenate([jnp.arange(n0, dtype=jnp.int32), i]),
        jnp.concatenate([j, jnp.arange(n1, dtype=jnp.int32)]),
        jnp.concatenate([row_ok, col_ok & ~mutual]),
    )


def scale_from_matches(k0, k1, valid, max_scale: float):
    """(direction, scale) from matched keypoints [N, 2] (valid [N]).

    r = exp(median over match pairs (a, b) with |k0_a - k0_b| >= 8 px of log(|k1_a - k1_b| /
    |k0_a - k0_b|)): how much larger the content appears in image 1. Direction 1 iff r > 1, scale =
    clamp(max(r, 1 / r), 1, max_scale), the convention of `assignment.direction_and_scale`. Without
    two such matches: direction 0, scale 1. Not differentiated (it picks a window size)."""
    k0, k1 = jax.lax.stop_gradient(k0), jax.lax.stop_gradient(k1)
    d0 = jnp.linalg.norm(k0[:, None] - k0[None], axis=-1)
    d1 = jnp.linalg.norm(k1[:, None] - k1[None], axis=-1)
    n = k0.shape[0]
    pair = valid[:, None] & valid[None, :] & (jnp.arange(n)[:, None] < jnp.arange(n)[None, :]) & (d0 >= MIN_SPREAD) & (d1 > 0)
    logr = jnp.where(pair, jnp.log(jnp.where(pair, d1, 1.0)) - jnp.log(jnp.where(pair, d0, 1.0)), jnp.nan)
    med = jnp.nanmedian(logr.reshape(-1)) if n > 1 else jnp.float32(jnp.nan)
    ok = jnp.isfinite(med)
    med = jnp.where(ok, med, 0.0)
    direction = (med > 0).astype(jnp.int32)
    scale = jnp.clip(jnp.exp(jnp.abs(med)), 1.0, max_scale).astype(jnp.float32)
    return direction, scale


def _cells(k, hw8):
    """Nearest 1/8 grid point of keypoints [N, 2] in input pixels -> row-major cell [N]."""
    h, w = hw8
    x = jnp.clip(jnp.round(k[:, 0] / 8.0), 0, w - 1).astype(jnp.int32)
    y = jnp.clip(jnp.round(k[:, 1] / 8.0), 0, h - 1).astype(jnp.int32)
    return y * w + x


def refine_matches(
    model: AdaMatcher,
    image0,
    image1,
    keypoints0,
    keypoints1,
    valid=None,
    *,
    mask0=None,
    mask1=None,
    scale0=None,
    scale1=None,
    scale_from: str = "matches",
    differentiable: bool = False,
) -> RefinedMatches:
    """Refine N matched keypoints with AdaMatcher's refinement (pure; jit / vmap / grad).

    image0/1 [H, W, 3] float in [0, 1], sides multiples of 32 (the model input); keypoints0/1
    [N, 2] (x, y) in input pixels, slot n matching keypoints0[n] with keypoints1[n]; valid [N]
    (default all; a slot outside its image or not finite is invalid). scale0/1 [2]: input ->
    original pixels for the outputs. scale_from: "matches" (`scale_from_matches`) or "coarse"
    (AdaMatcher's coarse stage on the two images). differentiable: refine every slot in one static
    pass (reverse mode); else only the chunks holding valid slots."""
    cfg = model.cfg
    if scale_from not in SCALE_SOURCES:
        raise ValueError(f"scale_from must be one of {', '.join(SCALE_SOURCES)}, got {scale_from!r}")
    check_image("image0", image0, mask0, scale0)
    check_image("image1", image1, mask1, scale1)
    n = keypoints0.shape[0]
    if keypoints0.shape != (n, 2) or keypoints1.shape != (n, 2):
        raise ValueError(f"keypoints0 / keypoints1 must both be [N, 2], got {keypoints0.shape} / {keypoints1.shape}")
    (H0, W0), (H1, W1) = image0.shape[:2], image1.shape[:2]
    k0 = jnp.asarray(keypoints0, jnp.float32)
    k1 = jnp.asarray(keypoints1, jnp.float32)
    v = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)

    def inside(k, h, w):
        return jnp.all(jnp.isfinite(k), -1) & (k[:, 0] >= 0) & (k[:, 0] <= w - 1) & (k[:, 1] >= 0) & (k[:, 1] <= h - 1)

    v = v & inside(k0, H0, W0) & inside(k1, H1, W1)
    k0 = jnp.where(v[:, None], k0, 0.0)
    k1 = jnp.where(v[:, None], k1, 0.0)
    mask0 = jnp.ones((H0, W0), bool) if mask0 is None else jnp.asarray(mask0, bool)
    mask1 = jnp.ones((H1, W1), bool) if mask1 is None else jnp.asarray(mask1, bool)
    scale0 = jnp.ones((2,), jnp.float32) if scale0 is None else jnp.asarray(scale0, jnp.float32)
    scale1 = jnp.ones((2,), jnp.float32) if scale1 is None else jnp.asarray(scale1, jnp.float32)
    with jax.default_matmul_precision(cfg.precision):
        feats = model.features(image0.astype(jnp.float32), image1.astype(jnp.float32))
        m0_d8, m1_d8 = mask0[::8, ::8], mask1[::8, ::8]
        inter = model.interact(feats.f8_0, feats.f8_1, m0_d8, m1_d8)
        if scale_from == "coarse":
            m0_l0, m1_l0 = mask0[::32, ::32], mask1[::32, ::32]
            st = assignment.coarse_stage(inter.y0, inter.y1, inter.cas0, inter.cas1, m0_d8, m1_d8, m0_l0, m1_l0, cfg)
            direction, scale = st.direction, st.scale
        else:
            direction, scale = scale_from_matches(k0, k1, v, cfg.max_scale)
        hw0, hw1 = m0_d8.shape, m1_d8.shape
        # the refinement reads the valid slots first (its inference loop skips empty chunks)
        order = jnp.argsort(~v, stable=True)
        back = jnp.argsort(order)
        a0, a1 = k0[order], k1[order]
        fine = model.fine_module.refine(
            FinePair(feats.f2_0, feats.f2_1, inter.y0, inter.y1, hw0[1], hw1[1]),
            _cells(a0, hw0),
            _cells(a1, hw1),
            direction,
            refinement.refine_scale(scale, cfg),
            jnp.sum(v),
            canvas_sizes=refinement.refine_canvases(cfg),
            chunk=cfg.fine_chunk,
            differentiable=differentiable,
            centres=(a0 / 2.0, a1 / 2.0),
        )
    rel, std = fine.rel[back], fine.std[back]
    d1 = direction == 1
    # the refined image's window is centred on its keypoint: 1/2-pixel offset 2 * rel = 4 * rel px
    out0 = jnp.where(d1, k0 + 4.0 * rel, k0) * scale0
    out1 = jnp.where(d1, k1, k1 + 4.0 * rel) * scale1
    v = v & jnp.all(jnp.isfinite(out0), -1) & jnp.all(jnp.isfinite(out1), -1) & jnp.isfinite(std)
    idx = jnp.where(v, jnp.arange(n, dtype=jnp.int32), -1)
    return RefinedMatches(
        jnp.where(v[:, None], out0, 0.0), jnp.where(v[:, None], out1, 0.0), jnp.where(v, std, 0.0), v, idx, idx, direction, scale
    )


def refine_scored(model, image0, image1, keypoints0, keypoints1, scores, threshold: float = 0.2, *, valid0=None, valid1=None, **kw):
    """`matches_from_scores` on keypoints0 [N0, 2], keypoints1 [N1, 2] and scores [N0, N1], then
    `refine_matches` of the N0 + N1 slots; index0 / index1 name the keypoints of each slot."""
    n0, n1 = keypoints0.shape[0], keypoints1.shape[0]
    if tuple(scores.shape) != (n0, n1):
        raise ValueError(f"scores must be [N0, N1] = [{n0}, {n1}] for {n0} + {n1} keypoints, got {tuple(scores.shape)}")
    i0, i1, ok = matches_from_scores(jnp.asarray(scores, jnp.float32), threshold, valid0, valid1)
    out = refine_matches(model, image0, image1, jnp.asarray(keypoints0)[i0], jnp.asarray(keypoints1)[i1], ok, **kw)
    return out._replace(index0=jnp.where(out.valid, i0, -1), index1=jnp.where(out.valid, i1, -1))


# ---------------------------------------------------------------- arrays / paths in, numpy out


def _bucket(n: int) -> int:
    """Slots a call of n matches compiles for (powers of 2 from 64: few programs, little waste)."""
    return max(64, 1 << max(n - 1, 0).bit_length())


def check_keypoints(name: str, k, hw) -> np.ndarray:
    """[N, 2] float keypoints inside an image of size hw = (h, w); ValueError naming the problem."""
    k = np.asarray(k)
    if k.ndim != 2 or k.shape[1] != 2:
        raise ValueError(f"{name} must be [N, 2] (x, y), got shape {k.shape}")
    if not np.issubdtype(k.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {k.dtype}")
    k = k.astype(np.float32)
    bad = ~np.all(np.isfinite(k), 1)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} non-finite rows (first: row {int(np.flatnonzero(bad)[0])})")
    h, w = hw
    out = (k[:, 0] < 0) | (k[:, 0] > w - 1) | (k[:, 1] < 0) | (k[:, 1] > h - 1)
    if out.any():
        r = int(np.flatnonzero(out)[0])
        raise ValueError(f"{name} has {int(out.sum())} points outside the {w}x{h} image (first: row {r} at {tuple(k[r].tolist())})")
    return k


class Refiner:
    """Refine another matcher's matches with AdaMatcher weights (original pixels in and out).

    refiner = Refiner.from_weights("model.npz")
    out = refiner.refine("a.jpg", "b.jpg", kp0, kp1)                  # matched pairs
    out = refiner.refine("a.jpg", "b.jpg", kp0, kp1, scores=S)        # keypoints + scores
    """

    def __init__(self, model: AdaMatcher, *, compilation_cache: bool = True):
        from . import compile_cache

        if compilation_cache:
            compile_cache.enable()
        model.eval()
        self.model = model
        self._compiled = {}

    @classmethod
    def from_weights(cls, path: str | os.PathLike, cfg=None, *, overrides=None, log=None, **kw) -> Refiner:
        from .convert import load_official

        return cls(load_official(path, cfg, overrides=overrides, log=log), **kw)

    def _fn(self, scored: bool, scale_from: str, threshold: float):
        from flax import nnx

        graphdef, _ = nnx.split(self.model)

        def run(state, im0, im1, m0, m1, s0, s1, k0, k1, v0, v1, scores):
            model = nnx.merge(graphdef, state)
            kw = {"mask0": m0, "mask1": m1, "scale0": s0, "scale1": s1, "scale_from": scale_from}
            if scored:
                return refine_scored(model, im0, im1, k0, k1, scores, threshold, valid0=v0, valid1=v1, **kw)
            return refine_matches(model, im0, im1, k0, k1, v0, **kw)

        return xla_options.jit(run)

    def refine(
        self,
        image0,
        image1,
        keypoints0,
        keypoints1,
        scores=None,
        *,
        threshold: float = 0.2,
        resize: int | None = 832,
        square: bool = True,
        scale_from: str = "matches",
    ) -> dict:
        """Refined matches (numpy, original pixels): keypoints0, keypoints1 [M, 2], std [M],
        index0 / index1 [M] (the input keypoints), direction, scale, seconds (model call after
        compilation). keypoints0/1: matched pairs [N, 2] each, or with `scores` [N0, N1] the two
        images' keypoints. No match in: an empty result, no model call."""
        from flax import nnx

        if scale_from not in SCALE_SOURCES:
            raise ValueError(f"scale_from must be one of {', '.join(SCALE_SOURCES)}, got {scale_from!r}")
        rgb0 = io.as_rgb_uint8(image0, "image0")
        rgb1 = io.as_rgb_uint8(image1, "image1")
        k0 = check_keypoints("keypoints0", keypoints0, rgb0.shape[:2])
        k1 = check_keypoints("keypoints1", keypoints1, rgb1.shape[:2])
        scored = scores is not None
        if scored:
            scores = np.asarray(scores, np.float32)
            if scores.shape != (len(k0), len(k1)):
                raise ValueError(f"scores must be [N0, N1] = [{len(k0)}, {len(k1)}] for these keypoints, got {scores.shape}")
        elif len(k0) != len(k1):
            raise ValueError(f"keypoints0 and keypoints1 must have the same length (one row per match), got {len(k0)} and {len(k1)}")
        if len(k0) == 0 or len(k1) == 0:
            e2, e1 = np.zeros((0, 2), np.float32), np.zeros((0,), np.float32)
            return {"keypoints0": e2, "keypoints1": e2, "std": e1, "index0": e1.astype(np.int32), "index1": e1.astype(np.int32),
                    "direction": 0, "scale": 1.0, "seconds": 0.0}  # fmt: skip
        p0, p1 = io.prepare(rgb0, resize, square=square), io.prepare(rgb1, resize, square=square)
        n0, n1 = _bucket(len(k0)), _bucket(len(k1))
        pad0 = np.zeros((n0, 2), np.float32)
        pad0[: len(k0)] = k0 / p0.scale
        pad1 = np.zeros((n1, 2), np.float32)
        pad1[: len(k1)] = k1 / p1.scale
        v0, v1 = np.arange(n0) < len(k0), np.arange(n1) < len(k1)
        s = np.zeros((1, 1), np.float32)  # unused without scores
        if scored:
            s = np.full((n0, n1), -np.inf, np.float32)
            s[: len(k0), : len(k1)] = scores
        args = (p0.image, p1.image, p0.mask, p1.mask, p0.scale, p1.scale, pad0, pad1, v0, v1, s)
        key = (scored, scale_from, float(threshold), *(np.shape(a) for a in args))
        if key not in self._compiled:
            _, state = nnx.split(self.model)
            self._compiled[key] = (self._fn(scored, scale_from, float(threshold)).lower(state, *args).compile(), state)
        fn, state = self._compiled[key]
        t = time.perf_counter()
        out = jax.device_get(fn(state, *args))
        seconds = time.perf_counter() - t
        v = np.asarray(out.valid)
        return {
            "keypoints0": np.asarray(out.keypoints0)[v],
            "keypoints1": np.asarray(out.keypoints1)[v],
            "std": np.asarray(out.std)[v],
            "index0": np.asarray(out.index0)[v],
            "index1": np.asarray(out.index1)[v],
            "direction": int(out.direction),
            "scale": float(out.scale),
            "seconds": seconds,
        }
