"""Linear attention's block-diagonal contraction against the per-head definition."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax.nn.attention import linear_attention


def _per_head(q, k, v, q_mask=None, kv_mask=None, eps=1e-6):
    """The definition, head by head (the einsums the official code writes)."""
    qf, kf = jax.nn.elu(q) + 1.0, jax.nn.elu(k) + 1.0
    if q_mask is not None:
        qf = qf * q_mask[..., :, None, None]
    if kv_mask is not None:
        kf = kf * kv_mask[..., :, None, None]
        v = v * kv_mask[..., :, None, None]
    s = v.shape[-3]
    v = v / s
    kv = jnp.einsum("...shd,...shv->...hdv", kf, v)
    z = 1.0 / (jnp.einsum("...lhd,...hd->...lh", qf, kf.sum(-3)) + eps)
    return jnp.einsum("...lhd,...hdv->...lhv", qf, kv) * z[..., None] * s


# no leading axis, one (windows / pairs), two (pairs x windows); heads of the tiny and outdoor presets
@pytest.mark.parametrize(
    "lead,l,s,h,d",
    [((), 30, 30, 4, 8), ((3,), 25, 25, 8, 16), ((2, 3), 12, 20, 4, 4), ((2,), 40, 17, 2, 16)],
)
def test_block_diagonal_contraction_equals_per_head_definition(lead, l, s, h, d):
    keys = jax.random.split(jax.random.PRNGKey(l + s + h), 6)
    q = jax.random.normal(keys[0], (*lead, l, h, d)) * 2
    k = jax.random.normal(keys[1], (*lead, s, h, d)) * 2
    v = jax.random.normal(keys[2], (*lead, s, h, d))
    qm = jax.random.bernoulli(keys[3], 0.8, (*lead, l))
    km = jax.random.bernoulli(keys[4], 0.7, (*lead, s))
    cot = jax.random.normal(keys[5], (*lead, l, h, d))
    with jax.default_matmul_precision("highest"):
        for masks in ((None, None), (qm, km)):
            want, vjp_want = jax.vjp(lambda *a, m=masks: _per_head(*a, *m), q, k, v)
            got, vjp_got = jax.vjp(lambda *a, m=masks: linear_attention(*a, *m), q, k, v)
            scale = float(jnp.max(jnp.abs(want)))
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-6, atol=2e-6 * scale)
            if masks[0] is not None:
                assert not np.any(np.asarray(got)[~np.asarray(qm)]), "a masked query must get 0"
            for g_got, g_want in zip(vjp_got(cot), vjp_want(cot), strict=True):
                np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(g_want))))
