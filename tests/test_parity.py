"""Parity with the official PyTorch model on every fixture pair of shared/reference.

Tolerances from shared/reference/README.md: features rtol 1e-5 (max|d| / max|x|), probabilities
atol 1e-3, final keypoints 5e-4 px; the match set compared as a set, excluding tie rows.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax import xla_options
from adamatcher_jax.api import functional
from adamatcher_jax.matching import refinement as R
from adamatcher_jax.nn.fine import FinePair

from .conftest import PAIRS, assert_matches_official, load_pair, official_matches, pair_inputs

FEAT_RTOL = 1e-5
PROB_ATOL = 1e-3
KPT_ATOL = 5e-4


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


@pytest.fixture(scope="module")
def japply(official_model):
    apply, variables = functional(official_model, return_intermediates=True)
    f = xla_options.jit(apply)
    return lambda *a, **k: f(variables, *a, **k)


# the smallest pair in the fast tier (`-m "not slow"`), the other three in the full suite
@pytest.fixture(scope="module", params=[PAIRS[0], *(pytest.param(p, marks=pytest.mark.slow) for p in PAIRS[1:])])
def run(request, japply):
    z = load_pair(request.param)
    im0, im1, kw = pair_inputs(z)
    out, inter = japply(im0, im1, **kw)
    return z, jax.device_get(out), jax.device_get(inter)


def _at(z, key, full, sel_key):
    """Our full tensor in the fixture's storage: `key` full, or `key@sel` at selected positions."""
    if key in z:
        return full, z[key]
    return full.reshape(-1, full.shape[-1])[z[sel_key]], z[key + "@sel"]


def test_features(run):
    z, out, it = run
    f, I = it.features, it.interaction
    checks = {
        "backbone.feat_d8_0": (f.f8_0, "sel.l8_img0_flat"),
        "backbone.feat_d8_1": (f.f8_1, "sel.l8_img1_flat"),
        "backbone.feat_d2_0": (f.f2_0, "sel.l2_img0_flat"),
        "backbone.feat_d2_1": (f.f2_1, "sel.l2_img1_flat"),
        "ficas.stage1.1_cross.x0": (I.mem0, "sel.l8_img0_flat"),
        "ficas.stage1.1_cross.x1": (I.mem1, "sel.l8_img1_flat"),
        "ficas.stage2.x0_mid": (I.x0_mid, "sel.l8_img0_flat"),
        "ficas.stage2.x1_mid": (I.x1_mid, "sel.l8_img1_flat"),
        "ficas.stage3.1_cross.x0": (I.y0, "sel.l8_img0_flat"),
        "ficas.stage3.1_cross.x1": (I.y1, "sel.l8_img1_flat"),
    }
    for key, (ours, sel) in checks.items():
        ours = np.asarray(ours)
        if key in z:  # full storage: NCHW / NLC with batch
            ref = z[key][0]
            if ref.ndim == 3 and key.startswith("backbone"):
                ref = ref.transpose(1, 2, 0)
            a, b = ours.reshape(ref.shape), ref
        else:
            a, b = ours.reshape(-1, ours.shape[-1])[z[sel]], z[key + "@sel"]
        assert rel_err(a, b) < FEAT_RTOL, key
    for i in (0, 1):
        assert rel_err(getattr(I, f"query{i}"), z[f"ficas.decoder.hs{i}"][0]) < FEAT_RTOL
        assert rel_err(getattr(I, f"hs{i}"), z[f"ficas.stage2.hs{i}"][0]) < FEAT_RTOL


def _check_attn_mask(ours, ref_logit, ref_mask):
    """attn_mask = sigmoid(<hs, x_mid>) with logits up to ~700: the feature tolerance (1e-5 of
    max|logit|) becomes up to 0.25 * 1e-5 * 700 = 1.7e-3 on the sigmoid, above PROB_ATOL (measured
    1.04e-3 on one element on an AMD EPYC CPU, 0.75e-3 on Intel). So: the logit, recovered from our
    mask where it is not saturated, within the feature tolerance; the mask within what that allows."""
    m = np.asarray(ours, np.float64)
    live = (m > 1e-3) & (m < 1 - 1e-3)
    scale = np.abs(ref_logit).max()
    if live.any():
        assert np.abs(np.log(m[live] / (1 - m[live])) - ref_logit[live]).max() < FEAT_RTOL * scale
    np.testing.assert_allclose(m, ref_mask, atol=max(PROB_ATOL, 0.25 * FEAT_RTOL * scale))


