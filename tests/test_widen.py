"""`widen.widen_fine`: the wide model computes what the narrow one did, and its copies can diverge."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax import bundled, io, xla_options
from adamatcher_jax.api import functional
from adamatcher_jax.convert import abstract_model, load_official, load_official_into, pop_saved_config, read_state_dict
from adamatcher_jax.widen import _head_order, _split, widen_fine, widen_npz

ASSETS = bundled.default_weights().parent


@pytest.fixture(scope="module")
def narrow():
    sd = read_state_dict(bundled.default_weights())
    return sd, pop_saved_config(sd)


@pytest.fixture(scope="module")
def wide(narrow):
    return widen_fine(*narrow, 32, seed=3, jitter=1.0)  # splits of both signs: the demanding case


def _model(cfg, sd):
    return load_official_into(abstract_model(cfg), sd)


def _match(cfg, sd, p0, p1):
    apply, variables = functional(_model(cfg, sd))
    with jax.default_matmul_precision("highest"):
        return jax.device_get(xla_options.jit(apply)(variables, p0.image, p1.image))


def test_wide_config_and_shapes(narrow, wide):
    sd, cfg = narrow
    wsd, wcfg = wide
    assert (wcfg.initial_dim, wcfg.block_dims, wcfg.d_fine, wcfg.fine_groups) == (32, (32, 24, 32), 32, 8)
    assert dataclasses.replace(wcfg, initial_dim=16, block_dims=(16, 24, 32), d_fine=16, fine_groups=4) == cfg
    assert set(wsd) == set(sd)
    assert wsd["fine_module.heatmap_conv.0.weight"].shape == (32, 32, 3, 3)
    assert wsd["backbone.layer2.0.conv1.weight"].shape == (24, 32, 3, 3)
    # the coarse path is untouched
    for k in ("backbone.layer3.0.conv1.weight", "feature_interaction.layers1.0.q_proj.weight"):
        np.testing.assert_array_equal(wsd[k], sd[k])


def test_copies_split_the_old_weight_unevenly(narrow, wide):
    """Each old input column is split over its copies: they sum to it, but differ (so training
    can move them apart)."""
    sd, cfg = narrow
    wsd, _ = wide
    order = _head_order(16, 32, cfg.nhead)
    old = sd["fine_module.attention.layers.0.q_proj.weight"]
    new = wsd["fine_module.attention.layers.0.q_proj.weight"]
    rows = new[[int(np.flatnonzero(order == o)[0]) for o in range(16)]]  # one copy of each old row
    summed = np.zeros_like(old)
    for k, o in enumerate(order):
        summed[:, o] += rows[:, k]
    np.testing.assert_allclose(summed, old, rtol=1e-5, atol=1e-7)
    a, b = np.flatnonzero(order == 0)
    assert not np.allclose(rows[:, a], rows[:, b])


@pytest.mark.parametrize("jitter", [0.0, 0.2, 1.0])
def test_split_factors_sum_to_one_and_take_opposite_signs_at_large_jitter(jitter):
    order = _head_order(16, 48, 4)  # three copies
    f = _split(order, np.random.default_rng(0), jitter)
    np.testing.assert_allclose(np.bincount(order, weights=f), 1.0, rtol=1e-12)
    if jitter == 0.0:
        np.testing.assert_array_equal(f, 1.0 / 3.0)
    else:
        assert f.std() > 0.1 * jitter
    assert (f.min() < 0) == (jitter == 1.0)


@pytest.mark.slow
def test_wide_model_matches_like_the_narrow_one(narrow, wide):
    a = io.read_image(ASSETS / "st_pauls_0.jpg")
    b = io.read_image(ASSETS / "st_pauls_1.jpg")
    p0, p1 = io.prepare(a, 256), io.prepare(b, 256)
    m0 = _match(narrow[1], narrow[0], p0, p1)
    m1 = _match(wide[1], wide[0], p0, p1)
    assert int(m0.valid.sum()) > 100
    np.testing.assert_array_equal(m0.valid, m1.valid)

    def by_cells(m):  # slots of equal confidence may swap under float rounding: compare by the cells
        v = m.valid
        order = np.lexsort((m.cell1[v], m.cell0[v]))
        return m.cell0[v][order], m.cell1[v][order], m.keypoints0[v][order], m.keypoints1[v][order], m.std[v][order]

    (c0, c1, k0, k1, s0), (d0, d1, q0, q1, t0) = by_cells(m0), by_cells(m1)
    np.testing.assert_array_equal(c0, d0)
    np.testing.assert_array_equal(c1, d1)
    np.testing.assert_allclose(q0, k0, atol=1e-3)
    np.testing.assert_allclose(q1, k1, atol=1e-3)
    np.testing.assert_allclose(t0, s0, atol=1e-4)
    assert float(m1.scale) == pytest.approx(float(m0.scale), abs=1e-6)


def test_backbone_in_training_mode_repeats_the_fine_features(narrow, wide):
    """Batch statistics of repeated channels are the old ones: the 1/2 map is the old one repeated."""
    x = jax.random.uniform(jax.random.key(0), (2, 64, 64, 3))
    outs = []
    for sd, cfg in (narrow, wide):
        m = _model(cfg, sd)
        m.train()
        with jax.default_matmul_precision("highest"):
            outs.append(m.backbone(x))
    (f8, f2), (wf8, wf2) = outs
    np.testing.assert_allclose(wf8, f8, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(wf2, jnp.take(f2, _head_order(16, 32, narrow[1].nhead), axis=-1), rtol=1e-4, atol=1e-5)


def test_widen_npz_writes_a_loadable_wide_model(tmp_path):
    out = tmp_path / "wide.npz"
    cfg = widen_npz(bundled.default_weights(), out, 48, seed=0)
    assert cfg.d_fine == 48 and cfg.fine_groups == 12
    assert load_official(out).cfg == cfg


def test_bad_requests_are_clear_errors(narrow, tmp_path):
    sd, cfg = narrow
    with pytest.raises(ValueError, match="whole multiple"):
        widen_fine(sd, cfg, 24)
    with pytest.raises(ValueError, match="whole multiple"):
        widen_fine(sd, cfg, 16)
    with pytest.raises(ValueError, match="initial_dim == d_fine"):
        widen_fine(sd, dataclasses.replace(cfg, initial_dim=8), 32)
    with pytest.raises(ValueError, match="jitter"):
        widen_fine(sd, cfg, 32, jitter=-0.1)
    with pytest.raises(KeyError, match="fine_module.down_proj.weight"):
        widen_fine({k: v for k, v in sd.items() if k != "fine_module.down_proj.weight"}, cfg, 32)
    np.savez(tmp_path / "noconfig.npz", **sd)
    with pytest.raises(ValueError, match="no saved config"):
        widen_npz(tmp_path / "noconfig.npz", tmp_path / "x.npz", 32)
