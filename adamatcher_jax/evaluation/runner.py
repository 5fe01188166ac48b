"""The benchmark runner: matchers behind one interface (`SIFTMatcher`, `AdaMatcherMatcher`) and
`evaluate(pairs, matcher, out_dir)`, which matches every pair once (predictions cached as .npz per
pair under out_dir/predictions), computes the metrics and writes `summary.json` with the matcher
settings, the protocol and the software versions. An output directory written with other settings
is refused unless `overwrite=True`."""

from __future__ import annotations

import hashlib
import json
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ..config import AdaMatcherConfig
from ..progress import Progress
from . import metrics
from .reports import describe


def weights_digest(weights, model) -> str:
    """First 16 hex digits of the SHA-256 of a weights file, or of the model's arrays when the
    weights are a train.py checkpoint (RUN@STEP, a run directory) rather than a file."""
    p = Path(weights)
    if p.is_file():
        return hashlib.sha256(p.read_bytes()).hexdigest()[:16]
    from flax import nnx

    h = hashlib.sha256()
    for path, var in nnx.to_flat_state(nnx.state(model)):
        h.update("/".join(map(str, path)).encode())
        h.update(np.ascontiguousarray(np.asarray(var.get_value())).tobytes())
    return h.hexdigest()[:16]


class SIFTMatcher:
    """OpenCV SIFT + ratio test, the classical baseline (shared/data/BASELINES.md settings).

    Each image's keypoints and descriptors are computed once and kept for the pairs that follow
    (`cache_images` most recent images, keyed by path, size and modification time): benchmarks
    reuse an image in several pairs (Strecha: 29 images in 49 pairs, 98 -> 29 extractions). SIFT
    is deterministic for an image, so the matches are the same as without the cache."""

    def __init__(self, features: int = 8000, ratio: float = 0.8, max_matches: int = 1024, cache_images: int = 64):
        self.features, self.ratio, self.max_matches = features, ratio, max_matches
        self.sift = cv2.SIFT_create(nfeatures=features)
        self.cache_images = cache_images
        self._cache: dict = {}  # (path, size, mtime) -> (keypoint xy [N, 2], descriptors [N, 128] | None)

    @property
    def settings(self):
        return {"matcher": "opencv-sift", "features": self.features, "ratio": self.ratio, "max_matches": self.max_matches}

    def features_of(self, path):
        """(keypoints xy [N, 2] float32, descriptors [N, 128] float32 or None) of one image."""
        p = Path(path)
        try:
            st = p.stat()
            key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
        except OSError:
            key = None
        if key is not None and key in self._cache:
            self._cache[key] = self._cache.pop(key)  # most recently used last
            return self._cache[key]
        g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if g is None:
            raise ValueError(f"cannot read {path}")
        kp, d = self.sift.detectAndCompute(g, None)
        out = (np.array([k.pt for k in kp], np.float32).reshape(-1, 2), d)
        if key is not None and self.cache_images > 0:
            self._cache[key] = out
            while len(self._cache) > self.cache_images:
                self._cache.pop(next(iter(self._cache)))
        return out

    def __call__(self, path0, path1):
        (xy0, d0), (xy1, d1) = self.features_of(path0), self.features_of(path1)
        if d0 is None or d1 is None or len(xy0) < 2 or len(xy1) < 2:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
        good = [
            (m.distance / max(n.distance, 1e-12), m) for m, n in (x for x in knn if len(x) == 2) if m.distance < self.ratio * n.distance
        ]
        good.sort(key=lambda x: x[1].distance)  # most confident = smallest descriptor distance
        good = good[: self.max_matches]
        k0 = xy0[[m.queryIdx for _, m in good]].reshape(-1, 2)
        k1 = xy1[[m.trainIdx for _, m in good]].reshape(-1, 2)
        return k0, k1, np.array([1 - r for r, _ in good], np.float32)


class AdaMatcherMatcher:
    """Our model behind the same interface (keypoints in original pixels)."""

    def __init__(
        self,
        weights,
        resize: int | None = 832,
        square: bool = True,
        max_matches: int = AdaMatcherConfig.max_matches,
        assignment: str | None = None,
        compute_dtype: str = "float32",
        overrides: dict | None = None,
    ):
        """assignment: "adaptive" / "one_to_one" (None: the saved config's, adaptive for official
        checkpoints); overrides: further model config fields (e.g. thresholds) on top of the saved
        config."""
        from ..convert import load_official
        from ..matcher import Matcher

        model = load_official(
            weights,
            AdaMatcherConfig(max_matches=max_matches, compute_dtype=compute_dtype),
            overrides={**({} if assignment is None else {"assignment": assignment}), **(overrides or {})},
        )
        self.weights = str(weights)
        self.resize, self.square, self.assignment = resize, square, model.cfg.assignment
        self.cfg = model.cfg
        self.matcher = Matcher(model)

    @property
    def settings(self):
        digest = weights_digest(self.weights, self.matcher.model)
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