def test_covisibility_and_probabilities(run):
    z, out, it = run
    I, C = it.interaction, it.coarse
    for i in (0, 1):
        np.testing.assert_allclose(getattr(I, f"cas{i}"), z[f"ficas.cas_score{i}"][0], atol=PROB_ATOL)
        _check_attn_mask(getattr(I, f"attn_mask{i}"), z[f"cas.attn_logit{i}"][0, 0], z[f"cas.attn_mask{i}"][0, 0])
        np.testing.assert_allclose(getattr(out, f"covisibility{i}"), z[f"ficas.cas_score{i}"][0], atol=PROB_ATOL)
    sim = np.asarray(C.scores.sim)
    if "coarse.sim_matrix" in z:
        assert rel_err(sim, z["coarse.sim_matrix"][0]) < FEAT_RTOL * 10
        np.testing.assert_allclose(C.scores.p1, z["coarse.mask1_scores"][0], atol=PROB_ATOL)
        np.testing.assert_allclose(C.scores.p0, z["coarse.mask0_scores"][0], atol=PROB_ATOL)
        np.testing.assert_allclose(C.patch_prob1, z["coarse.instance_masks_d"][0], atol=PROB_ATOL)
        np.testing.assert_allclose(C.patch_prob0, z["coarse.query_masks_d"][0], atol=PROB_ATOL)
    else:
        rows = z["sel.l8_img0_simcrop_flat"]
        cols = z["sel.l8_img1_simcrop_flat"]
        assert rel_err(sim[rows], z["coarse.sim_matrix@rows_simcrop0"]) < FEAT_RTOL * 10
        assert rel_err(sim[:, cols], z["coarse.sim_matrix@cols_simcrop1"]) < FEAT_RTOL * 10
        for key, ours in (
            ("coarse.mask1_scores", C.scores.p1),
            ("coarse.mask0_scores", C.scores.p0),
            ("coarse.instance_masks_d", C.patch_prob1),
            ("coarse.query_masks_d", C.patch_prob0),
        ):
            ours = np.asarray(ours)
            np.testing.assert_allclose(ours.max(0), z[key + "@max_dim0"], atol=PROB_ATOL, err_msg=key)
            np.testing.assert_allclose(ours.max(1), z[key + "@max_dim1"], atol=PROB_ATOL, err_msg=key)
            idx = z[key + "@coo_idx"]
            np.testing.assert_allclose(ours[idx[:, 0], idx[:, 1]], z[key + "@coo_val"], atol=PROB_ATOL, err_msg=key)


def test_discrete_decisions(run):
    z, out, it = run
    C = it.coarse
    np.testing.assert_array_equal(C.covis_patches0, z["out.pred_class0_l0"][0])
    np.testing.assert_array_equal(C.covis_patches1, z["out.pred_class1_l0"][0])
    np.testing.assert_array_equal(C.covis_cells0, z["out.pred_class0_l1"][0])
    np.testing.assert_array_equal(C.covis_cells1, z["out.pred_class1_l1"][0])
    np.testing.assert_allclose(C.overlap0, z["out.overlap_scores0"][0], rtol=1e-6)
    np.testing.assert_allclose(C.overlap1, z["out.overlap_scores1"][0], rtol=1e-6)
    assert int(out.direction) == (1 if len(z["out.b_ids1_l1"]) else 0)
    np.testing.assert_allclose(out.scale, z["out.scales"][0], rtol=1e-6)
    assert int(R.window_size(out.scale)) == int(np.floor(5 * np.float64(z["out.scales"][0])))


def test_match_set_and_keypoints(run):
    z, out, it = run
    assert_matches_official(out, z, kpt_atol=KPT_ATOL, prob_atol=PROB_ATOL)


@pytest.mark.parametrize("short", [True, False], ids=["inference_form", "training_form"])
@pytest.mark.parametrize("prefix", ["", "forced_scale."])
def test_fine_stage_teacher_forced(official_model, prefix, short):
    """The fine stage on the official match list of pair (d), including the re-run at scale 2.3,
    with the window attention contracted as inference does (short) and as training does."""
    z = load_pair("tiny_full_128x160")
    im0, im1, _ = pair_inputs(z)
    m = official_model
    with jax.default_matmul_precision("highest"):
        f = m.features(jnp.asarray(im0), jnp.asarray(im1))
        I = m.interact(f.f8_0, f.f8_1, jnp.ones((16, 20), bool), jnp.ones((16, 20), bool))
        c0, c1 = (jnp.asarray(c, jnp.int32) for c in official_matches(z))
        direction = jnp.int32(1 if len(z["out.b_ids1_l1"]) else 0)
        scale = jnp.float32(z[prefix + "out.scales"][0])
        nw = R.window_size(scale)
        assert int(nw) == int(np.floor(5 * np.float64(z[prefix + "out.scales"][0])))
        canvas = [c for c in m.cfg.fine_canvas_sizes if c >= int(nw)][0]
        res, fi = m.fine_module.intermediates(FinePair(f.f2_0, f.f2_1, I.y0, I.y1, 20, 20), c0, c1, direction, nw, canvas, short=short)
    n = int(nw)
    nf = int(z["meta.NF_forced" if prefix else "meta.NF"])
    for key, ours in (
        ("fine.win_query_raw", fi.win_query),
        ("fine.win_other_raw", fi.win_other),
        ("fine.win_query_merged", fi.merged_query),
        ("fine.win_other_merged", fi.merged_other),
        ("fine.attn_self_out_query", fi.self_query),
        ("fine.attn_self_out_other", fi.self_other),
        ("fine.win_query_att", fi.att_query),
        ("fine.win_other_att", fi.att_other),
    ):
        ours = np.asarray(ours)
        assert rel_err(ours[:nf], z[prefix + key + "@first"]) < FEAT_RTOL, key
        assert rel_err(np.linalg.norm(ours, axis=-1), z[prefix + key + "@norm"]) < FEAT_RTOL, key
    aligned = np.asarray(fi.aligned)[:, :n, :n].reshape(len(c0), n * n, -1)
    assert rel_err(aligned[:nf], z[prefix + "fine.win_other_aligned@first"]) < FEAT_RTOL
    logits = np.asarray(fi.heatmap_logits)[:, :n, :n].reshape(len(c0), n * n)
    assert rel_err(logits, z[prefix + "fine.heatmap_logits"][..., 0]) < FEAT_RTOL
    np.testing.assert_allclose(np.asarray(fi.heatmap)[:, :n, :n], z[prefix + "fine.heatmap"], atol=5e-5)
    side = "1from0" if int(direction) == 0 else "0from1"
    np.testing.assert_allclose(res.rel, z[prefix + f"out.relative_kpts{side}_l2"], atol=KPT_ATOL / 4)  # 4 * rel is the keypoint offset
    std_ref = z[prefix + ("out.std1" if int(direction) == 0 else "out.std0")]
    np.testing.assert_allclose(res.std, std_ref, atol=1e-4)
