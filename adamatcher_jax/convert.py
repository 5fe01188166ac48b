"""Official PyTorch checkpoint <-> our NNX parameters.

Our module tree mirrors the official names: list indices stay indices and a `name_N` attribute is
the official Sequential entry `name.N`. Leaves: conv / linear `kernel` <-> `weight` (HWIO <-> OIHW,
[in, out] <-> [out, in]), norm `scale` <-> `weight`, BatchNorm `mean/var` <-> `running_mean/var`;
`num_batches_tracked` is not used at inference and is dropped (exported as 0).

Accepted files: `.npz` of arrays keyed by the official names (the format of
`shared/reference/weights.npz`; needs no torch), and `.ckpt` / `.pth` / `.pt` (Lightning
`state_dict` nesting and the `matcher.` prefix handled) when torch is installed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import re
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from .config import AdaMatcherConfig
from .nn.model import AdaMatcher

_SEQ = re.compile(r"^(.*)_(\d+)$")
_LEAF = {
    "kernel": "weight",
    "scale": "weight",
    "bias": "bias",
    "mean": "running_mean",
    "var": "running_var",
    "level_weights": "level_weights",
    # ASpanFormer's layernorm2d and global temperature (attention="aspan")
    "affine": "affine",
    "temp": "temp",
}


class CheckpointError(ValueError):
    """A checkpoint that does not fit the model: lists missing, unexpected and mis-shaped keys."""


def torch_key(path: tuple) -> str:
    """Our state path -> official state-dict key."""
    parts = []
    for seg in path[:-1]:
        seg = str(seg)
        m = _SEQ.match(seg)
        parts.append(f"{m.group(1)}.{m.group(2)}" if m else seg)
    leaf = str(path[-1])
    if leaf == "feature_embed":  # nn.Embedding(1, d) stored as a plain parameter here
        return ".".join([*parts, "feature_embed", "weight"])
    return ".".join([*parts, _LEAF[leaf]])


def _to_ours(leaf: str, w: np.ndarray) -> np.ndarray:
    if leaf == "kernel" and w.ndim == 4:
        return np.transpose(w, (2, 3, 1, 0))  # OIHW -> HWIO
    if leaf == "kernel" and w.ndim == 2:
        return w.T
    return w


def _to_torch(leaf: str, w: np.ndarray) -> np.ndarray:
    if leaf == "kernel" and w.ndim == 4:
        return np.transpose(w, (3, 2, 0, 1))
    if leaf == "kernel" and w.ndim == 2:
        return w.T
    return w


def _expected_torch_shape(leaf: str, shape: tuple) -> tuple:
    if leaf == "kernel" and len(shape) == 4:
        h, w, i, o = shape
        return (o, i, h, w)
    if leaf == "kernel" and len(shape) == 2:
        return (shape[1], shape[0])
    return tuple(shape)


def strip_prefixes(sd: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drop Lightning's `matcher.` (or DDP's `module.`) prefix."""
    out = {}
    for k, v in sd.items():
        for p in ("matcher.", "module.", "model."):
            if k.startswith(p):
                k = k[len(p) :]
                break
        out[k] = v
    return out


def load_official_into(model: AdaMatcher, state_dict: Mapping[str, np.ndarray], *, source: str = "state dict"):
    """Copy official weights into `model` (in place). Raises CheckpointError listing every problem."""
    sd = strip_prefixes(state_dict)
    flat = nnx.to_flat_state(nnx.state(model))
    missing, wrong, used = [], [], set()
    new = []
    for path, var in flat:
        key = torch_key(path)
        leaf = str(path[-1])
        if key not in sd:
            missing.append(key)
            continue
        w = np.asarray(sd[key])
        want = _expected_torch_shape(leaf, var.shape)
        if tuple(w.shape) != want:
            wrong.append(f"{key}: checkpoint {tuple(w.shape)} vs model {want}")
            continue
        used.add(key)
        new.append((path, _to_ours(leaf, w).astype(np.float32)))
    unexpected = sorted(k for k in sd if k not in used and not k.endswith("num_batches_tracked"))
    unexpected = [k for k in unexpected if k not in missing]
    if missing or wrong or unexpected:
        lines = [f"{source} does not fit the AdaMatcher architecture of this config:"]
        if missing:
            lines.append(f"  missing keys ({len(missing)}): " + ", ".join(missing[:20]) + (" ..." if len(missing) > 20 else ""))
        if unexpected:
            lines.append(f"  unexpected keys ({len(unexpected)}): " + ", ".join(unexpected[:20]) + (" ..." if len(unexpected) > 20 else ""))
        if wrong:
            lines.append(f"  wrong shapes ({len(wrong)}): " + "; ".join(wrong[:20]) + (" ..." if len(wrong) > 20 else ""))
        raise CheckpointError("\n".join(lines))
    state = nnx.state(model)
    flat_vals = dict(zip((p for p, _ in new), jax.device_put([w for _, w in new])))  # one transfer, no per-array dispatch
    for path, var in nnx.to_flat_state(state):
        var.set_value(flat_vals[path])
    nnx.update(model, state)
    return model


