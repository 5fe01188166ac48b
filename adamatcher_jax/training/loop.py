"""The training loop behind `train.py`: config -> model, data, step, checkpoints, logs, validation.

A run directory holds `checkpoints/<step>/` (orbax; model + optimizer + step, data iterator
state, config.json), `metrics.jsonl` (one JSON object per logged step and per validation) and
`model.npz` (the final weights in the official naming, with their config; loadable by
`adamatcher-jax match --weights`). Re-running with the same directory resumes exactly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import signal
import threading
import time
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from .. import xla_options
from ..convert import save_npz
from ..nn.model import AdaMatcher
from ..progress import Progress
from . import distributed as dist
from .checkpoint import (
    Checkpointer,
    RunWriteError,
    StderrDiversion,
    TrainCheckpointError,
    UnreadableCheckpoint,
    is_write_failure,
    short_cause,
)
from .data import SyntheticConfig, SyntheticPairs, batches, check_images, list_images
from .run_config import DataSection, RunConfig, as_run_config
from .step import check_trainable, compiled_step, data_mesh, init_state, make_optimizer, pmap_batch, pmap_replicate, replicate, shard_batch
from .tensorboard import open_writer


def _real_data(d: DataSection, validation: bool):
    """MegaDepth / ScanNet source of the config (`data.val` overrides keys for validation)."""
    from .datasets import MegaDepthPairs, ScanNetPairs, scene_list

    if validation:
        if not d.val:
            raise KeyError(f"data.kind {d.kind!r} validation needs data.val (e.g. {{'scene_info': ...}}) or train.val_every=0")
        d = d.validation()
    root = d.root
    if not root:
        raise KeyError(f"data.kind {d.kind!r} needs data.root (the dataset folder)")
    seed = d.val_seed if validation else d.seed
    length = d.val_pairs if validation else 10**9
    per = None if validation else d.samples_per_scene
    if d.kind == "megadepth":
        if not d.scene_info:
            raise KeyError("data.kind 'megadepth' needs data.scene_info (a scene-info .npz, a folder of them, or a list)")
        if not Path(root).exists():  # before the scene list, whose paths are usually next to it
            raise FileNotFoundError(f"MegaDepth root not found: {root}")
        files = scene_list(d.scene_list, d.scene_info) if d.scene_list else d.scene_info
        files = list(files) if isinstance(files, tuple) else files
        return MegaDepthPairs(
            root,
            files,
            resize=d.size,
            depth_pad=d.depth_pad,
            min_overlap=0.0 if d.min_overlap is None else d.min_overlap,
            samples_per_scene=per,
            seed=seed,
            length=length,
        )
    for k in ("index", "intrinsics"):
        if not getattr(d, k):
            raise KeyError(f"data.kind 'scannet' needs data.{k}")
    return ScanNetPairs(
        root,
        d.index,
        d.intrinsics,
        size=d.image_size or (640, 480),
        min_overlap=0.4 if d.min_overlap is None else d.min_overlap,
        samples_per_scene=per,
        seed=seed,
        length=length,
    )


def build_data(cfg: RunConfig, *, validation: bool = False):
    d = as_run_config(cfg).data
    if d.kind != "synthetic":
        return _real_data(d, validation)
    syn = SyntheticConfig(
        size=d.size,
        max_zoom=d.max_zoom,
        max_rotation=d.max_rotation,
        max_perspective=d.max_perspective,
        max_noise=d.max_noise,
        heavy_noise_prob=d.heavy_noise_prob,
        heavy_noise=d.heavy_noise,
        max_upsample=d.max_upsample,
        load_side=d.load_side,
    )
    key = "data.val_images" if validation and d.val_images else "data.images"
    paths = list_images((d.val_images or d.images) if validation else d.images)
    bad = check_images(paths)
    if bad and d.bad_files == "refuse":
        listed = "; ".join(f"{p} ({why})" for p, why in bad)
        raise ValueError(
            f"{key}: {len(bad)} of {len(paths)} image files cannot be read: {listed}. Fix or remove them, or set data.bad_files=skip"
        )
    paths = [p for p in paths if p not in {b for b, _ in bad}]
    if not paths:
        raise ValueError(f"{key}: none of the image files can be read")
    src = SyntheticPairs(paths, syn, seed=d.val_seed, length=d.val_pairs) if validation else SyntheticPairs(paths, syn, seed=d.seed)
    src.bad_files = [(str(p), why) for p, why in bad]
    return src


def validate(graphdef, state, pairs, max_matches: int = 512, threshold: float | None = None) -> dict:
    """Eval-mode matching on held-out pairs and #matches. Homography pairs: match precision
    (reprojection < 3 px under the true homography) and corner accuracy at 3 / 5 px (RANSAC 3 px).
    Depth + pose pairs: precision (squared symmetric epipolar distance < 1e-4, official) and
    the pose AUC@5/10/20 (LoFTR protocol). threshold: the proposal threshold to match at
    (None: the model's own `inference_conf_threshold`)."""
    from ..api import functional
    from ..evaluation import metrics

    model = nnx.merge(graphdef, state.params, state.rest)
    model.eval()
    if threshold is not None:
        model.cfg = dataclasses.replace(model.cfg, inference_conf_threshold=float(threshold))
    apply, variables = functional(model)
    fn = xla_options.jit(apply)
    precs, errs, nums = [], [], []
    for i in range(len(pairs)):
        p = pairs[i]
        pose = "K0" in p
        args = (p.get("mask0"), p.get("mask1"), p.get("scale0"), p.get("scale1")) if pose else (None,) * 4
        out = jax.device_get(fn(variables, p["image0"], p["image1"], *args))
        v = np.asarray(out.valid)
        k0, k1 = np.asarray(out.keypoints0, np.float64)[v], np.asarray(out.keypoints1, np.float64)[v]
        nums.append(int(v.sum()))
        if pose:
            T = np.asarray(p["T_0to1"], np.float64)
            K0, K1 = np.asarray(p["K0"], np.float64), np.asarray(p["K1"], np.float64)
            precs.append(metrics.epipolar_precision(k0, k1, T, K0, K1, thresholds=(1e-4,))["prec@1e-04"])
            errs.append(metrics.pose_error(k0, k1, K0, K1, T) if len(k0) >= 5 else np.inf)
            continue
        H = p["H_0to1"].astype(np.float64)
        precs.append(float(np.mean(metrics.reprojection_errors(k0, k1, H) < 3.0)) if len(k0) else 0.0)
        errs.append(metrics.corner_error(metrics.estimate_homography(k0, k1, 3.0), H, p["image0"].shape[:2]))
    errs = np.asarray(errs)
    if "K0" in pairs[0]:
        auc = {f"pose_{k}": v for k, v in metrics.error_auc(errs).items()}
        return {"precision@1e-4": float(np.mean(precs)), **auc, "matches": float(np.mean(nums))}
    return {
        "precision@3px": float(np.mean(precs)),
        "homography_acc@3px": float(np.mean(errs <= 3)),
        "homography_acc@5px": float(np.mean(errs <= 5)),
        "matches": float(np.mean(nums)),
    }


# The jitted steps of the last few train() calls in this process. A fresh jax.jit per call would
# trace the step again (~7 s for the tiny preset on one core) and fetch its executable from the
# persistent cache (~5 s) although nothing changed; notebooks, sweeps and the tests call train()
# several times in one process. The key is everything the step closes over: the model's graph (its
# structure and static config), the optimizer config (a step built with an equal config's `tx`
# computes the same update of the same optimizer state), the device mesh and the step options;
# the state and batch shapes are jit's own cache key.
_STEPS: dict = {}
_STEPS_KEEP = 4


def _step_for(graphdef, tx, cfg: RunConfig, mesh, mode):
    t = cfg.train
    key = (graphdef, cfg.optim, mesh, mode, t.precision, t.padding, t.remat)
    step = _STEPS.pop(key, None)
    if step is None:
        kw = {"precision": t.precision, "padding": t.padding, "remat": t.remat, "trainable": cfg.optim.trainable}
        step = compiled_step(graphdef, tx, mesh, mode=mode or "shard_map", **kw)
    _STEPS[key] = step  # most recently used last
    while len(_STEPS) > _STEPS_KEEP:
        _STEPS.pop(next(iter(_STEPS)))
    return step


class Preempted(RuntimeError):
    """SIGTERM / SIGINT arrived: a checkpoint of the current step was written and the run stopped."""

    def __init__(self, step: int, path: Path, signame: str):
        super().__init__(f"{signame}: checkpoint of step {step} written to {path}; re-run the same command to resume")
        self.step, self.path = step, path


class NonFiniteError(FloatingPointError):
    pass


class _StopSignal:
    """SIGTERM / SIGINT set a flag (the step in flight finishes); `agreed` says whether to stop now,
    the same answer on every process of a multi-process run (one small all-gather per step there)."""

    def __init__(self):
        self.name = None
        self._old = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGTERM, signal.SIGINT)}

    def _handle(self, signum, _frame):
        self.name = signal.Signals(signum).name

    def agreed(self, n_proc: int) -> bool:
        if n_proc == 1:
            return self.name is not None
        from jax.experimental import multihost_utils

        flags = multihost_utils.process_allgather(np.int32(self.name is not None))
        if flags.any() and self.name is None:
            self.name = "SIGTERM (another process)"
        return bool(flags.any())

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _restore(ck: Checkpointer, state, cfg: RunConfig, resume_step: int | None, log):
    """(state, data_state, step) of the newest checkpoint that can be read, or of `resume_step`
    (which must then be readable: no fallback), or None for a fresh run. An unreadable newer
    checkpoint is moved aside (`<step>.unreadable`) with a warning naming it and the cause."""
    steps = sorted(ck.all_steps())
    if resume_step is not None:
        if resume_step not in steps:
            raise TrainCheckpointError(
                f"no checkpoint {resume_step} in {ck.directory} (checkpoints: {', '.join(map(str, steps)) or 'none'})"
            )
        state, data, _ = ck.restore(state, cfg.to_dict(), step=resume_step)
        for newer in [s_ for s_ in steps if s_ > resume_step]:
            if dist.is_main():
                moved = ck.quarantine(newer)
                log(f"warning: resuming from checkpoint {resume_step} as asked; the newer checkpoint {newer} was moved to {moved.name}")
        return state, data, resume_step
    for step in reversed(steps):
        try:
            state_r, data, _ = ck.restore(state, cfg.to_dict(), step=step)
            if step != steps[-1] and jax.process_count() > 1:
                from jax.experimental import multihost_utils

                multihost_utils.sync_global_devices("adamatcher-jax: checkpoints checked")
                ck.manager.reload()
            return state_r, data, step
        except UnreadableCheckpoint as e:
            log(f"warning: {e}; trying an older one")
            if dist.is_main():
                moved = ck.quarantine(step)
                log(f"warning: moved it to {moved} (kept for inspection, never read)")
    if jax.process_count() > 1:  # process 0 moved unreadable ones aside: every process sees the same steps
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("adamatcher-jax: checkpoints checked")
        ck.manager.reload()
    if steps:
        raise TrainCheckpointError(
            f"no checkpoint in {ck.directory} can be read (tried {', '.join(map(str, reversed(steps)))}); remove the folder to start afresh"
        )
    return None


