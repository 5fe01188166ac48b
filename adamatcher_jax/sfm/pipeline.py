"""`reconstruct`: a folder of photos -> pairs -> matches -> keypoints per image -> COLMAP model.

    from adamatcher_jax.sfm import reconstruct
    summary = reconstruct("photos/", "out/")              # the bundled model, exhaustive pairs
    summary["registered"], summary["points3D"]

What lands in OUT_DIR (see `docs/RECONSTRUCTION.md`): `pairs.txt`, `matches/` (one .npz per
matched pair: the resume state), `database.db` (COLMAP), `sparse/0` (the largest model;
`sparse/1`, ... any others), `points.ply`, `features.h5` + `matches.h5` (hloc's layout),
`summary.json`, `reconstruction.png`, `reconstruction.html` (an interactive 3D view, `view3d.py`),
`run.json` (the settings, to resume or refuse) and, with
co-visibility screening, `screening.json` (the screened pairs, read back on resume).

`reconstruct` reads as its stages, each a function of its inputs: `validate` and `list_images`,
`_candidate_pairs` (pairs and the screen), `stage_screening`, `stage_matching` (-> `Matched`),
`stage_keypoints` (-> `Keypoints`: merged keypoints and tracks), `stage_verification`
(-> `Verified`: the COLMAP database, two-view geometry, the inlier-ratio floor), `stage_mapping`
(-> `Mapped`), `stage_interchange` (hloc's files), `stage_pictures`, then the summary.
`model_matcher` and `weights_path` are shared with `localize`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import colmap
from .pairs import make_pairs, write_pairs
from .tracks import MergedMatches, PairMatches, merge_keypoints, tracks

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".jp2"}
OUR_FILES = (
    "pairs.txt",
    "matches",
    "database.db",
    "sparse",
    "points.ply",
    "features.h5",
    "matches.h5",
    "summary.json",
    "reconstruction.png",
    "reconstruction.html",
    "run.json",
    "screening.json",
)


class ReconstructionError(RuntimeError):
    """A problem with the input or the result, explained in one line (the CLI prints it and exits 1)."""


@dataclass(frozen=True)
class Settings:
    weights: str | None = None  # None: the bundled model
    resize: int = 640
    # pad every image to a square (one compiled program for landscape and portrait images alike)
    # instead of resizing it to sides that are multiples of 32 only: a 3:2 photo at 640 px then has
    # 6400 instead of 4160 coarse cells, and the pair's [L0, L1] assignment 2.4x the entries
    square: bool = False
    pairs: str = "exhaustive"
    camera: str = "single"  # single | per-image
    intrinsics: str | None = None
    batch: int = 1
    sift: bool = False
    # model-input pixels (original pixels for --sift); None: `merge_radii`' rule (the model: 0.5 for
    # an image that overlaps DENSE_PARTNERS others or more, 2 otherwise; SIFT: 1)
    merge_radius: float | None = None
    ply: bool = True
    seed: int = 0
    # co-visibility screening of the candidate pairs: "K" or "K:T" (each image's K most co-visible
    # partners with a predicted overlap >= T; `screening.py`); `pairs="covisible:K[:T]"` is
    # exhaustive candidates screened so
    screen: str | None = None
    min_inlier_ratio: float = colmap.MIN_INLIER_RATIO
    # "incremental", "global" (COLMAP's global pipeline) or "auto" (`choose_mapper`: global where
    # every image that overlaps another overlaps DENSE_PARTNERS or more, incremental otherwise)
    mapper: str = "auto"
    extras: dict = field(default_factory=dict)


def list_images(folder: Path, log) -> tuple[list[str], list[dict]]:
    """Readable images of `folder` (top level, sorted by name) and the skipped files with the reason.
    A file that is not an image, or an image that cannot be decoded, is skipped with a warning: one
    bad file in a photo folder should not stop a reconstruction, and the summary lists it."""
    import cv2

    if not folder.exists():
        raise ReconstructionError(f"image folder not found: {folder}")
    if not folder.is_dir():
        raise ReconstructionError(f"expected a folder of images, got a file: {folder}")
    names, skipped = [], []
    for p in sorted(folder.iterdir()):
        if p.is_dir() or p.name.startswith("."):
            continue
        if p.suffix.lower() not in IMAGE_EXTENSIONS:
            skipped.append({"name": p.name, "why": "not an image file (extension)"})
            continue
        if p.stat().st_size == 0 or cv2.imread(str(p), cv2.IMREAD_REDUCED_GRAYSCALE_8) is None:
            skipped.append({"name": p.name, "why": "cannot be read as an image (corrupt or unsupported)"})
            continue
        names.append(p.name)
    for s in skipped:
        log(f"warning: skipping {folder / s['name']}: {s['why']}")
    if len(names) == 0:
        raise ReconstructionError(f"no readable image in {folder}" + (f" ({len(skipped)} file(s) skipped)" if skipped else ""))
    if len(names) == 1:
        raise ReconstructionError(f"only one readable image in {folder} ({names[0]}): a reconstruction needs at least 2")
    return names, skipped


def _sha(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def run_stamp(old: dict) -> dict:
    """A run.json read back, with the settings added since it was written at the values runs had
    before them (square padding), so that an interrupted run of an earlier version still resumes
    and `localize` prepares images as that run did."""
    if isinstance(old.get("settings"), dict) and "square" not in old["settings"]:
        old = {**old, "settings": {**old["settings"], "square": True}}
    return old


def _differences(run: Path, stamp: dict, most: int = 4) -> str:
    """What differs between the run.json at `run` and this run's stamp, for the refusal: e.g.
    "merge_radius: 2.0 there, None here; mapper: 'incremental' there, 'auto' here"."""
    try:
        old = run_stamp(json.loads(run.read_text()))
    except (ValueError, OSError):
        return "its run.json cannot be read"
    diff = []
    if old.get("images") != stamp["images"]:
        diff.append("the images")
    if old.get("weights") != stamp["weights"]:
        diff.append("the weights")
    was = old.get("settings") if isinstance(old.get("settings"), dict) else {}
    for k, v in stamp["settings"].items():
        if k in was and was[k] != v:
            diff.append(f"{k}: {was[k]!r} there, {v!r} here")
    if not diff:
        return "its run.json differs"
    return "; ".join(diff[:most]) + ("; ..." if len(diff) > most else "")


def _prepare_out(out: Path, stamp: dict, overwrite: bool, log) -> bool:
    """Create OUT_DIR, or resume an interrupted run of the same settings. Returns True on resume."""
    if out.exists() and not out.is_dir():
        raise ReconstructionError(f"OUT_DIR is a file: {out}")
    if out.exists() and any(out.iterdir()):
        run = out / "run.json"
        same = run.exists() and run_stamp(json.loads(run.read_text())) == stamp
        finished = (out / "summary.json").exists()
        if overwrite:
            for p in [out / n for n in OUR_FILES] + sorted(out.glob("colmap.log.*")):
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
            log(f"--overwrite: cleared the reconstruction files in {out}")
        elif same and not finished:
            log(f"resuming the interrupted run in {out}")
            return True
        elif finished and same:
            raise ReconstructionError(f"{out} already holds this reconstruction (summary.json); pass --overwrite to redo it")
        elif run.exists():
            raise ReconstructionError(
                f"{out} holds a reconstruction with other settings ({_differences(run, stamp)}); "
                "pass --overwrite to replace it, or another OUT_DIR"
            )
        else:
            raise ReconstructionError(f"{out} exists and is not empty; pass --overwrite to write into it, or choose another OUT_DIR")
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(stamp, indent=1))
    return False


def _pair_file(out: Path, a: str, b: str) -> Path:
    return out / "matches" / f"{a}__{b}.npz"


def _save_pair(path: Path, r) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, keypoints0=r.keypoints0, keypoints1=r.keypoints1, confidence=r.confidence)
    os.replace(tmp, path)


def _load_pair(path: Path, a: str, b: str) -> PairMatches | None:
    try:
        z = np.load(path)
        return PairMatches(a, b, z["keypoints0"], z["keypoints1"], z["confidence"])
    except Exception:  # a file cut short by an interruption: match the pair again
        return None


class SiftCollectionMatcher:
    """OpenCV SIFT (8000 features, ratio test 0.8, every match kept) with the features of each
    image computed once: the classical matcher through the same glue."""

    def __init__(self, folder: Path, features: int = 8000, ratio: float = 0.8):
        import cv2

        self.folder, self.ratio = folder, ratio
        self.sift = cv2.SIFT_create(nfeatures=features)
        self._feats: dict = {}
        self.backbone_runs = 0

    def _f(self, name):
        import cv2

        if name not in self._feats:
            g = cv2.imread(str(self.folder / name), cv2.IMREAD_GRAYSCALE)
            kp, d = self.sift.detectAndCompute(g, None)
            self._feats[name] = (np.array([k.pt for k in kp], np.float32).reshape(-1, 2), d)
            self.backbone_runs += 1
        return self._feats[name]

    def match(self, pairs, *, batch=1, log=None, on_result=None):
        import cv2

        from ..matcher import MatchResult

        bf = cv2.BFMatcher(cv2.NORM_L2)
        for a, b in pairs:
            (k0, d0), (k1, d1) = self._f(a), self._f(b)
            good = []
            if d0 is not None and d1 is not None and len(k0) >= 2 and len(k1) >= 2:
                good = [(m, n) for m, n in (x for x in bf.knnMatch(d0, d1, k=2) if len(x) == 2) if m.distance < self.ratio * n.distance]
            i0 = np.array([m.queryIdx for m, _ in good], np.int64)
            i1 = np.array([m.trainIdx for m, _ in good], np.int64)
            conf = np.array([1 - m.distance / max(n.distance, 1e-12) for m, n in good], np.float32)
            z2, z = np.zeros(2, np.float32), np.zeros((0, 0), np.float32)
            r = MatchResult(k0[i0], k1[i1], conf, np.zeros_like(conf), z, z, z2, z2, 0, 1.0, len(good), False, 0.0)
            if on_result is not None:
                on_result((a, b), r)


def validate(s: Settings) -> None:
    """Refuse bad settings in one line, before anything is read or written."""
    if s.camera not in ("single", "per-image"):
        raise ReconstructionError(f"--camera must be 'single' or 'per-image', got {s.camera!r}")
    if s.batch < 1 or s.resize < 32 or (s.merge_radius is not None and not s.merge_radius > 0):
        raise ReconstructionError("--batch must be >= 1, --resize >= 32 and --merge-radius > 0")
    try:
        colmap.require_pycolmap()
    except ImportError as e:
        raise ReconstructionError(str(e)) from None
    if s.mapper not in MAPPER_CHOICES:
        raise ReconstructionError(f"--mapper must be one of {', '.join(MAPPER_CHOICES)}, got {s.mapper!r}")
    if not 0.0 <= s.min_inlier_ratio <= 1.0:
        raise ReconstructionError(f"--min-inlier-ratio must be in [0, 1], got {s.min_inlier_ratio}")


def weights_path(weights: str | None) -> Path:
    """The weights file (None: the bundled model)."""
    from ..bundled import default_weights

    return Path(weights) if weights else default_weights()


def weights_id(s: Settings) -> str:
    """What identifies the matcher in run.json: "opencv-sift", or the weights' name and hash."""
    if s.sift:
        return "opencv-sift"
    w = weights_path(s.weights)
    return f"{w.name} sha256 {_sha(w)}" if w.is_file() else str(w)


