"""orbax checkpoints of a training run: model + optimizer state + step, the data iterator state and
the resolved config (also written as `config.json` next to every checkpoint).

A checkpoint that cannot be read, or that was written with a different model / optimizer
configuration, raises `TrainCheckpointError` naming the directory and the problem -- it is never
silently reused.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import sys
import threading
from pathlib import Path

import jax
import orbax.checkpoint as ocp


class TrainCheckpointError(RuntimeError):
    pass


class UnreadableCheckpoint(TrainCheckpointError):
    """The checkpoint's files cannot be read (truncated, corrupt); an older one may still be."""


class RunWriteError(OSError):
    """A file of a training run could not be written (disk full, quota, permissions, ...); the
    one-line message says what failed, where, and which checkpoint is the newest intact one."""


class CheckpointWriteError(RunWriteError):
    """A checkpoint could not be written; half-written files are removed first."""


WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EIO})


def is_write_failure(e: BaseException) -> bool:
    """An OSError of the storage itself (full, read-only, no permission, I/O), not of a missing file."""
    return isinstance(e, OSError) and e.errno in WRITE_ERRNOS


class StderrDiversion:
    """Process-wide, for a command about to exit after a write failure: from `divert(log)` on, file
    descriptor 2 goes to `log`, so that what storage libraries' worker threads print as they fail
    one after another (orbax / TensorStore's "Event loop is closed", TensorBoard's writer thread)
    lands there; `stream()` is then a stream on the terminal's stderr for the one line the command
    prints. Never used by the library on its own: `train(divert_on_write_failure=True)` (train.py)
    asks for it."""

    original = None
    log: Path | None = None

    _lock = threading.Lock()  # a failing worker thread and the main thread may divert at once

    @classmethod
    def divert(cls, log: Path) -> None:
        with cls._lock:
            if cls.original is None:
                cls._divert(log)

    @classmethod
    def _divert(cls, log: Path) -> None:
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        saved = os.dup(_TERMINAL_FD[-1] if _TERMINAL_FD else 2)  # inside _stderr_to: the terminal it saved
        try:
            log.parent.mkdir(parents=True, exist_ok=True)
            target = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError:  # the log cannot be written either (a full disk): nowhere
            target = os.open(os.devnull, os.O_WRONLY)
        os.dup2(target, 2)
        os.close(target)
        cls.original = os.fdopen(saved, "w", buffering=1)
        cls.log = log

    @classmethod
    def stream(cls):
        return cls.original if cls.original is not None else sys.stderr


