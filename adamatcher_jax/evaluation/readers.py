"""Benchmark readers: each dataset layout -> a list of `Pair` records (paths + ground truth)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import relative_pose
from ..io import need as _need


@dataclass
class Pair:
    id: str
    image0: Path
    image1: Path
    H_0to1: np.ndarray | None = None
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    T_0to1: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def kind(self):
        return "homography" if self.H_0to1 is not None else "pose"


# ------------------------------------------------------------------ readers


def homography_index(root) -> list[Pair]:
    """The `shared/data` layout: root/homography/index.json (or root = the homography folder)."""
    root = Path(root)
    index = root / "homography" / "index.json" if (root / "homography" / "index.json").exists() else root / "index.json"
    _need(index, "homography index")
    base = index.parent.parent if index.parent.name == "homography" else index.parent
    pairs = []
    for e in json.loads(index.read_text()):
        for k in ("image0", "image1", "H_0to1"):
            if k not in e:
                raise KeyError(f"{index}: entry {e} lacks '{k}'")
        H = np.loadtxt(_need(base / e["H_0to1"], "homography file"))
        if H.shape != (3, 3):
            raise ValueError(f"{base / e['H_0to1']}: expected a 3x3 matrix, got {H.shape}")
        pid = f"{e.get('scene', '')}/{Path(e['image0']).stem}-{Path(e['image1']).stem}"
        pairs.append(
            Pair(
                pid,
                _need(base / e["image0"], "image"),
                _need(base / e["image1"], "image"),
                H_0to1=H,
                meta={"scene": e.get("scene"), "type": e.get("type")},
            )
        )
    return pairs


def hpatches(root, subset: str = "all") -> list[Pair]:
    """hpatches-sequences-release: root/<i_*|v_*>/{1..6}.ppm and H_1_<k>; pairs (1, k), k = 2..6."""
    root = _need(Path(root), "HPatches root")
    seqs = sorted(p for p in root.iterdir() if p.is_dir() and p.name[:2] in ("i_", "v_"))
    if not seqs:
        raise FileNotFoundError(f"no i_*/v_* sequences under {root} (expected hpatches-sequences-release)")
    pairs = []
    for s in seqs:
        if subset in ("i", "v") and not s.name.startswith(subset + "_"):
            continue
        for k in range(2, 7):
            H = np.loadtxt(_need(s / f"H_1_{k}", "homography file"))
            pairs.append(
                Pair(f"{s.name}/1-{k}", _need(s / "1.ppm", "image"), _need(s / f"{k}.ppm", "image"), H_0to1=H, meta={"scene": s.name})
            )
    return pairs


def pose_pairs(path) -> list[Pair]:
    """Generic pose pairs: .json list or .npz with image0, image1, K0, K1, T_0to1 (paths relative to
    the file's parent's parent, as shared/data/pose/*/pairs.*, or to the file's folder)."""
    path = _need(Path(path), "pairs file")
    if path.suffix == ".json":
        entries = json.loads(path.read_text())
    elif path.suffix == ".npz":
        z = np.load(path, allow_pickle=False)
        n = len(z["image0"])
        entries = [{k: z[k][i] for k in z.files} for i in range(n)]
    else:
        raise ValueError(f"{path}: pairs file must be .json or .npz")
    pairs = []
    for i, e in enumerate(entries):
        for k in ("image0", "image1", "K0", "K1", "T_0to1"):
            if k not in e:
                raise KeyError(f"{path}: pair {i} lacks '{k}'")

        def resolve(p):
            p = Path(str(p))
            for base in (path.parent.parent.parent, path.parent.parent, path.parent):
                if (base / p).exists():
                    return base / p
            raise FileNotFoundError(f"{path}: image {p} not found next to the pairs file")

        T = np.asarray(e["T_0to1"], np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"{path}: pair {i} T_0to1 must be 4x4, got {T.shape}")
        pid = f"{e.get('scene', '')}/{Path(str(e['image0'])).stem}-{Path(str(e['image1'])).stem}"
        pairs.append(
            Pair(
                pid,
                resolve(e["image0"]),
                resolve(e["image1"]),
                K0=np.asarray(e["K0"], np.float64),
                K1=np.asarray(e["K1"], np.float64),
                T_0to1=T,
            )
        )
    return pairs


def megadepth_scene_info(npz_paths, images_root) -> list[Pair]:
    """MegaDepth-1500 / scale splits: LoFTR scene-info .npz files (image_paths, intrinsics, poses,
    pair_infos) and the MegaDepth images root."""
    pairs = []
    root = Path(images_root)
    for p in [npz_paths] if isinstance(npz_paths, (str, Path)) else npz_paths:
        z = np.load(_need(Path(p), "scene info"), allow_pickle=True)
        for k in ("image_paths", "intrinsics", "poses", "pair_infos"):
            if k not in z.files:
                raise KeyError(f"{p}: scene info lacks '{k}'")
        for info in z["pair_infos"]:
            (i0, i1) = info[0] if isinstance(info[0], (tuple, list, np.ndarray)) else info[:2]
            T0, T1 = z["poses"][i0], z["poses"][i1]
            pairs.append(
                Pair(
                    f"{Path(p).stem}/{i0}-{i1}",
                    _need(root / z["image_paths"][i0], "image"),
                    _need(root / z["image_paths"][i1], "image"),
                    K0=z["intrinsics"][i0].astype(np.float64),
                    K1=z["intrinsics"][i1].astype(np.float64),
                    T_0to1=relative_pose(T0, T1),
                )
            )
    return pairs


def scannet_test(npz_path, intrinsics_path, images_root) -> list[Pair]:
    """ScanNet-1500 (LoFTR test.npz with name [scene, seq, id0, id1] and rel_pose; intrinsics.npz)."""
    z = np.load(_need(Path(npz_path), "ScanNet test list"), allow_pickle=True)
    intr = dict(np.load(_need(Path(intrinsics_path), "ScanNet intrinsics"), allow_pickle=True))
    root = Path(images_root)
    pairs = []
    for name, rel in zip(z["name"], z["rel_pose"]):
        scene = f"scene{int(name[0]):04d}_{int(name[1]):02d}"
        K = np.asarray(intr[scene], np.float64).reshape(3, 3)
        p0 = root / scene / "color" / f"{int(name[2])}.jpg"
        p1 = root / scene / "color" / f"{int(name[3])}.jpg"
        T = np.concatenate([np.asarray(rel, np.float64).reshape(3, 4), [[0, 0, 0, 1]]], 0)
        pairs.append(
            Pair(
                f"{scene}/{int(name[2])}-{int(name[3])}",
                _need(p0, "image"),
                _need(p1, "image"),
                K0=K,
                K1=K,
                T_0to1=T,
                meta={"resize": (640, 480)},
            )
        )
    return pairs