class RefinedMatcher:
    """Another matcher's matches refined by the model (`refiner.Refiner`: Ada as a refinement
    stage). After each call, `split` holds the seconds of matching and refinement."""

    def __init__(self, base, weights, resize: int | None = 832, square: bool = True, scale_from: str = "matches"):
        from ..refiner import Refiner

        self.base, self.weights = base, str(weights)
        self.resize, self.square, self.scale_from = resize, square, scale_from
        self.refiner = Refiner.from_weights(weights)
        self.split = {}

    @property
    def settings(self):
        digest = weights_digest(self.weights, self.refiner.model)
        ada = {"weights": Path(self.weights).name, "weights_sha256": digest, "resize": self.resize, "square": self.square}
        return {**self.base.settings, "refined_by": {"matcher": "adamatcher-jax", **ada, "scale_from": self.scale_from}}

    def __call__(self, path0, path1):
        t = time.perf_counter()
        k0, k1, conf = self.base(path0, path1)
        t1 = time.perf_counter()
        r = self.refiner.refine(str(path0), str(path1), k0, k1, resize=self.resize, square=self.square, scale_from=self.scale_from)
        self.split = {"matching": t1 - t, "refinement": time.perf_counter() - t1, "refine_model": r["seconds"]}
        return r["keypoints0"], r["keypoints1"], np.asarray(conf)[r["index0"]]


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


def _evaluate_pair(p, matcher, cache, protocol, overwrite):
    """One pair's record (cached predictions are reused) and its MMA / precision dict."""
    f = cache / (hashlib.sha1(p.id.encode()).hexdigest()[:16] + ".npz")
    if f.exists() and not overwrite:
        z = np.load(f)
        k0, k1, conf, secs = z["k0"], z["k1"], z["conf"], float(z["seconds"])
        split = json.loads(str(z["split"])) if "split" in z.files else {}
    else:
        t = time.perf_counter()
        k0, k1, conf = matcher(p.image0, p.image1)
        secs = time.perf_counter() - t
        split = dict(getattr(matcher, "split", {}))  # a matcher's own breakdown of secs (RefinedMatcher)
        np.savez(f, k0=k0, k1=k1, conf=conf, seconds=secs, id=p.id, split=json.dumps(split))
    rec = {"id": p.id, "matches": int(len(k0)), "seconds": secs}
    if split:
        rec["split"] = split
    t_ransac = time.perf_counter()
    if p.kind == "homography":
        img = cv2.imread(str(p.image0), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"cannot read {p.image0}")
        H = metrics.estimate_homography(k0, k1, protocol["ransac_homography_px"])
        e = metrics.corner_error(H, p.H_0to1, img.shape[:2])
        rec["ransac_seconds"] = time.perf_counter() - t_ransac
        m = metrics.mma(k0, k1, p.H_0to1)
        rec.update(corner_error=e, **m, **{"loc_err@5": metrics.localisation_error(k0, k1, p.H_0to1)})
        return rec, m
    e = metrics.pose_error(k0, k1, p.K0, p.K1, p.T_0to1, protocol["ransac_pose_px"], protocol["ransac_conf"], protocol["ransac_runs"])
    rec["ransac_seconds"] = (time.perf_counter() - t_ransac) / protocol["ransac_runs"]
    pr = metrics.epipolar_precision(k0, k1, p.T_0to1, p.K0, p.K1)
    rec.update(pose_error=e, **pr)
    return rec, pr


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
    failed = []
    for i, p in enumerate(pairs):
        try:
            rec, extra = _evaluate_pair(p, matcher, cache, protocol, overwrite)
        except Exception as e:  # noqa: BLE001 -- a bad pair is reported and the evaluation goes on
            failed.append({"id": p.id, "error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:300]})
            if bar:
                bar.update(i + 1, f"{len(failed)} failed")
            continue
        if "corner_error" in rec:
            corner.append(rec["corner_error"])
            mmas.append(extra)
        else:
            pose_errs.append(rec["pose_error"])
            precs.append(extra)
        per_pair.append(rec)
        if bar:
            bar.update(i + 1)
    if bar:
        bar.close()
    if pairs and not per_pair:
        raise ValueError(f"every one of the {len(pairs)} pairs failed; the first: {failed[0]['id']}: {failed[0]['error']}")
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
        "failed": failed,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary
