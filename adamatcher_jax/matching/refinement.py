"""Scale-aligned sub-pixel refinement (paper section 3.4; spec section 9), static shapes.

For each match the 5x5 windows of the 1/2-resolution features around both cells are refined by
window attention (in `nn.fine`); the refined image's window is then bilinearly resampled to
nW = floor(5 * scale) samples per side (align_corners=True), correlated with the query window's
centre, turned into a heatmap by a conv head, and the expectation gives the sub-pixel offset.

nW is data dependent (5..25). Here the heatmap is computed on a static canvas c >= nW with the
true nW passed as a traced value: the resampling matrix has zero rows beyond nW, the conv sees the
same zero padding, GroupNorm statistics and the softmax are masked to the nW x nW region, so the
result equals the official one for every scale while the cost follows the canvas. The canvas is
picked from `cfg.fine_canvas_sizes` with `lax.switch`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

WINDOW = 5
STRIDE = 4  # 1/8 -> 1/2


def window_size(scale):
    """nW = floor(5 * scale) exactly as float64 arithmetic on the float32 scale would give.

    5*s = 4*s + s with 4*s exact; TwoSum gives the exact rounding error of the float32 sum, so
    the floor is corrected when the float32 product rounds up onto an integer.
    """
    s = jnp.asarray(scale, jnp.float32)
    a = s * 4.0
    t = a + s
    bp = t - a
    err = (a - (t - bp)) + (s - bp)  # exact: a + s = t + err
    f = jnp.floor(t)
    f = jnp.where((t == f) & (err < 0), f - 1, f)
    return jnp.clip(f, WINDOW, None).astype(jnp.int32)


def gather_windows(f2, cells, w8: int):
    """5x5 windows of f2 [H2, W2, C] (zero padded by 2) centred at 1/2-pixel (4x, 4y) of 1/8 cells.

    cells [K] int32 (row-major on a grid of width w8) -> [K, 25, C], window index t = wy * 5 + wx.
    """
    pad = WINDOW // 2
    fp = jnp.pad(f2, ((pad, pad), (pad, pad), (0, 0)))
    x = (cells % w8) * STRIDE
    y = (cells // w8) * STRIDE
    off = jnp.arange(WINDOW)
    ys = y[:, None, None] + off[None, :, None]
    xs = x[:, None, None] + off[None, None, :]
    win = fp[ys, xs]  # [K, 5, 5, C]
    return win.reshape(cells.shape[0], WINDOW * WINDOW, f2.shape[-1])


def bilinear(grid, xs, ys):
    """Bilinear samples of grid [h, w, C] at (xs, ys) (any equal shapes, cell-index coordinates:
    cell (i, j) at x = j, y = i), zero outside the grid -> [..., C]. At integer positions the
    result is the cell's value exactly (weights 1 and 0); differentiable in the positions."""
    h, w, c = grid.shape
    x0, y0 = jnp.floor(xs), jnp.floor(ys)
    flat = grid.reshape(h * w, c)
    out = 0.0
    for dy in (0, 1):
        for dx in (0, 1):
            cx, cy = x0 + dx, y0 + dy
            wgt = (1.0 - jnp.abs(xs - cx)) * (1.0 - jnp.abs(ys - cy))
            inside = (cx >= 0) & (cx <= w - 1) & (cy >= 0) & (cy <= h - 1)
            idx = (jnp.clip(cy, 0, h - 1) * w + jnp.clip(cx, 0, w - 1)).astype(jnp.int32)
            out = out + jnp.where(inside, wgt, 0.0)[..., None] * flat[idx]
    return out


def sample_windows(f2, centres):
    """5x5 windows of f2 [H2, W2, C] at fractional centres [K, 2] (x, y) in 1/2-resolution pixels,
    bilinearly interpolated (zero outside the map, as `gather_windows`' padding) -> [K, 25, C].
    At integer centres (4 * cell) the result is `gather_windows`' exactly; differentiable with
    respect to the centres."""
    off = jnp.arange(WINDOW, dtype=jnp.float32) - WINDOW // 2
    xs = jnp.broadcast_to(centres[:, 0, None, None] + off[None, None, :], (centres.shape[0], WINDOW, WINDOW))
    ys = jnp.broadcast_to(centres[:, 1, None, None] + off[None, :, None], (centres.shape[0], WINDOW, WINDOW))
    return bilinear(f2, xs, ys).reshape(centres.shape[0], WINDOW * WINDOW, f2.shape[-1])


