"""Ground truth and loss against the official supervision fixtures (shared/reference/supervision)."""

import jax
import numpy as np
import pytest

from adamatcher_jax.losses import FineRows, LossInputs, adamatcher_loss, matching_loss_from_logits
from adamatcher_jax.supervision import DepthView, GroundTruth, LevelMatches, conf_matrix0, conf_matrix1, depth_ground_truth

from .conftest import REFERENCE, require

SUP = REFERENCE / "supervision"
CASES = ["plane_zoom", "plane_zoom_swapped", "two_planes_megadepth", "plane_zoom_nodepth1", "plane_zoom_nodepth"]
LOSS_CASES = ["plane_zoom", "plane_zoom_swapped", "two_planes_megadepth"]


def load(name):
    z = np.load(require(SUP / f"{name}.npz"))
    return {k: z[k] for k in z.files}


def ours(z):
    hw0 = z["input.image0_rgb_u8"].shape[:2]
    hw1 = z["input.image1_rgb_u8"].shape[:2]
    views = [
        DepthView(
            *(z[f"input.{k}{i}"][0] for k in ("depth", "K", "scale", "scale_wh")),
            z[f"input.mask{i}_d8"][0] if "input.mask0_d8" in z else None,
        )
        for i in (0, 1)
    ]
    # jitted, as the training step computes it (and one program per size instead of ~2000 eager
    # operations: 39 -> 9 s for the five cases, the same results)
    gt = jax.jit(depth_ground_truth, static_argnums=(0, 1), static_argnames="padding")
    return gt(hw0, hw1, *views, z["input.T_0to1"][0], z["input.T_1to0"][0], padding="official")


