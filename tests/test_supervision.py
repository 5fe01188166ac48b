"""Analytic tests of the ground truth (homography and depth + pose) and of the loss edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax import geometry as G
from adamatcher_jax.losses import FineRows, LossInputs, adamatcher_loss, focal, matching_loss, matching_loss_from_logits
from adamatcher_jax.supervision import DepthView, depth_ground_truth, homography_ground_truth

S = 128  # image side: 16x16 cells, 4x4 patches


def test_identity_homography_is_one_to_one():
    gt = homography_ground_truth(np.eye(3), (S, S), (S, S))
    c = gt.coarse
    n = S // 8
    xs, ys = np.meshgrid(np.arange(n), np.arange(n))
    interior = ((xs > 0) & (xs < n - 1) & (ys > 0) & (ys < n - 1)).reshape(-1)  # target border cells excluded
    np.testing.assert_array_equal(np.asarray(c.valid0), interior)
    np.testing.assert_array_equal(np.asarray(c.valid1), interior)
    idx = np.arange(n * n)
    np.testing.assert_array_equal(np.asarray(c.target0)[interior], idx[interior])
    np.testing.assert_array_equal(np.asarray(c.target1)[interior], idx[interior])
    assert np.asarray(gt.covis0).all()  # every cell has a fine point with a partner


def test_zoom_gives_many_to_one():
    """Image 1 shows image 0 magnified 2x: each image-0 cell receives 4 image-1 cells (2 x 2).
    (The 12 px shift keeps the image-1 -> image-0 warps off exact .5 rounding ties.)"""
    H = np.array([[2.0, 0, 12], [0, 2.0, 12], [0, 0, 1]])
    gt = homography_ground_truth(H, (S, S), (S, S))
    c = gt.coarse
    t1 = np.asarray(c.target1)[np.asarray(c.valid1)]
    counts = np.bincount(t1)
    counts = counts[counts > 0]
    assert counts.max() == 4 and np.median(counts) == 4  # partial 2x1 groups only at the image edge
    t0 = np.asarray(c.target0)[np.asarray(c.valid0)]
    assert len(np.unique(t0)) == len(t0)  # the other direction is one-to-one
    assert int(gt.num1) > 3 * int(gt.num0)
    # image-0 cell (x, y) -> pixel 16 x + 12 -> image-1 cell round(2 x + 1.5) (half to even)
    n = S // 8
    x, y = 3, 2
    tx, ty = np.round(2 * x + 1.5), np.round(2 * y + 1.5)
    assert bool(c.valid0[y * n + x]) and int(c.target0[y * n + x]) == int(ty * n + tx)


def _plane_scene():
    K = np.array([[150.0, 0, 63.7], [0, 152.0, 64.2], [0, 0, 1]])
    n = np.array([0.15, -0.1, 1.0])
    n /= np.linalg.norm(n)
    d = 4.0
    a = np.deg2rad(6.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([-0.35, 0.05, -1.2])  # camera 1 moves towards the plane: a zoom of ~1.4x
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t

    def depth(Kc, nc, dc):
        ys, xs = np.mgrid[0:S, 0:S].astype(np.float64)
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(Kc).T
        return (dc / (rays @ nc)).astype(np.float32)

    n1 = R @ n
    d1 = d + n1 @ t
    return K, T, depth(K, n, d), depth(K, n1, d1), np.asarray(G.plane_homography(K, K, T, n, d))


def test_plane_depth_equals_plane_homography():
    K, T, depth0, depth1, H = _plane_scene()
    gd = depth_ground_truth((S, S), (S, S), DepthView(depth0, K), DepthView(depth1, K), T)
    gh = homography_ground_truth(H, (S, S), (S, S))
    a, b = gd.coarse, gh.coarse
    assert int(gd.num0) > 50 and int(gd.num1) > 50
    for va, vb, ta, tb in ((a.valid0, b.valid0, a.target0, b.target0), (a.valid1, b.valid1, a.target1, b.target1)):
        va, vb = np.asarray(va), np.asarray(vb)
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(np.asarray(ta)[va], np.asarray(tb)[vb])
    np.testing.assert_allclose(np.asarray(a.warp0)[np.asarray(a.valid0)], np.asarray(b.warp0)[np.asarray(b.valid0)], atol=0.02)
    np.testing.assert_array_equal(np.asarray(gd.covis0), np.asarray(gh.covis0))
    np.testing.assert_array_equal(np.asarray(gd.covis1), np.asarray(gh.covis1))


def test_padded_cells_are_never_positives():
    m0 = np.zeros((S, S), bool)
    m0[:, : S - 32] = True  # right 32 px of image 0 padded
    m1 = np.zeros((S, S), bool)
    m1[: S - 64, :] = True  # bottom 64 px of image 1 padded
    gt = homography_ground_truth(np.eye(3), (S, S), (S, S), m0, m1)
    c = gt.coarse
    assert not np.asarray(c.valid0)[~m0[::8, ::8].reshape(-1)].any()
    assert not np.asarray(c.valid1)[~m1[::8, ::8].reshape(-1)].any()
    # targets never land in the other image's padding either
    assert m1[::8, ::8].reshape(-1)[np.asarray(c.target0)[np.asarray(c.valid0)]].all()
    assert m0[::8, ::8].reshape(-1)[np.asarray(c.target1)[np.asarray(c.valid1)]].all()
    assert not np.asarray(gt.covis0)[~m0[::8, ::8]].any()
    # also under a sub-cell shift, where points on valid pixels round into a padded cell
    shifted = homography_ground_truth(np.array([[1.0, 0, 0], [0, 1.0, 5.0], [0, 0, 1]]), (S, S), (S, S), m0, m1)
    t0, v0 = np.asarray(shifted.coarse.target0), np.asarray(shifted.coarse.valid0)
    assert v0.sum() > 50 and m1[::8, ::8].reshape(-1)[t0[v0]].all()
    # depth version: padded cells (grid points set to pixel 0) get no ground truth by default...
    K, T, depth0, depth1, _ = _plane_scene()
    d8 = np.ones((S // 8, S // 8), bool)
    d8[:, -4:] = False
    gd = depth_ground_truth((S, S), (S, S), DepthView(depth0, K, mask_d8=d8), DepthView(depth1, K, mask_d8=d8), T)
    assert not np.asarray(gd.coarse.valid0)[~d8.reshape(-1)].any()
    # ... while the official quirk gives every padded cell the target of pixel (0, 0)
    shift = np.array([[1.0, 0, 20], [0, 1.0, 20], [0, 0, 1]])
    go = homography_ground_truth(shift, (S, S), (S, S), m0, None, padding="official")
    pad = ~m0[::8, ::8].reshape(-1)
    assert np.asarray(go.coarse.valid0)[pad].all()
    assert set(np.asarray(go.coarse.target0)[pad].tolist()) == {2 * (S // 8) + 2}  # (20, 20) / 8 -> cell (2, 2)


def _random_loss_inputs(gt, key=0):
    rng = np.random.default_rng(key)
    l = (S // 8) ** 2
    logits = rng.normal(size=(l, l)).astype(np.float32) * 3
    p1 = np.asarray(jax.nn.softmax(logits, 0))
    p0 = np.asarray(jax.nn.softmax(logits, 1)).T
    cas = rng.uniform(size=(S // 8, S // 8)).astype(np.float32)
    m = 64
    rows = FineRows(
        np.int32(0),
        rng.integers(0, l, m).astype(np.int32),
        rng.uniform(0, S // 2, (m, 2)).astype(np.float32),
        rng.uniform(-1, 1, (m, 2)).astype(np.float32),
        rng.uniform(0.1, 1, m).astype(np.float32),
        np.ones(m, bool),
    )
    return cas, cas[::-1].copy(), p0, p1, rows


@pytest.mark.parametrize("kind", ["no_depth", "no_overlap"])
def test_degenerate_inputs_give_empty_targets_and_finite_loss(kind):
    K, T, depth0, depth1, _ = _plane_scene()
    if kind == "no_depth":
        gt = depth_ground_truth((S, S), (S, S), DepthView(np.zeros_like(depth0), K), DepthView(np.zeros_like(depth1), K), T)
    else:
        gt = homography_ground_truth(np.array([[1.0, 0, 5000], [0, 1, 0], [0, 0, 1]]), (S, S), (S, S))
    assert int(gt.num0) == 0 and int(gt.num1) == 0
    assert not np.asarray(gt.covis0).any() and not np.asarray(gt.patches1).any()
    cas0, cas1, p0, p1, rows = _random_loss_inputs(gt)
    for has in (True, False):
        total, terms = adamatcher_loss(LossInputs(cas0, cas1, p0, p1, rows, has), gt)
        assert np.isfinite(float(total)) and float(total) > 0
        assert float(terms["refine"]) == 0.0 and int(terms["fine_correct"]) == 0
    g = jax.grad(lambda c: adamatcher_loss(LossInputs(c, cas1, p0, p1, rows, True), gt)[0])(jnp.asarray(cas0))
    assert np.isfinite(np.asarray(g)).all()


def test_focal_means_are_separate():
    x = jnp.array([0.9, 0.2, 0.1, 0.3])
    pos = jnp.array([True, True, False, False])
    lp = -0.25 * (1 - x[:2]) ** 2 * jnp.log(x[:2])
    ln = -0.75 * x[2:] ** 2 * jnp.log(1 - x[2:])
    np.testing.assert_allclose(float(focal(x, pos, ~pos)), float(lp.mean() + ln.mean()), rtol=1e-6)
    np.testing.assert_allclose(float(focal(x, pos, jnp.zeros(4, bool))), float(lp.mean()), rtol=1e-6)
    w = jnp.array([1.0, 0.0, 1.0, 1.0])  # weight-0 entries stay in the denominator
    np.testing.assert_allclose(float(focal(x, pos, ~pos, w)), float(lp[0] / 2 + ln.mean()), rtol=1e-6)


def _matching_reference(sim, gt, m0, m1):
    """The official formulation: focal loss on P0 / P1, the softmaxes of the logits."""
    return matching_loss(jax.nn.softmax(sim, axis=1).T, jax.nn.softmax(sim, axis=0), gt, m0, m1)[0]


@pytest.mark.parametrize("direction", [1, 0])
@pytest.mark.parametrize("sharpness", [4.0, 40.0])
def test_matching_loss_from_logits_equals_the_softmax_formulation(direction, sharpness):
    """The custom-VJP matching term (training's) against autodiff of `matching_loss`: value and
    gradient, either direction, unequal L0 / L1, padded cells, and logits sharp enough that many
    probabilities hit the focal loss's clamp (zero gradient there)."""
    s0, s1 = (128, 96), (96, 128)
    gt = homography_ground_truth(np.array([[1.3, 0.05, 4], [0.02, 1.25, 6], [0, 0, 1]]), s0, s1)
    assert int(gt.num1) > int(gt.num0) > 0
    if direction == 0:
        gt = gt._replace(num0=gt.num1 + 1)
    l0, l1 = s0[0] * s0[1] // 64, s1[0] * s1[1] // 64
    sim = jnp.asarray(np.random.default_rng(direction).normal(size=(l0, l1)).astype(np.float32) * sharpness)
    m0 = np.ones((s0[0] // 8, s0[1] // 8), bool)
    m0[-2:] = False
    m1 = np.ones((s1[0] // 8, s1[1] // 8), bool)
    m1[:, -1] = False
    ref, g_ref = jax.value_and_grad(_matching_reference)(sim, gt, m0, m1)
    (val, d), g = jax.jit(jax.value_and_grad(lambda x: matching_loss_from_logits(x, gt, m0, m1), has_aux=True))(sim)
    assert int(d) == direction
    if sharpness > 10:  # the clamp is exercised
        assert float(jnp.mean(jax.nn.softmax(sim, axis=1 - direction) < 1e-6)) > 0.5
    np.testing.assert_allclose(float(val), float(ref), rtol=1e-6)
    scale = float(jnp.abs(g_ref).max())
    assert scale > 0
    # At sharpness 40 the gradient is ill-conditioned (d/dx of the clamped log near 1 is ~1e6):
    # both float32 forms are ~7e-4 x scale from a float64 autodiff, the fused one no farther.
    tol = 1e-5 if sharpness < 10 else 2e-3
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), atol=tol * scale, rtol=0)


def test_matching_loss_from_logits_without_positives():
    """No ground-truth match: only the negatives' mean counts (as `focal`), and the gradient is finite."""
    gt = homography_ground_truth(np.array([[1.0, 0, 5000], [0, 1, 0], [0, 0, 1]]), (S, S), (S, S))
    assert int(gt.num0) == int(gt.num1) == 0
    n = (S // 8) ** 2
    sim = jnp.asarray(np.random.default_rng(3).normal(size=(n, n)).astype(np.float32))
    m = np.ones((S // 8, S // 8), bool)
    ref, g_ref = jax.value_and_grad(_matching_reference)(sim, gt, m, m)
    val, g = jax.value_and_grad(lambda x: matching_loss_from_logits(x, gt, m, m)[0])(sim)
    np.testing.assert_allclose(float(val), float(ref), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), atol=1e-5 * float(jnp.abs(g_ref).max()), rtol=0)


def test_adamatcher_loss_reads_the_logits_when_given():
    """`LossInputs(sim=...)` changes how the matching term is computed, not any term's value; p0 /
    p1 are then not read (garbage there changes nothing)."""
    K, T, depth0, depth1, _ = _plane_scene()
    gt = depth_ground_truth((S, S), (S, S), DepthView(depth0, K), DepthView(depth1, K), T)
    cas0, cas1, _, _, rows = _random_loss_inputs(gt)
    n = (S // 8) ** 2
    sim = jnp.asarray(np.random.default_rng(5).normal(size=(n, n)).astype(np.float32) * 3)
    p0, p1 = jax.nn.softmax(sim, axis=1).T, jax.nn.softmax(sim, axis=0)
    _, ref = adamatcher_loss(LossInputs(cas0, cas1, p0, p1, rows, True), gt)
    _, new = adamatcher_loss(LossInputs(cas0, cas1, p0 * 0 + 0.5, p1 * 0 + 0.5, rows, True, sim=sim), gt)
    assert float(ref["matching"]) > 0
    for k in ref:
        np.testing.assert_allclose(float(new[k]), float(ref[k]), rtol=1e-6, err_msg=k)