def resample_matrix(nw, canvas: int):
    """[canvas, 5] bilinear (align_corners=True) taps from 5 samples to nw samples; rows >= nw are 0.

    Float32 arithmetic as PyTorch: src = u * (4 / (nw - 1)), i0 = floor(src), l1 = src - i0.
    """
    u = jnp.arange(canvas, dtype=jnp.float32)
    ratio = jnp.float32(WINDOW - 1) / jnp.maximum(nw - 1, 1).astype(jnp.float32)
    src = ratio * u
    i0 = jnp.minimum(jnp.floor(src), WINDOW - 1)
    l1 = jnp.clip(src - i0, 0.0, 1.0)
    l0 = 1.0 - l1
    i0 = i0.astype(jnp.int32)
    i1 = i0 + (i0 < WINDOW - 1)
    taps = jnp.arange(WINDOW)
    r = l0[:, None] * (taps[None, :] == i0[:, None]) + l1[:, None] * (taps[None, :] == i1[:, None])
    return jnp.where((u < nw)[:, None], r, 0.0)


def spatial_grid(nw, canvas: int):
    """Normalised coordinates (u / (nw - 1) - 0.5) * 2 of the canvas samples (kornia create_meshgrid)."""
    u = jnp.arange(canvas, dtype=jnp.float32)
    return (u / (nw - 1).astype(jnp.float32) - 0.5) * 2.0


def heatmap_expectation(head, other, query_centre, nw, canvas: int):
    """Scale alignment, correlation, heatmap head and expectation on a static canvas.

    other [K, 25, C]: refined-image windows after attention; query_centre [K, C];
    nw [] int32 (<= canvas); head: callable (S [K, c, c, C], mask [c, c]) -> logits [K, c, c].
    Returns rel [K, 2] in [-1, 1] (x, y), std [K], heatmap [K, c, c] (zero outside nw x nw),
    aligned windows [K, c, c, C], logits [K, c, c] (-inf outside nw x nw).
    """
    k, _, c = other.shape
    r = resample_matrix(nw, canvas)
    win = other.reshape(k, WINDOW, WINDOW, c)
    if canvas == WINDOW:
        aligned = win  # nw == 5: identity resampling
    else:
        aligned = jnp.einsum("ua,vb,kabc->kuvc", r, r, win)
    att = jnp.einsum("kuvc,kc->kuv", aligned, query_centre)
    sim = aligned * att[..., None]
    valid1 = jnp.arange(canvas) < nw
    mask = valid1[:, None] & valid1[None, :]
    logits = head(sim, mask).astype(jnp.float32)
    logits = jnp.where(mask, logits, -jnp.inf)
    heat = jax.nn.softmax(logits.reshape(k, -1), axis=-1).reshape(k, canvas, canvas)
    g = jnp.where(valid1, spatial_grid(nw, canvas), 0.0)
    ex = jnp.sum(heat * g[None, None, :], axis=(1, 2))
    ey = jnp.sum(heat * g[None, :, None], axis=(1, 2))
    vx = jnp.sum(heat * (g * g)[None, None, :], axis=(1, 2)) - ex * ex
    vy = jnp.sum(heat * (g * g)[None, :, None], axis=(1, 2)) - ey * ey
    std = jnp.sqrt(jnp.maximum(vx, 1e-10)) + jnp.sqrt(jnp.maximum(vy, 1e-10))
    return jnp.stack([ex, ey], axis=-1), std, heat, aligned, logits


def canvas_index(nw, sizes) -> jax.Array:
    """Index of the smallest canvas in `sizes` that holds nw samples."""
    return jnp.sum(jnp.asarray(sizes, jnp.int32) < nw).astype(jnp.int32)


def refine_scale(scale, cfg):
    """The scale the refinement window follows: the estimated one, or 1 (fixed 5x5 window)
    without scale alignment."""
    return scale if cfg.scale_alignment else jnp.ones_like(scale)


def refine_canvases(cfg) -> tuple[int, ...]:
    """Canvas sizes the refinement may need: all of them, or the 5x5 one without scale alignment."""
    return tuple(cfg.fine_canvas_sizes) if cfg.scale_alignment else tuple(cfg.fine_canvas_sizes[:1])