def model_matcher(weights: str | None, resize: int, read=None, *, square: bool = False):
    """A `CollectionMatcher` of the weights (None: bundled) whose names are image paths (or what
    `read(name)` turns into a path), prepared at `resize` (and `square`) as `reconstruct` prepares them."""
    from .. import io
    from ..convert import load_official
    from .matching import CollectionMatcher

    read = read or (lambda n: n)
    return CollectionMatcher(load_official(weights_path(weights)), lambda n: io.prepare(io.read_image(read(n)), resize, square=square))


@dataclass
class Matched:
    """What the matching stage did in this process."""

    mine: int  # pairs of this process
    backbone_runs: int
    devices: int
    seconds: float
    input_sizes: dict[str, int] = field(default_factory=dict)  # "HxW" of the model inputs -> images


def stage_screening(out: Path, matcher, names, pairs, screen, log) -> tuple[list[tuple[str, str]], dict | None, float]:
    """Co-visibility screening of the candidate pairs (every process screens all of them, ties
    broken by the candidates' order, and keeps the same pairs); a resumed run reads the pairs it
    screened before from OUT/screening.json. Returns (pairs to match, report or None, seconds)."""
    if screen is None:
        return pairs, None, 0.0
    import jax

    t = time.perf_counter()
    done = out / "screening.json"
    previous = json.loads(done.read_text()) if done.exists() else None  # only this run's own (run.json matched)
    _sync("screening read")
    if previous is not None:
        kept = {k for k, v in previous["pairs"].items() if v["kept"]}
        pairs = [(a, b) for a, b in pairs if f"{a} {b}" in kept]
        log(f"screening: {len(pairs)} of {previous['candidates']} pairs kept (read from {done})")
        return pairs, previous, time.perf_counter() - t
    pairs, report = screen_pairs(matcher, names, pairs, screen, log)
    if jax.process_index() == 0:
        done.write_text(json.dumps(report, indent=1))
    return pairs, report, time.perf_counter() - t


