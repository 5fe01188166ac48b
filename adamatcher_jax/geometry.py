"""Two-view geometry shared by supervision and evaluation (pure jnp, static shapes, jit/vmap safe;
`relative_pose` is the one host-side numpy helper).

Conventions (those of LoFTR and the official AdaMatcher): points are (x, y) pixels with integer
coordinates at pixel centres; poses are world->camera `T = [R t; 0 1]`; `T_0to1 = T1 @ inv(T0)`
maps camera-0 coordinates to camera-1 coordinates; depth is the camera z, 0 = invalid.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

HI = jax.lax.Precision.HIGHEST


def skew(t):
    """[t]_x for t [..., 3]."""
    z = jnp.zeros_like(t[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -t[..., 2], t[..., 1]], -1),
            jnp.stack([t[..., 2], z, -t[..., 0]], -1),
            jnp.stack([-t[..., 1], t[..., 0], z], -1),
        ],
        -2,
    )


def essential_from_pose(T_0to1):
    """E = [t]_x R of a relative pose [..., 4, 4] (or [..., 3, 4]); x1^T E x0 = 0 in normalised coords."""
    T = jnp.asarray(T_0to1)
    return jnp.matmul(skew(T[..., :3, 3]), T[..., :3, :3], precision=HI)


def relative_pose(T0_w2c, T1_w2c) -> np.ndarray:
    """T_0to1 = T1 @ inv(T0) [4, 4] float64 for world->camera poses (host side, numpy: dataset
    readers and evaluation pairs)."""
    T0, T1 = np.asarray(T0_w2c, np.float64), np.asarray(T1_w2c, np.float64)
    return T1 @ np.linalg.inv(T0)


def symmetric_epipolar_distance(pts0, pts1, E, K0, K1):
    """Squared symmetric epipolar distance in normalised coordinates (official `symmetric_epipolar_distance`).

    pts0 [N, 2] in image 0, pts1 [N, 2] in image 1, E [3, 3] with x1^T E x0 = 0, K0/K1 [3, 3].
    d = (x1^T E x0)^2 (1 / ((E x0)_1^2 + (E x0)_2^2) + 1 / ((E^T x1)_1^2 + (E^T x1)_2^2)).
    """
    p0 = (pts0 - K0[jnp.array([0, 1]), jnp.array([2, 2])]) / K0[jnp.array([0, 1]), jnp.array([0, 1])]
    p1 = (pts1 - K1[jnp.array([0, 1]), jnp.array([2, 2])]) / K1[jnp.array([0, 1]), jnp.array([0, 1])]
    p0 = jnp.concatenate([p0, jnp.ones_like(p0[..., :1])], -1)
    p1 = jnp.concatenate([p1, jnp.ones_like(p1[..., :1])], -1)
    ep0 = jnp.matmul(p0, E.T, precision=HI)
    p1ep0 = jnp.sum(p1 * ep0, -1)
    etp1 = jnp.matmul(p1, E, precision=HI)
    return p1ep0**2 * (1.0 / (ep0[..., 0] ** 2 + ep0[..., 1] ** 2) + 1.0 / (etp1[..., 0] ** 2 + etp1[..., 1] ** 2))


def lookup_nearest(image, pts):
    """image[round(y), round(x)] (half-to-even rounding, as torch.round); 0 outside the array."""
    h, w = image.shape[:2]
    r = jnp.round(pts).astype(jnp.int32)
    inside = (r[..., 0] >= 0) & (r[..., 0] < w) & (r[..., 1] >= 0) & (r[..., 1] < h)
    x = jnp.clip(r[..., 0], 0, w - 1)
    y = jnp.clip(r[..., 1], 0, h - 1)
    return jnp.where(inside, image[y, x], jnp.zeros((), image.dtype))


def _project(pts, depth, K_a, T_a2b, K_b):
    h = jnp.concatenate([pts, jnp.ones_like(pts[..., :1])], -1) * depth[..., None]
    cam = jnp.matmul(h, jnp.linalg.inv(K_a).T, precision=HI)
    cam_b = jnp.matmul(cam, T_a2b[:3, :3].T, precision=HI) + T_a2b[:3, 3]
    proj = jnp.matmul(cam_b, K_b.T, precision=HI)
    return proj[..., :2] / (proj[..., 2:3] + 1e-4), cam_b[..., 2]


class Warp(NamedTuple):
    """Warp of points of image a into image b.

    warped [N, 2]: the points in image b (pixels); valid [N]: source depth != 0 and the warp lies
    strictly inside the depth map of b (`0 < x < W - 1`); depth_valid [N]: source depth != 0;
    consistent [N]: the warp back with the depth of b lands within `cycle_threshold` px.
    """

    warped: jax.Array
    valid: jax.Array
    depth_valid: jax.Array
    consistent: jax.Array


def warp_with_depth(pts, depth_a, depth_b, T_a2b, T_b2a, K_a, K_b, cycle_threshold: float = 4.0) -> Warp:
    """The official `warp_kpts` with the cycle-consistency test (nearest depth lookups).

    pts [N, 2] pixels of image a; depth_a/b [H, W] (0 = invalid; the in-image test uses the size of
    depth_b, as the official code, which zero-pads MegaDepth depth maps to 2000x2000); T [4, 4]; K [3, 3].
    Depth-0 points warp to the projection of camera a's centre (0 * K^-1 p is transformed), as official.
    """
    d = lookup_nearest(depth_a, pts)
    depth_valid = d != 0
    w, _ = _project(pts, d, K_a, T_a2b, K_b)
    hb, wb = depth_b.shape
    inside = (w[..., 0] > 0) & (w[..., 0] < wb - 1) & (w[..., 1] > 0) & (w[..., 1] < hb - 1)
    w_look = jnp.where(inside[..., None], w, 0.0)  # official: outside points read depth_b[0, 0]
    d_b = lookup_nearest(depth_b, w_look)
    back, _ = _project(w, d_b, K_b, T_b2a, K_a)
    consistent = jnp.linalg.norm(back - pts, axis=-1) < cycle_threshold
    return Warp(w, depth_valid & inside, depth_valid, consistent)


def warp_with_homography(pts, H):
    """x' ~ H [x, y, 1]; returns (warped [N, 2], in_front [N]) where in_front = positive w."""
    h = jnp.concatenate([pts, jnp.ones_like(pts[..., :1])], -1)
    p = jnp.matmul(h, jnp.asarray(H, jnp.float32).T, precision=HI)
    wz = p[..., 2:3]
    ok = wz[..., 0] > 1e-8
    return p[..., :2] / jnp.where(ok[..., None], wz, 1.0), ok


def plane_homography(K0, K1, T_0to1, normal0, distance0):
    """Homography induced by the plane n^T X = d (camera-0 coordinates): H = K1 (R + t n^T / d) K0^-1."""
    R = T_0to1[:3, :3]
    t = T_0to1[:3, 3]
    Hn = R + jnp.outer(t, normal0) / distance0
    return K1 @ Hn @ jnp.linalg.inv(K0)