# The attention of QuadTree-LoFTR (`QuadtreeAttention`, Tang et al.: `loftr_coarse.layers.{i}.attn`
# in its checkpoints) -> an `EncoderLayer` with attention="quadtree": 1x1 convolutions without bias
# for q, k, v, the output Linear with bias, and QTAttB's level logits (coarsest first).
QUADTREE_ATTENTION = {
    "q_proj.weight": "q_proj.kernel",
    "k_proj.weight": "k_proj.kernel",
    "v_proj.weight": "v_proj.kernel",
    "proj.weight": "merge.kernel",
    "proj.bias": "merge.bias",
    "py_att.weight": "level_weights",
}


def _original_to_ours(w: np.ndarray, shape: tuple) -> np.ndarray:
    """An original (PyTorch) weight in our layout `shape`: Linear [O, I] and 1x1 Conv1d / Conv2d
    [O, I, 1(, 1)] -> [I, O], k x k conv OIHW -> HWIO, anything else as is."""
    if len(shape) == 2 and w.ndim >= 2 and all(n == 1 for n in w.shape[2:]):
        return w.reshape(w.shape[:2]).T
    if len(shape) == 4 and w.ndim == 4:
        return np.transpose(w, (2, 3, 1, 0))
    return w


def original_names(module: nnx.Module) -> dict[str, str]:
    """{original key: our parameter path} for a module whose parameters are named after the
    original's (`merge_f_0` for `merge_f.0`, `kernel` and LayerNorm `scale` for `weight`, other
    leaves as they are): the name tables of `ASpanTransformer` and of the LoFTR interaction's
    `QuadtreeBlock` layers (ASpanFormer's and QuadTree-LoFTR's `loftr_coarse`)."""
    out = {}
    for path, _ in nnx.to_flat_state(nnx.state(module, nnx.Param)):
        segs = [str(p) for p in path]
        orig = []
        for seg in segs[:-1]:
            m = _SEQ.match(seg)
            orig.append(f"{m.group(1)}.{m.group(2)}" if m else seg)
        orig.append("weight" if segs[-1] in ("kernel", "scale") else segs[-1])
        out[".".join(orig)] = ".".join(segs)
    return out


def load_renamed(
    module: nnx.Module,
    state_dict: Mapping[str, np.ndarray],
    table: Mapping[str, str],
    *,
    prefix: str = "",
    source: str = "state dict",
    constants: tuple[str, ...] = (),
):
    """Copy weights named as in another code base into `module` (in place): `table` maps each
    original key (after `prefix`) to our parameter path (dots; `layers.0` for list items). Every
    parameter of the table must be present with a convertible shape and every original key under
    `prefix` must be in the table or end with one of `constants` (buffers the original stores
    with its weights, e.g. ASpanFormer's `sample_offset`); otherwise one CheckpointError lists
    the problems."""
    flat = {".".join(map(str, p)): v for p, v in nnx.to_flat_state(nnx.state(module, nnx.Param))}
    keys = {k[len(prefix) :] for k in state_dict if k.startswith(prefix) and not k.endswith(constants)}
    missing = sorted(k for k in table if k not in keys)
    unexpected = sorted(k for k in keys if k not in table)
    unknown = sorted(v for v in table.values() if v not in flat)
    wrong, vals = [], {}
    for k, ours in table.items():
        if k in keys and ours in flat:
            w = _original_to_ours(np.asarray(state_dict[prefix + k], np.float64), tuple(flat[ours].shape))
            if tuple(w.shape) != tuple(flat[ours].shape):
                wrong.append(f"{prefix}{k}: {tuple(np.shape(state_dict[prefix + k]))} does not fit {ours} {tuple(flat[ours].shape)}")
            vals[ours] = w
    if missing or unexpected or unknown or wrong:
        lines = [f"{source} does not fit the module:"]
        for what, items in (
            ("missing keys", missing),
            ("unexpected keys", unexpected),
            ("parameters the module lacks", unknown),
            ("wrong shapes", wrong),
        ):
            if items:
                lines.append(f"  {what} ({len(items)}): " + ", ".join(prefix + i if what.endswith("keys") else i for i in items[:20]))
        raise CheckpointError("\n".join(lines))
    for ours, w in vals.items():
        flat[ours].set_value(jnp.asarray(w, flat[ours].dtype))
    return module