def stage_matching(out: Path, images_dir: Path, names, pairs, s: Settings, matcher, progress: bool, log) -> Matched:
    """This process's share of the pairs not matched yet, each written to OUT/matches/ as soon as
    it exists (the resume state)."""
    import jax

    t = time.perf_counter()
    pid, nproc = jax.process_index(), jax.process_count()
    mine = pairs[pid::nproc]
    todo = [(a, b) for a, b in mine if _load_pair(_pair_file(out, a, b), a, b) is None]
    log(
        f"{len(names)} images, {len(pairs)} pairs ({s.pairs}); {len(mine) - len(todo)} already matched"
        + (f" (process {pid} of {nproc})" if nproc > 1 else "")
    )
    backbone_runs, devices, sizes = 0, len(jax.local_devices()), {}
    if todo:
        from ..progress import Progress

        bar = Progress(len(todo), unit="pairs") if progress else None
        done = [0]

        def on_result(pair, r):
            _save_pair(_pair_file(out, *pair), r)
            done[0] += 1
            if bar:
                bar.update(done[0], f"{len(r)} matches")

        if s.sift:
            m = SiftCollectionMatcher(images_dir)
            m.match(todo, on_result=on_result)
            backbone_runs = m.backbone_runs
        else:
            matcher.match(todo, batch=s.batch, log=log, on_result=on_result)
            backbone_runs = matcher.stats.backbone_runs
            devices = len(matcher.devices)
            sizes = matcher.input_sizes()
        if bar:
            bar.close()
    return Matched(len(mine), backbone_runs, devices, time.perf_counter() - t, sizes)


