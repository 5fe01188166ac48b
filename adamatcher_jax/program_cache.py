"""Traced programs on disk, beside JAX's persistent compilation cache (on with it).

A new process first traces the model's Python code into a program, then XLA compiles it or loads
the executable from the compilation cache (`compile_cache`). Tracing alone takes 2.0 s for the
bundled model's pair stages at 416x640 (interaction, assignment, refinement) on a 2-core AMD EPYC
(Zen 5, 2026-12-24): a third of `adamatcher-jax reconstruct`'s fixed cost on a small scene.
`compiled(...)` serialises the traced program with `jax.export` (StableHLO, ~0.2 MB; the weights
are arguments, not part of it) and a later process with the same key deserialises it and compiles
its call instead of tracing: 1.2 s instead of 2.3-2.7 s for that program with the executable in
the compilation cache. The same program runs either way, so results do not depend on whether the
file existed (tested bit for bit).

* Where: `programs/` inside the compilation cache's directory; off wherever that cache is off
  (`ADAMATCHER_JAX_NO_CACHE=1`, `--no-cache`, `compilation_cache=False`). At most `KEEP` files
  (the oldest go first).
* Key: the function's name and static settings, `repr` of the model's graph (module classes,
  config, static fields; functions by name), the arguments' tree, shapes, dtypes and weak types,
  the platform of their devices, the compile options, the versions of jax, jaxlib and flax, a
  hash of this library's source files, and the settings that tracing reads (`XLA_FLAGS`, the
  library's `ADAMATCHER_JAX_*` switches, JAX's x64 / matmul-precision / PRNG configuration).
* Only models built from this library's and flax's modules are cached: a module class from
  elsewhere brings code that the key does not cover, and such a model is traced as usual.
* A file that cannot be read (truncated, another jax version's format) is traced again and
  rewritten; a program `jax.export` cannot serialise, or this process cannot call (another
  platform), is compiled the usual way.
* Not in the key: library functions replaced at run time (monkeypatching) and the code of a
  function stored in a static field (its name is): turn the cache off while doing either.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
from pathlib import Path

import jax

KEEP = 256  # program files kept (~0.2 MB each for the bundled model)
SUFFIX = ".jaxexport"
_LIBRARY_ROOTS = ("adamatcher_jax", "flax")
_TRACE_ENV = ("XLA_FLAGS", "ADAMATCHER_JAX_FAST_COMPILE", "ADAMATCHER_JAX_YNN_FUSIONS")
_TRACE_CONFIG = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_default_prng_impl",
    "jax_numpy_rank_promotion",
    "jax_numpy_dtype_promotion",
    "jax_threefry_partitionable",
)
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")  # `<function f at 0x7f...>` in the graph's static fields: the name stays
_registered = False


def directory() -> Path | None:
    """`programs/` in the compilation cache's directory in use, None when that cache is off."""
    from . import compile_cache

    current = jax.config.jax_compilation_cache_dir
    if not current or compile_cache.disabled_by_env():
        return None
    return Path(current) / "programs"


@functools.cache
def source_hash() -> str:
    """sha256 of this library's Python files (their paths and contents)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def _versions() -> str:
    import flax
    import jaxlib

    return f"jax {jax.__version__} jaxlib {jaxlib.__version__} flax {flax.__version__}"


def library_model(model) -> bool:
    """Whether every module of `model`'s graph is a class of this library or of flax."""
    from flax import nnx

    return all(type(node).__module__.split(".")[0] in _LIBRARY_ROOTS for _, node in nnx.iter_graph(model) if isinstance(node, nnx.Module))


def _spec(x) -> str:
    return f"{tuple(x.shape)}:{x.dtype}:{int(bool(getattr(x, 'weak_type', False)))}"


def graph_id(model) -> str | None:
    """sha256 of `model`'s graph (module classes, config, static fields; functions by name), or
    None where a module class comes from outside this library and flax (not cached). Take it
    when the function to cache takes the graph (`nnx.split`), so that a later change of the model
    (`model.train()`, a new `cfg`) cannot file the old graph's program under the new graph."""
    from flax import nnx

    if not library_model(model):
        return None
    return hashlib.sha256(_ADDRESS.sub("", repr(nnx.graphdef(model))).encode()).hexdigest()


