"""Benchmark pipelines: readers for each dataset layout, matchers behind one interface, a cached
runner and Markdown / PNG reports.

Readers return `Pair` records; `evaluate(pairs, matcher, out_dir)` matches every pair once
(predictions cached as .npz per pair under out_dir/predictions), computes the metrics, and writes
`summary.json` with the matcher settings, the protocol and the software versions. An output
directory written with other settings is refused unless `overwrite=True`.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..geometry import relative_pose
from ..io import need as _need
from ..progress import Progress
from . import metrics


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


# ------------------------------------------------------------------ matchers


class SIFTMatcher:
    """OpenCV SIFT + ratio test, the classical baseline (shared/data/BASELINES.md settings)."""

    def __init__(self, features: int = 8000, ratio: float = 0.8, max_matches: int = 1024):
        self.features, self.ratio, self.max_matches = features, ratio, max_matches
        self.sift = cv2.SIFT_create(nfeatures=features)

    @property
    def settings(self):
        return {"matcher": "opencv-sift", "features": self.features, "ratio": self.ratio, "max_matches": self.max_matches}

    def __call__(self, path0, path1):
        g0 = cv2.imread(str(path0), cv2.IMREAD_GRAYSCALE)
        g1 = cv2.imread(str(path1), cv2.IMREAD_GRAYSCALE)
        if g0 is None or g1 is None:
            raise ValueError(f"cannot read {path0 if g0 is None else path1}")
        kp0, d0 = self.sift.detectAndCompute(g0, None)
        kp1, d1 = self.sift.detectAndCompute(g1, None)
        if d0 is None or d1 is None or len(kp0) < 2 or len(kp1) < 2:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
        good = [
            (m.distance / max(n.distance, 1e-12), m) for m, n in (x for x in knn if len(x) == 2) if m.distance < self.ratio * n.distance
        ]
        good.sort(key=lambda x: x[1].distance)  # most confident = smallest descriptor distance
        good = good[: self.max_matches]
        k0 = np.array([kp0[m.queryIdx].pt for _, m in good], np.float32).reshape(-1, 2)
        k1 = np.array([kp1[m.trainIdx].pt for _, m in good], np.float32).reshape(-1, 2)
        return k0, k1, np.array([1 - r for r, _ in good], np.float32)


class AdaMatcherMatcher:
    """Our model behind the same interface (keypoints in original pixels)."""

    def __init__(
        self,
        weights,
        resize: int | None = 832,
        square: bool = True,
        max_matches: int = 4096,
        assignment: str = "adaptive",
        compute_dtype: str = "float32",
    ):
        from ..config import AdaMatcherConfig
        from ..convert import load_official
        from ..matcher import Matcher

        model = load_official(
            weights, AdaMatcherConfig(max_matches=max_matches, compute_dtype=compute_dtype), overrides={"assignment": assignment}
        )
        self.weights = str(weights)
        self.resize, self.square, self.assignment = resize, square, assignment
        self.cfg = model.cfg
        self.matcher = Matcher(model)

    @property
    def settings(self):
        digest = hashlib.sha256(Path(self.weights).read_bytes()).hexdigest()[:16]
        return {
            "matcher": "adamatcher-jax",
            "weights": Path(self.weights).name,
            "weights_sha256": digest,
            "resize": self.resize,
            "square": self.square,
            "assignment": self.assignment,
            "model": self.cfg.to_dict(),
        }

    def __call__(self, path0, path1):
        r = self.matcher.match(str(path0), str(path1), resize=self.resize, square=self.square)
        return r.keypoints0, r.keypoints1, r.confidence


# ------------------------------------------------------------------ runner


def versions() -> dict:
    import jax

    out = {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "jax": jax.__version__,
        "platform": platform.platform(),
    }
    try:
        import flax

        out["flax"] = flax.__version__
    except ImportError:
        pass
    from .. import __version__

    out["adamatcher_jax"] = __version__
    return out


def evaluate(
    pairs, matcher, out_dir, *, benchmark: str, protocol: dict | None = None, overwrite: bool = False, progress: bool = True
) -> dict:
    """Match and score every pair; returns (and writes) the summary with per-pair results."""
    out = Path(out_dir)
    protocol = {"ransac_pose_px": 0.5, "ransac_conf": 0.99999, "ransac_homography_px": 3.0, "ransac_runs": 1, **(protocol or {})}
    settings = {"benchmark": benchmark, "matcher": matcher.settings, "protocol": protocol}
    stamp = out / "settings.json"
    if stamp.exists() and not overwrite:
        old = json.loads(stamp.read_text())
        if old != json.loads(json.dumps(settings)):
            raise ValueError(f"{out} holds results of other settings (see {stamp}); use another directory or overwrite=True")
    out.mkdir(parents=True, exist_ok=True)
    stamp.write_text(json.dumps(settings, indent=2, sort_keys=True))
    cache = out / "predictions"
    cache.mkdir(exist_ok=True)
    per_pair = []
    bar = Progress(len(pairs), unit="pairs") if progress else None
    corner, mmas, pose_errs, precs = [], [], [], []
    for i, p in enumerate(pairs):
        f = cache / (hashlib.sha1(p.id.encode()).hexdigest()[:16] + ".npz")
        if f.exists() and not overwrite:
            z = np.load(f)
            k0, k1, conf, secs = z["k0"], z["k1"], z["conf"], float(z["seconds"])
        else:
            t = time.perf_counter()
            k0, k1, conf = matcher(p.image0, p.image1)
            secs = time.perf_counter() - t
            np.savez(f, k0=k0, k1=k1, conf=conf, seconds=secs, id=p.id)
        rec = {"id": p.id, "matches": int(len(k0)), "seconds": secs}
        if p.kind == "homography":
            hw = cv2.imread(str(p.image0), cv2.IMREAD_GRAYSCALE).shape[:2]
            H = metrics.estimate_homography(k0, k1, protocol["ransac_homography_px"])
            e = metrics.corner_error(H, p.H_0to1, hw)
            m = metrics.mma(k0, k1, p.H_0to1)
            corner.append(e)
            mmas.append(m)
            rec.update(corner_error=e, **m)
        else:
            e = metrics.pose_error(
                k0, k1, p.K0, p.K1, p.T_0to1, protocol["ransac_pose_px"], protocol["ransac_conf"], protocol["ransac_runs"]
            )
            pr = metrics.epipolar_precision(k0, k1, p.T_0to1, p.K0, p.K1)
            pose_errs.append(e)
            precs.append(pr)
            rec.update(pose_error=e, **pr)
        per_pair.append(rec)
        if bar:
            bar.update(i + 1)
    if bar:
        bar.close()
    figures = {}
    if corner:
        figures.update(metrics.homography_summary(corner, mmas))
    if pose_errs:
        figures.update(metrics.pose_summary(pose_errs, precs))
    figures["mean_matches"] = float(np.mean([r["matches"] for r in per_pair])) if per_pair else 0.0
    summary = {
        **settings,
        "caption": describe(settings),
        "pairs": len(pairs),
        "metrics": figures,
        "versions": versions(),
        "per_pair": per_pair,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


# ------------------------------------------------------------------ reports


def describe(settings: dict) -> str:
    """One line naming what produced a result: matcher, weights, input protocol, thresholds, RANSAC."""
    m, pr = settings["matcher"], settings.get("protocol", {})
    if m.get("matcher") == "adamatcher-jax":
        c = m.get("model", {})
        resize = "none (pad only)" if m.get("resize") is None else m.get("resize")
        what = (
            f"adamatcher-jax, weights {m.get('weights')} (sha256 {m.get('weights_sha256')}), resize {resize}, "
            f"square padding {'on' if m.get('square') else 'off'}, {m.get('assignment')} assignment, "
            f"proposal threshold {c.get('inference_conf_threshold')}, co-visibility threshold {c.get('cas_threshold')}, "
            f"<= {c.get('max_matches')} matches, {c.get('compute_dtype')}"
        )
    else:
        what = ", ".join(f"{k} {v}" for k, v in m.items())
    if settings.get("benchmark") in ("homography", "hpatches"):
        proto = f"RANSAC homography {pr.get('ransac_homography_px')} px, corner error"
    else:
        proto = (
            f"RANSAC essential {pr.get('ransac_pose_px')} px / mean focal, "
            f"confidence {pr.get('ransac_conf')}, {pr.get('ransac_runs')} run(s)"
        )
    return f"{settings.get('benchmark')}: {what}; {proto}"


def markdown_table(summaries: dict, keys) -> str:
    """{label: summary} -> Markdown table of the chosen metric keys."""
    lines = ["| method | pairs | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for label, s in summaries.items():
        m = s["metrics"]
        cells = [f"{m[k]:.3f}" if isinstance(m.get(k), float) else str(m.get(k, "-")) for k in keys]
        lines.append(f"| {label} | {s['pairs']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_accuracy(summaries: dict, path, *, kind: str = "homography", max_t: float = 10.0):
    """Accuracy (fraction of pairs with error <= t) against the threshold t, one curve per method, as PNG."""
    from ..viz import line_plot, save_rgb

    key = "corner_error" if kind == "homography" else "pose_error"
    ts = np.linspace(0, max_t, 101)
    series = {}
    for label, s in summaries.items():
        e = np.array([r.get(key, np.inf) for r in s["per_pair"]], np.float64)
        series[label] = (ts, [float(np.mean(e <= t)) for t in ts])
    unit = "corner error [px]" if kind == "homography" else "pose error [deg]"
    save_rgb(path, line_plot(series, xlabel=f"threshold: {unit}", ylabel="accuracy", ylim=(0, 1)))