@dataclass
class Keypoints:
    """The matches of every pair merged into keypoints per image (the tracks' observations)."""

    merged: MergedMatches
    sizes: dict[str, tuple[int, int]]  # name -> (width, height)
    track_lengths: list[int]
    radii: dict[str, float]  # name -> merge radius (model-input pixels; SIFT: original pixels)
    partners: dict[str, int]  # name -> overlapping partners (`overlapping_partners`; {} without the rule)


def stage_keypoints(out: Path, images_dir: Path, names, pairs, s: Settings) -> Keypoints:
    pms = []
    for a, b in pairs:
        pm = _load_pair(_pair_file(out, a, b), a, b)
        if pm is None:
            raise ReconstructionError(f"matches of {a} {b} are missing from {out / 'matches'}: re-run to match them")
        pms.append(pm)
    sizes = {n: _size(images_dir / n) for n in names}  # read once
    partners = overlapping_partners(names, pms, s) if uses_rule(s) else {}
    radii = merge_radii(names, partners, s)
    merged = merge_keypoints(pms, _radii(sizes, s, radii))
    return Keypoints(merged, sizes, [len(tk) for tk in tracks(merged)], radii, partners)


@dataclass
class Verified:
    db: Path
    pairs: dict[str, dict]  # "a b" -> matches, inliers, verified, why (summary.json["verification"]["pairs"])
    verified: int
    dropped_below_ratio: list[str]
    skipped_by_precheck: int = 0  # pairs not sent to COLMAP's verification (colmap.precheck)


