"""The training step: one pure function of (state, batch, key), for one device or a device mesh.

* Single device: `jax.jit(step)`.
* Data parallel (`shard_map` over a mesh, or `pmap`): build the step with `axis_name=...`;
  gradients, metrics and BatchNorm statistics are averaged over that axis, so BatchNorm uses
  global-batch statistics (the official SyncBatchNorm). `compiled_step` builds either.

The optimizer (spec section 14): AdamW (0.9, 0.999, eps 1e-8) with decoupled weight decay on all
parameters, linear warm-up from `warmup_ratio * lr`, multi-step decay, global-norm clipping;
gradient accumulation via `optax.MultiSteps`. Two recipes (`OptimConfig.recipe`):

* "official": the released training loop step for step (LoFTR's Lightning module, which
  AdaMatcher inherits, under PyTorch Lightning 1.3 and torch.optim.AdamW):
  - warm-up lr_k = base + k / W * (lr - base) for the steps k = 0 .. W-1 (base = warmup_ratio *
    lr), set by the module's `optimizer_step`; nothing resets it afterwards, so from step W on
    the lr stays at the *last warm-up value* base + (W-1) / W * (lr - base) until a milestone;
  - MultiStepLR stepped per epoch: milestone m (in epochs, `milestones`) multiplies the lr by
    gamma from step m * steps_per_epoch on; a milestone inside the warm-up is overwritten by the
    warm-up, as in the original;
  - gradients clipped as torch's `clip_grad_norm_` / Lightning's norm clipping compute it:
    g * min(1, clip_norm / (||g||_2 + 1e-6)), the norm over all parameters.
* "plain" (the default of the other configs): the same optimizer with optax's own pieces: the
  warm-up reaches lr at step W, `milestones` are steps, `optax.clip_by_global_norm` (no 1e-6).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from .. import xla_options
from .forward import training_loss


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 4e-3  # TRUE_LR of the released 32-GPU recipe (8e-3 * 32 / 64)
    warmup_steps: int = 3750
    warmup_ratio: float = 0.1
    milestones: tuple[int, ...] = ()  # steps at which the lr is multiplied by gamma
    gamma: float = 0.5
    weight_decay: float = 0.1
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    clip_norm: float = 0.5
    accumulate: int = 1  # gradient accumulation (micro-steps per update)
    # parameter path prefixes to train, e.g. ("fine_module",); empty: all. The rest is frozen and
    # runs as at inference (BatchNorm on its running statistics); `make_train_step(trainable=...)`
    trainable: tuple[str, ...] = ()
    # "plain" or "official" (the released training loop exactly: module docstring); with
    # "official", `milestones` are epochs of `steps_per_epoch` optimizer steps
    recipe: str = "plain"
    steps_per_epoch: int = 0

    def __post_init__(self):
        if self.recipe not in RECIPES:
            raise ValueError(f"optim.recipe must be one of {', '.join(RECIPES)}, got {self.recipe!r}")
        if self.recipe == "official" and self.milestones and self.steps_per_epoch < 1:
            raise ValueError("optim.recipe 'official' counts milestones in epochs: set optim.steps_per_epoch (optimizer steps per epoch)")
        if self.warmup_steps < 0 or self.steps_per_epoch < 0:
            raise ValueError(f"optim.warmup_steps and optim.steps_per_epoch must be >= 0, got {self.warmup_steps}, {self.steps_per_epoch}")


RECIPES = ("plain", "official")


def learning_rate(cfg: OptimConfig):
    """The lr of optimizer step k (k = 0 for the first update), as a function of k."""
    if cfg.recipe == "official":
        return _official_learning_rate(cfg)
    warm = optax.linear_schedule(cfg.lr * cfg.warmup_ratio, cfg.lr, max(cfg.warmup_steps, 1))
    decay = optax.piecewise_constant_schedule(cfg.lr, {int(m): cfg.gamma for m in cfg.milestones})

    def schedule(step):
        return jnp.where(step < cfg.warmup_steps, warm(step), decay(step))

    return schedule


def _official_learning_rate(cfg: OptimConfig):
    """Lightning's per-step warm-up over torch's per-epoch MultiStepLR (module docstring)."""
    W, base = cfg.warmup_steps, cfg.lr * cfg.warmup_ratio
    # a milestone multiplies the lr the optimizer holds when its epoch ends; inside the warm-up the
    # next warm-up step overwrites it
    bounds = sorted(int(m) * cfg.steps_per_epoch for m in cfg.milestones if int(m) * cfg.steps_per_epoch >= W)

    def schedule(step):
        k = jnp.asarray(step)
        held = base + jnp.minimum(k, W - 1) / W * (cfg.lr - base) if W > 0 else jnp.float32(cfg.lr)
        n = sum((k >= b).astype(jnp.int32) for b in bounds) if bounds else 0
        return held * jnp.float32(cfg.gamma) ** n

    return schedule


def torch_clip_by_global_norm(max_norm: float, eps: float = 1e-6) -> optax.GradientTransformation:
    """Gradient clipping as torch.nn.utils.clip_grad_norm_ (and Lightning 1.3's norm clipping):
    every gradient times min(1, max_norm / (global L2 norm + eps))."""

    def update(updates, state, params=None):
        del params
        coef = jnp.minimum(max_norm / (_norm(updates) + eps), 1.0)
        return jax.tree.map(lambda g: (g * coef).astype(g.dtype), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    clip = torch_clip_by_global_norm(cfg.clip_norm) if cfg.recipe == "official" else optax.clip_by_global_norm(cfg.clip_norm)
    tx = optax.chain(
        clip,
        optax.adamw(learning_rate(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay),
    )
    if cfg.accumulate > 1:
        tx = optax.MultiSteps(tx, every_k_schedule=cfg.accumulate)
    return tx


class TrainState(NamedTuple):
    """Everything a step changes: parameters, non-parameter model state (BatchNorm statistics),
    optimizer state and the step counter."""

    params: Any
    rest: Any
    opt_state: Any
    step: jax.Array


def init_state(model, tx) -> tuple[nnx.GraphDef, TrainState]:
    """Split a model (put into training mode) into its graph and a `TrainState`."""
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    params = jax.tree.map(jnp.asarray, params)
    return graphdef, TrainState(params, rest, tx.init(params), jnp.zeros((), jnp.int32))


_norm = optax.tree.norm if hasattr(getattr(optax, "tree", None), "norm") else optax.global_norm  # optax >= 0.2.5


def _set_bn_axis(model, axis_name):
    """Average BatchNorm batch statistics over `axis_name` (None: local statistics)."""
    for _, m in nnx.iter_graph(model):
        if isinstance(m, nnx.BatchNorm):
            m.axis_name = axis_name


def packed_pmean(tree, axis_name: str):
    """`jax.lax.pmean(tree, axis_name)` as one collective per dtype instead of one per leaf.

    The leaves of each dtype are raveled into one vector, averaged and split back, so the values
    are those of the per-leaf pmean (the same element-wise mean). Across processes every collective
    is a synchronising round trip (gloo on a CPU), and a per-leaf mean of the tiny preset's ~200
    gradient leaves made the 2-process step 1.7x slower than this (docs/history/measurement_log.md, 2026-12-19).
    """
    leaves, treedef = jax.tree.flatten(tree)
    groups: dict[Any, list[int]] = {}
    for i, x in enumerate(leaves):
        groups.setdefault(jnp.result_type(x), []).append(i)
    out = list(leaves)
    for idx in groups.values():
        parts = [jnp.ravel(leaves[i]) for i in idx]
        flat = jax.lax.pmean(jnp.concatenate(parts), axis_name)
        offsets = np.cumsum([0] + [p.size for p in parts])
        for j, i in enumerate(idx):
            out[i] = flat[offsets[j] : offsets[j + 1]].reshape(jnp.shape(leaves[i]))
    return jax.tree.unflatten(treedef, out)


class FlatParams:
    """The parameter tree as one vector (under jit): `ravel` / `unravel` a tree of the parameters'
    structure, `to_flat` / `from_flat` an optimizer state whose parameter-shaped subtrees (Adam's
    moments, accumulated gradients) become such vectors and back. `ok`: every leaf has one dtype
    (otherwise the caller keeps the tree)."""

    def __init__(self, params):
        leaves, self.treedef = jax.tree.flatten(params)
        self.shapes = [jnp.shape(x) for x in leaves]
        self.sizes = [int(np.prod(s, dtype=np.int64)) for s in self.shapes]
        self.ok = len(leaves) > 0 and len({jnp.result_type(x) for x in leaves}) == 1
        self.offsets = np.cumsum([0] + self.sizes)

    def is_tree(self, node) -> bool:
        return jax.tree.structure(node) == self.treedef

    def ravel(self, tree):
        return jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(tree)])

    def unravel(self, flat):
        parts = [flat[a:b].reshape(s) for a, b, s in zip(self.offsets[:-1], self.offsets[1:], self.shapes)]
        return jax.tree.unflatten(self.treedef, parts)

    def to_flat(self, state):
        return jax.tree.map(lambda n: self.ravel(n) if self.is_tree(n) else n, state, is_leaf=self.is_tree)

    def from_flat(self, flat_state, like):
        return jax.tree.map(lambda n, f: self.unravel(f) if self.is_tree(n) else f, like, flat_state, is_leaf=self.is_tree)


def _path(path) -> str:
    return "/".join(map(str, path))


def _under(path: str, prefixes) -> bool:
    return any(path == p or path.startswith(p + "/") for p in prefixes)


def trainable_filter(prefixes):
    """nnx filter of the parameters under the path prefixes (`"fine_module"`,
    `"backbone/layer1_outconv2_0"`; "/" joins the attribute names of `AdaMatcher`)."""
    return nnx.All(nnx.Param, _prefix_filter(prefixes))


def _prefix_filter(prefixes):
    return lambda path, _: _under(_path(path), prefixes)


def check_trainable(params, prefixes) -> None:
    """Raise a ValueError naming each prefix of `optim.trainable` that matches no parameter."""
    paths = [_path(k) for k, _ in params.flat_state()]
    for p in prefixes:
        if not any(_under(q, [p]) for q in paths):
            top = sorted({q.split("/")[0] for q in paths})
            near = sorted({"/".join(q.split("/")[:2]) for q in paths if q.split("/")[0] == p.split("/")[0]})
            raise ValueError(
                f"optim.trainable prefix {p!r} matches no parameter (top-level: {', '.join(top)}"
                + (f"; under {p.split('/')[0]!r}: {', '.join(near[:12])}{' ...' if len(near) > 12 else ''}" if near else "")
                + ")"
            )


def _freeze_batchnorm(model, prefixes):
    """BatchNorm layers outside the trained prefixes run on their running statistics (as at
    inference) and leave them unchanged."""
    for path, m in nnx.iter_graph(model):
        if isinstance(m, nnx.BatchNorm) and not _under(_path(path), prefixes):
            m.use_running_average = True


def make_train_step(
    graphdef,
    tx,
    *,
    precision: str = "highest",
    axis_name: str | None = None,
    padding: str = "exclude",
    remat: bool = False,
    trainable: tuple[str, ...] = (),
    flat_update: bool = True,
    pairs: str = "unroll",
):
    """Returns step(state, batch, key) -> (state, metrics). Pure; jit it (or shard_map / pmap it
    with `axis_name`). `key` is folded with the step so a resumed run draws the same numbers.

    `trainable` (path prefixes, `OptimConfig.trainable`): only those parameters are differentiated
    and updated, so the reverse pass skips everything the loss does not need for them (a frozen
    backbone costs no backward); frozen parameters keep their values exactly (no weight decay),
    frozen BatchNorm layers use and keep their running statistics. Empty: train everything.

    `flat_update`: the optimizer computes on the parameters, gradients and its moments raveled
    into one vector (`FlatParams`; the state keeps the tree layout, so checkpoints are the same
    either way). The update of every element is the one of the per-leaf form (the global norm
    only sums in another order, ~1 float32 rounding); the program has one fused update instead
    of ~15 operations per leaf, which took a quarter of the tiny preset's compile time. A
    transformation that needs the parameter tree (`optax.masked`, `optax.multi_transform`):
    `flat_update=False`; parameters of mixed dtypes take the per-leaf form by themselves.

    `pairs`: "unroll" (default) or "vmap", how the per-pair stages run over a device's pairs
    (`training_loss`): vmap compiles a batch of B pairs in about the time of one, unrolling runs
    faster on a CPU."""
    trainable = tuple(trainable)

    def step(state: TrainState, batch, key):
        model = nnx.merge(graphdef, state.params, state.rest)
        if axis_name is not None:  # BatchNorm only: LayerNorm's axis_name would mix tokens across devices
            _set_bn_axis(model, axis_name)
        if trainable:
            _freeze_batchnorm(model, trainable)
        k = jax.random.fold_in(key, state.step)
        # pairs draw random numbers by global index: a device holding pairs [o, o + b) of the
        # global batch draws what one device holding the whole batch draws for them
        offset = 0 if axis_name is None else jax.lax.axis_index(axis_name) * batch["image0"].shape[0]

        def loss_fn(m):
            return training_loss(m, batch, k, padding=padding, remat=remat, pair_offset=offset, pairs=pairs)

        wrt = trainable_filter(trainable) if trainable else nnx.Param
        with jax.default_matmul_precision(precision):
            (loss, aux), grads = nnx.value_and_grad(loss_fn, has_aux=True, argnums=nnx.DiffState(0, wrt))(model)
        if trainable:  # zeros for the frozen leaves: the optimizer sees the whole tree
            grads = nnx.merge_state(jax.tree.map(jnp.zeros_like, state.params), grads)
        terms = {k_: jnp.mean(v) for k_, v in aux["terms"].items()}
        terms["scale"] = jnp.mean(aux["scale"])
        if axis_name is not None:
            _set_bn_axis(model, None)
            grads, loss, terms = packed_pmean((grads, loss, terms), axis_name)
        _, _, rest = nnx.split(model, nnx.Param, ...)
        keep = None
        if trainable:  # no weight decay (nor any update) for frozen parameters
            trained = state.params.filter(_prefix_filter(trainable))
            keep = nnx.merge_state(jax.tree.map(lambda _: False, state.params), jax.tree.map(lambda _: True, trained))
        view = FlatParams(state.params) if flat_update else None
        if view is not None and view.ok:
            params0, grads, opt_state0 = view.ravel(state.params), view.ravel(grads), view.to_flat(state.opt_state)
            if keep is not None:
                keep = np.concatenate([np.full(n, k_, bool) for n, k_ in zip(view.sizes, jax.tree.leaves(keep))])
        else:
            view, params0, opt_state0 = None, state.params, state.opt_state
        updates, opt_state = tx.update(grads, opt_state0, params0)
        if keep is not None:
            updates = jax.tree.map(lambda u, k_: jnp.where(k_, u, jnp.zeros_like(u)), updates, keep)
        params = optax.apply_updates(params0, updates)
        # grads are already averaged, so grad_norm is the same on every device
        metrics = {"loss": loss, "grad_norm": _norm(grads), **terms}
        # a non-finite loss or gradient skips the update (parameters, optimizer and BatchNorm
        # statistics stay as they were; the step counter moves on) without a host sync: the loop
        # counts `nonfinite` on the device and reads it at its log steps
        ok = jnp.isfinite(loss) & jnp.isfinite(metrics["grad_norm"])
        params, rest, opt_state = jax.tree.map(
            lambda n, o: jnp.where(ok, n, o), (params, rest, opt_state), (params0, state.rest, opt_state0)
        )
        if view is not None:
            params, opt_state = view.unravel(params), view.from_flat(opt_state, state.opt_state)
        metrics["nonfinite"] = 1.0 - ok.astype(jnp.float32)
        return TrainState(params, rest, opt_state, state.step + 1), metrics

    return step


def data_mesh(devices=None, axis: str = "data"):
    devices = np.asarray(jax.devices() if devices is None else devices)
    return jax.sharding.Mesh(devices.reshape(-1), (axis,))


def shard_batch(batch: dict, mesh, axis: str = "data") -> dict:
    """This process's host batch -> global arrays split along the batch axis of `mesh`.

    One process: the whole batch, split over the devices. Several processes (jax.distributed):
    each passes its own pairs, which go to its own devices (`make_array_from_process_local_data`).
    """
    n = len(mesh.local_devices)
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        if v.shape[0] % n:
            raise ValueError(f"batch['{k}'] has {v.shape[0]} pairs, not divisible by the {n} devices of the mesh on this process")
        out[k] = jax.make_array_from_process_local_data(NamedSharding(mesh, P(axis)), v)
    return out


def replicate(tree, mesh):
    """A host pytree (the same on every process) -> arrays replicated over `mesh` (also a mesh
    spanning several processes)."""
    sharding = NamedSharding(mesh, P())

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(put, tree)


PARALLEL_MODES = ("shard_map", "pmap")


def _shard_map():
    smap = getattr(jax, "shard_map", None)
    if smap is None:  # jax < 0.7
        from jax.experimental.shard_map import shard_map as smap
    import inspect

    params = inspect.signature(smap).parameters
    # the step's outputs are replicated by its pmeans; skip the replication check (it cannot see
    # through the BatchNorm statistics' running averages)
    kw = {"check_vma": False} if "check_vma" in params else ({"check_rep": False} if "check_rep" in params else {})
    return smap, kw


def compiled_step(graphdef, tx, mesh=None, *, mode: str = "shard_map", axis: str = "data", donate: bool = True, **step_kw):
    """The jitted training step for one device (mesh None) or data parallel over `mesh`.

    mode "shard_map": every device runs the per-pair work of its own pairs (the step built with
    `axis_name`; gradients, metrics and BatchNorm statistics averaged over the axis) -- on a CPU
    this is what runs the pairs on different cores at the same time. "pmap": `jax.pmap` over
    the local devices (the batch gets a leading device axis; `pmap_batch` / `unreplicate`).
    (A plain `jax.jit` of the global-batch step with the batch sharded, XLA's partitioner
    deciding, also works but was 1.6x slower than shard_map on 2 CPU devices, docs/history/measurement_log.md.)
    Returns step(state, batch, key) -> (state, metrics).
    """
    donate_args = (0,) if donate else ()
    if mesh is None:
        return xla_options.jit(make_train_step(graphdef, tx, **step_kw), donate_argnums=donate_args)
    if mode == "shard_map":
        smap, kw = _shard_map()
        fn = smap(
            make_train_step(graphdef, tx, axis_name=axis, **step_kw), mesh=mesh, in_specs=(P(), P(axis), P()), out_specs=(P(), P()), **kw
        )
        return xla_options.jit(fn, platform=mesh.devices.flat[0].platform, donate_argnums=donate_args)
    if mode == "pmap":  # (jax.pmap takes no compiler options: adamatcher_jax.xla_options)
        return jax.pmap(
            make_train_step(graphdef, tx, axis_name=axis, **step_kw), axis_name=axis, in_axes=(0, 0, None), donate_argnums=donate_args
        )
    raise ValueError(f"train.parallel must be one of {', '.join(PARALLEL_MODES)}, got {mode!r}")


def pmap_batch(batch: dict, n: int) -> dict:
    """[B, ...] host arrays -> [n, B / n, ...] for `jax.pmap`."""
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        if v.shape[0] % n:
            raise ValueError(f"batch['{k}'] has {v.shape[0]} pairs, not divisible by the {n} devices")
        out[k] = v.reshape(n, v.shape[0] // n, *v.shape[1:])
    return out


def pmap_replicate(tree, n: int):
    """A copy of `tree` per device along a new leading axis (the state layout of `jax.pmap`)."""
    return jax.tree.map(lambda x: np.stack([np.asarray(x)] * n), tree)
