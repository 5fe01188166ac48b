"""The swappable attentions of the interaction module against slow references written here from
their definitions: full softmax attention and QuadTree-B (dense form and explicit top-K
selection), with masks and gradients, where the fixtures of the original code do not reach
(unequal grids, masks; tests/test_variants_parity.py compares with the originals)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax import xla_options
from adamatcher_jax.nn.attention import full_attention
from adamatcher_jax.nn.quadtree import quadtree_attention

jax.config.update("jax_default_matmul_precision", "highest")


def _rand(seed, *shapes):
    keys = jax.random.split(jax.random.PRNGKey(seed), len(shapes))
    return [jax.random.normal(k, s, jnp.float32) for k, s in zip(keys, shapes, strict=True)]


def _value_and_vjp(fn, args, cot):
    """`fn(*args)` and its vjp at `cot`, as one compiled program (eagerly, each of the 80-400
    operations of an attention's forward and backward pass compiles on its own)."""

    def both(*a):
        out, vjp = jax.vjp(fn, *a)
        return out, vjp(cot)

    return xla_options.jit(both)(*args)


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
    got, grads_got = _value_and_vjp(lambda *a: full_attention(*a, qm, km), (q, k, v), cot)
    want, grads_want = _value_and_vjp(lambda *a: _full_ref(*a, qm, km), (q, k, v), cot)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert not np.any(np.asarray(got)[~np.asarray(qm)])
    for a, b in zip(grads_got, grads_want, strict=True):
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

        got, grads_got = _value_and_vjp(got_fn, (q, k, v, lw), cot)
        want, grads_want = _value_and_vjp(want_fn, (q, k, v, lw), cot)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        for a, b in zip(grads_got, grads_want, strict=True):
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
    got = xla_options.jit(lambda q, k, v: quadtree_attention(q, k, v, q_hw, kv_hw, topk=topk))(q * 2, k * 2, v)
    want = _explicit_quadtree(q * 2, k * 2, v, q_hw, kv_hw, topk)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # and it is not the dense form: the selection matters at this K
    ones_q, ones_k, zeros = np.ones(lq, bool), np.ones(lk, bool), jnp.zeros(len(topk) + 1)
    dense = xla_options.jit(lambda q, k, v: _dense_quadtree(q, k, v, q_hw, kv_hw, ones_q, ones_k, len(topk) + 1, zeros))(q * 2, k * 2, v)
    assert np.max(np.abs(np.asarray(got) - np.asarray(dense))) > 1e-3


@pytest.mark.slow
def test_quadtree_ignores_masked_keys_and_batches_under_vmap():
    q, k, v, k2 = _rand(11, (2, 64, 2, 4), (2, 64, 2, 4), (2, 64, 2, 4), (2, 64, 2, 4))
    km = jnp.arange(64)[None].repeat(2, 0) % 3 != 0
    attend = xla_options.jit(lambda q, k, v, km: quadtree_attention(q, k, v, (8, 8), (8, 8), None, km, topk=(4, 6)))
    a = attend(q, k, v, km)
    # different values (and keys) behind the masked positions change nothing
    kb = jnp.where(km[..., None, None], k, k2)
    vb = jnp.where(km[..., None, None], v, k2 * 3)
    b = attend(q, kb, vb, km)
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    # leading axes are the same as one call per item
    one = attend(q[1], k[1], v[1], km[1])
    np.testing.assert_allclose(a[1], one, rtol=1e-6, atol=1e-6)
