"""Export the matcher as a `jax.export` artifact: serialized StableHLO that runs in any process with
jax installed -- no flax, no adamatcher_jax model code.

    from adamatcher_jax import export
    exp = export.export_matcher(model, (480, 640), batch=None)          # jax.export.Exported
    export.save(exp, "adamatcher_480x640.jaxexport", model=model)        # + .json description

and later, with only jax + numpy:

    import jax, numpy as np
    exp = jax.export.deserialize(open("adamatcher_480x640.jaxexport", "rb").read())  # + flatbuffers
    out = exp.call(image0, image1, mask0, mask1, scale0, scale1)       # dict of arrays

Inputs (one pair; with `batch=B` every input gets a leading axis of B pairs):
image0/1 [H, W, 3] float32 RGB in [0, 1], zero-padded to the exported size; mask0/1 [H, W] bool,
True on the image content; scale0/1 [2] float32 (w_orig / w_content, h_orig / h_content), so the
keypoints come out in original pixels (`adamatcher_jax.io.prepare_to` does all three). Outputs:
the fields of `adamatcher_jax.types.Matches` as a dict (fixed `max_matches` slots with `valid`).

Weights are embedded as constants by default; `weights_as_argument=True` exports
`f(weights, image0, ...)` instead, with `weights` the tuple of arrays saved next to the artifact
(`<path>.weights.npz`, keys in call order): one artifact then serves several checkpoints of the
same architecture. Limits: fixed shapes (one artifact per input size and batch); it runs on the
platforms it was lowered for (`platforms`, default the current backend; the .json lists them).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .api import functional
from .nn.model import AdaMatcher

FORMAT = "adamatcher-jax export 1"


def _size(name: str, size) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in size)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (height, width), got {size!r}") from None
    if h < 32 or w < 32 or h % 32 or w % 32:
        raise ValueError(f"{name} {h}x{w}: both sides must be multiples of 32 (the model works on 1/32 patches), at least 32")
    return h, w


def _pair_specs(size0, size1, batch):
    lead = () if batch is None else (batch,)
    specs = []
    for h, w in (size0, size1):
        specs.append(((h, w, 3), jnp.float32))
    for h, w in (size0, size1):
        specs.append(((h, w), jnp.bool_))
    specs += [((2,), jnp.float32), ((2,), jnp.float32)]
    args = [jax.ShapeDtypeStruct(lead + s, d) for s, d in specs]
    # call order: image0, image1, mask0, mask1, scale0, scale1
    return args


def export_matcher(
    model: AdaMatcher,
    size0,
    size1=None,
    *,
    batch: int | None = None,
    weights_as_argument: bool = False,
    platforms=None,
) -> jax.export.Exported:
    """Lower the eval-mode forward pass of `model` for inputs of `size0` (and `size1`, default the
    same) = (height, width), one pair or a batch of `batch` pairs, to a `jax.export.Exported`."""
    size0 = _size("size0", size0)
    size1 = size0 if size1 is None else _size("size1", size1)
    if batch is not None and (not isinstance(batch, (int, np.integer)) or batch < 1):
        raise ValueError(f"batch must be a positive whole number or None, got {batch!r}")
    model.eval()
    apply, variables = functional(model)
    flat, tree = jax.tree.flatten(variables)

    def pair(weights, image0, image1, mask0, mask1, scale0, scale1):
        out = apply(jax.tree.unflatten(tree, list(weights)), image0, image1, mask0, mask1, scale0, scale1)
        return dict(out._asdict())

    if batch is not None:
        pair = jax.vmap(pair, in_axes=(None, 0, 0, 0, 0, 0, 0))
    specs = _pair_specs(size0, size1, batch)
    kw = {} if platforms is None else {"platforms": tuple(platforms)}
    if weights_as_argument:
        wspecs = tuple(jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in flat)
        return jax.export.export(jax.jit(pair), **kw)(wspecs, *specs)
    consts = tuple(flat)
    return jax.export.export(jax.jit(lambda *a: pair(consts, *a)), **kw)(*specs)


def weight_arrays(model: AdaMatcher) -> dict[str, np.ndarray]:
    """The variables of `model` in the call order of a `weights_as_argument` export."""
    model.eval()
    _, variables = functional(model)
    return {f"{i:05d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(variables))}


def describe(exp: jax.export.Exported, model: AdaMatcher | None = None, **extra) -> dict:
    names = ["image0", "image1", "mask0", "mask1", "scale0", "scale1"]
    avals = list(exp.in_avals)
    weights = len(avals) > len(names)
    ins = avals[len(avals) - len(names) :]
    d = {
        "format": FORMAT,
        "jax": jax.__version__,
        "platforms": list(exp.platforms),
        "weights": "argument (first, a tuple: <artifact>.weights.npz in key order)" if weights else "embedded",
        "inputs": {n: {"shape": list(a.shape), "dtype": str(a.dtype)} for n, a in zip(names, ins)},
        "outputs": {k: {"shape": list(a.shape), "dtype": str(a.dtype)} for k, a in zip(_out_names(exp), exp.out_avals)},
    }
    if model is not None:
        c = model.cfg
        d["model"] = {"d_model": c.d_model, "assignment": c.assignment, "max_matches": c.max_matches, "compute_dtype": c.compute_dtype}
    d.update(extra)
    return d


def _out_names(exp) -> list[str]:
    # the output tree is a dict: its flattening order is sorted keys
    from .types import Matches

    return sorted(Matches._fields)


def _need_flatbuffers():
    try:
        import flatbuffers  # noqa: F401 -- what jax.export (de)serialization needs
    except ImportError:
        raise ImportError("writing or reading an export artifact needs flatbuffers: pip install 'adamatcher-jax[export]'") from None


def save(exp: jax.export.Exported, path, *, model: AdaMatcher | None = None, **extra) -> Path:
    """Write the artifact (`path`, raw `exp.serialize()` bytes), its description (`path` + .json)
    and, for a weights-as-argument export, the weights (`path` + .weights.npz, needs `model`)."""
    _need_flatbuffers()
    path = Path(path)
    if not path.parent.is_dir():
        raise OSError(f"cannot write {path}: directory {path.parent} does not exist")
    meta = describe(exp, model, **extra)
    if meta["weights"] != "embedded":
        if model is None:
            raise ValueError("a weights-as-argument export needs `model` to save its weights")
        np.savez(str(path) + ".weights.npz", **weight_arrays(model))
    path.write_bytes(exp.serialize())
    Path(str(path) + ".json").write_text(json.dumps(meta, indent=2))
    return path


def load(path):
    """A callable f(image0, image1, mask0, mask1, scale0, scale1) -> dict of arrays from an artifact
    written by `save` (the weights file is passed for you when the export takes them as argument)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"export artifact not found: {path}")
    _need_flatbuffers()
    try:
        exp = jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception as e:  # noqa: BLE001 -- flatbuffer / version errors
        raise ValueError(f"{path} is not a jax.export artifact readable by jax {jax.__version__}: {type(e).__name__}: {e}") from e
    if len(exp.in_avals) == 6:
        return exp.call
    wfile = Path(str(path) + ".weights.npz")
    if not wfile.is_file():
        raise FileNotFoundError(f"{path} takes its weights as an argument, but {wfile} is missing")
    with np.load(wfile) as z:
        weights = tuple(z[k] for k in sorted(z.files))

    def call(*args):
        return exp.call(weights, *args)

    return call