def short_cause(e: BaseException, limit: int = 200) -> str:
    """`Type: first line of the message`, cut to `limit` characters: orbax and TensorStore put a
    storage spec of dozens of lines into their messages."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    for marker in ("RESOURCE_EXHAUSTED", "No space left on device", "Permission denied", "NOT_FOUND", "DATA_LOSS", "FAILED_PRECONDITION"):
        if marker in str(e) and marker not in text:
            text = f"{text} ({marker})"
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


COMPAT_KEYS = ("model", "optim")  # config sections that must match to resume


_TERMINAL_FD: list[int] = []  # what fd 2 was before the innermost _stderr_to block


@contextlib.contextmanager
def _stderr_to(path: Path):
    """Send file descriptor 2 to `path` for the block: orbax / TensorStore report a failed read or
    write with dozens of tracebacks from their worker threads ("Event loop is closed"); the run
    reports one line and keeps them in this file. Captured text of a block that succeeds is passed
    on. A `StderrDiversion` made inside the block outlasts it."""
    sys.stderr.flush()
    saved = os.dup(2)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab") as f:
        os.dup2(f.fileno(), 2)
        _TERMINAL_FD.append(saved)
        try:
            yield
        finally:
            _TERMINAL_FD.pop()
            sys.stderr.flush()
            if StderrDiversion.original is None:
                os.dup2(saved, 2)
            os.close(saved)


def _settle(seconds: float = 1.0) -> None:
    """After a failed orbax call: let its worker threads run out and collect the coroutines they
    left, so that their tracebacks land in the log file rather than on the terminal later."""
    import gc
    import time

    for _ in range(2):
        time.sleep(seconds / 2)
        gc.collect()


class Checkpointer:
    def __init__(self, directory, keep: int = 3, *, divert_on_failure: bool = False):
        self.directory = Path(directory).absolute()
        self.divert_on_failure = divert_on_failure  # a failed write diverts stderr for good (StderrDiversion)
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
        )

    def _log(self) -> Path:
        """Where orbax's stderr goes during a save or restore: RUN/orbax_errors.log, one file per
        process in a multi-process run (they share the run directory; one shared file let a
        process delete it while another was reading it, which failed that process mid-run)."""
        name = "orbax_errors.log" if jax.process_count() == 1 else f"orbax_errors.{jax.process_index()}.log"
        return self.directory.parent / name

    def latest_step(self):
        return self.manager.latest_step()

    def all_steps(self):
        return list(self.manager.all_steps())

    def save(self, step: int, state, data_state: dict, config: dict):
        """Write checkpoint `step`. A failure (a full disk, say) raises CheckpointWriteError with one
        line, after removing what was half written, so that no later run reads it."""
        log = self._log()
        start = log.stat().st_size if log.exists() else 0
        try:
            with _stderr_to(log):
                try:
                    self.manager.save(
                        int(step),
                        args=ocp.args.Composite(
                            state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_state), config=ocp.args.JsonSave(config)
                        ),
                    )
                    self.manager.wait_until_finished()
                except Exception:
                    if self.divert_on_failure:  # before fd 2 is back on the terminal: its threads are still printing
                        StderrDiversion.divert(log)
                    raise
            if jax.process_index() == 0:  # every process saves together; one writes the readable copy
                (self.directory / str(int(step)) / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
        except Exception as e:  # noqa: BLE001 -- orbax / TensorStore raise many types
            if self.divert_on_failure:  # the command exits after this: its threads print to the log until then
                StderrDiversion.divert(log)
            with contextlib.nullcontext() if self.divert_on_failure else _stderr_to(log), contextlib.suppress(Exception):
                self.manager.wait_until_finished()  # let its threads stop before cleaning up
                _settle()
            self._discard(int(step))
            intact = [s_ for s_ in sorted(self.all_steps()) if s_ != int(step)]
            newest = f"checkpoint {intact[-1]} is the newest intact one; " if intact else "no intact checkpoint is left; "
            free = ""
            try:
                free = f" ({shutil.disk_usage(self.directory).free / 2**20:.0f} MiB free there)"
            except OSError:
                pass
            raise CheckpointWriteError(
                f"cannot write checkpoint {step} to {self.directory}{free}: {short_cause(e)}; {newest}"
                f"free space (or fix the folder) and re-run the same command to resume (details: {log.name})"
            ) from None
        self._pass_on(log, start)

    @staticmethod
    def _pass_on(log: Path, start: int) -> None:
        """What a successful orbax call printed (warnings) goes to the terminal after all."""
        try:
            Checkpointer._pass_on_unguarded(log, start)
        except FileNotFoundError:  # removed meanwhile: nothing left to pass on
            pass

    @staticmethod
    def _pass_on_unguarded(log: Path, start: int) -> None:
        if log.exists() and log.stat().st_size == 0:
            log.unlink()  # nothing was printed
        elif log.exists() and log.stat().st_size > start:
            with open(log, "rb") as f:
                f.seek(start)
                sys.stderr.write(f.read().decode(errors="replace"))
            with open(log, "r+b") as f:
                f.truncate(start)
            if start == 0:
                log.unlink()

    def _discard(self, step: int) -> None:
        """Remove a half-written checkpoint of `step` (its folder and orbax's temporary folders)."""
        for p in [self.directory / str(step), *self.directory.glob(f"{step}.orbax-checkpoint-tmp*")]:
            shutil.rmtree(p, ignore_errors=True)
        with contextlib.suppress(Exception):
            self.manager.reload()

    def quarantine(self, step: int) -> Path:
        """Move an unreadable checkpoint aside (`<step>.unreadable`), so that the run resumes from an
        older one and can write `step` again; kept for inspection, never read."""
        src, dst = self.directory / str(step), self.directory / f"{step}.unreadable"
        if dst.exists():
            shutil.rmtree(dst)
        src.rename(dst)
        self.manager.reload()
        return dst

    def restore(self, state_like, config: dict, step: int | None = None):
        """Restore (state, data_state, saved_config) at `step` (default latest) into the structure of
        `state_like`; raises TrainCheckpointError if missing, unreadable or incompatible."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise TrainCheckpointError(f"no checkpoint in {self.directory}")
        path = self.directory / str(step)
        try:
            saved_cfg = self.manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
        except Exception as e:  # noqa: BLE001 -- orbax raises many types for broken files
            raise UnreadableCheckpoint(f"checkpoint {path} is unreadable (config): {short_cause(e)}") from None
        saved_cmp = _normalized(saved_cfg)
        for k in COMPAT_KEYS:
            if saved_cmp.get(k) != config.get(k):
                raise TrainCheckpointError(
                    f"checkpoint {path} was written with a different '{k}' config:\n saved:   {saved_cfg.get(k)}\n current: {config.get(k)}"
                )
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state_like)
        log = self._log()
        start = log.stat().st_size if log.exists() else 0
        failure = None
        try:
            with _stderr_to(log):
                out = self.manager.restore(
                    step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore())
                )
            self._pass_on(log, start)
        except Exception as e:  # noqa: BLE001
            failure = short_cause(e)
        if failure is not None:  # outside the except block: the failed call's frames can be collected now
            with _stderr_to(log):
                _settle()
            raise UnreadableCheckpoint(f"checkpoint {path} is unreadable or does not fit the model: {failure}")
        return out["state"], out["data"], saved_cfg


def checkpoint_steps(run) -> list[int]:
    """The steps of the checkpoints a train.py run directory holds (sorted; [] without any)."""
    ckpts = Path(run) / "checkpoints"
    return sorted(int(d.name) for d in ckpts.iterdir() if d.name.isdigit()) if ckpts.is_dir() else []


def checkpoint_model(run, step: int | None = None):
    """The model (eval mode) of checkpoint `step` (default: the latest) of a train.py run directory.

    The model and optimizer are rebuilt from the checkpoint's own saved config, so no config file
    is needed. A missing run or step is a FileNotFoundError naming the run and the steps it holds;
    an unreadable checkpoint a TrainCheckpointError."""
    from flax import nnx

    from ..nn.model import AdaMatcher
    from .run_config import RunConfig
    from .step import init_state, make_optimizer

    run = Path(run)
    ckpts = run / "checkpoints"
    have = checkpoint_steps(run)
    step = (have[-1] if have else None) if step is None else int(step)
    cfg_path = ckpts / str(step) / "config.json"
    if step not in have or not cfg_path.exists():
        which = "" if step is None else f" {step}"
        raise FileNotFoundError(f"{run}: no checkpoint{which} (checkpoints: {', '.join(map(str, have)) or 'none'})")
    saved = json.loads(cfg_path.read_text())
    cfg = RunConfig.from_dict(saved)
    gd, like = init_state(AdaMatcher(cfg.model_config(), rngs=nnx.Rngs(0)), make_optimizer(cfg.optim))
    state, _, _ = Checkpointer(ckpts).restore(like, saved, step=step)
    model = nnx.merge(gd, state.params, state.rest)
    model.eval()
    return model


def _normalized(saved: dict) -> dict:
    """A saved config with today's defaults filled in (a run written before a field existed, or
    before the typed config, still resumes when its values are the same)."""
    from .run_config import RunConfig

    try:
        return RunConfig.from_dict(saved).to_dict()
    except (KeyError, ValueError, TypeError):
        return saved
