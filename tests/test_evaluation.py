"""Pipelines: the SIFT baseline through our pipelines reproduces shared/data/BASELINES.md, the
runner caches and refuses mixed settings, readers give clear errors, the CLI writes reports."""

import json

import cv2
import numpy as np
import pytest

from adamatcher_jax import cli
from adamatcher_jax.evaluation import pipelines as P

from .conftest import DATA, REFERENCE, require


@pytest.fixture(scope="module")
def sift_homography(tmp_path_factory):
    require(DATA / "homography" / "index.json")
    out = tmp_path_factory.mktemp("sift_h")
    return P.evaluate(P.homography_index(DATA), P.SIFTMatcher(), out, benchmark="homography", progress=False), out


@pytest.mark.slow
def test_sift_reproduces_homography_baseline(sift_homography):
    """BASELINES.md: acc@1/3/5 = 0.37/0.67/0.70, MMA@1/2/3 = 0.45/0.61/0.67, median 1.61 px.
    OpenCV's findHomography RANSAC is deterministic for a given match order, but the figures move by
    a pair when the order of equally good matches changes: allow one pair (1/27) on the accuracies,
    0.01 on MMA (which depends only on the match set) and 0.1 px on the median."""
    s, _ = sift_homography
    m = s["metrics"]
    assert s["pairs"] == 27
    for k, ref in (("mma@1", 0.45), ("mma@2", 0.61), ("mma@3", 0.67)):
        assert abs(m[k] - ref) <= 0.01, (k, m[k])
    for k, ref in (("acc@1px", 0.37), ("acc@3px", 0.67), ("acc@5px", 0.70)):
        assert abs(m[k] - ref) <= 1 / 27 + 0.005, (k, m[k])
    assert abs(m["median_corner_error"] - 1.61) <= 0.1


@pytest.mark.slow
def test_sift_reproduces_strecha_baseline(tmp_path):
    """BASELINES.md pose/strecha: AUC@5/10/20 = 91.1 / 95.6 / 97.8 (RANSAC noise ~1 point)."""
    pairs = P.pose_pairs(require(DATA / "pose" / "strecha" / "pairs.json"))
    s = P.evaluate(pairs, P.SIFTMatcher(), tmp_path, benchmark="strecha", progress=False)
    m = s["metrics"]
    for k, ref in (("auc@5", 0.911), ("auc@10", 0.956), ("auc@20", 0.978)):
        assert abs(m[k] - ref) < 0.015, (k, m[k])


def test_runner_caches_and_refuses_other_settings(tmp_path):
    pairs = P.homography_index(require(DATA))[:2]
    s1 = P.evaluate(pairs, P.SIFTMatcher(), tmp_path, benchmark="h", progress=False)
    assert len(list((tmp_path / "predictions").glob("*.npz"))) == 2
    s2 = P.evaluate(pairs, P.SIFTMatcher(), tmp_path, benchmark="h", progress=False)  # from the cache
    assert s1["metrics"] == s2["metrics"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["versions"]["opencv"].startswith("4.") and summary["matcher"]["ratio"] == 0.8
    with pytest.raises(ValueError, match="other settings"):
        P.evaluate(pairs, P.SIFTMatcher(ratio=0.7), tmp_path, benchmark="h", progress=False)


def test_readers_name_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="homography index"):
        P.homography_index(tmp_path)
    with pytest.raises(FileNotFoundError, match="i_\\*/v_\\*"):
        P.hpatches(tmp_path)
    bad = tmp_path / "pairs.json"
    bad.write_text(json.dumps([{"image0": "a.png", "image1": "b.png", "K0": np.eye(3).tolist(), "K1": np.eye(3).tolist()}]))
    with pytest.raises(KeyError, match="T_0to1"):
        P.pose_pairs(bad)


def test_hpatches_layout(tmp_path):
    seq = tmp_path / "v_test"
    seq.mkdir()
    img = (np.random.default_rng(0).uniform(0, 255, (64, 80, 3))).astype(np.uint8)
    for k in range(1, 7):
        cv2.imwrite(str(seq / f"{k}.ppm"), img)
        if k > 1:
            np.savetxt(seq / f"H_1_{k}", np.eye(3))
    pairs = P.hpatches(tmp_path)
    assert [p.id for p in pairs] == [f"v_test/1-{k}" for k in range(2, 7)]
    assert P.hpatches(tmp_path, "i") == []