def _check_finite(tree, what: str) -> None:
    bad = [jax.tree_util.keystr(k) for k, v in jax.tree_util.tree_leaves_with_path(tree) if not np.all(np.isfinite(np.asarray(v)))]
    if bad:
        raise NonFiniteError(f"{what} holds non-finite values in {len(bad)} arrays (e.g. {bad[0]}); not written")


class _WriteFailureThreads:
    """While a run lasts, a worker thread (TensorBoard's event writer, say) that dies of a write
    failure prints its traceback to the run's error log instead of the terminal, once stderr is
    diverted (`divert`); other threads' exceptions go to the previous hook."""

    def __init__(self, log: Path, divert: bool):
        self.log, self.divert, self.previous = log, divert, None

    def __enter__(self):
        self.previous = threading.excepthook
        threading.excepthook = self._hook
        return self

    def _hook(self, args):
        if self.divert and is_write_failure(args.exc_value):
            StderrDiversion.divert(self.log)
        self.previous(args)

    def __exit__(self, *exc):
        threading.excepthook = self.previous


def _write_failure(e: OSError, path: Path, out: Path, ck: Checkpointer | None, log: Path, divert: bool) -> RunWriteError:
    """One line for a file of the run that could not be written (not a checkpoint: those raise
    CheckpointWriteError themselves)."""
    if divert:
        StderrDiversion.divert(log)
    free = ""
    with contextlib.suppress(OSError):
        free = f" ({shutil.disk_usage(out).free / 2**20:.0f} MiB free there)"
    newest = None
    with contextlib.suppress(Exception):
        ck.manager.reload()
        newest = ck.latest_step()
    intact = f"checkpoint {newest} is the newest intact one" if newest is not None else "no checkpoint was written yet"
    where = path if path.is_absolute() else path.absolute()
    return RunWriteError(
        f"cannot write {where.name} in {where.parent}{free}: {short_cause(e)}; {intact}; "
        "free space (or fix the folder) and re-run the same command to resume"
    )


