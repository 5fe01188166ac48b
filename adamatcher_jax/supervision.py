"""Many-to-one ground truth for training (spec section 12), as pure static-shape functions.

The official supervision (`spvs_instance_gt2`) produces variable-length id lists. Here every
direction is dense: one row per source grid point with a validity flag and the target cell, in
the row-major order of the official `nonzero` lists (so `np.nonzero(valid)` gives the official
ids). Direction 0 maps image-0 points into image 1, direction 1 image-1 points into image 0.

Two sources of geometry share one assignment core:
* `depth_ground_truth`: depth + intrinsics + relative pose, exactly as the official code
  (nearest depth lookups, in-image test, 4 px cycle consistency dropped when nothing survives it,
  border cells of the target excluded, the epipolar fallback when one direction is empty, the
  final symmetric epipolar filter);
* `homography_ground_truth`: the same semantics from a homography (no epipolar tests).

Padded images. The official code sets the grid points of padded 1/8 cells to pixel (0, 0) and
then lets them take the ground truth of pixel (0, 0) (spec 17 / supervision README quirk 1).
`padding="official"` reproduces that; the default `padding="exclude"` never makes a padded cell a
positive (they carry weight 0 in the matching loss either way; the difference is the positive
mean's denominator and the GT pads of training).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import geometry
from .config import PATCH


class LevelMatches(NamedTuple):
    """Ground-truth correspondences of one grid level (s = 8: coarse cells, s = 2: fine points).

    valid0 [L0] bool, target0 [L0] int32: image-0 grid point -> image-1 grid cell (direction 0).
    valid1 [L1] bool, target1 [L1] int32: image-1 grid point -> image-0 grid cell (direction 1).
    grid0 [L0, 2], grid1 [L1, 2]: grid points in original pixels ((x, y) * s * scale; padded -> 0).
    warp0 [L0, 2], warp1 [L1, 2]: their warps into the other image (original pixels); rows without
        ground truth keep the raw warp, rows derived by the fallback hold the derived point.
    consistency_dropped [] bool: no point passed the cycle test, so it was not applied.
    fallback [] int32: 0 none, 1 direction 1 derived from 0, 2 direction 0 derived from 1.
    """

    valid0: jax.Array
    target0: jax.Array
    grid0: jax.Array
    warp0: jax.Array
    valid1: jax.Array
    target1: jax.Array
    grid1: jax.Array
    warp1: jax.Array
    consistency_dropped: jax.Array
    fallback: jax.Array


class GroundTruth(NamedTuple):
    """Training targets of one pair.

    coarse: `LevelMatches` at 1/8 (the many-to-one assignment targets and fine-loss points).
    covis0 [h0, w0], covis1 [h1, w1] float32: cell co-visibility target (`spv_class_l1_gt*`): a
        cell is positive if one of its 4x4 fine (s = 2) points has ground truth.
    patches0 [h0/4, w0/4], patches1 bool: co-visible 1/32 patches (> 10 % positive cells).
    fine_valid0 [L0_s2], fine_valid1 bool: the s = 2 points with ground truth.
    num0, num1 [] int32: number of coarse ground-truth matches per direction.
    """

    coarse: LevelMatches
    covis0: jax.Array
    covis1: jax.Array
    patches0: jax.Array
    patches1: jax.Array
    fine_valid0: jax.Array
    fine_valid1: jax.Array
    num0: jax.Array
    num1: jax.Array


# ------------------------------------------------------------------ helpers


def grid_points(hw, step):
    """(x, y) * step of the h x w grid, row-major [h*w, 2]; float32 in the official order."""
    h, w = hw
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    g = jnp.stack([xs.reshape(-1), ys.reshape(-1)], -1)
    return jnp.asarray(step, jnp.float32) * g


def cell_points(cells, w: int, step):
    xy = jnp.stack([cells % w, cells // w], -1).astype(jnp.float32)
    return jnp.asarray(step, jnp.float32) * xy


def conf_matrix1(level: LevelMatches, l0: int):
    """Dense direction-1 target [L0, L1]: 1 at (target1[j], j) for every valid image-1 cell j."""
    return ((jnp.arange(l0)[:, None] == level.target1[None, :]) & level.valid1[None, :]).astype(jnp.float32)


def conf_matrix0(level: LevelMatches, l1: int):
    """Dense direction-0 target [L1, L0]: 1 at (target0[i], i) for every valid image-0 cell i."""
    return ((jnp.arange(l1)[:, None] == level.target0[None, :]) & level.valid0[None, :]).astype(jnp.float32)


def one_to_one_targets(level: LevelMatches):
    """LoFTR's one-to-one coarse ground truth from the same geometry: (i, j) is a positive iff
    image-0 cell i lands in cell j and cell j lands back in cell i (mutual nearest cells).

    Returns (valid [L0] bool, target [L0] int32): image-0 cell i -> image-1 cell target[i]. No two
    valid rows share a target (a target cell points back to one cell only).
    """
    l1 = level.valid1.shape[0]
    j = jnp.clip(level.target0, 0, l1 - 1)
    mutual = level.valid0 & level.valid1[j] & (level.target1[j] == jnp.arange(level.valid0.shape[0]))
    return mutual, jnp.where(mutual, j, 0).astype(jnp.int32)


def _level_targets(warp, step_other, wh_other_level, w_other: int):
    """Target cell of every warp and the level co-visibility test (border cells of the target excluded)."""
    q = jnp.round(warp / step_other)
    cov = (q[:, 0] > 0) & (q[:, 0] < wh_other_level[0] - 1) & (q[:, 1] > 0) & (q[:, 1] < wh_other_level[1] - 1)
    qi = jnp.clip(q, -1, 2**20).astype(jnp.int32)
    return cov, qi[:, 0] + qi[:, 1] * w_other


def _chunked_argmin(fn, n_targets: int, n_sources: int):
    """argmin over sources of fn(target_rows) [C, S] for all targets, in chunks (bounded memory)."""
    c = int(max(1, min(1024, (1 << 22) // max(n_sources, 1))))
    n = -(-n_targets // c)
    rows = jnp.arange(n * c, dtype=jnp.int32).reshape(n, c)
    idx = jax.lax.map(lambda r: jnp.argmin(fn(jnp.minimum(r, n_targets - 1)), axis=1).astype(jnp.int32), rows)
    return idx.reshape(-1)[:n_targets]


def _derive(src, step_src, w_src: int, step_tgt, w_tgt: int, l_tgt: int, E_s2t, E_t2s, K_s, K_t, thr):
    """The official `get_warp_index`: derive the empty direction from the other one.

    src = (valid, target, grid, warp) of the non-empty direction. Source points are kept if their
    epipolar distance is <= thr; every target cell hit by a kept source gets as partner the kept
    source point whose epipolar line passes closest to the target cell's grid point.
    """
    valid, target, grid, warp = src
    keep = valid & (geometry.symmetric_epipolar_distance(grid, warp, E_s2t, K_s, K_t) <= thr)
    hit = jnp.zeros((l_tgt,), bool).at[jnp.where(keep, target, l_tgt)].set(True, mode="drop")
    t_grid = cell_points(jnp.arange(l_tgt, dtype=jnp.int32), w_tgt, step_tgt)

    def dist(rows):
        d = geometry.symmetric_epipolar_distance(t_grid[rows][:, None, :], grid[None, :, :], E_t2s, K_t, K_s)
        return jnp.where(keep[None, :], d, jnp.inf)

    best = _chunked_argmin(dist, l_tgt, grid.shape[0])
    d_warp = grid[best]
    q = jnp.round(d_warp / step_src).astype(jnp.int32)
    d_target = q[:, 0] + q[:, 1] * w_src
    return (keep, target, grid, warp), (hit, d_target, t_grid, d_warp)


def _assign_level(hw0, hw1, step0, step1, wh0, wh1, grid0, grid1, wr0: geometry.Warp, wr1: geometry.Warp, src_ok0, src_ok1, epi):
    """Shared core: level co-visibility, consistency switch, optional fallback and epipolar filter."""
    (h0, w0), (h1, w1) = hw0, hw1
    l0, l1 = h0 * w0, h1 * w1
    cov0, tgt0 = _level_targets(wr0.warped, step1, wh1, w1)
    cov1, tgt1 = _level_targets(wr1.warped, step0, wh0, w0)
    full0 = wr0.valid & cov0 & wr0.consistent & src_ok0
    full1 = wr1.valid & cov1 & wr1.consistent & src_ok1
    dropped = ~(jnp.any(full0) | jnp.any(full1))
    m0 = jnp.where(dropped, wr0.valid & cov0 & src_ok0, full0)
    m1 = jnp.where(dropped, wr1.valid & cov1 & src_ok1, full1)
    dir0 = (m0, tgt0, grid0, wr0.warped)
    dir1 = (m1, tgt1, grid1, wr1.warped)
    fallback = jnp.int32(0)
    if epi is not None:
        E01, E10, K0, K1, thr, use_fallback = epi
        if use_fallback:
            n0, n1 = jnp.sum(m0), jnp.sum(m1)
            fallback = jnp.where((n0 > 0) & (n1 == 0), 1, jnp.where((n0 == 0) & (n1 > 0), 2, 0)).astype(jnp.int32)

            def direct():
                return dir0, dir1

            def from0():
                a, b = _derive(dir0, step0, w0, step1, w1, l1, E01, E10, K0, K1, thr)
                return a, b

            def from1():
                a, b = _derive(dir1, step1, w1, step0, w0, l0, E10, E01, K1, K0, thr)
                return b, a

            dir0, dir1 = jax.lax.switch(fallback, [direct, from0, from1])
        v0, t0, g0, p0 = dir0
        v1, t1, g1, p1 = dir1
        v0 = v0 & (geometry.symmetric_epipolar_distance(g0, p0, E01, K0, K1) <= thr)
        v1 = v1 & (geometry.symmetric_epipolar_distance(p1, g1, E01, K0, K1) <= thr)
        dir0, dir1 = (v0, t0, g0, p0), (v1, t1, g1, p1)
    v0, t0, _, p0 = dir0
    v1, t1, _, p1 = dir1
    warp0 = jnp.where(v0[:, None], p0, wr0.warped)
    warp1 = jnp.where(v1[:, None], p1, wr1.warped)
    t0 = jnp.where(v0, t0, 0).astype(jnp.int32)
    t1 = jnp.where(v1, t1, 0).astype(jnp.int32)
    return LevelMatches(v0, t0, grid0, warp0, v1, t1, grid1, warp1, dropped, fallback)


def _pool_any(mask_flat, hw, k: int):
    """[h*w] bool on a grid -> [h/k, w/k] any over k x k blocks."""
    h, w = hw
    return jnp.any(mask_flat.reshape(h // k, k, w // k, k), axis=(1, 3))


def _finish(fine: LevelMatches, coarse: LevelMatches, hw0, hw1) -> GroundTruth:
    (H0, W0), (H1, W1) = hw0, hw1
    covis0 = _pool_any(fine.valid0, (H0 // 2, W0 // 2), 4)
    covis1 = _pool_any(fine.valid1, (H1 // 2, W1 // 2), 4)

    def patches(c):
        h, w = c.shape
        n = c.reshape(h // PATCH, PATCH, w // PATCH, PATCH).sum(axis=(1, 3)).astype(jnp.float32)
        return n / jnp.float32(PATCH * PATCH) > 0.1

    return GroundTruth(
        coarse,
        covis0.astype(jnp.float32),
        covis1.astype(jnp.float32),
        patches(covis0),
        patches(covis1),
        fine.valid0,
        fine.valid1,
        jnp.sum(coarse.valid0).astype(jnp.int32),
        jnp.sum(coarse.valid1).astype(jnp.int32),
    )


def _check_hw(name, hw):
    h, w = hw
    if h % 32 or w % 32 or h <= 0 or w <= 0:
        raise ValueError(f"{name} must be positive multiples of 32 (the 1/32 patch grid), got {hw}")


def _vec2(x, default, name):
    if x is None:
        return jnp.asarray(default, jnp.float32)
    x = jnp.asarray(x, jnp.float32)
    if x.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {x.shape}")
    return x


def _check_padding(padding):
    if padding not in ("exclude", "official"):
        raise ValueError(f"padding must be 'exclude' or 'official', got {padding!r}")


# ------------------------------------------------------------------ depth + pose


class DepthView(NamedTuple):
    """One image of a depth + pose pair, as the ground truth reads it.

    depth [Hd, Wd]: depth of the ORIGINAL image (0 = invalid). The in-image test uses this array's
        size; the official readers zero-pad MegaDepth depth to 2000x2000.
    K [3, 3]: intrinsics of the original image.
    scale [2]: (w_orig / w_input, h_orig / h_input), default 1.
    size [2]: (w, h) of the unpadded resized content (`scale_wh`), default (W, H) of the input.
    mask_d8 [H/8, W/8] bool: valid 1/8 cells of a padded input (None = all valid).
    """

    depth: jax.Array
    K: jax.Array
    scale: jax.Array | None = None
    size: jax.Array | None = None
    mask_d8: jax.Array | None = None


def depth_ground_truth(
    hw0,
    hw1,
    view0: DepthView,
    view1: DepthView,
    T_0to1,
    T_1to0=None,
    *,
    padding: str = "exclude",
    epipolar_threshold: float = 1e-4,
    cycle_threshold: float = 4.0,
    fallback: bool = True,
) -> GroundTruth:
    """Ground truth of one pair from depth maps and the relative pose (official `spvs_instance_gt2`).

    hw0, hw1: (H, W) of the model inputs (static, multiples of 32).
    view0, view1: `DepthView` (depth, intrinsics, scale, content size, cell mask) of each image.
    T_0to1 [4, 4] (or [3, 4]); T_1to0 defaults to its inverse.
    fallback: derive an empty direction from the other one (official); costs one epipolar
        distance per (target cell, source point) pair when it triggers.
    """
    depth0, K0, scale0, size0, mask0_d8 = view0
    depth1, K1, scale1, size1, mask1_d8 = view1
    _check_hw("hw0", hw0)
    _check_hw("hw1", hw1)
    _check_padding(padding)
    for name, d in (("depth0", depth0), ("depth1", depth1)):
        if jnp.ndim(d) != 2:
            raise ValueError(f"{name} must be a 2-D [H, W] depth map, got shape {jnp.shape(d)}")
    for name, k in (("K0", K0), ("K1", K1)):
        if jnp.shape(k) != (3, 3):
            raise ValueError(f"{name} must be 3x3, got shape {jnp.shape(k)}")
    if jnp.shape(T_0to1) not in ((4, 4), (3, 4)):
        raise ValueError(f"T_0to1 must be 4x4 (or 3x4), got shape {jnp.shape(T_0to1)}")
    K0 = jnp.asarray(K0, jnp.float32)
    K1 = jnp.asarray(K1, jnp.float32)
    T01 = jnp.asarray(T_0to1, jnp.float32)
    if T01.shape == (3, 4):
        T01 = jnp.concatenate([T01, jnp.array([[0, 0, 0, 1]], jnp.float32)], 0)
    T10 = jnp.linalg.inv(T01) if T_1to0 is None else jnp.asarray(T_1to0, jnp.float32)
    depth0 = jnp.asarray(depth0, jnp.float32)
    depth1 = jnp.asarray(depth1, jnp.float32)
    sc0 = _vec2(scale0, [1.0, 1.0], "scale0")
    sc1 = _vec2(scale1, [1.0, 1.0], "scale1")
    wh0 = _vec2(size0, [hw0[1], hw0[0]], "size0")
    wh1 = _vec2(size1, [hw1[1], hw1[0]], "size1")
    E01 = geometry.essential_from_pose(T01)
    E10 = geometry.essential_from_pose(T10)

    def level(s, m0, m1):
        lh0 = (hw0[0] // s, hw0[1] // s)
        lh1 = (hw1[0] // s, hw1[1] // s)
        step0 = jnp.float32(s) * sc0
        step1 = jnp.float32(s) * sc1
        g0 = grid_points(lh0, step0)
        g1 = grid_points(lh1, step1)
        ok0 = jnp.ones((g0.shape[0],), bool)
        ok1 = jnp.ones((g1.shape[0],), bool)
        if m0 is not None:
            m0 = jnp.asarray(m0, bool).reshape(-1)
            g0 = jnp.where(m0[:, None], g0, 0.0)
            if padding == "exclude":
                ok0 = m0
        if m1 is not None:
            m1 = jnp.asarray(m1, bool).reshape(-1)
            g1 = jnp.where(m1[:, None], g1, 0.0)
            if padding == "exclude":
                ok1 = m1
        wr0 = geometry.warp_with_depth(g0, depth0, depth1, T01, T10, K0, K1, cycle_threshold)
        wr1 = geometry.warp_with_depth(g1, depth1, depth0, T10, T01, K1, K0, cycle_threshold)
        epi = (E01, E10, K0, K1, jnp.float32(epipolar_threshold), fallback)
        return _assign_level(lh0, lh1, step0, step1, jnp.floor(wh0 / s), jnp.floor(wh1 / s), g0, g1, wr0, wr1, ok0, ok1, epi)

    if mask0_d8 is not None and tuple(jnp.shape(mask0_d8)) != (hw0[0] // 8, hw0[1] // 8):
        raise ValueError(f"mask0_d8 must have shape {(hw0[0] // 8, hw0[1] // 8)}, got {jnp.shape(mask0_d8)}")
    if mask1_d8 is not None and tuple(jnp.shape(mask1_d8)) != (hw1[0] // 8, hw1[1] // 8):
        raise ValueError(f"mask1_d8 must have shape {(hw1[0] // 8, hw1[1] // 8)}, got {jnp.shape(mask1_d8)}")
    with jax.default_matmul_precision("highest"):
        fine = level(2, None, None)
        coarse = level(8, mask0_d8, mask1_d8)
    return _finish(fine, coarse, hw0, hw1)


# ------------------------------------------------------------------ homography


def homography_ground_truth(H_0to1, hw0, hw1, mask0=None, mask1=None, *, padding: str = "exclude") -> GroundTruth:
    """Ground truth of one pair related by a homography (no depth needed).

    Same semantics as the depth version: every grid point of one image whose warp lands in a
    non-border cell of the other image (and on a valid pixel of both images) is a positive for
    that cell -- many-to-one under zoom, one-to-one for the identity.

    H_0to1 [3, 3]: maps image-0 pixels to image-1 pixels (x1 ~ H x0) of the model inputs.
    hw0, hw1: (H, W) of the inputs (multiples of 32); mask0/1 [H, W] bool: valid pixels
    (e.g. where a synthetic warp has content); None = all valid.
    """
    _check_hw("hw0", hw0)
    _check_hw("hw1", hw1)
    _check_padding(padding)
    if jnp.shape(H_0to1) != (3, 3):
        raise ValueError(f"H_0to1 must be 3x3, got shape {jnp.shape(H_0to1)}")
    H01 = jnp.asarray(H_0to1, jnp.float32)
    H10 = jnp.linalg.inv(H01)
    full0 = jnp.ones(hw0, bool) if mask0 is None else jnp.asarray(mask0, bool)
    full1 = jnp.ones(hw1, bool) if mask1 is None else jnp.asarray(mask1, bool)
    if full0.shape != tuple(hw0) or full1.shape != tuple(hw1):
        raise ValueError(f"mask0/mask1 must have shapes {tuple(hw0)} / {tuple(hw1)}, got {full0.shape} / {full1.shape}")
    wh0 = jnp.array([hw0[1], hw0[0]], jnp.float32)
    wh1 = jnp.array([hw1[1], hw1[0]], jnp.float32)

    def warp(pts, H, src_mask, dst_mask):
        w, front = geometry.warp_with_homography(pts, H)
        hb, wb = dst_mask.shape
        inside = front & (w[:, 0] > 0) & (w[:, 0] < wb - 1) & (w[:, 1] > 0) & (w[:, 1] < hb - 1)
        src_ok = geometry.lookup_nearest(src_mask, pts)
        dst_ok = geometry.lookup_nearest(dst_mask, jnp.where(inside[:, None], w, 0.0))
        valid = inside & src_ok & dst_ok
        return geometry.Warp(w, valid, src_ok, jnp.ones_like(valid))

    def level(s, use_masks):
        lh0 = (hw0[0] // s, hw0[1] // s)
        lh1 = (hw1[0] // s, hw1[1] // s)
        step = jnp.full((2,), s, jnp.float32)
        g0 = grid_points(lh0, step)
        g1 = grid_points(lh1, step)
        ok0 = jnp.ones((g0.shape[0],), bool)
        ok1 = jnp.ones((g1.shape[0],), bool)
        if use_masks:  # 1/8 cell validity = mask at the cell's top-left pixel (as mask[::8, ::8])
            m0 = full0[::s, ::s].reshape(-1)
            m1 = full1[::s, ::s].reshape(-1)
            g0 = jnp.where(m0[:, None], g0, 0.0)
            g1 = jnp.where(m1[:, None], g1, 0.0)
            if padding == "exclude":
                ok0, ok1 = m0, m1
        wr0 = warp(g0, H01, full0, full1)
        wr1 = warp(g1, H10, full1, full0)
        lm = _assign_level(lh0, lh1, step, step, jnp.floor(wh0 / s), jnp.floor(wh1 / s), g0, g1, wr0, wr1, ok0, ok1, None)
        if use_masks and padding == "exclude":
            # a point on a valid pixel can still round to a cell whose top-left pixel is invalid
            # (within 4 px of the content edge): never make such a cell a target
            v0 = lm.valid0 & m1[lm.target0]
            v1 = lm.valid1 & m0[lm.target1]
            lm = lm._replace(valid0=v0, target0=jnp.where(v0, lm.target0, 0), valid1=v1, target1=jnp.where(v1, lm.target1, 0))
        return lm

    with jax.default_matmul_precision("highest"):
        fine = level(2, False)
        coarse = level(8, True)
    return _finish(fine, coarse, hw0, hw1)