def _coarse_state(state_dict, source: str):
    """(the state dict without Lightning's `matcher.` prefix, "loftr_coarse."), or a
    CheckpointError when it holds no coarse transformer."""
    sd = {k[len("matcher.") :] if k.startswith("matcher.") else k: v for k, v in state_dict.items()}
    prefix = "loftr_coarse."
    if not any(k.startswith(prefix) for k in sd):
        raise CheckpointError(f"{source} has no '{prefix}*' keys (the coarse transformer)")
    return sd, prefix


def load_aspanformer(model: AdaMatcher, state_dict: Mapping[str, np.ndarray], *, source: str = "ASpanFormer state dict") -> AdaMatcher:
    """ASpanFormer's coarse transformer (`loftr_coarse.*` of its released checkpoints, also under
    Lightning's `matcher.` prefix) into a model with interaction="loftr", attention="aspan" (in
    place; the other parts keep their weights). Names follow `original_names`; the constant
    `sample_offset` buffers are checked, not loaded."""
    from .nn.aspanformer import _sample_offsets

    inter = getattr(model, "feature_interaction", None)
    if getattr(inter, "aspan", None) is None or not hasattr(inter, "transformer"):
        raise ValueError("load_aspanformer needs a model with interaction='loftr' and attention='aspan'")
    sd, prefix = _coarse_state(state_dict, source)
    want = np.asarray(_sample_offsets(inter.aspan.nsample[1]))
    for k, v in sd.items():
        if k.startswith(prefix) and k.endswith("sample_offset") and not np.array_equal(np.asarray(v), want):
            raise CheckpointError(f"{source}: {k} is not the {inter.aspan.nsample[1]}x{inter.aspan.nsample[1]} sample grid of this config")
    load_renamed(inter.transformer, sd, original_names(inter.transformer), prefix=prefix, source=source, constants=("sample_offset",))
    return model


def load_quadtree_loftr(
    model: AdaMatcher, state_dict: Mapping[str, np.ndarray], *, source: str = "QuadTree-LoFTR state dict"
) -> AdaMatcher:
    """QuadTree-LoFTR's coarse transformer (`loftr_coarse.layers.{i}.*`: QuadtreeBlock norms,
    attention, MLP with its depth-wise conv) into a model with interaction="loftr",
    attention="quadtree" (in place)."""
    from .nn.quadtree import QuadtreeBlock

    inter = getattr(model, "feature_interaction", None)
    layers = getattr(inter, "layers", None)
    if getattr(inter, "aspan", 1) is not None or not layers or not isinstance(layers[0], QuadtreeBlock):
        raise ValueError("load_quadtree_loftr needs a model with interaction='loftr' and attention='quadtree'")
    sd, prefix = _coarse_state(state_dict, source)
    table = {k: v for k, v in original_names(inter).items() if k.startswith("layers.")}
    load_renamed(inter, sd, table, prefix=prefix, source=source)
    return model


def export_official(model: AdaMatcher) -> dict[str, np.ndarray]:
    """Our parameters -> official state dict (numpy, float32; num_batches_tracked = 0)."""
    out: dict[str, np.ndarray] = {}
    for path, var in nnx.to_flat_state(nnx.state(model)):
        leaf = str(path[-1])
        key = torch_key(path)
        out[key] = np.array(_to_torch(leaf, np.asarray(var.get_value())), order="C")  # (ascontiguousarray makes 0-d 1-d)
        if leaf == "mean":
            out[key.replace("running_mean", "num_batches_tracked")] = np.array(0, np.int64)
    return out


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read official weights from `.npz` (no torch needed) or `.ckpt` / `.pth` / `.pt` (torch)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"weights file not found: {path}")
    if os.path.isdir(path):
        raise IsADirectoryError(f"weights path is a directory, expected a file: {path}")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                sd = {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001 - report any unreadable archive the same way
            raise CheckpointError(f"cannot read {path} as an .npz of arrays: {e}") from e
    elif ext in (".ckpt", ".pth", ".pt"):
        try:
            import torch  # optional extra: pip install adamatcher-jax[torch]
        except ImportError as e:
            raise ImportError(
                f"reading {path} needs PyTorch (pip install 'adamatcher-jax[torch]'), "
                "or convert it once to .npz with `adamatcher-jax convert` on a machine that has torch"
            ) from e
        obj = torch.load(path, map_location="cpu", weights_only=False)
        if isinstance(obj, dict) and "state_dict" in obj:
            obj = obj["state_dict"]
        if not isinstance(obj, Mapping):
            raise CheckpointError(f"{path} holds no state dict (found {type(obj).__name__})")
        sd = {k: v.detach().cpu().numpy() for k, v in obj.items() if hasattr(v, "detach")}
    else:
        raise CheckpointError(f"unsupported weights format {ext!r} for {path}: use .npz, .ckpt, .pth or .pt")
    return {k: (v.astype(np.float32) if v.dtype == np.float16 else v) for k, v in sd.items()}


CONFIG_KEY = "__adamatcher_config__"
RUNTIME_FIELDS = ("max_matches", "fine_chunk", "precision", "compute_dtype")  # may differ from the saved config


def pop_saved_config(sd: dict) -> AdaMatcherConfig | None:
    """Remove the config `save_npz` stores with the weights from `sd` and return it (None if absent)."""
    if CONFIG_KEY not in sd:
        return None
    return AdaMatcherConfig.from_dict(json.loads(str(sd.pop(CONFIG_KEY))))


def _caller_fields(cfg: AdaMatcherConfig | None, overrides: Mapping | None) -> dict:
    """The config fields the caller chose: the runtime fields of `cfg`, every field of `cfg` that
    differs from the defaults, and `overrides` (checked against the field names)."""
    names = [f.name for f in dataclasses.fields(AdaMatcherConfig)]
    out = {}
    if cfg is not None:
        default = AdaMatcherConfig()
        out = {n: getattr(cfg, n) for n in names if n in RUNTIME_FIELDS or getattr(cfg, n) != getattr(default, n)}
    for k, v in (overrides or {}).items():
        if k not in names:
            raise ValueError(f"unknown model config field {k!r}; the fields are: {', '.join(names)}")
        out[k] = tuple(v) if isinstance(v, list) else v
    return out


def load_official(
    path: str | os.PathLike, cfg: AdaMatcherConfig | None = None, *, overrides: Mapping | None = None, log=None
) -> AdaMatcher:
    """Build a model from an official checkpoint, a converted / exported .npz, or a train.py run:
    `RUN` (its model.npz; the latest checkpoint while the run has none yet) or `RUN@STEP` (the
    checkpoint of that step, see `run_checkpoint`).

    Files written by `save_npz` carry their config; the model gets that saved config with the
    caller's choices on top: the runtime fields of `cfg` (max_matches, fine_chunk, precision,
    compute_dtype), every other field of `cfg` that differs from the defaults, and `overrides`
    (e.g. {"assignment": "one_to_one"}). Nothing the caller set is silently replaced; `log` (e.g.
    print) is told which saved fields the caller's values replaced. Files without a config (official
    checkpoints) use `cfg` (default: the official outdoor config) with `overrides`.
    """
    run, step = run_checkpoint(path)
    if run is not None:  # a checkpoint of a train.py run: its arrays and saved config, as save_npz writes them
        from .training.checkpoint import checkpoint_model

        trained = checkpoint_model(run, step)
        sd = export_official(trained)
        sd[CONFIG_KEY] = np.array(trained.cfg.to_json())
        path = f"{run}@{step}"
    else:
        if os.path.isdir(path) and os.path.isfile(os.path.join(path, "model.npz")):
            path = os.path.join(path, "model.npz")  # a finished train.py run directory
        sd = read_state_dict(path)
    mine = _caller_fields(cfg, overrides)
    saved = pop_saved_config(sd)
    if saved is not None:
        changed = {k: (getattr(saved, k), v) for k, v in mine.items() if getattr(saved, k) != v}
        if changed and log:
            log(f"{os.fspath(path)}: saved config, with " + ", ".join(f"{k}={v!r} (saved {old!r})" for k, (old, v) in changed.items()))
        cfg = dataclasses.replace(saved, **mine)
    else:
        cfg = dataclasses.replace(cfg or AdaMatcherConfig(), **mine)
    return load_official_into(abstract_model(cfg), sd, source=os.fspath(path))


def abstract_model(cfg: AdaMatcherConfig) -> AdaMatcher:
    """A fresh model of `cfg` whose variables hold shapes only (`jax.ShapeDtypeStruct`), to be
    filled with weights: no random initialisation. The model's structure is traced once per config
    (`nnx.eval_shape`, 0.3 s for the outdoor config on a 2-core AMD EPYC) and kept; each call
    builds new variables from it, so models of the same config never share state."""
    try:
        graphdef, state = _abstract_split(cfg)
    except TypeError:  # a config with unhashable fields (lists): traced without the cache
        graphdef, state = _abstract_split.__wrapped__(cfg)
    return nnx.merge(graphdef, jax.tree.map(lambda x: x, state))  # new Variable objects per call


class _ShapeOnlyRngs:
    """The key source of a model traced for its shapes (`nnx.eval_shape`): `params()` hands out one
    key and updates no counter. With `nnx.Rngs`, each key bumps a counter variable, and flax's
    check of that update asks the traced counter for its sharding, whose error message JAX builds
    by walking the whole trace so far (quadratic in the number of parameters: 1.2-1.5 s of the
    outdoor config's 1.5 s trace on a 2-core AMD EPYC Zen 5, 2026-12-24, against 0.3 s without).
    The values are never computed, so one key serves every parameter; the model keeps no key
    source, so its structure is that of a model built with `nnx.Rngs` (tested)."""

    def params(self):
        return jax.random.key(0)


@functools.lru_cache(maxsize=16)
def _abstract_split(cfg: AdaMatcherConfig):
    return nnx.split(nnx.eval_shape(lambda: AdaMatcher(cfg, rngs=_ShapeOnlyRngs())))


def run_checkpoint(path) -> tuple[str | None, int | None]:
    """(run directory, step) when `path` names a train.py checkpoint, else (None, None).

    `RUN@STEP` (RUN a directory with checkpoints/, STEP digits) is that step; a run directory with
    checkpoints/ but no model.npz (a run still training) is its latest checkpoint. An
    existing file, or a finished run's directory, is not a checkpoint (its weights file is read)."""
    s = os.fspath(path)
    if os.path.isfile(s):
        return None, None
    head, at, tail = s.rpartition("@")
    if at and tail.isdigit() and os.path.isdir(os.path.join(head, "checkpoints")):
        return head, int(tail)
    if at and tail.isdigit() and os.path.isdir(head):
        raise FileNotFoundError(f"{s}: {head} is not a train.py run directory (no checkpoints/ in it)")
    if os.path.isdir(os.path.join(s, "checkpoints")) and not os.path.isfile(os.path.join(s, "model.npz")):
        from .training.checkpoint import checkpoint_steps

        steps = checkpoint_steps(s)
        return s, (steps[-1] if steps else None)
    return None, None


def save_npz(model: AdaMatcher, path: str | os.PathLike, *, with_config: bool = True) -> None:
    """Write our parameters in the official naming as .npz (float32), with the model config
    (JSON, key `__adamatcher_config__`) unless with_config=False (e.g. for official tooling).
    Atomic: written to a temporary file next to `path`, then renamed; a failed write (a full
    disk) leaves any previous file in place and no partial one."""
    arrays = export_official(model)
    if with_config:
        arrays[CONFIG_KEY] = np.array(model.cfg.to_json())
    path = os.fspath(path)
    if not path.endswith(".npz"):
        path += ".npz"  # as np.savez names it
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:  # a file object: np.savez would append .npz to a name
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
