"""Training data with ground truth from depth + pose: MegaDepth and ScanNet in the LoFTR layouts.

Both are grain random-access sources with static shapes whose item `i` is a pure function of
(seed, i), like the synthetic source: the index picks a pair from a seeded per-epoch draw, so a
grain iterator's state is all a checkpoint needs to resume the exact stream.

MegaDepth (official recipe, spec section 14): LoFTR scene-info `.npz` files (`image_paths`,
`depth_paths`, `intrinsics`, `poses` world->camera, `pair_infos` = ((i, j), overlap, ...)), images
under `root`, depth as HDF5 (`/depth`, read with h5py: `pip install 'adamatcher-jax[megadepth]'`)
or `.npy`. Images are read as RGB, the longest side resized to `resize`, padded to a square with a
validity mask; depth is zero-padded to `depth_pad` x `depth_pad` (the official 2000). Each epoch
draws `samples_per_scene` pairs per scene with replacement (official 100), or every pair once
when it is None.

ScanNet (LoFTR export): index `.npz` files with `name` [N, 4] = (scene, sub-scene, frame0,
frame1) and `score` [N]; `intrinsics.npz` maps `sceneXXXX_YY` -> K of the depth frame;
`root/sceneXXXX_YY/{color/F.jpg, depth/F.png (uint16 mm), pose/F.txt (camera->world)}`. Images
are resized to `size` (640x480); `scale` maps input pixels to the depth frame.

Item keys: image0/1 [H, W, 3] float32 in [0, 1], mask0/1 [H, W] bool, scale0/1 [2], size0/1 [2]
(w, h of the unpadded content), depth0/1 [Hd, Wd] float32, K0/K1 [3, 3], T_0to1/T_1to0 [4, 4]
float32, index [3] int64 (scene, i0, i1) -- what `training_loss` and `depth_ground_truth` take.
"""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import grain
import numpy as np

from ..geometry import relative_pose
from ..io import DF, prepare, read_image
from ..io import need as _need

_Source = grain.sources.RandomAccessDataSource if hasattr(grain.sources, "RandomAccessDataSource") else object


def read_depth(path) -> np.ndarray:
    """Depth map [H, W] float32 (0 = invalid) from HDF5 (`/depth`, MegaDepth), 16-bit PNG in
    millimetres (ScanNet) or .npy."""
    p = _need(Path(path), "depth file")
    suffix = p.suffix.lower()
    if suffix in (".h5", ".hdf5"):
        try:
            import h5py
        except ImportError as e:
            raise ImportError(
                f"reading HDF5 depth ({p}) needs h5py: pip install 'adamatcher-jax[megadepth]' (or convert the depth to .npy)"
            ) from e
        try:
            with h5py.File(p, "r") as f:
                if "depth" not in f:
                    raise KeyError(f"{p}: HDF5 file has no 'depth' dataset (has: {', '.join(f.keys()) or 'nothing'})")
                d = np.asarray(f["depth"], np.float32)
        except OSError as e:
            raise ValueError(f"cannot read HDF5 depth file {p}: {e}") from e
    elif suffix == ".png":
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"cannot read depth image {p}")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise ValueError(f"{p}: depth PNG must be single-channel 16-bit (millimetres), got {raw.dtype} with shape {raw.shape}")
        d = raw.astype(np.float32) / 1000.0
    elif suffix == ".npy":
        d = np.load(p).astype(np.float32)
    else:
        raise ValueError(f"{p}: unknown depth format '{suffix}' (expected .h5, .png or .npy)")
    if d.ndim != 2:
        raise ValueError(f"{p}: depth must be a 2-D [H, W] array, got shape {d.shape}")
    if not np.isfinite(d).all():
        raise ValueError(f"{p}: depth contains NaN or infinite values")
    return d


def _pad_to(d: np.ndarray, side: int | None, path) -> np.ndarray:
    if side is None:
        return d
    if d.shape[0] > side or d.shape[1] > side:
        raise ValueError(f"{path}: depth is {d.shape[0]}x{d.shape[1]}, larger than depth_pad={side}")
    out = np.zeros((side, side), np.float32)
    out[: d.shape[0], : d.shape[1]] = d
    return out


