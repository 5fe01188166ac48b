"""The swappable attentions of the interaction module against slow references written here from
their definitions: full softmax attention, QuadTree-B (dense form and explicit top-K selection)
and ASpanFormer's global-local attention (pooled global part, directly gathered span windows),
with masks and gradients; the flow loss on a hand-computed case."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax.nn.aspan import aspan_attention, flow_loss, span_points
from adamatcher_jax.nn.attention import full_attention
from adamatcher_jax.nn.quadtree import quadtree_attention

jax.config.update("jax_default_matmul_precision", "highest")


def _rand(seed, *shapes):
    keys = jax.random.split(jax.random.PRNGKey(seed), len(shapes))
    return [jax.random.normal(k, s, jnp.float32) for k, s in zip(keys, shapes, strict=True)]


def _softmax_rows(s, valid):
    s = np.where(valid, s, -np.inf)
    s = s - s.max(-1, keepdims=True)
    e = np.exp(s)
    return e / e.sum(-1, keepdims=True)


# ------------------------------------------------------------------ full


def _full_ref(q, k, v, qm, km):
    s = jnp.einsum("...lhd,...shd->...hls", q, k) / np.sqrt(q.shape[-1])
    s = jnp.where(km[..., None, None, :], s, -jnp.inf)
    out = jnp.einsum("...hls,...shd->...lhd", jax.nn.softmax(s, -1), v)
    return out * qm[..., :, None, None]


@pytest.mark.slow
@pytest.mark.parametrize("lead", [(), (3,), (2, 2)])
def test_full_attention_is_masked_softmax_attention(lead):
    q, k, v, cot = _rand(1, (*lead, 12, 2, 8), (*lead, 20, 2, 8), (*lead, 20, 2, 8), (*lead, 12, 2, 8))
    qm = jax.random.bernoulli(jax.random.PRNGKey(2), 0.7, (*lead, 12))
    km = jax.random.bernoulli(jax.random.PRNGKey(3), 0.6, (*lead, 20)).at[..., 0].set(True)
    got, vjp_got = jax.vjp(lambda *a: full_attention(*a, qm, km), q, k, v)
    want, vjp_want = jax.vjp(lambda *a: _full_ref(*a, qm, km), q, k, v)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert not np.any(np.asarray(got)[~np.asarray(qm)])
    for a, b in zip(vjp_got(cot), vjp_want(cot), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------ quadtree


def _pool_ref(x, m):
    """2x2 mean of the valid tokens (x [h, w, ...] jnp, m [h, w] numpy): an averaging matrix built
    cell by cell, applied as one product."""
    h, w = m.shape
    avg = np.zeros((h // 2 * (w // 2), h * w), np.float32)
    for i, j in itertools.product(range(h // 2), range(w // 2)):
        cells = [(2 * i + a) * w + 2 * j + b for a in (0, 1) for b in (0, 1) if m[2 * i + a, 2 * j + b]]
        avg[i * (w // 2) + j, cells] = 1.0 / max(len(cells), 1)
    pooled = jnp.tensordot(jnp.asarray(avg), x.reshape(h * w, *x.shape[2:]), axes=1)
    return pooled.reshape(h // 2, w // 2, *x.shape[2:]), (avg.sum(1) > 0).reshape(h // 2, w // 2)


def _grids(q, k, v, q_hw, kv_hw, qm, km, levels):
    mult = 2 ** (levels - 1)

    def pad(x, hw, m):
        h, w = hw
        H, W = -(-h // mult) * mult, -(-w // mult) * mult
        g = jnp.zeros((H, W, *x.shape[1:]), x.dtype).at[:h, :w].set(x.reshape(h, w, *x.shape[1:]))
        mm = np.zeros((H, W), bool)
        mm[:h, :w] = np.asarray(m).reshape(h, w)
        return g, mm

    qg, qmm = pad(q, q_hw, qm)
    kg, kmm = pad(k, kv_hw, km)
    vg, _ = pad(v, kv_hw, km)
    qs, ks, vs = [(qg, qmm)], [(kg, kmm)], [vg]
    for _ in range(levels - 1):
        qs.append(_pool_ref(*qs[-1]))
        ks.append(_pool_ref(*ks[-1]))
        vs.append(_pool_ref(vs[-1], ks[-2][1])[0])
    return qs, ks, vs


def _dense_quadtree(q, k, v, q_hw, kv_hw, qm, km, levels, weights):
    """QuadTree-B when K covers every key: at every level each query attends to every key of that
    level; the level messages upsampled and combined with softmax(weights)."""
    qs, ks, vs = _grids(q, k, v, q_hw, kv_hw, qm, km, levels)
    w = jax.nn.softmax(weights)
    out = 0.0
    for lev in range(levels):
        (ql, _), (kl, kml), vl = qs[lev], ks[lev], vs[lev]
        hq, wq = ql.shape[:2]
        s = jnp.einsum("lhd,shd->hls", ql.reshape(hq * wq, *ql.shape[2:]), kl.reshape(-1, *kl.shape[2:])) / np.sqrt(q.shape[-1])
        s = jnp.where(kml.reshape(-1)[None, None], s, -jnp.inf)
        msg = jnp.einsum("hls,shd->lhd", jax.nn.softmax(s, -1), vl.reshape(-1, *vl.shape[2:])).reshape(hq, wq, *ql.shape[2:])
        f = 2**lev
        out = out + w[levels - 1 - lev] * jnp.repeat(jnp.repeat(msg, f, 0), f, 1)  # weights coarsest first
    h, w_ = q_hw
    return out[:h, :w_].reshape(h * w_, *q.shape[1:]) * jnp.asarray(qm)[:, None, None]


QT_CASES = [
    # q grid, kv grid, topk covering every key (coarsest first)
    ((8, 8), (8, 12), (6, 24)),
    ((6, 10), (4, 8), (2, 8)),  # padded to multiples of 4 (masked tokens)
    ((4, 4), (8, 4), (8,)),  # two levels
]


@pytest.mark.slow
@pytest.mark.parametrize("q_hw,kv_hw,topk", QT_CASES)
def test_quadtree_with_k_covering_every_key_equals_its_dense_form(q_hw, kv_hw, topk):
    lq, lk = q_hw[0] * q_hw[1], kv_hw[0] * kv_hw[1]
    q, k, v, cot = _rand(lq + lk, (lq, 2, 4), (lk, 2, 4), (lk, 2, 4), (lq, 2, 4))
    lw = jnp.asarray(np.linspace(-0.5, 0.5, len(topk) + 1), jnp.float32)
    qm = np.array(jax.random.bernoulli(jax.random.PRNGKey(5), 0.8, (lq,)))
    km = np.array(jax.random.bernoulli(jax.random.PRNGKey(6), 0.75, (lk,)))
    km[0] = True
    for masks in ((np.ones(lq, bool), np.ones(lk, bool)), (qm, km)):

        def got_fn(q, k, v, lw, masks=masks):
            return quadtree_attention(q, k, v, q_hw, kv_hw, jnp.asarray(masks[0]), jnp.asarray(masks[1]), topk=topk, level_weights=lw)

        def want_fn(q, k, v, lw, masks=masks):
            return _dense_quadtree(q, k, v, q_hw, kv_hw, *masks, len(topk) + 1, lw)

        got, vjp_got = jax.vjp(got_fn, q, k, v, lw)
        want, vjp_want = jax.vjp(want_fn, q, k, v, lw)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        for a, b in zip(vjp_got(cot), vjp_want(cot), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert not np.any(np.asarray(got)[~qm]), "a masked query gets 0"


def _explicit_quadtree(q, k, v, q_hw, kv_hw, topk):
    """QuadTree-B by explicit sets, one query and one head at a time (numpy, float64, no masks)."""
    levels = len(topk) + 1
    qs, ks, vs = _grids(q, k, v, q_hw, kv_hw, np.ones(q.shape[0], bool), np.ones(k.shape[0], bool), levels)
    qs = [np.asarray(x, np.float64) for x, _ in qs]
    ks = [np.asarray(x, np.float64) for x, _ in ks]
    vs = [np.asarray(x, np.float64) for x in vs]
    nh, d = q.shape[1:]
    out = np.zeros((*q_hw, nh, d))
    for y, x, h in itertools.product(range(q_hw[0]), range(q_hw[1]), range(nh)):
        selected = None  # key positions chosen at the level above, for this query's ancestor there
        msgs = []
        for lev in range(levels - 1, -1, -1):
            qv = qs[lev][y >> lev, x >> lev, h]
            kh, kw = ks[lev].shape[:2]
            cand = [(i, j) for i in range(kh) for j in range(kw)] if selected is None else [
                (2 * i + a, 2 * j + b) for (i, j) in selected for a in (0, 1) for b in (0, 1)
            ]  # fmt: skip
            s = np.array([ks[lev][c][h] @ qv for c in cand]) / np.sqrt(d)
            a = _softmax_rows(s, np.ones_like(s, bool))
            msgs.append(sum(ai * vs[lev][c][h] for ai, c in zip(a, cand, strict=True)))
            if lev:
                kk = topk[levels - 1 - lev]
                selected = [cand[i] for i in np.argsort(-a, kind="stable")[:kk]]
        out[y, x, h] = np.mean(msgs, axis=0)  # equal level weights
    return out.reshape(-1, nh, d)


@pytest.mark.slow
@pytest.mark.parametrize("q_hw,kv_hw,topk", [((8, 8), (8, 8), (2, 3)), ((8, 4), (4, 8), (3, 5))])
def test_quadtree_small_k_equals_explicit_selection(q_hw, kv_hw, topk):
    lq, lk = q_hw[0] * q_hw[1], kv_hw[0] * kv_hw[1]
    q, k, v = _rand(7 + lq, (lq, 2, 4), (lk, 2, 4), (lk, 2, 4))
    got = quadtree_attention(q * 2, k * 2, v, q_hw, kv_hw, topk=topk)
    want = _explicit_quadtree(q * 2, k * 2, v, q_hw, kv_hw, topk)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # and it is not the dense form: the selection matters at this K
    dense = _dense_quadtree(q * 2, k * 2, v, q_hw, kv_hw, np.ones(lq, bool), np.ones(lk, bool), len(topk) + 1, jnp.zeros(len(topk) + 1))
    assert np.max(np.abs(np.asarray(got) - np.asarray(dense))) > 1e-3


@pytest.mark.slow
def test_quadtree_ignores_masked_keys_and_batches_under_vmap():
    q, k, v, k2 = _rand(11, (2, 64, 2, 4), (2, 64, 2, 4), (2, 64, 2, 4), (2, 64, 2, 4))
    km = jnp.arange(64)[None].repeat(2, 0) % 3 != 0
    a = quadtree_attention(q, k, v, (8, 8), (8, 8), None, km, topk=(4, 6))
    # different values (and keys) behind the masked positions change nothing
    kb = jnp.where(km[..., None, None], k, k2)
    vb = jnp.where(km[..., None, None], v, k2 * 3)
    b = quadtree_attention(q, kb, vb, (8, 8), (8, 8), None, km, topk=(4, 6))
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    # leading axes are the same as one call per item
    one = quadtree_attention(q[1], k[1], v[1], (8, 8), (8, 8), None, km[1], topk=(4, 6))
    np.testing.assert_allclose(a[1], one, rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------ aspan


def _bilinear_ref(grid, m, x, y):
    h, w = m.shape
    val = np.zeros(grid.shape[-1])
    for cy, cx in itertools.product((np.floor(y), np.floor(y) + 1), (np.floor(x), np.floor(x) + 1)):
        if 0 <= cx <= w - 1 and 0 <= cy <= h - 1:
            val += (1 - abs(x - cx)) * (1 - abs(y - cy)) * grid[int(cy), int(cx)]
    nx, ny = round(x), round(y)
    ok = 0 <= nx <= w - 1 and 0 <= ny <= h - 1 and bool(m[int(ny), int(nx)])
    return val, ok


def _aspan_local_ref(q, k, v, q_hw, kv_hw, flow, log_var, km, samples, radius, group):
    (hq, wq), (hk, wk) = q_hw, kv_hw
    nh, d = q.shape[1:]
    q, k, v, flow, log_var = (np.asarray(a, np.float64) for a in (q, k, v, flow, log_var))
    kg = np.concatenate([k, v], -1).reshape(hk, wk, nh, 2 * d)
    kmg = np.asarray(km).reshape(hk, wk)
    out = np.zeros((hq, wq, nh, d))
    fl = flow.reshape(hq, wq, 2)
    sp = np.maximum(2 * radius * np.exp(0.5 * log_var.reshape(hq, wq, 2)) / samples, 1)
    offs = np.arange(samples) - samples / 2 + 0.5
    for by, bx in itertools.product(range(hq // group), range(wq // group)):
        cells = [(by * group + a, bx * group + b) for a in range(group) for b in range(group)]
        c = np.mean([fl[p] for p in cells], 0)
        s = np.mean([sp[p] for p in cells], 0)
        pts = [(c[0] + ox * s[0], c[1] + oy * s[1]) for oy in offs for ox in offs]
        sampled = [_bilinear_ref(kg.reshape(hk, wk, -1), kmg, x, y) for x, y in pts]
        vals = np.stack([a for a, _ in sampled]).reshape(len(pts), nh, 2 * d)
        ok = np.array([b for _, b in sampled])
        for p in cells:
            qv = q.reshape(hq, wq, nh, d)[p]
            for h in range(nh):
                a = _softmax_rows(vals[:, h, :d] @ qv[h] / np.sqrt(d), ok)
                out[p][h] = a @ vals[:, h, d:]
    return out.reshape(-1, nh, d)


def test_aspan_local_window_equals_direct_gather_and_global_is_pooled_attention():
    q_hw, kv_hw = (4, 8), (8, 8)
    lq, lk = 32, 64
    q, k, v = _rand(21, (lq, 2, 4), (lk, 2, 4), (lk, 2, 4))
    rng = np.random.default_rng(0)
    flow = jnp.asarray(rng.uniform(-1, 9, (lq, 2)), jnp.float32)  # some windows reach outside the grid
    log_var = jnp.asarray(rng.normal(0, 1.5, (lq, 2)), jnp.float32)
    km = jnp.asarray(rng.random(lk) > 0.2)
    qm = jnp.asarray(rng.random(lq) > 0.1)
    g, loc = aspan_attention(q, k, v, q_hw, kv_hw, flow, log_var, qm, km, pool=2, samples=4, radius=3.0, group=2)
    want = _aspan_local_ref(q, k, v, q_hw, kv_hw, flow, log_var, km, 4, 3.0, 2) * np.asarray(qm)[:, None, None]
    np.testing.assert_allclose(loc, want, rtol=1e-4, atol=1e-5)
    # global: both sides pooled 2x2 (valid tokens), full attention, nearest upsampling
    qs, ks, vs = _grids(q, k, v, q_hw, kv_hw, np.asarray(qm), np.asarray(km), 2)  # valid queries pooled
    (qp, _), (kp, kpm), vp = qs[1], ks[1], vs[1]
    pooled = _full_ref(
        qp.reshape(-1, 2, 4), kp.reshape(-1, 2, 4), vp.reshape(-1, 2, 4), jnp.ones(qp.shape[0] * qp.shape[1]), jnp.asarray(kpm.reshape(-1))
    )
    up = jnp.repeat(jnp.repeat(pooled.reshape(2, 4, 2, 4), 2, 0), 2, 1).reshape(lq, 2, 4)
    np.testing.assert_allclose(g, up * qm[:, None, None], rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_aspan_span_follows_uncertainty_and_gradients_skip_the_flow():
    flow = jnp.zeros((16, 2)) + 3.0
    tight = span_points(flow, jnp.full((16, 2), -10.0), (4, 4), samples=4, radius=5.0, group=2)
    wide = span_points(flow, jnp.full((16, 2), 4.0), (4, 4), samples=4, radius=5.0, group=2)
    # a confident flow: unit spacing (the span's minimum); an uncertain one: spacing 2 sigma / samples
    np.testing.assert_allclose(np.diff(np.unique(np.asarray(tight[0, :, 0]))), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.diff(np.unique(np.asarray(wide[0, :, 0]))), 2 * 5.0 * np.exp(2.0) / 4, rtol=1e-5)
    q, k, v = _rand(3, (16, 2, 4), (16, 2, 4), (16, 2, 4))

    def f(q, k, v, flow, lv):
        g, loc = aspan_attention(q, k, v, (4, 4), (4, 4), flow, lv, pool=2, samples=4, radius=2.0, group=2)
        return jnp.sum(g * loc) + jnp.sum(loc**2)

    grads = jax.grad(f, argnums=(0, 1, 2, 3, 4))(q, k, v, flow + 0.3, jnp.zeros((16, 2)))
    for gr in grads[:3]:
        assert np.all(np.isfinite(gr)) and np.any(gr != 0)
    assert not np.any(grads[3]) and not np.any(grads[4]), "the sampling positions are not differentiated"


def test_flow_loss_hand_case():
    # two cells with ground truth in a width-4 grid: targets 5 -> (1, 1) and 2 -> (2, 0)
    flow = jnp.asarray([[1.0, 2.0], [2.0, 0.0], [9.0, 9.0]])
    log_var = jnp.asarray([[0.0, np.log(2.0)], [1.0, 0.0], [0.0, 0.0]])
    valid = jnp.asarray([True, True, False])
    target = jnp.asarray([5, 2, 0])
    # per coordinate: lv + exp(-lv) (gt - f)^2 -> [0, ln2 + 1/2], [1, 0]
    want = (0.0 + (np.log(2.0) + 0.5) + 1.0 + 0.0) / 4
    np.testing.assert_allclose(flow_loss(flow, log_var, valid, target, 4), want, rtol=1e-6)
    assert float(flow_loss(flow, log_var, jnp.zeros(3, bool), target, 4)) == 0.0
