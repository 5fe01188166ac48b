"""Ada as a refinement stage for other matchers: the matcher's own coarse matches give its own
refined output, the paper's row / column assignment of a score matrix, the scale estimator,
gradients to the keypoints, bad input, the `refine` command and `eval --sift --refine`."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher, tiny, xla_options
from adamatcher_jax.refiner import Refiner, matches_from_scores, refine_matches, scale_from_matches

from .conftest import REPO

ASSETS = REPO / "adamatcher_jax" / "assets"


@pytest.fixture(scope="module")
def model():
    m = AdaMatcher(tiny(max_matches=64, inference_conf_threshold=0.0), rngs=nnx.Rngs(0))
    m.eval()
    return m


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.random((64, 96, 3)), jnp.float32), jnp.asarray(rng.random((64, 96, 3)), jnp.float32)


@pytest.mark.slow
def test_the_matchers_own_coarse_matches_give_its_own_refinement(model, images):
    im0, im1 = images
    out, st = model(im0, im1, return_intermediates=True)
    valid = np.asarray(out.valid)
    assert valid.sum() > 20 and 1.0 < float(out.scale)  # random weights: a real window scale
    w = im0.shape[1] // 8
    c0, c1 = np.asarray(st.slots.cell0), np.asarray(st.slots.cell1)
    k0 = 8.0 * np.stack([c0 % w, c0 // w], -1).astype(np.float32)
    k1 = 8.0 * np.stack([c1 % w, c1 // w], -1).astype(np.float32)
    r = xla_options.jit(lambda a, b, c, d, v: refine_matches(model, a, b, c, d, v, scale_from="coarse"))(im0, im1, k0, k1, st.slots.valid)
    assert int(r.direction) == int(out.direction) and float(r.scale) == float(out.scale)
    np.testing.assert_array_equal(np.asarray(r.valid), valid)
    for got, want in ((r.keypoints0, out.keypoints0), (r.keypoints1, out.keypoints1)):
        np.testing.assert_allclose(np.asarray(got)[valid], np.asarray(want)[valid], atol=2e-5)  # 8c + 4r vs (4c + 2r) * 2
    np.testing.assert_allclose(np.asarray(r.std)[valid], np.asarray(out.std)[valid], rtol=1e-5, atol=1e-6)
    moved = np.asarray(r.keypoints0 if int(out.direction) == 1 else r.keypoints1)[valid]
    kept = (k0 if int(out.direction) == 1 else k1)[valid]
    assert np.abs(moved - kept).max() > 0.05, "the refined side moved"


def test_row_and_column_matches_of_a_score_matrix():
    s = jnp.asarray(
        [
            [0.9, 0.1, 0.0, 0.0],  # row 0 -> col 0 (mutual)
            [0.6, 0.3, 0.0, 0.1],  # row 1 -> col 0 (many-to-one: col 0 takes rows 0 and 1)
            [0.0, 0.05, 0.1, 0.15],  # row 2: best 0.15 below the threshold
        ]
    )
    i0, i1, ok = matches_from_scores(s, 0.2)
    got = {(int(a), int(b)) for a, b, v in zip(i0, i1, ok, strict=True) if v}
    # rows: (0,0) (1,0); columns: col0 -> row0 (mutual, kept once), col1 -> row1 (0.3), col2 none, col3 none
    assert got == {(0, 0), (1, 0), (1, 1)}
    assert int(ok.sum()) == 3 and i0.shape == (7,)
    # a masked keypoint takes part in nothing: without row 1, column 1's best is row 0 (0.1 < 0.2)
    i0, i1, ok = matches_from_scores(s, 0.2, valid0=jnp.asarray([True, False, True]))
    assert {(int(a), int(b)) for a, b, v in zip(i0, i1, ok, strict=True) if v} == {(0, 0)}


def test_scale_from_matches():
    rng = np.random.default_rng(1)
    k0 = jnp.asarray(rng.uniform(0, 200, (40, 2)), jnp.float32)
    valid = jnp.ones(40, bool)
    d, s = scale_from_matches(k0, 2.5 * k0 + 7.0, valid, 5.0)
    assert int(d) == 1 and abs(float(s) - 2.5) < 1e-4  # image 1 shows the content larger
    d, s = scale_from_matches(k0, k0 / 3.0, valid, 5.0)
    assert int(d) == 0 and abs(float(s) - 3.0) < 1e-4
    d, s = scale_from_matches(k0, 9.0 * k0, valid, 5.0)
    assert int(d) == 1 and float(s) == 5.0  # clamped to max_scale
    d, s = scale_from_matches(k0, 2.0 * k0, jnp.arange(40) < 1, 5.0)
    assert (int(d), float(s)) == (0, 1.0)  # fewer than two matches: no estimate


@pytest.mark.slow
def test_gradients_flow_to_the_keypoints(model, images):
    im0, im1 = images
    k0 = jnp.asarray([[20.3, 17.8], [50.1, 30.2], [70.6, 40.9], [33.3, 50.5]], jnp.float32)
    k1 = k0 + jnp.asarray([1.7, -2.2])

    def f(k0, k1):
        r = refine_matches(model, im0, im1, k0, k1, scale_from="matches", differentiable=True)
        return jnp.sum(r.keypoints0 + r.keypoints1), r

    # one compiled program (eagerly, its ~400 operations compile one by one)
    (val, r), (g0, g1) = xla_options.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))(k0, k1)
    assert bool(r.valid.all()) and np.isfinite(float(val))
    g0, g1 = np.asarray(g0), np.asarray(g1)
    assert np.isfinite(g0).all() and np.isfinite(g1).all()
    moved = g0 if int(r.direction) == 1 else g1
    # the refined keypoint = its input + 4 rel: d/dk = 1 + 4 drel/dk, and rel depends on the window
    assert np.abs(moved - 1.0).max() > 1e-4


def test_keypoints_with_scores_refine_row_and_column_matches(model):
    refiner = Refiner(model, compilation_cache=False)
    img = (np.random.default_rng(2).random((64, 96, 3)) * 255).astype(np.uint8)
    k0 = np.asarray([[10.0, 10.0], [40.0, 20.0], [70.0, 50.0]], np.float32)
    k1 = np.asarray([[12.0, 11.0], [41.0, 22.0], [69.0, 48.0], [30.0, 30.0]], np.float32)
    s = np.full((3, 4), 0.01, np.float32)
    s[0, 0], s[1, 1], s[2, 1], s[2, 2] = 0.9, 0.8, 0.5, 0.3  # row 2 -> col 1 (many-to-one); col 2 -> row 2
    out = refiner.refine(img, img, k0, k1, scores=s, resize=96)
    pairs = sorted(zip(out["index0"].tolist(), out["index1"].tolist(), strict=True))
    assert pairs == [(0, 0), (1, 1), (2, 1), (2, 2)]
    assert out["keypoints0"].shape == (4, 2) and np.isfinite(out["std"]).all()
    kept = out["keypoints0"] if out["direction"] == 0 else out["keypoints1"]
    src = k0[out["index0"]] if out["direction"] == 0 else k1[out["index1"]]
    np.testing.assert_allclose(kept, src, atol=1e-3)  # the query side stays where it was


def test_bad_input_gives_one_line_errors_or_an_empty_result(model):
    refiner = Refiner(model, compilation_cache=False)
    img = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    good = np.asarray([[10.0, 10.0], [20.0, 30.0]], np.float32)
    cases = [
        ((np.asarray([[np.nan, 1.0], [2.0, 2.0]]), good), {}, "keypoints0 has 1 non-finite"),
        ((good, np.asarray([[10.0, 10.0], [70.0, 3.0]])), {}, "keypoints1 has 1 points outside the 64x48 image"),
        ((good, good[:1]), {}, "same length"),
        ((good, good), {"scores": np.zeros((2, 3))}, r"scores must be \[N0, N1\] = \[2, 2\]"),
        ((good[:, :1], good), {}, r"keypoints0 must be \[N, 2\]"),
    ]
    for (a, b), kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            refiner.refine(img, img, a, b, resize=64, **kw)
    empty = refiner.refine(img, img, np.zeros((0, 2)), np.zeros((0, 2)), resize=64)
    assert empty["keypoints0"].shape == (0, 2) and empty["std"].shape == (0,)


@pytest.mark.slow
def test_refine_command_and_eval_with_sift(tmp_path):
    """`adamatcher-jax refine` on the bundled pair with SIFT matches, then with keypoints + scores;
    bad files get one line; `eval homography --sift --refine` on one pair."""
    import cv2

    from adamatcher_jax.evaluation.runner import SIFTMatcher

    a, b = ASSETS / "st_pauls_0.jpg", ASSETS / "st_pauls_1.jpg"
    k0, k1, conf = SIFTMatcher(features=500, max_matches=200)(a, b)
    assert len(k0) > 20
    np.savez(tmp_path / "m.npz", keypoints0=k0, keypoints1=k1)
    n0 = len(k0)
    np.savez(tmp_path / "bad.npz", points=k0)
    cli = [sys.executable, "-m", "adamatcher_jax.cli"]
    r = subprocess.run(
        [*cli, "refine", str(a), str(b), str(tmp_path / "m.npz"), "--output", str(tmp_path / "out.npz"), "--resize", "256"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    with np.load(tmp_path / "out.npz") as z:
        assert z["keypoints0"].shape == z["keypoints1"].shape and 0 < len(z["keypoints0"]) <= n0
        h, w = cv2.imread(str(a)).shape[:2]
        assert (z["keypoints0"][:, 0] <= w).all() and (z["index0"] == z["index1"]).all()
        # one side kept exactly: the refined matches are the SIFT matches with one keypoint moved
        d0 = int(z["direction"]) == 0  # direction 0: image 0 queries (kept), image 1 is refined
        kept, out_kept = (k0, z["keypoints0"]) if d0 else (k1, z["keypoints1"])
        np.testing.assert_allclose(out_kept, kept[z["index0"]], atol=1e-3)
    r = subprocess.run(
        [*cli, "refine", str(a), str(b), str(tmp_path / "bad.npz"), "--output", str(tmp_path / "x.npz")], capture_output=True, text=True
    )
    assert r.returncode != 0 and "lacks keypoints0, keypoints1" in r.stderr and "Traceback" not in r.stderr
    # the evaluation compares a matcher with and without Ada: one synthetic homography pair
    data = tmp_path / "data" / "homography"
    data.mkdir(parents=True)
    H = np.asarray([[0.9, 0.05, 12.0], [-0.04, 0.95, 8.0], [1e-5, 0.0, 1.0]])
    img = cv2.imread(str(a))
    cv2.imwrite(str(data / "0.png"), img)
    cv2.imwrite(str(data / "1.png"), cv2.warpPerspective(img, H, (img.shape[1], img.shape[0])))
    np.savetxt(data / "H.txt", H)
    entry = {"scene": "t", "image0": "homography/0.png", "image1": "homography/1.png", "H_0to1": "homography/H.txt"}
    (data / "index.json").write_text(json.dumps([entry]))
    out = tmp_path / "eval"
    r = subprocess.run(
        [*cli, "eval", "homography", "--data", str(tmp_path / "data"), "--sift", "--refine", "--resize", "256", "--out", str(out)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    rec = summary["per_pair"][0]
    assert rec["matches"] > 10 and set(rec["split"]) >= {"matching", "refinement"} and rec["ransac_seconds"] > 0
    assert json.loads((out / "settings.json").read_text())["matcher"]["refined_by"]["matcher"] == "adamatcher-jax"
    r = subprocess.run([*cli, "eval", "homography", "--data", str(tmp_path / "data"), "--refine"], capture_output=True, text=True)
    assert r.returncode != 0 and "use it with --sift" in r.stderr and "Traceback" not in r.stderr
