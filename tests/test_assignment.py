"""The pure coarse-assignment functions on hand-made inputs (no fixtures needed; the parity tests
check them against the official model where ../shared is present)."""

import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax.config import tiny
from adamatcher_jax.matching import assignment as assign


def test_patches_group_the_cells_of_each_patch():
    h, w = 8, 12  # 2 x 3 patches of 4 x 4 cells
    cells = jnp.arange(h * w)
    grouped = np.asarray(assign.to_patches(cells[:, None], (h, w))[..., 0])  # [6, 16]
    of_cell = np.asarray(assign.patch_of_cell((h, w)))
    assert grouped.shape == (6, 16)
    for k in range(6):
        assert set(of_cell[grouped[k]]) == {k}
    np.testing.assert_array_equal(grouped[1][:4], [4, 5, 6, 7])  # first row of patch (0, 1)


def test_covisible_patches_need_more_than_the_fraction_and_the_mask():
    cas = np.zeros((8, 8), np.float32)
    cas[:4, :4] = 0.9  # patch 0: all 16 cells co-visible
    cas[4:, :4][:2] = 0.9  # patch 2: 8 of 16 cells
    cas[:4, 4:][:1, :3] = 0.9  # patch 1: 3 of 16
    mask = np.ones((2, 2), bool)
    cells, patches = assign.covisible_patches(jnp.asarray(cas), jnp.asarray(mask), 0.5, 0.25)
    np.testing.assert_array_equal(np.asarray(cells), cas > 0.5)
    np.testing.assert_array_equal(np.asarray(patches), [[True, False], [True, False]])
    mask[0, 0] = False  # a padded patch is never co-visible
    _, patches = assign.covisible_patches(jnp.asarray(cas), jnp.asarray(mask), 0.5, 0.25)
    np.testing.assert_array_equal(np.asarray(patches), [[False, False], [True, False]])


def test_overlap_score_counts_captured_columns_per_capturing_patch():
    a = np.zeros((3, 5), np.float32)
    a[0, [0, 1, 2]] = 0.9  # patch 0 captures 3 columns
    a[1, [2, 3]] = 0.9  # patch 1 captures 2 (one shared)
    a[2, 4] = 0.9  # patch 2 is not co-visible: ignored
    covis = jnp.asarray([True, True, False])
    s = assign.overlap_score(jnp.asarray(a), covis, jnp.ones(5, bool), 0.5)
    assert float(s) == 4 / 2  # columns {0, 1, 2, 3} over 2 patches
    col_mask = jnp.asarray([True, True, True, False, True])  # a masked column is not captured
    assert float(assign.overlap_score(jnp.asarray(a), covis, col_mask, 0.5)) == 3 / 2
    assert float(assign.overlap_score(jnp.zeros((3, 5)), covis, jnp.ones(5, bool), 0.5)) == 0.0


def test_direction_and_scale():
    d, s = assign.direction_and_scale(jnp.float32(2.0), jnp.float32(5.0), 8.0)
    assert (int(d), float(s)) == (1, 2.5)
    d, s = assign.direction_and_scale(jnp.float32(3.0), jnp.float32(3.0), 8.0)  # tie -> direction 0
    assert (int(d), float(s)) == (0, 1.0)
    d, s = assign.direction_and_scale(jnp.float32(1.0), jnp.float32(20.0), 8.0)  # clamped
    assert (int(d), float(s)) == (1, 8.0)
    d, s = assign.direction_and_scale(jnp.float32(4.0), jnp.float32(0.0), 8.0)  # divisor 0 -> max
    assert (int(d), float(s)) == (0, 8.0)


def test_dense_proposals_many_to_one_with_a_row_limit():
    # rows = image-0 cells, columns = query cells; columns 0-2 all point to row 0, 3 to row 1
    p = np.full((2, 5), 0.05, np.float32)
    p[0, [0, 1, 2]] = [0.9, 0.8, 0.7]
    p[1, 3] = 0.95
    p[1, 4] = 0.4  # below the threshold
    partner, score, valid = assign.dense_proposals(jnp.asarray(p), jnp.ones(2, bool), jnp.ones(5, bool), 2, 0.5)
    np.testing.assert_array_equal(np.asarray(partner)[:4], [0, 0, 0, 1])
    # row 0 keeps its 2 largest columns (patch limit k = 2): column 2 is dropped
    np.testing.assert_array_equal(np.asarray(valid), [True, True, False, True, False])
    np.testing.assert_allclose(np.asarray(score)[[0, 1, 3]], [0.9, 0.8, 0.95])
    # a row outside the co-visible patches proposes nothing
    _, _, valid = assign.dense_proposals(jnp.asarray(p), jnp.asarray([True, False]), jnp.ones(5, bool), 2, 0.5)
    np.testing.assert_array_equal(np.asarray(valid), [True, True, False, False, False])


