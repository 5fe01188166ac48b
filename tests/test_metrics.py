"""Metrics on hand-made cases with known answers."""

import cv2
import numpy as np
import pytest

from adamatcher_jax.evaluation import metrics as M


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.deg2rad(deg))[0]


def _scene(R, t, n=300, seed=0):
    rng = np.random.default_rng(seed)
    X = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 9, n)], 1)
    K = np.array([[500.0, 0, 320], [0, 505.0, 240], [0, 0, 1]])
    x0 = X @ K.T
    x0 = x0[:, :2] / x0[:, 2:]
    X1 = X @ R.T + t
    x1 = X1 @ K.T
    x1 = x1[:, :2] / x1[:, 2:]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return x0, x1, K, T


def test_exact_correspondences_give_zero_pose_error():
    x0, x1, K, T = _scene(_rot([0.2, 1, 0.1], 12), np.array([0.8, 0.1, 0.2]))
    assert M.pose_error(x0, x1, K, K, T) < 0.05
    assert M.epipolar_precision(x0, x1, T, K, K)["prec@1e-04"] == 1.0


def test_known_rotation_error():
    R = _rot([0, 1, 0], 10)
    t_err, R_err = M.relative_pose_error(np.eye(4), R, np.array([1.0, 0, 0]))
    assert R_err == pytest.approx(10.0, abs=1e-9)
    T = np.eye(4)
    T[:3, 3] = [1, 0, 0]
    t_err, _ = M.relative_pose_error(T, np.eye(3), np.array([np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30)), 0]))
    assert t_err == pytest.approx(30.0, abs=1e-9)
    t_err, _ = M.relative_pose_error(T, np.eye(3), np.array([-1.0, 0, 0]))  # sign ambiguity folded
    assert t_err == pytest.approx(0.0, abs=1e-6)


def test_too_few_matches_fail():
    x0, x1, K, T = _scene(np.eye(3), np.array([1.0, 0, 0]), n=4)
    assert M.pose_error(x0, x1, K, K, T) == np.inf


def test_auc_of_known_errors():
    # errors 0, 0, 10: recall 2/3 at 0, rising linearly to 1 at 10 (the curve is cut at the threshold)
    a = M.error_auc([0.0, 0.0, 10.0], (5, 10, 20))
    assert a["auc@5"] == pytest.approx(2 / 3)
    assert a["auc@10"] == pytest.approx(2 / 3)
    assert a["auc@20"] == pytest.approx(((2 / 3 + 1) / 2 * 10 + 1 * 10) / 20)
    # a single error of 2: recall rises linearly to 1 at 2 -> AUC@4 = (1 + 2) / 4
    assert M.error_auc([2.0], (4,))["auc@4"] == pytest.approx(0.75)
    assert M.error_auc([np.inf, np.inf], (5,))["auc@5"] == 0.0


def test_corner_error_of_known_homography():
    H = np.array([[1.0, 0, 2], [0, 1, 0], [0, 0, 1]])  # 2 px shift
    assert M.corner_error(H, np.eye(3), (100, 200)) == pytest.approx(2.0)
    assert M.corner_error(None, np.eye(3), (100, 200)) == np.inf
    s = M.homography_summary([0.5, 2.0, 4.0, np.inf])
    assert (s["acc@1px"], s["acc@3px"], s["acc@5px"]) == (0.25, 0.5, 0.75)


def test_mma():
    k0 = np.array([[10.0, 10], [20, 20], [30, 30], [40, 40]])
    k1 = k0 + np.array([[0.5, 0], [0, 1.5], [3.5, 0], [20, 0]])
    m = M.mma(k0, k1, np.eye(3), thresholds=(1, 2, 5))
    assert (m["mma@1"], m["mma@2"], m["mma@5"]) == (0.25, 0.5, 0.75)
    assert M.mma(np.zeros((0, 2)), np.zeros((0, 2)), np.eye(3))["mma@3"] == 0.0


def test_localisation_error():
    k0 = np.array([[10.0, 10], [20, 20], [30, 30], [40, 40]])
    k1 = k0 + np.array([[0.5, 0], [0, 1.5], [3.5, 0], [20, 0]])  # the 20 px match is left out
    assert M.localisation_error(k0, k1, np.eye(3)) == 1.5
    assert M.localisation_error(k0, k1, np.eye(3), within=1.0) == 0.5
    assert np.isnan(M.localisation_error(k0[3:], k1[3:], np.eye(3)))


@pytest.mark.parametrize("direction", [0, 1])
def test_refinement_offsets_and_slope_of_a_known_shrinkage(direction):
    """Matches whose refined side sits at centre + 0.5 * (truth - centre) give slope 0.5 on both
    axes, in either direction; a true point outside the 4 px window is left out."""
    rng = np.random.default_rng(0)
    w8, h8 = 12, 10
    H = np.array([[1.1, 0.02, 3.0], [-0.01, 1.05, -2.0], [1e-5, 0, 1]])
    s0, s1 = np.array([1.5, 1.25]), np.array([2.0, 2.0])  # original / model pixels
    cells_q = rng.integers(0, w8 * h8, 200)
    q = np.stack([cells_q % w8, cells_q // w8], 1) * 8.0  # query points, model px (cell centres)
    if direction == 0:  # image-0 cells query, image 1 refined
        k0 = q * s0
        true = M.warp_points(k0, H) / s1
        sq, sr = s0, s1
    else:
        k1 = q * s1
        true = M.warp_points(k1, np.linalg.inv(H)) / s0
        sq, sr = s1, s0
    ref_cells = np.clip(np.round(true / 8.0), 0, [w8 - 1, h8 - 1]).astype(int)
    centre = ref_cells * 8.0
    pred = (centre + 0.5 * (true - centre)) * sr
    cell = ref_cells[:, 1] * w8 + ref_cells[:, 0]
    if direction == 0:
        args = (k0, pred, cells_q, cell)
    else:
        args = (pred, k1, cell, cells_q)
    p, t, keep = M.refinement_offsets(*args, direction, w8, s0, s1, H)
    inside = np.all(np.abs(true - centre) < 4, 1)
    assert len(p) == inside.sum() > 100 and 0 < (~inside).sum() and sq is not sr
    np.testing.assert_array_equal(keep, inside)
    np.testing.assert_allclose(p, 0.5 * t, atol=1e-9)
    assert M.offset_slope(p, t) == pytest.approx([0.5, 0.5])
    assert M.offset_slope(t, t) == pytest.approx([1.0, 1.0])
    assert np.isnan(M.offset_slope(np.zeros((0, 2)), np.zeros((0, 2)))).all()