def _platform(leaves) -> str:
    """The platform of the arguments' devices (committed arrays), else the default backend's."""
    for x in leaves:
        if isinstance(x, jax.Array):
            return next(iter(x.devices())).platform
    return jax.default_backend()


def key(name: str, graph: str, leaves, in_tree, compiler_options: dict | None) -> str:
    """The file name (sha256) of the program `name` of the graph `graph` (`graph_id`) for these
    arguments."""
    parts = [
        name,
        graph,
        _ADDRESS.sub("", str(in_tree)),
        ",".join(_spec(x) for x in leaves),
        _platform(leaves),
        repr(sorted((compiler_options or {}).items())),
        _versions(),
        source_hash(),
        repr([(k, os.environ.get(k, "")) for k in _TRACE_ENV]),
        repr([(k, str(getattr(jax.config, k, None))) for k in _TRACE_CONFIG]),
    ]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _register_outputs():
    """Our result NamedTuples in exported programs' output trees (once per process)."""
    global _registered
    if _registered:
        return
    from .types import Matches

    try:
        jax.export.register_namedtuple_serialization(Matches, serialized_name="adamatcher_jax.types.Matches")
    except ValueError:  # already registered (a reloaded module)
        pass
    _registered = True


def _read(path: Path):
    try:
        return jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # noqa: BLE001 -- missing, truncated or foreign file: trace again, (re)write it
        return None


def _write(path: Path, data: bytes) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)  # atomic: a concurrent reader sees the old file or the whole new one
        files = sorted(path.parent.glob(f"*{SUFFIX}"), key=lambda p: p.stat().st_mtime)
        for old in files[:-KEEP]:
            old.unlink(missing_ok=True)
    except OSError:
        pass  # a read-only or full cache: the program was compiled anyway


class Program:
    """A compiled program called with the original function's arguments (any pytrees).

    `cached`: "read" (deserialised from its file), "written" (traced, exported and saved), or
    None (compiled without the program cache)."""

    def __init__(self, compiled, in_tree, cached: str | None):
        self._compiled, self._in_tree, self.cached = compiled, in_tree, cached

    def __call__(self, *args):
        leaves, tree = jax.tree.flatten(args)
        if tree != self._in_tree:
            raise TypeError(f"arguments of another structure than the program was compiled for: {tree} vs {self._in_tree}")
        return self._compiled(*leaves)

    def __getattr__(self, name):  # as_text, memory_analysis, cost_analysis, ... of the executable
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._compiled, name)


def compiled(name: str, fn, args: tuple, *, graph: str | None, compiler_options: dict | None = None, enabled: bool = True) -> Program:
    """`fn` (a pure function, not jitted) compiled for `args` (arrays or `jax.ShapeDtypeStruct`s,
    in any pytrees), its traced program read from or written to the program cache.

    `name` names `fn` and every static setting it closes over besides the model's graph (e.g.
    "Matcher.forward_batch"); `graph` is `graph_id` of the graph `fn` runs, taken when `fn` took
    it (None: not cached)."""
    leaves, in_tree = jax.tree.flatten(args)
    folder = directory() if enabled else None
    opts = compiler_options or {}

    def flat(*xs):
        return fn(*jax.tree.unflatten(in_tree, xs))

    if folder is not None and graph is not None:
        _register_outputs()
        path = folder / (key(name, graph, leaves, in_tree, opts) + SUFFIX)
        exp, cached = _read(path), "read"
        if exp is None:
            try:
                specs = [jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False)) for x in leaves]
                exp = jax.export.export(jax.jit(flat), platforms=(_platform(leaves),))(*specs)
                data = exp.serialize()
            except Exception:  # noqa: BLE001 -- not exportable (a custom call, an output type): compile as usual
                exp = None
            else:
                _write(path, data)
                cached = "written"
        if exp is not None:
            try:
                c = jax.jit(exp.call, compiler_options=opts or None).lower(*leaves).compile()
            except Exception:  # noqa: BLE001 -- a program this process cannot call: trace it instead
                pass
            else:
                return Program(c, in_tree, cached)
    return Program(jax.jit(flat, compiler_options=opts or None).lower(*leaves).compile(), in_tree, None)