def _relative(T0: np.ndarray, T1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World->camera poses -> (T_0to1, T_1to0) float32."""
    T01 = relative_pose(T0, T1)
    return T01.astype(np.float32), np.linalg.inv(T01).astype(np.float32)


def _list_npz(paths, what: str) -> list[Path]:
    """`paths`: one .npz, a folder of them, or a list of either."""
    out = []
    for p in [paths] if isinstance(paths, (str, Path)) else paths:
        p = _need(Path(p), what)
        found = sorted(p.glob("*.npz")) if p.is_dir() else [p]
        if not found:
            raise FileNotFoundError(f"no .npz {what} files in {p}")
        out += found
    return out


def scene_list(list_file, folder) -> list[Path]:
    """Scene files named in a LoFTR list (`train_list3.txt`: one scene-info name per line)."""
    lf = _need(Path(list_file), "scene list")
    names = [n.strip() for n in lf.read_text().splitlines() if n.strip()]
    return [_need(Path(folder) / (n if n.endswith(".npz") else n + ".npz"), f"scene info of {lf.name}") for n in names]


class _PairDraw:
    """Per-epoch draw of (scene, pair) indices, deterministic in (seed, epoch); safe under grain's
    reader threads (the per-epoch order is cached under a lock, two epochs at a time)."""

    def __init__(self, counts: list[int], samples_per_scene: int | None, seed: int):
        self.counts, self.per, self.seed = counts, samples_per_scene, seed
        self.epoch_len = sum(counts) if samples_per_scene is None else samples_per_scene * len(counts)
        self._lock = threading.Lock()
        self._cache: dict[int, np.ndarray] = {}

    def __getstate__(self):  # picklable for process-based readers
        return {k: v for k, v in self.__dict__.items() if k not in ("_lock", "_cache")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock, self._cache = threading.Lock(), {}

    def order(self, epoch: int) -> np.ndarray:
        with self._lock:
            if epoch not in self._cache:
                rng = np.random.default_rng([self.seed, epoch])
                parts = []
                for s, n in enumerate(self.counts):
                    k = np.arange(n) if self.per is None else rng.integers(n, size=self.per)
                    parts.append(np.stack([np.full(len(k), s), k], 1))
                order = np.concatenate(parts)
                if len(self._cache) >= 2:
                    self._cache.pop(min(self._cache))
                self._cache[epoch] = order[rng.permutation(len(order))]
            return self._cache[epoch]

    def __call__(self, i: int) -> tuple[int, int]:
        e, r = divmod(int(i), self.epoch_len)
        s, k = self.order(e)[r]
        return int(s), int(k)


class _ScenePairs(_Source):
    """Pairs grouped by scene, drawn per epoch by `_PairDraw`; `length` items (indices wrap epochs)."""

    length: int

    def _add_scene(self, scene, keep: list) -> None:
        if keep:
            self.scenes.append(scene)
            self.pairs.append(keep)

    def _start_draw(self, empty_message: str, samples_per_scene: int | None, seed: int) -> None:
        if not self.pairs:
            raise ValueError(empty_message)
        self.draw = _PairDraw([len(x) for x in self.pairs], samples_per_scene, seed)

    def __len__(self):
        return self.length


class MegaDepthPairs(_ScenePairs):
    """MegaDepth training pairs (LoFTR scene-info layout); see the module docstring."""

    KEYS = ("image_paths", "depth_paths", "intrinsics", "poses", "pair_infos")

    def __init__(
        self,
        root,
        scene_info,
        *,
        resize: int = 832,
        depth_pad: int | None = 2000,
        min_overlap: float = 0.0,
        samples_per_scene: int | None = 100,
        seed: int = 66,
        length: int = 10**9,
    ):
        if resize % DF:
            raise ValueError(f"resize must be a multiple of {DF}, got {resize}")
        self.root = _need(Path(root), "MegaDepth root")
        self.resize, self.depth_pad, self.length = resize, depth_pad, length
        self.scenes, self.pairs = [], []
        for p in _list_npz(scene_info, "scene info"):
            try:
                z = np.load(p, allow_pickle=True)
            except Exception as e:
                raise ValueError(f"cannot read scene info {p}: {e}") from e
            missing = [k for k in self.KEYS if k not in z.files]
            if missing:
                raise KeyError(f"{p}: scene info lacks {', '.join(repr(k) for k in missing)} (has {', '.join(z.files)})")
            info = {k: z[k] for k in self.KEYS}
            keep = []
            for rec in info["pair_infos"]:
                try:
                    (i0, i1), overlap = rec[0], float(rec[1])
                except (TypeError, ValueError, IndexError) as e:
                    raise ValueError(f"{p}: malformed pair_infos entry {rec!r} (expected ((i, j), overlap, ...))") from e
                if overlap > min_overlap:
                    keep.append((int(i0), int(i1)))
            self._add_scene((p, info), keep)
        self._start_draw(f"no MegaDepth pairs with overlap > {min_overlap} in {scene_info}", samples_per_scene, seed)

    def _image(self, info, idx, path):
        rel = info["image_paths"][idx]
        if rel is None:
            raise ValueError(f"{path}: image {idx} has no path")
        return prepare(read_image(_need(self.root / str(rel), "image")), self.resize, square=True)

    def __getitem__(self, i: int) -> dict:
        s, k = self.draw(i)
        path, info = self.scenes[s]
        i0, i1 = self.pairs[s][k]
        out = {}
        for n, idx in ((0, i0), (1, i1)):
            im = self._image(info, idx, path)
            rel = info["depth_paths"][idx]
            dpath = self.root / str(rel)
            out[f"image{n}"] = im.image
            out[f"mask{n}"] = im.mask
            out[f"scale{n}"] = im.scale
            out[f"size{n}"] = np.array([im.mask[0].sum(), im.mask[:, 0].sum()], np.float32)
            out[f"depth{n}"] = _pad_to(read_depth(dpath), self.depth_pad, dpath)
            out[f"K{n}"] = np.asarray(info["intrinsics"][idx], np.float32).reshape(3, 3)
        out["T_0to1"], out["T_1to0"] = _relative(info["poses"][i0], info["poses"][i1])
        out["index"] = np.array([s, i0, i1], np.int64)
        return out


class ScanNetPairs(_ScenePairs):
    """ScanNet training pairs (LoFTR export); see the module docstring."""

    def __init__(
        self,
        root,
        index,
        intrinsics,
        *,
        size: tuple[int, int] = (640, 480),
        min_overlap: float = 0.4,
        samples_per_scene: int | None = None,
        seed: int = 66,
        length: int = 10**9,
    ):
        w, h = size
        if w % DF or h % DF:
            raise ValueError(f"ScanNet size must be multiples of {DF}, got {w}x{h}")
        self.root = _need(Path(root), "ScanNet root")
        self.size, self.length = (int(w), int(h)), length
        ipath = _need(Path(intrinsics), "ScanNet intrinsics")
        self.intrinsics = dict(np.load(ipath, allow_pickle=True))
        self.ipath = ipath
        self.scenes, self.pairs = [], []
        for p in _list_npz(index, "ScanNet index"):
            z = np.load(p, allow_pickle=True)
            if "name" not in z.files:
                raise KeyError(f"{p}: ScanNet index lacks 'name' (has {', '.join(z.files)})")
            names = np.asarray(z["name"])
            if names.ndim != 2 or names.shape[1] != 4:
                raise ValueError(f"{p}: 'name' must be [N, 4] (scene, sub-scene, frame0, frame1), got shape {names.shape}")
            score = np.asarray(z["score"]) if "score" in z.files else np.ones(len(names))
            keep = [tuple(int(v) for v in n) for n, sc in zip(names, score) if sc > min_overlap]
            self._add_scene(p, keep)
        self._start_draw(f"no ScanNet pairs with score > {min_overlap} in {index}", samples_per_scene, seed)

    def _pose(self, path: Path) -> np.ndarray:
        try:
            c2w = np.loadtxt(_need(path, "pose file"), dtype=np.float64)
        except ValueError as e:
            raise ValueError(f"cannot parse pose file {path}: {e}") from e
        if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
            raise ValueError(f"{path}: pose must be a finite 4x4 camera->world matrix, got shape {c2w.shape}")
        return np.linalg.inv(c2w)

    def __getitem__(self, i: int) -> dict:
        s, k = self.draw(i)
        sc, sub, f0, f1 = self.pairs[s][k]
        scene = f"scene{sc:04d}_{sub:02d}"
        if scene not in self.intrinsics:
            raise KeyError(f"{self.ipath}: no intrinsics for {scene}")
        K = np.asarray(self.intrinsics[scene], np.float32).reshape(3, 3)
        d = self.root / scene
        w, h = self.size
        out, poses = {}, []
        for n, f in ((0, f0), (1, f1)):
            rgb = read_image(_need(d / "color" / f"{f}.jpg", "image"))
            depth = read_depth(d / "depth" / f"{f}.png")
            hd, wd = depth.shape
            out[f"image{n}"] = cv2.resize(rgb, (w, h)).astype(np.float32) / 255
            out[f"mask{n}"] = np.ones((h, w), bool)
            out[f"scale{n}"] = np.array([wd / w, hd / h], np.float32)
            out[f"size{n}"] = np.array([w, h], np.float32)
            out[f"depth{n}"] = depth
            out[f"K{n}"] = K
            poses.append(self._pose(d / "pose" / f"{f}.txt"))
        out["T_0to1"], out["T_1to0"] = _relative(*poses)
        out["index"] = np.array([s, f0, f1], np.int64)
        return out


def epoch_length(source) -> int:
    """Pairs per epoch of a MegaDepth / ScanNet source."""
    return source.draw.epoch_len


__all__ = ["MegaDepthPairs", "ScanNetPairs", "epoch_length", "read_depth", "scene_list"]