@pytest.mark.slow
def test_eval_cli_with_model_writes_reports(tmp_path):
    weights = require(REFERENCE / "weights.npz")
    idx = tmp_path / "homography" / "index.json"
    idx.parent.mkdir()
    src = json.loads((require(DATA / "homography" / "index.json")).read_text())[:1]
    for e in src:
        for k in ("image0", "image1", "H_0to1"):
            e[k] = str((DATA / e[k]).resolve())
    idx.write_text(json.dumps(src))
    out = tmp_path / "out"
    rc = cli.main(["eval", "homography", "--data", str(tmp_path), "--weights", str(weights), "--resize", "320", "--out", str(out)])
    assert rc == 0
    assert (out / "results.md").read_text().startswith("| method |")
    assert (out / "accuracy.png").stat().st_size > 1000
    s = json.loads((out / "summary.json").read_text())
    assert s["matcher"]["resize"] == 320 and s["per_pair"][0]["matches"] > 0
    assert cli.main(["eval", "pose", "--data", str(tmp_path)]) == 2  # --pairs missing: one-line error


def test_megadepth_and_scannet_readers(tmp_path):
    cv2.imwrite(str(tmp_path / "a.jpg"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "b.jpg"), np.zeros((8, 8, 3), np.uint8))
    K = np.array([[100.0, 0, 4], [0, 100, 4], [0, 0, 1]])
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, 3] = [1, 0, 0]
    info = np.empty(1, dtype=object)
    info[0] = ((0, 1), 0.5, None)  # LoFTR layout: ((i, j), overlap, central matches)
    scene = tmp_path / "0001.npz"
    np.savez(
        scene,
        image_paths=np.array(["a.jpg", "b.jpg"], dtype=object),
        intrinsics=np.stack([K, K]),
        poses=np.stack([T0, T1]),
        pair_infos=info,
    )
    (p,) = P.megadepth_scene_info(scene, tmp_path)
    np.testing.assert_allclose(p.T_0to1, T1 @ np.linalg.inv(T0))
    assert p.image1.name == "b.jpg" and p.kind == "pose"
    with pytest.raises(FileNotFoundError, match="image not found"):
        P.megadepth_scene_info(scene, tmp_path / "elsewhere")
    # ScanNet-1500: name = [scene, sub-scene, frame0, frame1], rel_pose 3x4, intrinsics per scene
    (tmp_path / "scene0707_00" / "color").mkdir(parents=True)
    for f in (15, 45):
        cv2.imwrite(str(tmp_path / "scene0707_00" / "color" / f"{f}.jpg"), np.zeros((8, 8, 3), np.uint8))
    np.savez(tmp_path / "test.npz", name=np.array([[707, 0, 15, 45]]), rel_pose=np.array([np.eye(4)[:3].reshape(-1)]))
    np.savez(tmp_path / "intrinsics.npz", scene0707_00=K)
    (q,) = P.scannet_test(tmp_path / "test.npz", tmp_path / "intrinsics.npz", tmp_path)
    assert q.id == "scene0707_00/15-45" and q.T_0to1.shape == (4, 4)
    np.testing.assert_array_equal(q.K0, K)


def test_weights_digest_of_a_file_and_of_a_checkpoint(tmp_path):
    """Evaluation settings name their weights by digest: a file's bytes, or (RUN@STEP, a run
    directory) the loaded model's arrays, so `eval --weights RUN@STEP` works and changes with them."""
    import hashlib

    from flax import nnx

    from adamatcher_jax import AdaMatcher, tiny
    from adamatcher_jax.evaluation.runner import weights_digest

    f = tmp_path / "w.npz"
    f.write_bytes(b"weights")
    assert weights_digest(f, None) == hashlib.sha256(b"weights").hexdigest()[:16]
    a, b = AdaMatcher(tiny(), rngs=nnx.Rngs(0)), AdaMatcher(tiny(), rngs=nnx.Rngs(1))
    run = tmp_path / "run@5"  # not a file
    assert weights_digest(run, a) == weights_digest(run, AdaMatcher(tiny(), rngs=nnx.Rngs(0)))
    assert weights_digest(run, a) != weights_digest(run, b)
