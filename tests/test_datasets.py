"""MegaDepth / ScanNet training sources on small synthetic layouts of the LoFTR formats.

The scenes are textured planes seen by two cameras, so the depth + pose ground truth built from a
dataset item must equal the ground truth of the plane homography between the model inputs: this
checks image scaling, intrinsics, pose direction (world->camera vs camera->world) and depth
reading together.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from adamatcher_jax import geometry as G
from adamatcher_jax.supervision import DepthView, depth_ground_truth, homography_ground_truth
from adamatcher_jax.training.datasets import MegaDepthPairs, ScanNetPairs, read_depth, scene_list
from adamatcher_jax.training.loop import build_data
from adamatcher_jax.training.run_config import load_config

h5py = pytest.importorskip("h5py")


def _plane(K0, K1, T, n, d, hw0, hw1):
    """Depth maps of the plane n.X = d (camera 0) in both cameras, and the homography 0 -> 1."""

    def depth(K, nc, dc, hw):
        ys, xs = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
        return (dc / (rays @ nc)).astype(np.float32)

    R, t = T[:3, :3], T[:3, 3]
    n1 = R @ n
    return depth(K0, n, d, hw0), depth(K1, n1, d + n1 @ t, hw1), np.asarray(G.plane_homography(K0, K1, T, n, d), np.float64)


def _scene():
    K0 = np.array([[160.0, 0, 99.5], [0, 160.0, 79.5], [0, 0, 1]])
    K1 = np.array([[200.0, 0, 120.0], [0, 198.0, 90.0], [0, 0, 1]])
    n = np.array([0.1, -0.05, 1.0])
    n /= np.linalg.norm(n)
    a = np.deg2rad(5.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [-0.3, 0.05, -0.6]
    return K0, K1, T, n, 4.0


def _texture(hw, seed):
    rng = np.random.default_rng(seed)
    x = cv2.GaussianBlur(rng.uniform(0, 255, (*hw, 3)).astype(np.float32), (0, 0), 2.0)
    return np.clip(x, 0, 255).astype(np.uint8)


def _input_homography(H, item):
    """Homography between the model inputs: input px -> original px is x * scale."""
    S0 = np.diag([*np.asarray(item["scale0"], np.float64), 1.0])
    S1 = np.diag([*np.asarray(item["scale1"], np.float64), 1.0])
    return np.linalg.inv(S1) @ H @ S0


def _assert_same_ground_truth(item, H):
    hw0, hw1 = item["image0"].shape[:2], item["image1"].shape[:2]
    m0, m1 = item.get("mask0"), item.get("mask1")
    v0 = DepthView(item["depth0"], item["K0"], item["scale0"], item["size0"], m0[::8, ::8])
    v1 = DepthView(item["depth1"], item["K1"], item["scale1"], item["size1"], m1[::8, ::8])
    gd = depth_ground_truth(hw0, hw1, v0, v1, item["T_0to1"], item["T_1to0"])
    gh = homography_ground_truth(_input_homography(H, item).astype(np.float32), hw0, hw1, m0, m1)
    sizes = (item["size1"], item["size0"])  # (w, h) of the content each direction lands in
    for d, (va, vb, ta, tb) in enumerate(
        (
            (gd.coarse.valid0, gh.coarse.valid0, gd.coarse.target0, gh.coarse.target0),
            (gd.coarse.valid1, gh.coarse.valid1, gd.coarse.target1, gh.coarse.target1),
        )
    ):
        va, vb, ta, tb = (np.asarray(x) for x in (va, vb, ta, tb))
        assert va.sum() > 40, "the scene must give many positives"
        np.testing.assert_array_equal(ta[va & vb], tb[va & vb])
        # the only difference allowed: the depth version (official) also drops targets in the last
        # row / column of the unpadded content, which the homography version keeps
        assert not (va & ~vb).any()
        w_other = (item["image1"] if d == 0 else item["image0"]).shape[1] // 8
        tx, ty = tb[vb & ~va] % w_other, tb[vb & ~va] // w_other
        last_x, last_y = int(sizes[d][0]) // 8 - 1, int(sizes[d][1]) // 8 - 1
        assert ((tx == last_x) | (ty == last_y)).all()


@pytest.fixture()
def megadepth(tmp_path):
    K0, K1, T, n, d = _scene()
    hw0, hw1 = (160, 200), (180, 240)
    D0, D1, H = _plane(K0, K1, T, n, d, hw0, hw1)
    root = tmp_path / "megadepth"
    (root / "Undistorted_SfM/0001/images").mkdir(parents=True)
    (root / "depths").mkdir()
    im0 = _texture(hw0, 0)
    im1 = cv2.warpPerspective(im0, H, (hw1[1], hw1[0]))
    for name, im, D in (("a", im0, D0), ("b", im1, D1)):
        cv2.imwrite(str(root / f"Undistorted_SfM/0001/images/{name}.png"), im[..., ::-1])
        with h5py.File(root / f"depths/{name}.h5", "w") as f:
            f.create_dataset("depth", data=D)
    info = tmp_path / "scene_info"
    info.mkdir()
    pair_infos = np.empty(2, dtype=object)
    pair_infos[0] = ((0, 1), 0.5, np.zeros(0))
    pair_infos[1] = ((1, 0), 0.0, np.zeros(0))  # overlap 0: filtered (official: > min_overlap)
    np.savez(
        info / "0001_0.1_0.3.npz",
        image_paths=np.array(["Undistorted_SfM/0001/images/a.png", "Undistorted_SfM/0001/images/b.png"], dtype=object),
        depth_paths=np.array(["depths/a.h5", "depths/b.h5"], dtype=object),
        intrinsics=np.stack([K0, K1]),
        poses=np.stack([np.eye(4), T]),  # world -> camera; world = camera 0
        pair_infos=pair_infos,
    )
    (tmp_path / "train_list.txt").write_text("0001_0.1_0.3\n")
    return root, info, H


@pytest.mark.slow
def test_megadepth_item_geometry(megadepth):
    root, info, H = megadepth
    src = MegaDepthPairs(root, info, resize=128, depth_pad=256, samples_per_scene=None)
    assert src.draw.epoch_len == 1  # the overlap-0 pair is dropped
    item = src[0]
    assert item["image0"].shape == (128, 128, 3) and item["image0"].dtype == np.float32
    assert item["mask0"].shape == (128, 128) and not item["mask0"].all()  # 200x160 -> 128x96 + padding
    np.testing.assert_array_equal(item["size0"], [128, 96])
    np.testing.assert_allclose(item["scale0"], [200 / 128, 160 / 96], rtol=1e-6)
    np.testing.assert_allclose(item["scale1"], [240 / 128, 180 / 96], rtol=1e-6)
    assert item["depth0"].shape == (256, 256) and item["depth0"][170:].max() == 0
    _assert_same_ground_truth(item, H)


def test_megadepth_draw_is_deterministic_and_balanced(megadepth):
    root, info, _ = megadepth
    a = MegaDepthPairs(root, info, resize=64, depth_pad=256, samples_per_scene=5, seed=3)
    b = MegaDepthPairs(root, info, resize=64, depth_pad=256, samples_per_scene=5, seed=3)
    assert a.draw.epoch_len == 5
    np.testing.assert_array_equal(a[7]["index"], b[7]["index"])
    np.testing.assert_array_equal(a[7]["image1"], b[7]["image1"])
    assert {tuple(a[i]["index"]) for i in range(5)} == {(0, 0, 1)}
    # the draw is a pure function of (seed, index), also from many reader threads and after pickling
    import pickle
    from concurrent.futures import ThreadPoolExecutor

    draw = MegaDepthPairs(root, info, resize=64, depth_pad=256, samples_per_scene=None).draw
    draw.counts, draw.epoch_len = [7, 3], 10  # two scenes' worth of pairs (indices only)
    want = [draw(i) for i in range(60)]
    fresh = pickle.loads(pickle.dumps(draw))
    with ThreadPoolExecutor(8) as ex:
        got = list(ex.map(fresh, [i for i in reversed(range(60))]))
    assert got[::-1] == want
    assert sorted(want[:10]) == [(0, k) for k in range(7)] + [(1, k) for k in range(3)]  # every pair once per epoch


def test_megadepth_errors(megadepth, tmp_path):
    root, info, _ = megadepth
    with pytest.raises(FileNotFoundError, match="scene info not found"):
        MegaDepthPairs(root, tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, image_paths=np.array(["x"]), poses=np.eye(4)[None])
    with pytest.raises(KeyError, match="lacks 'depth_paths', 'intrinsics', 'pair_infos'"):
        MegaDepthPairs(root, bad)
    with pytest.raises(ValueError, match="no MegaDepth pairs with overlap > 0.9"):
        MegaDepthPairs(root, info, min_overlap=0.9)
    with pytest.raises(ValueError, match="multiple of 32"):
        MegaDepthPairs(root, info, resize=100)
    src = MegaDepthPairs(root, info, resize=128, depth_pad=200)
    with pytest.raises(ValueError, match=r"b\.h5: depth is 180x240, larger than depth_pad=200"):
        src[0]
    (root / "depths/a.h5").unlink()
    with h5py.File(root / "depths/a.h5", "w") as f:
        f.create_dataset("z", data=np.zeros((4, 4)))
    with pytest.raises(KeyError, match="no 'depth' dataset"):
        read_depth(root / "depths/a.h5")
    (root / "depths/a.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match="cannot read HDF5 depth file"):
        read_depth(root / "depths/a.h5")
    with pytest.raises(FileNotFoundError, match="depth file not found"):
        read_depth(root / "depths/missing.h5")
    with pytest.raises(FileNotFoundError, match="scene info of train_list.txt not found"):
        (tmp_path / "train_list.txt").write_text("0001_0.1_0.3\nmissing_scene\n")
        scene_list(tmp_path / "train_list.txt", info)


def test_hdf5_without_h5py_names_the_extra(megadepth, monkeypatch):
    import sys

    root, _, _ = megadepth
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ImportError, match=r"needs h5py: pip install 'adamatcher-jax\[megadepth\]'"):
        read_depth(root / "depths/a.h5")


def test_read_depth_formats(tmp_path):
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.save(tmp_path / "d.npy", d)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.npy"), d)
    cv2.imwrite(str(tmp_path / "d.png"), (d * 1000).astype(np.uint16))
    np.testing.assert_allclose(read_depth(tmp_path / "d.png"), d)
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((3, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="single-channel 16-bit"):
        read_depth(tmp_path / "c.png")
    np.save(tmp_path / "n.npy", np.full((2, 2), np.nan, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        read_depth(tmp_path / "n.npy")
    (tmp_path / "d.exr").write_bytes(b"")
    with pytest.raises(ValueError, match="unknown depth format"):
        read_depth(tmp_path / "d.exr")


@pytest.fixture()
def scannet(tmp_path):
    K, _, T, n, d = _scene()
    hw = (120, 160)
    K = K.copy()
    K[:2] *= 0.8  # a 160x120 depth frame
    D0, D1, H = _plane(K, K, T, n, d, hw, hw)
    root = tmp_path / "scannet"
    scene = root / "scene0007_01"
    for sub in ("color", "depth", "pose"):
        (scene / sub).mkdir(parents=True)
    im0 = _texture(hw, 1)
    im1 = cv2.warpPerspective(im0, H, (hw[1], hw[0]))
    c2w0 = np.eye(4)
    c2w0[:3, 3] = [1.0, 2.0, 0.5]  # camera 0 is not at the world origin
    c2w1 = c2w0 @ np.linalg.inv(T)  # X_cam1 = T X_cam0
    for f, im, D, c2w in ((10, im0, D0, c2w0), (20, im1, D1, c2w1)):
        cv2.imwrite(str(scene / f"color/{f}.jpg"), im[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(scene / f"depth/{f}.png"), np.round(D * 1000).astype(np.uint16))
        np.savetxt(scene / f"pose/{f}.txt", c2w)
    idx = tmp_path / "index"
    idx.mkdir()
    np.savez(idx / "scene0007_01.npz", name=np.array([[7, 1, 10, 20], [7, 1, 20, 10]]), score=np.array([0.6, 0.1]))
    np.savez(tmp_path / "intrinsics.npz", scene0007_01=K)
    return root, idx, tmp_path / "intrinsics.npz", H


@pytest.mark.slow
def test_scannet_item_geometry(scannet):
    root, idx, intr, H = scannet
    src = ScanNetPairs(root, idx, intr, size=(128, 96))
    assert src.draw.epoch_len == 1  # score 0.1 <= 0.4 is dropped
    item = src[0]
    assert item["image0"].shape == (96, 128, 3) and item["mask0"].all()
    np.testing.assert_allclose(item["scale0"], [160 / 128, 120 / 96])
    np.testing.assert_allclose(item["T_0to1"], np.asarray(_scene()[2], np.float32), atol=1e-5)
    _assert_same_ground_truth(item, H)


def test_scannet_errors(scannet, tmp_path):
    root, idx, intr, _ = scannet
    with pytest.raises(ValueError, match="multiples of 32"):
        ScanNetPairs(root, idx, intr, size=(100, 96))
    np.savez(tmp_path / "other.npz", scene0001_00=np.eye(3))
    with pytest.raises(KeyError, match="no intrinsics for scene0007_01"):
        ScanNetPairs(root, idx, tmp_path / "other.npz", size=(128, 96))[0]
    np.savetxt(root / "scene0007_01/pose/20.txt", np.full((4, 4), -np.inf))
    with pytest.raises(ValueError, match=r"20\.txt: pose must be a finite 4x4"):
        ScanNetPairs(root, idx, intr, size=(128, 96))[0]
    bad = tmp_path / "badidx"
    bad.mkdir()
    np.savez(bad / "x.npz", name=np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"'name' must be \[N, 4\]"):
        ScanNetPairs(root, bad, intr)


def test_config_builds_real_sources(megadepth, scannet, tmp_path):
    root, info, _ = megadepth
    cfg = load_config(None, ["data.kind=megadepth", f"data.root={root}", f"data.scene_list={tmp_path / 'train_list.txt'}",
                             f"data.scene_info={info}", "data.size=64", "data.depth_pad=256"])  # fmt: skip
    src = build_data(cfg)
    assert isinstance(src, MegaDepthPairs) and src.draw.epoch_len == 100  # official: 100 pairs per scene
    with pytest.raises(KeyError, match="needs data.val"):
        build_data(cfg, validation=True)
    cfg = cfg.override([f'data.val={{"scene_info": "{info}"}}'])
    val = build_data(cfg, validation=True)
    assert len(val) == cfg.data.val_pairs and val.draw.epoch_len == 1
    sroot, idx, intr, _ = scannet
    cfg = load_config(None, ["data.kind=scannet", f"data.root={sroot}", f"data.index={idx}", f"data.intrinsics={intr}",
                             "data.image_size=[128,96]"])  # fmt: skip
    assert build_data(cfg)[0]["image0"].shape == (96, 128, 3)
    json.dumps(cfg.to_dict())  # configs stay JSON
    cfg = cfg.override(["data.intrinsics=null"])
    with pytest.raises(KeyError, match="needs data.intrinsics"):
        build_data(cfg)


@pytest.mark.slow
def test_train_on_megadepth_layout(megadepth, tmp_path):
    """Two steps of the tiny preset on MegaDepth-format data, with pose validation."""
    from adamatcher_jax.training.loop import train

    root, info, _ = megadepth
    cfg = load_config(
        None,
        [
            "data.kind=megadepth", f"data.root={root}", f"data.scene_info={info}", "data.size=256", "data.depth_pad=256",
            f'data.val={{"scene_info": "{info}"}}', "data.val_pairs=1", "data.num_threads=1",
            "train.steps=2", "train.batch_size=1", "train.val_every=2", "train.ckpt_every=2", "train.log_every=1",
        ],
    )  # fmt: skip
    out = train(cfg, tmp_path / "run", progress=False, log=lambda *a: None)
    assert out["step"] == 2 and np.isfinite(out["last"]["loss"])
    recs = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    val = [r["val"] for r in recs if "val" in r]
    assert len(val) == 1 and set(val[0]) == {"precision@1e-4", "pose_auc@5", "pose_auc@10", "pose_auc@20", "matches"}