def stage_verification(out: Path, images_dir: Path, names, kp: Keypoints, s: Settings, intrinsics, log) -> Verified:
    """The COLMAP database (images, cameras, keypoints, raw matches), COLMAP's two-view geometric
    verification (seeded), then the inlier-ratio floor."""
    colmap.log_to(out)
    db = out / "database.db"
    colmap.write_database(
        db, images_dir, names, kp.merged.keypoints, kp.merged.matches, camera=s.camera, intrinsics=intrinsics, sizes=kp.sizes, log=log
    )
    # the pre-check: pairs far below the floor skip COLMAP's RANSAC (colmap.PRECHECK_FRACTION)
    ratios = colmap.precheck(db, seed=s.seed) if s.min_inlier_ratio > 0 else {}
    floor = colmap.PRECHECK_FRACTION * s.min_inlier_ratio
    skip = {k for k, r in ratios.items() if r < floor}
    pairs = [ln.split() for ln in (out / "pairs.txt").read_text().splitlines() if ln.strip()]
    todo = out / "pairs_to_verify.txt"
    write_pairs([(a, b) for a, b in pairs if f"{a} {b}" not in skip and f"{b} {a}" not in skip], todo)
    try:
        colmap.verify(db, todo, seed=s.seed, min_inlier_ratio=s.min_inlier_ratio)
    finally:
        todo.unlink(missing_ok=True)
    verification = colmap.screen_verified(db, min_inlier_ratio=s.min_inlier_ratio, prechecked=ratios, precheck_floor=floor)
    if skip:
        log(f"verification: {len(skip)} pair(s) with a fundamental-matrix inlier ratio below {floor:.3f} not sent to COLMAP (pre-check)")
    dropped = [k for k, v in verification.items() if v["why"].startswith("inlier ratio") and not v["verified"]]
    if dropped:
        log(f"verification: {len(dropped)} pair(s) below the inlier-ratio floor {s.min_inlier_ratio} dropped (summary.json lists them)")
    return Verified(db, verification, sum(v["verified"] for v in verification.values()), dropped, len(skip))


@dataclass
class Mapped:
    rec: object  # pycolmap.Reconstruction of the largest model, or None
    models: int
    support: dict[str, dict]
    suspicious: list[str]


def stage_mapping(out: Path, images_dir: Path, v: Verified, s: Settings, intrinsics, log, mapper: str) -> Mapped:
    """COLMAP's `mapper` ("incremental" or "global": `choose_mapper`) into OUT/sparse, the PLY, and
    the cameras that disagree with their verified pairs (reported as a warning)."""
    if (out / "sparse").exists():
        shutil.rmtree(out / "sparse")
    rec, n_models = colmap.map_images(v.db, images_dir, out / "sparse", refine_intrinsics=intrinsics is None, seed=s.seed, mapper=mapper)
    if rec is not None and s.ply:
        rec.export_PLY(str(out / "points.ply"))
    support = colmap.pair_support(rec, v.db)
    suspicious = colmap.suspicious_cameras(support)
    if suspicious:
        log(
            f"warning: {len(suspicious)} registered camera(s) disagree with most of their verified pairs "
            f"(the model triangulates little of what those pairs matched): {', '.join(suspicious[:8])}"
            + (" ..." if len(suspicious) > 8 else "")
            + "; the poses may be wrong (e.g. a repeated or symmetric structure); summary.json lists them"
        )
    return Mapped(rec, n_models, support, suspicious)


def stage_interchange(out: Path, kp: Keypoints, log) -> list[str] | None:
    """hloc's features.h5 / matches.h5 (h5py, part of the [sfm] extra)."""
    try:
        from . import hloc

        hloc.write(out, kp.merged.keypoints, kp.merged.keypoint_scores, kp.sizes, kp.merged.matches, kp.merged.scores)
        return ["features.h5", "matches.h5"]
    except ImportError as e:
        log(f"warning: {e}; features.h5 / matches.h5 not written")
        return None


def stage_pictures(out: Path, images_dir: Path, mapped: Mapped, stats: dict, n_images: int) -> None:
    """OUT/reconstruction.png (top view) and OUT/reconstruction.html (the 3D view)."""
    from ..viz import save_rgb
    from .report import top_view
    from .view3d import write_html

    cams = colmap.cameras(mapped.rec) if mapped.rec is not None else {}
    title = f"{images_dir.name}: {stats['registered']} / {n_images} images registered, {stats['points3D']} points"
    save_rgb(out / "reconstruction.png", top_view(cams, colmap.points(mapped.rec), title=title))
    if mapped.rec is not None:
        write_html(out / "reconstruction.html", mapped.rec, images_dir, title=title)