@contextlib.contextmanager
def _writing(path: Path):
    """Name the file in an OSError raised while writing it (a file object's write does not)."""
    try:
        yield
    except OSError as e:
        if e.filename is None:
            e.filename = str(path)
        raise


def train(
    cfg: RunConfig,
    out_dir,
    *,
    log=print,
    progress: bool = True,
    stop_after: int | None = None,
    resume_step: int | None = None,
    divert_on_write_failure: bool = False,
) -> dict:
    """Run (or resume) training; returns a summary dict. `cfg`: a RunConfig (or its dict).
    `stop_after`: leave after this many steps in this call (to train across sittings).
    `resume_step`: resume from that checkpoint (default: the newest one that can be read).

    SIGTERM and SIGINT (how clusters preempt jobs) write a checkpoint of the current step and raise
    `Preempted`. A step whose loss or gradient is not finite is skipped (counted as `nonfinite` in
    the metrics); `train.max_nonfinite` of them in a row stop the run with `NonFiniteError`.

    A file of the run that cannot be written (a full disk, say) raises `RunWriteError` (a checkpoint:
    `CheckpointWriteError`) with one line naming the file, the free space and the newest intact
    checkpoint. `divert_on_write_failure` (for a command that exits on it, as train.py does): from
    that failure on, stderr goes to `RUN/write_errors.log`, where the storage libraries' threads
    print as they fail in turn; `StderrDiversion.stream()` is still the terminal."""
    cfg = as_run_config(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    errors_log = out / "write_errors.log"
    ck_holder: list[Checkpointer] = []
    try:
        with _WriteFailureThreads(errors_log, divert_on_write_failure):
            return _train(cfg, out, log, progress, stop_after, resume_step, divert_on_write_failure, ck_holder)
    except RunWriteError:
        raise
    except OSError as e:
        if not is_write_failure(e):
            raise
        named = e
        while named is not None and getattr(named, "filename", None) is None:
            named = named.__context__  # a file's close() failing again after its write failed
        path = Path(named.filename) if named is not None else out
        raise _write_failure(e, path, out, ck_holder[0] if ck_holder else None, errors_log, divert_on_write_failure) from None


def _train(cfg, out, log, progress, stop_after, resume_step, divert, ck_holder) -> dict:
    t = cfg.train
    source = build_data(cfg)  # first: bad data is refused before the model is built and compiled
    model = AdaMatcher(cfg.model_config(), rngs=nnx.Rngs(t.seed))
    if cfg.model.init:
        from ..convert import CONFIG_KEY, load_official_into, read_state_dict

        sd = read_state_dict(cfg.model.init)
        sd.pop(CONFIG_KEY, None)  # a model.npz of ours carries its config; the run's model config rules
        load_official_into(model, sd, source=cfg.model.init)
    tx = make_optimizer(cfg.optim)
    graphdef, state = init_state(model, tx)
    check_trainable(state.params, cfg.optim.trainable)
    n_proc, n_dev = jax.process_count(), jax.device_count()
    parallel = n_dev > 1 if t.data_parallel == "auto" else bool(t.data_parallel)
    mode = t.parallel if parallel else None
    mesh = data_mesh() if parallel else None
    step_fn = _step_for(graphdef, tx, cfg, mesh, mode)
    ck = Checkpointer(out / "checkpoints", keep=t.keep, divert_on_failure=divert)
    ck_holder.append(ck)
    data_state = None
    main = dist.is_main()
    if not main:
        log = _quiet
    restored = _restore(ck, state, cfg, resume_step, log)
    if restored is not None:
        state, data_state, from_step = restored
        # orbax gives committed arrays; a fresh state is uncommitted, and jit compiles the two to
        # different programs (a resumed run would miss the persistent compilation cache)
        state = jax.device_put(dist.to_host(state))
        log(f"resumed from {ck.directory / str(from_step)} (step {int(state.step)})")
    if n_proc > 1 and not parallel:
        raise ValueError("a multi-process run is data parallel: train.data_parallel must be 'auto' or true")
    if t.batch_size % (n_dev if parallel else 1):
        raise ValueError(f"train.batch_size {t.batch_size} must be divisible by the {n_dev} devices (or set train.data_parallel=false)")
    local_batch = t.batch_size // n_proc
    base_source = source
    skipped = getattr(source, "bad_files", [])
    if skipped and main:
        log(f"warning: skipping {len(skipped)} unreadable image file(s) (data.bad_files=skip), listed in {out / 'data_check.json'}")
    if main and cfg.data.kind == "synthetic":
        report = {
            "policy": cfg.data.bad_files,
            "images": len(source.paths) + len(skipped),
            "skipped": [{"file": f, "why": w} for f, w in skipped],
        }
        with _writing(out / "data_check.json"):
            (out / "data_check.json").write_text(json.dumps(report, indent=1))
    if n_proc > 1:  # this process's pairs of every global batch
        source = dist.ProcessShard(source, local_batch, jax.process_index(), n_proc)
    it = batches(source, local_batch, num_threads=cfg.data.num_threads)
    if data_state is not None:
        it.set_state(data_state)
    val_pairs = build_data(cfg, validation=True) if t.val_every else None
    if mode == "pmap":
        if n_proc > 1:
            raise ValueError("train.parallel 'pmap' is single-process here; use 'shard_map' across processes")
        state = pmap_replicate(state, n_dev)
    elif mesh is not None:
        state = replicate(state, mesh)

    def device_batch(b):
        if mode == "pmap":
            return pmap_batch(b, n_dev)
        if mesh is None:
            return b
        return shard_batch(b, mesh)

    def host_state():
        return dist.to_host(jax.tree.map(lambda x: x[0], state) if mode == "pmap" else state)

    key = jax.random.key(t.seed)
    start = int(dist.to_host(state.step).reshape(-1)[0])
    end = t.steps if stop_after is None else min(t.steps, start + stop_after)
    bar = Progress(t.steps, start, unit="steps") if progress and main else None
    metrics_path = out / "metrics.jsonl"
    with _writing(out / "tensorboard"):  # its writer writes the event file's header at once
        tb = open_writer(t.tensorboard, out / "tensorboard", log=log) if main else None
    last = {}
    t_last = time.time()
    # non-finite steps, counted on the device (no host sync per step) and read at the log steps
    import jax.numpy as jnp

    bad_total, bad_run, bad_worst = jnp.zeros(()), jnp.zeros(()), jnp.zeros(())
    stop = _StopSignal() if threading.current_thread() is threading.main_thread() else None

    def save(step):
        hs_ = host_state()
        _check_finite(hs_.params, f"the parameters at step {step}")
        ck.save(step, hs_, it.get_state(), cfg.to_dict())  # every process takes part; arrays are written once

    def record(mf, line: dict, step: int, scalars: dict, prefix: str):
        """One metrics.jsonl line (main process) and the same scalars in TensorBoard."""
        if main:
            with _writing(metrics_path):
                mf.write(json.dumps(line) + "\n")
                mf.flush()
        if tb:
            with _writing(tb.log_dir):
                tb.scalars(step, scalars, prefix=prefix)
                tb.flush()

    try:
        with open(metrics_path, "a") if main else contextlib.nullcontext() as mf:
            for s in range(start, end):
                batch = device_batch(next(it))
                state, m = step_fn(state, batch, key)
                step = s + 1
                nf = jnp.asarray(m["nonfinite"]).reshape(-1)[0]
                bad_total = bad_total + nf
                bad_run = jnp.where(nf > 0, bad_run + 1, 0.0)
                bad_worst = jnp.maximum(bad_worst, bad_run)
                if step % t.log_every == 0 or step == end:
                    m = {k: float(np.asarray(v).reshape(-1)[0]) for k, v in dist.to_host(m).items()}
                    worst = int(np.asarray(dist.to_host(bad_worst)))
                    m["nonfinite_total"] = float(np.asarray(dist.to_host(bad_total)))
                    m["data_replaced"] = float(len(getattr(base_source, "replaced", ())))
                    dt = time.time() - t_last
                    n = t.log_every if step % t.log_every == 0 else step - start
                    t_last = time.time()
                    rec = {"step": step, **m, "steps_per_s": n / dt, "pairs_per_s": n * t.batch_size / dt, "time": time.time()}
                    record(mf, rec, step, {k: v for k, v in rec.items() if k not in ("step", "time")}, "train/")
                    last = rec
                    if bar:
                        bar.update(step, f"loss {m['loss']:.4f} {rec['pairs_per_s']:.2f} pairs/s")
                    if m["nonfinite_total"] and main:
                        log(f"\nwarning: {int(m['nonfinite_total'])} step(s) with a non-finite loss or gradient skipped so far")
                    if worst >= t.max_nonfinite:
                        raise NonFiniteError(
                            f"{worst} steps in a row had a non-finite loss or gradient (train.max_nonfinite = {t.max_nonfinite}) by step "
                            f"{step}; the updates were skipped, the newest checkpoint is {ck.latest_step()}"
                        )
                if step % t.ckpt_every == 0 or step == end:
                    save(step)
                if val_pairs is not None and main and (step % t.val_every == 0 or step == t.steps):
                    v = validate(graphdef, host_state(), val_pairs, threshold=t.val_threshold)
                    record(mf, {"step": step, "val": v, "time": time.time()}, step, v, "val/")
                    log(f"\nstep {step} validation: " + ", ".join(f"{k} {x:.3f}" for k, x in v.items()))
                if stop is not None and stop.agreed(n_proc) and step < end:
                    if ck.latest_step() != step:
                        save(step)
                    raise Preempted(step, ck.directory / str(step), stop.name)
    finally:
        if stop is not None:
            stop.restore()
    if bar:
        bar.close()
    if tb:
        with _writing(tb.log_dir):
            tb.close()
    hs = host_state()
    if main:
        final = nnx.merge(graphdef, hs.params, hs.rest)
        final.eval()
        with _writing(out / "model.npz"):
            save_npz(final, out / "model.npz")
    return {"step": int(hs.step), "last": last, "weights": str(out / "model.npz"), "processes": n_proc, "devices": n_dev}


def read_metrics(path) -> tuple[dict, dict]:
    """A run's `metrics.jsonl` (the run directory or the file) -> (step -> training record,
    step -> validation dict). A resumed run logs the steps after its last checkpoint again: the last
    record of a step is kept. A missing file or a line that is not JSON is an error naming it."""
    path = Path(path)
    log = path / "metrics.jsonl" if path.is_dir() else path
    if not log.is_file():
        raise FileNotFoundError(f"no training log {log}")
    train, val = {}, {}
    for i, line in enumerate(log.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{log} line {i} is not JSON ({e})") from None
        if "loss" in r:
            train[r["step"]] = r
        if "val" in r:
            val[r["step"]] = r["val"]
    return train, val


def _quiet(*_a, **_k):
    pass
