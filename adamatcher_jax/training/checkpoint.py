"""orbax checkpoints of a training run: model + optimizer state + step, the data iterator state and
the resolved config (also written as `config.json` next to every checkpoint).

A checkpoint that cannot be read, or that was written with a different model / optimizer
configuration, raises `TrainCheckpointError` naming the directory and the problem -- it is never
silently reused.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import orbax.checkpoint as ocp


class TrainCheckpointError(RuntimeError):
    pass


COMPAT_KEYS = ("model", "optim")  # config sections that must match to resume


class Checkpointer:
    def __init__(self, directory, keep: int = 3):
        self.directory = Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
        )

    def latest_step(self):
        return self.manager.latest_step()

    def all_steps(self):
        return list(self.manager.all_steps())

    def save(self, step: int, state, data_state: dict, config: dict):
        self.manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_state), config=ocp.args.JsonSave(config)
            ),
        )
        self.manager.wait_until_finished()
        if jax.process_index() == 0:  # every process saves together; one writes the readable copy
            (self.directory / str(int(step)) / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))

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
            raise TrainCheckpointError(f"checkpoint {path} is unreadable (config): {type(e).__name__}: {e}") from e
        saved_cmp = _normalized(saved_cfg)
        for k in COMPAT_KEYS:
            if saved_cmp.get(k) != config.get(k):
                raise TrainCheckpointError(
                    f"checkpoint {path} was written with a different '{k}' config:\n saved:   {saved_cfg.get(k)}\n current: {config.get(k)}"
                )
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state_like)
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
        except Exception as e:  # noqa: BLE001
            raise TrainCheckpointError(f"checkpoint {path} is unreadable or does not fit the model: {type(e).__name__}: {e}") from e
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