def test_mutual_nearest_and_slot_selection():
    sim = np.full((3, 3), -5.0, np.float32)
    sim[0, 1] = sim[1, 0] = 5.0  # 0 <-> 1 and 1 <-> 0 mutual
    sim[2, 0] = 4.0  # 2 -> 0, but 0's best is 1: not mutual
    sc = assign.CoarseScores(
        jnp.asarray(sim), jnp.asarray(np.exp(sim) / np.exp(sim).sum(0)), jnp.asarray(np.exp(sim) / np.exp(sim).sum(1, keepdims=True))
    )
    props = assign.mutual_nearest_proposals(sc, jnp.ones(3, bool), jnp.ones(3, bool), 0.1, 4)
    np.testing.assert_array_equal(np.asarray(props.valid), [True, True, False, False])
    np.testing.assert_array_equal(np.asarray(props.cell1)[:2], [1, 0])
    slots, num = assign.select_slots(props, 3)
    assert int(num) == 2 and np.asarray(slots.valid).tolist() == [True, True, False]
    s = np.asarray(slots.score)
    assert s[0] >= s[1] > 0.1


def test_coarse_assignment_of_identical_images_is_the_identity():
    """Two copies of the same distinct features, everything co-visible: direction 0, scale 1 and
    every cell matched to itself."""
    cfg = tiny()
    h = w = 8
    rng = np.random.default_rng(0)
    y = rng.normal(size=(h * w, 32)).astype(np.float32) * 4
    cas = jnp.ones((h, w), jnp.float32)
    m8, m32 = jnp.ones((h, w), bool), jnp.ones((h // 4, w // 4), bool)
    r = assign.coarse_assignment(jnp.asarray(y), jnp.asarray(y), cas, cas, m8, m8, m32, m32, cfg)
    assert int(r.direction) == 0 and float(r.scale) == 1.0
    v = np.asarray(r.proposals.valid)
    assert v.sum() == h * w
    np.testing.assert_array_equal(np.asarray(r.proposals.cell0)[v], np.asarray(r.proposals.cell1)[v])


def test_fast_forms_of_argmax_patch_sums_and_transposed_proposals():
    """The [L, L] reductions the coarse stage runs in XLA-CPU-friendly forms give the plain ones'
    results: first_argmax == jnp.argmax (lowest index among ties) on both axes, patch sums of the
    transposed layout == those of the transpose, dense proposals from p.T == those from p."""
    rng = np.random.default_rng(3)
    x = rng.integers(0, 4, size=(48, 64)).astype(np.float32)  # many ties
    for axis in (0, 1):
        np.testing.assert_array_equal(np.asarray(assign.first_argmax(jnp.asarray(x), axis)), np.argmax(x, axis))
    h, w = 8, 12
    p = rng.dirichlet(np.ones(h * w) * 0.05, size=40).T.astype(np.float32)  # [L_rows = 96, 40], columns sum to 1
    a = np.asarray(assign.patch_probabilities(jnp.asarray(p), (h, w)))
    np.testing.assert_allclose(np.asarray(assign.patch_probabilities_t(jnp.asarray(p.T), (h, w))), a, rtol=1e-6, atol=1e-7)
    ref = p.reshape(h // 4, 4, w // 4, 4, 40).transpose(0, 2, 1, 3, 4).reshape(-1, 16, 40).sum(1)
    np.testing.assert_allclose(a, np.minimum(ref, 1 - 1e-6), rtol=1e-6)
    cov = jnp.asarray(rng.uniform(size=h * w) > 0.2)
    cm = jnp.asarray(rng.uniform(size=40) > 0.1)
    plain = assign.dense_proposals(jnp.asarray(p), cov, cm, 5, 0.3)
    trans = assign.dense_proposals(jnp.asarray(p.T), cov, cm, 5, 0.3, transposed=True)
    assert int(np.asarray(plain[2]).sum()) > 5
    for u, v in zip(plain, trans, strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


@pytest.mark.parametrize("threshold", [0.5, 0.7, 0.3])
def test_dense_proposals_follow_the_official_rule(threshold):
    """(i, j) is proposed iff P[i, j] > threshold, row i is co-visible and j is among the 5 largest
    entries of row i (spec 8.4), checked against a direct numpy reading of the rule on peaky
    column-stochastic matrices; at >= 0.5 (partner read off the top-k lists) and below 0.5
    (partner = the column's argmax), in both layouts."""
    rng = np.random.default_rng(int(threshold * 10))
    lr, lc, k = 64, 48, 5
    p = rng.dirichlet(np.full(lr, 0.03), size=lc).T.astype(np.float32)  # columns sum to one
    cov = rng.uniform(size=lr) > 0.2
    cm = rng.uniform(size=lc) > 0.1
    pm = p * cm[None, :]
    top = np.argsort(-pm, axis=1, kind="stable")[:, :k]
    want = np.zeros(lc, bool)
    partner_want = np.argmax(pm, axis=0)
    for i in np.flatnonzero(cov):
        for j in top[i]:
            if pm[i, j] > threshold:
                want[j] = True
                if threshold >= 0.5:
                    assert partner_want[j] == i
    for transposed in (False, True):
        arg = jnp.asarray(p.T if transposed else p)
        partner, score, valid = assign.dense_proposals(arg, jnp.asarray(cov), jnp.asarray(cm), k, threshold, transposed=transposed)
        valid = np.asarray(valid)
        np.testing.assert_array_equal(valid, want & (pm.max(0) > threshold))
        assert valid.sum() >= 5
        np.testing.assert_array_equal(np.asarray(partner)[valid], partner_want[valid])
        np.testing.assert_array_equal(np.asarray(score)[valid], pm[partner_want[valid], np.flatnonzero(valid)])


@pytest.mark.parametrize("threshold", [0.5, 0.7, 0.3, 0.2])
def test_dense_proposals_row_limit_with_many_candidates_and_ties(threshold):
    """Rows with far more than k columns above the threshold, many of them tied: the rank among a
    row's candidates selects exactly the official top-k (lower column index first among equal
    values, as `lax.top_k`), in both layouts, with column masks and non-co-visible rows; below 0.5
    the candidates include entries that are not their column's maximum."""
    rng = np.random.default_rng(7)
    lr, lc, k = 6, 150, 5
    peak_row = rng.integers(0, lr, lc)
    low = threshold < 0.5  # then also entries that are not their column's maximum pass
    peak = rng.choice(np.float32([0.6, 0.75, 0.75, 0.9]), lc)  # ties within rows
    p = np.zeros((lr, lc), np.float32)
    for j in range(lc):
        rest = rng.dirichlet(np.ones(lr - 1)).astype(np.float32) * (1 - peak[j])
        p[np.arange(lr) != peak_row[j], j] = rest
        p[peak_row[j], j] = peak[j]
    if low:  # several entries above the threshold per column, tied values, columns summing to <= 1
        lc, rng = 32, np.random.default_rng(14)  # a draw where keeping 1 or 2 entries per column would differ
        p = (np.floor(rng.dirichlet(np.full(lr, 0.6), size=lc).T / 0.05) * 0.05).astype(np.float32)
    cov = np.array([True, True, False, True, True, True])
    cm = rng.uniform(size=lc) > 0.15
    pm = p * cm[None, :]
    top = np.argsort(-pm, axis=1, kind="stable")[:, :k]
    want = np.zeros(lc, bool)
    for i in np.flatnonzero(cov):
        want[top[i][pm[i, top[i]] > threshold]] = True
    want &= pm.max(0) > threshold  # the partner (column argmax) must pass too
    if threshold < 0.5:
        assert ((pm > threshold).sum(0) > 1).any()  # columns with several entries above it
    assert ((pm > threshold).sum(1) > k).any() if low else ((pm > threshold).sum(1) > k).all()  # the limit binds
    for transposed in (False, True):
        arg = jnp.asarray(p.T if transposed else p)
        partner, score, valid = assign.dense_proposals(arg, jnp.asarray(cov), jnp.asarray(cm), k, threshold, transposed=transposed)
        valid = np.asarray(valid)
        np.testing.assert_array_equal(valid, want)
        best = np.argmax(pm, axis=0)
        np.testing.assert_array_equal(np.asarray(partner)[valid], best[valid])
        np.testing.assert_array_equal(np.asarray(score)[valid], pm[best[valid], np.flatnonzero(valid)])
        if threshold >= 0.5:
            assert np.all(np.asarray(partner)[~valid] == 0)
        else:  # the column's argmax for every column
            np.testing.assert_array_equal(np.asarray(partner), np.argmax(pm, axis=0))