def _sync(what: str) -> None:
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"adamatcher-jax reconstruct: {what}")


def reconstruct(images_dir, out_dir, settings: Settings | None = None, *, overwrite: bool = False, log=None, progress: bool = True) -> dict:
    """Run every stage (module docstring); returns the summary (also `OUT/summary.json`). In a
    `jax.distributed` run (initialised before the call) every process matches its share of the
    pairs and process 0 does the rest; the others return None."""
    s = settings or Settings()
    log = log or (lambda m: print(m, file=sys.stderr))
    t_all = time.perf_counter()
    images_dir, out = Path(images_dir), Path(out_dir)
    validate(s)
    names, skipped = list_images(images_dir, log)
    screen, pairs = _candidate_pairs(names, s)
    intr = None
    if s.intrinsics:
        try:
            intr = colmap.read_intrinsics(s.intrinsics, names)
        except (ValueError, FileNotFoundError) as e:
            raise ReconstructionError(str(e)) from None

    import jax

    from ..evaluation.runner import versions

    pid, nproc = jax.process_index(), jax.process_count()
    stamp = {"images": names, "settings": {k: v for k, v in asdict(s).items() if k != "extras"}, "weights": weights_id(s)}
    if pid == 0:
        resumed = _prepare_out(out, stamp, overwrite, log)
    _sync("out dir ready")
    (out / "matches").mkdir(exist_ok=True)
    seconds = {}
    matcher = None if s.sift else model_matcher(s.weights, s.resize, lambda n: images_dir / n, square=s.square)
    pairs, screening, t = stage_screening(out, matcher, names, pairs, screen, log)
    if screen is not None:
        seconds["screening"] = t
    if pid == 0:
        write_pairs(pairs, out / "pairs.txt")
    matched = stage_matching(out, images_dir, names, pairs, s, matcher, progress, log)
    seconds["matching"] = matched.seconds
    _sync("matches written")
    if pid != 0:
        return None

    t = time.perf_counter()
    kp = stage_keypoints(out, images_dir, names, pairs, s)
    seconds["keypoints"] = time.perf_counter() - t
    t = time.perf_counter()
    ver = stage_verification(out, images_dir, names, kp, s, intr, log)
    seconds["verification"] = time.perf_counter() - t
    t = time.perf_counter()
    mapper = choose_mapper(kp.partners, s)
    mapped = stage_mapping(out, images_dir, ver, s, intr, log, mapper)
    seconds["mapping"] = time.perf_counter() - t
    t = time.perf_counter()
    hloc_files = stage_interchange(out, kp, log)
    seconds["hloc_files"] = time.perf_counter() - t
    stats = colmap.reconstruction_stats(mapped.rec)
    stage_pictures(out, images_dir, mapped, stats, len(names))
    seconds["total"] = time.perf_counter() - t_all
    merged = kp.merged
    summary = {
        "images_dir": str(images_dir.resolve()),
        "images_in": len(names),
        "images_skipped": skipped,
        "pairs": len(pairs),
        "pairs_verified": ver.verified,
        "screening": screening,
        "verification": {
            "min_inlier_ratio": s.min_inlier_ratio,
            "dropped_below_ratio": len(ver.dropped_below_ratio),
            "skipped_by_precheck": ver.skipped_by_precheck,
            "pairs": ver.pairs,
        },
        "registered": stats["registered"],
        "unregistered": sorted(set(names) - set(colmap.cameras(mapped.rec) if mapped.rec is not None else {})),
        "models": mapped.models,
        "status": "warning: cameras that disagree with their verified pairs" if mapped.suspicious else "ok",
        "suspicious_cameras": {n: mapped.support[n] for n in mapped.suspicious},
        "points3D": stats["points3D"],
        "mean_track_length": stats["mean_track_length"],
        "mean_reprojection_error_px": stats["mean_reprojection_error"],
        "keypoints_per_image": float(np.mean([len(merged.keypoints.get(n, ())) for n in names])),
        "matches_per_pair": float(np.mean([len(m) for m in merged.matches.values()])) if merged.matches else 0.0,
        "tracks_before_verification": {
            "count": len(kp.track_lengths),
            "mean_length": float(np.mean(kp.track_lengths)) if kp.track_lengths else 0.0,
        },
        "backbone_runs": matched.backbone_runs,
        "model_input_sizes": matched.input_sizes,
        "resumed": bool(resumed),
        "processes": nproc,
        "local_devices": matched.devices,
        "seconds": {k: round(v, 2) for k, v in seconds.items()},
        "seconds_per_pair_matching": round(seconds["matching"] / max(matched.mine, 1), 3),
        "settings": stamp["settings"],
        # what the settings' rules chose (`merge_radii`, `choose_mapper`)
        "mapper": mapper,
        "merge_radius": dict(sorted(kp.radii.items())),  # per image, model-input px (SIFT: original px)
        "overlapping_partners": dict(sorted(kp.partners.items())),
        "weights": stamp["weights"],
        "hloc_files": hloc_files,
        "versions": {**versions(), "pycolmap": colmap.require_pycolmap().__version__},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if stats["registered"] == 0:
        raise ReconstructionError(
            f"the mapper registered no image ({ver.verified} of {len(pairs)} pairs passed verification); "
            f"the database and matches are kept in {out}"
        )
    return summary


def _is_covisible_spec(spec: str) -> bool:
    return spec == "covisible" or spec.startswith("covisible:")


def _candidate_pairs(names: list[str], s: Settings):
    """(screen or None, candidate pairs) from `--pairs` and `--screen`, with one-line errors."""
    from .screening import parse_screen

    spec, screen_spec = s.pairs, s.screen
    covisible = _is_covisible_spec(spec)
    label = f"--pairs {s.pairs}" if covisible else f"--screen {screen_spec}"
    if covisible:
        if screen_spec:
            raise ReconstructionError(f"--pairs {spec} already screens by co-visibility: drop --screen {screen_spec}")
        _, _, screen_spec = spec.partition(":")
        if not screen_spec:
            raise ReconstructionError(f"--pairs {spec}: give K, as in covisible:5 (or covisible:5:0.1 with a threshold)")
        spec = "exhaustive"
    if screen_spec and s.sift:
        raise ReconstructionError(f"{label}: co-visibility screening needs the model's prediction, not available with --sift")
    try:
        screen = parse_screen(screen_spec, len(names), label) if screen_spec else None
        pairs = make_pairs(names, spec)
    except (ValueError, FileNotFoundError) as e:
        msg = str(e)
        if covisible and msg.startswith("--pairs exhaustive"):  # the candidates of covisible:K are all pairs
            msg = msg.replace("--pairs exhaustive", label, 1)
        raise ReconstructionError(msg) from None
    return screen, pairs


def screen_pairs(matcher, names: list[str], candidates: list[tuple[str, str]], screen, log) -> tuple[list[tuple[str, str]], dict]:
    """The screening stage: predicted overlaps of every candidate pair, then `screening.select`.
    Returns the pairs to match and the report for `summary.json`."""
    from .screening import select

    t = time.perf_counter()
    try:
        overlaps = matcher.overlap(candidates, log=log)
    except ValueError as e:  # a model without the co-visibility decoder
        raise ReconstructionError(str(e)) from None
    kept, report = select(names, overlaps, screen)
    log(f"screening: {len(kept)} of {len(candidates)} pairs kept (each image's {screen.k} most co-visible, overlap >= {screen.threshold})")
    return kept, {
        "k": screen.k,
        "threshold": screen.threshold,
        "candidates": len(candidates),
        "kept": len(kept),
        # the stage's wall time (with the backbone of every image and compilation) and the screen
        # itself per pair (the interaction's first two stages, after the backbone)
        "seconds_per_pair_all_in": round((time.perf_counter() - t) / max(len(candidates), 1), 4),
        "seconds_per_pair_screen": round(matcher.stats.screen_seconds / max(matcher.stats.screened, 1), 4),
        "pairs": report,
    }


def _size(path: Path) -> tuple[int, int]:
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return int(im.shape[1]), int(im.shape[0])


# The defaults' rule for the merge radius and the mapper (docs/RECONSTRUCTION.md, "Merge radius and
# mapper"; 2026-12-25 on the development scenes at 640 px, against COLMAP-SIFT's median rotation
# errors of 0.23 / 0.11 / 0.23 degrees). An image that overlaps many others: its refined keypoints
# merge over 0.5 model-input pixels (radius 2: fountain-P11 0.36 -> 0.29 degrees, Herz-Jesus-P8
# 0.39 -> 0.13; the refined side of a match moves by ~1 px from pair to pair, and a wide radius
# averages different points into one track), and COLMAP's global mapper (entry-P10 0.45 -> 0.27;
# the incremental mapper stays at 0.45 at any radius there). With few partners smaller radii lose
# the tracks that tie the views together: a 3-image chain registers nothing at 0.5, a 4-image set
# at 256 px (3 partners each) gets a 3.1 instead of 1.6-degree worst camera at radius 1 with the
# global mapper, and localisation against a 4-image model misses by 8-13 degrees at 0.5 and 1.
# Partners are counted by overlap, not by pairs: a pair counts where its raw matches fit a
# fundamental matrix with at least the verification pre-check's floor of inliers, so that an
# exhaustive pair list over a long sequence, or a few images of another place in the folder, do
# not pass for a dense view graph.
DENSE_PARTNERS = 6
DENSE_RADIUS, SPARSE_RADIUS, SIFT_RADIUS = 0.5, 2.0, 1.0
MAPPER_CHOICES = ("auto", *colmap.MAPPERS)


def uses_rule(s: Settings) -> bool:
    """Whether the settings leave the merge radius or the mapper to the rule (the model's matches)."""
    return not s.sift and (s.merge_radius is None or s.mapper == "auto")


def overlapping_partners(names, pms: list[PairMatches], s: Settings) -> dict[str, int]:
    """How many other images each image overlaps: the pairs whose raw matches have a
    fundamental-matrix inlier ratio (`colmap.fundamental_inlier_ratio`, 4 px) of at least the
    pre-check's floor (`colmap.PRECHECK_FRACTION` x `s.min_inlier_ratio`; the cross-scene pairs of
    the mixed Strecha folder stay below it, the pairs COLMAP verifies above)."""
    floor = colmap.PRECHECK_FRACTION * s.min_inlier_ratio
    other: dict[str, set] = {n: set() for n in names}
    for pm in pms:
        r = colmap.fundamental_inlier_ratio(pm.keypoints0, pm.keypoints1, seed=s.seed)
        if r is not None and r >= floor:
            other.setdefault(pm.name0, set()).add(pm.name1)
            other.setdefault(pm.name1, set()).add(pm.name0)
    return {n: len(o) for n, o in other.items()}


def merge_radii(names, partners: dict[str, int], s: Settings) -> dict[str, float]:
    """Each image's merge radius in model-input pixels (SIFT: original pixels): `s.merge_radius`
    where set, else DENSE_RADIUS for an image with DENSE_PARTNERS overlapping partners or more
    (`overlapping_partners`), SPARSE_RADIUS for the others (SIFT: SIFT_RADIUS, whose detected
    keypoints do not move from pair to pair)."""
    if s.merge_radius is not None:
        return {n: float(s.merge_radius) for n in names}
    if s.sift:
        return {n: SIFT_RADIUS for n in names}
    return {n: DENSE_RADIUS if partners.get(n, 0) >= DENSE_PARTNERS else SPARSE_RADIUS for n in names}


def choose_mapper(partners: dict[str, int], s: Settings) -> str:
    """`s.mapper`, or for "auto": "global" where every image that overlaps any other has
    DENSE_PARTNERS overlapping partners or more (`overlapping_partners`; an image of nowhere else
    in the folder does not count), "incremental" otherwise and for SIFT (as measured)."""
    if s.mapper != "auto":
        return s.mapper
    k = [v for v in partners.values() if v > 0]
    return "global" if not s.sift and k and min(k) >= DENSE_PARTNERS else "incremental"


def _radii(sizes: dict[str, tuple[int, int]], s: Settings, radii: dict[str, float]) -> dict[str, float]:
    """The merge radius in each image's original pixels: its radius (`radii`, `merge_radii`) in
    model-input pixels times the image's resize factor (for SIFT, original pixels already).
    `sizes`: name -> (width, height)."""
    from .. import io

    out = {}
    for n, (w, h) in sizes.items():
        r = radii[n]
        if s.sift:
            out[n] = r
            continue
        ch, cw = io.resized_size(h, w, s.resize)
        out[n] = r * max(w / cw, h / ch)
    return out