@pytest.fixture(scope="module")
def computed():
    return {c: (load(f"supervision_{c}"), ours(load(f"supervision_{c}"))) for c in CASES}


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
def test_ground_truth_equals_official(computed, case):
    z, gt = computed[case]
    c = gt.coarse
    v0, v1 = np.asarray(c.valid0), np.asarray(c.valid1)
    # id lists, in the official order
    np.testing.assert_array_equal(np.nonzero(v0)[0], z["spv.spv_i_ids0_l1"])
    np.testing.assert_array_equal(np.asarray(c.target0)[v0], z["spv.spv_j_ids0_l1"])
    np.testing.assert_array_equal(np.nonzero(v1)[0], z["spv.spv_j_ids1_l1"])
    np.testing.assert_array_equal(np.asarray(c.target1)[v1], z["spv.spv_i_ids1_l1"])
    # patch / sub-cell decomposition of the targets
    w0 = z["spv.spv_class_l1_gt0"].shape[2]
    t1 = np.asarray(c.target1)[v1]
    np.testing.assert_array_equal((t1 % w0) // 4 + (t1 // w0 // 4) * (w0 // 4), z["spv.spv_i_ids1_l0"])
    np.testing.assert_array_equal((t1 % w0) % 4 + (t1 // w0 % 4) * 4, z["spv.spv_i_ids1_l0l1"])
    # dense targets, co-visibility, patches
    l0, l1 = v0.shape[0], v1.shape[0]
    np.testing.assert_array_equal(np.asarray(conf_matrix1(c, l0)), z["spv.spv_conf_matrix1_l1"][0])
    np.testing.assert_array_equal(np.asarray(conf_matrix0(c, l1)), z["spv.spv_conf_matrix0_l1"][0])
    np.testing.assert_array_equal(np.asarray(gt.covis0), z["spv.spv_class_l1_gt0"][0])
    np.testing.assert_array_equal(np.asarray(gt.covis1), z["spv.spv_class_l1_gt1"][0])
    np.testing.assert_array_equal(np.nonzero(np.asarray(gt.patches0).reshape(-1))[0], z["spv.spv_class_k0_l0_ids"])
    np.testing.assert_array_equal(np.nonzero(np.asarray(gt.patches1).reshape(-1))[0], z["spv.spv_class_k1_l0_ids"])
    np.testing.assert_array_equal(np.asarray(gt.fine_valid0), z["aux.s2.out.depth_mask0"][0])
    np.testing.assert_array_equal(np.asarray(gt.fine_valid1), z["aux.s2.out.depth_mask1"][0])
    assert bool(c.consistency_dropped) == bool(z["aux.s8.consistency_dropped"])
    # fine-loss points: grid exact, warps (incl. rows without GT) within 1e-3 px
    np.testing.assert_array_equal(np.asarray(c.grid0), z["spv.spv_pt0_i_l1"][0])
    np.testing.assert_array_equal(np.asarray(c.grid1), z["spv.spv_pt1_i_l1"][0])
    np.testing.assert_allclose(np.asarray(c.warp0), z["spv.spv_w_pt0_i_l1"][0], atol=1e-3, rtol=0)
    np.testing.assert_allclose(np.asarray(c.warp1), z["spv.spv_w_pt1_i_l1"][0], atol=1e-3, rtol=0)


def test_fallback_and_empty_cases_are_flagged(computed):
    assert int(computed["plane_zoom_nodepth1"][1].coarse.fallback) == 1  # direction 1 derived from 0
    assert int(computed["plane_zoom"][1].coarse.fallback) == 0
    empty = computed["plane_zoom_nodepth"][1]
    assert int(empty.num0) == 0 and int(empty.num1) == 0 and not np.asarray(empty.covis0).any()


def gt_from_fixture(z):
    """GroundTruth built from the captured official spv_* tensors (not from our geometry)."""
    l0 = z["spv.spv_pt0_i_l1"].shape[1]
    l1 = z["spv.spv_pt1_i_l1"].shape[1]
    v0 = np.zeros(l0, bool)
    t0 = np.zeros(l0, np.int32)
    v0[z["spv.spv_i_ids0_l1"]] = True
    t0[z["spv.spv_i_ids0_l1"]] = z["spv.spv_j_ids0_l1"]
    v1 = np.zeros(l1, bool)
    t1 = np.zeros(l1, np.int32)
    v1[z["spv.spv_j_ids1_l1"]] = True
    t1[z["spv.spv_j_ids1_l1"]] = z["spv.spv_i_ids1_l1"]
    lvl = LevelMatches(
        v0, t0, z["spv.spv_pt0_i_l1"][0], z["spv.spv_w_pt0_i_l1"][0], v1, t1, z["spv.spv_pt1_i_l1"][0], z["spv.spv_w_pt1_i_l1"][0], False, 0
    )
    return GroundTruth(
        lvl, z["spv.spv_class_l1_gt0"][0], z["spv.spv_class_l1_gt1"][0], None, None, None, None, np.int32(v0.sum()), np.int32(v1.sum())
    )


def fixture_loss(z, lz, gt, variant):
    src = "out." if variant == "" else "soft."
    fd = int(lz["coarse.fine_direction"])
    if fd == 0:
        q, ctr, rel, std = lz["out.j_ids0_l1"], lz["out.patch1_center_coord_l2"], lz["out.relative_kpts1from0_l2"], lz["out.std1"]
    else:
        q, ctr, rel, std = lz["out.j_ids1_l1"], lz["out.patch0_center_coord_l2"], lz["out.relative_kpts0from1_l2"], lz["out.std0"]
    ctr = ctr.astype(np.float32) + (64.0 if variant == "soft_farcenters." else 0.0)
    l0 = z["spv.spv_pt0_i_l1"].shape[1]
    l1 = z["spv.spv_pt1_i_l1"].shape[1]
    p1 = lz.get(src + "mask1_scores", np.zeros((1, l0, l1), np.float32))[0]
    p0 = lz.get(src + "mask0_scores", np.zeros((1, l1, l0), np.float32))[0]
    has = len(lz["out.train_class_k0_l0_ids"]) > 0 and len(lz["out.train_class_k1_l0_ids"]) > 0 and variant != "soft_nopatch."
    rows = FineRows(np.int32(fd), q.astype(np.int32), ctr, rel, std, np.ones(len(q), bool))
    masks = {}
    if "input.mask0_d8" in z:
        masks = dict(mask0_d8=z["input.mask0_d8"][0], mask1_d8=z["input.mask1_d8"][0])
    _, terms = adamatcher_loss(
        LossInputs(lz[src + "cas_score0"][0], lz[src + "cas_score1"][0], p0, p1, rows, has),
        gt,
        scale0=z["input.scale0"][0],
        scale1=z["input.scale1"][0],
        **masks,
    )
    return terms


def check_terms(terms, lz, variant, rtol):
    for ours_k, ref_k in (
        ("cas0", "cas0"),
        ("cas1", "cas1"),
        ("refine_dir0", "refine_dir0"),
        ("refine_dir1", "refine_dir1"),
        ("total", "total"),
    ):
        ref = float(lz[f"{variant}loss.{ref_k}"])
        np.testing.assert_allclose(float(terms[ours_k]), ref, rtol=rtol, atol=1e-12, err_msg=f"{variant}{ref_k}")
    m = lz[f"{variant}loss.matching_per_element"]
    if m.size:  # the no-patch variant never computes L_M
        np.testing.assert_allclose(float(terms["matching"]), float(m[0]), rtol=rtol, err_msg=f"{variant}matching")
    assert float(terms["fine_correct"]) == float(lz[f"{variant}loss.scalars.v_n"])


@pytest.mark.parametrize("case", LOSS_CASES)
@pytest.mark.parametrize("variant", ["", "soft.", "soft_nopatch.", "soft_farcenters."])
def test_loss_terms_from_captured_predictions(case, variant):
    z = load(f"supervision_{case}")
    lz = load(f"loss_{case}")
    check_terms(fixture_loss(z, lz, gt_from_fixture(z), variant), lz, variant, rtol=1e-5)


@pytest.mark.parametrize("case", LOSS_CASES)
def test_loss_terms_with_our_ground_truth(computed, case):
    """End to end: our geometry -> our targets -> our loss on the official predictions. The
    float32 warps differ from the official ones by <= 2e-4 px, so the fine term agrees to ~1e-5."""
    z, gt = computed[case]
    lz = load(f"loss_{case}")
    for variant in ("", "soft."):
        check_terms(fixture_loss(z, lz, gt, variant), lz, variant, rtol=2e-5)


@pytest.mark.parametrize("case", LOSS_CASES)
def test_matching_term_from_logits_equals_official(case):
    """The training path's matching term (`matching_loss_from_logits`, custom VJP) on logits whose
    softmax in the fixture's direction is the captured official probability matrix."""
    z = load(f"supervision_{case}")
    lz = load(f"loss_{case}")
    gt = gt_from_fixture(z)
    d1 = int(gt.num1) > int(gt.num0)
    p = lz["out.mask1_scores"][0] if d1 else lz["out.mask0_scores"][0].T  # [L0, L1]
    sim = np.log(np.maximum(p, 1e-30))
    padded = "input.mask0_d8" in z
    m0 = z["input.mask0_d8"][0] if padded else np.ones(p.shape[0], bool)
    m1 = z["input.mask1_d8"][0] if padded else np.ones(p.shape[1], bool)
    loss, direction = matching_loss_from_logits(sim, gt, m0, m1)
    assert int(direction) == int(d1)
    np.testing.assert_allclose(float(loss), float(lz["loss.matching_per_element"][0]), rtol=1e-5)
