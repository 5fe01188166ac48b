"""XLA compile options the library's jitted functions use (on by default, CPU only).

XLA:CPU offloads some fusions to its YNNPACK library (`--xla_cpu_experimental_ynn_fusion_type`).
On this model one of them is pathological: the reverse pass of the softmax over the [L0, L1]
coarse matrices becomes a YNN fusion that runs a reduction inside an element-wise loop, 10 s of a
12 s training step at 512x512 (L = 4096) on a 2-core CPU, and the forward pass is slower with
the fusions too. Turning the YNN fusions off (the option set to the empty list) made, on that
machine (docs/history/measurement_log.md, 2026-12-18, back to back): the tiny training step 5.1x faster at 512 px,
1.12x at 384, 1.11x at 256, and the outdoor forward pass 1.18-1.22x faster, with less memory. Only the
order of a few float32 reductions changes (the parity tests hold).

* `compiler_options(platform)`: the dict for `jax.jit(..., compiler_options=...)` -- empty off
  the CPU, when the installed XLA has no such option, when `XLA_FLAGS` already sets it (the
  user's choice wins), or with the opt-out `ADAMATCHER_JAX_YNN_FUSIONS=1`.
* Fast compiles, `ADAMATCHER_JAX_FAST_COMPILE=1` (CPU, off by default): also LLVM's optimisation
  level 0 and no XLA:CPU fusion emitters (which build an MLIR pipeline per fused kernel), for
  programs compiled once and run a few times -- notebooks, tests, short experiments -- and the
  generated code as one LLVM module (`xla_cpu_parallel_codegen_split_count` 1: on a 2-core
  AMD EPYC the split into modules compiled in parallel cost more than it saved, the tiny step's
  XLA compile 9.1-12.3 -> 6.9-7.7 s, back to back, 2026-12-25). On one core
  of a 2-core AMD EPYC (2026-12-24, `benchmarks/investigations/xla_options/fast_compile.py`): the
  tiny preset's training step at 256 px compiles in 17.7 s instead of 80.8 s and runs in 2.93 s
  instead of 0.90 s; the bundled model's forward pass at 480x640 compiles in 5.7 s instead of
  13.5 s and runs in 1.91 s instead of 0.65 s. IEEE float semantics either way (no fast math);
  results agree to float32 rounding, not bit for bit.
* `unoptimised_codegen(platform)`: whether the programs compile at LLVM level 0 (fast compiles or
  `XLA_FLAGS`), for code whose fastest form depends on it.
* `jit(fn, **kw)`: `jax.jit` with those options for the default backend. `Matcher`, the
  training step and the evaluation use it; pass the same options when you jit
  `adamatcher_jax.functional(...)`'s `apply` yourself:
  `jax.jit(apply, compiler_options=adamatcher_jax.xla_options.compiler_options())`.
* Not covered: `jax.pmap` (no compiler options; set `XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=`
  before jax starts) and exported artifacts (compiled by the process that loads them, with its
  own flags).
"""

from __future__ import annotations

import functools
import os
import re

OPTION = "xla_cpu_experimental_ynn_fusion_type"
OPT_OUT = "ADAMATCHER_JAX_YNN_FUSIONS"
CPU_OPTIONS = {OPTION: ""}  # the empty list: no YNNPACK library fusions
FAST_COMPILE = "ADAMATCHER_JAX_FAST_COMPILE"
FAST_COMPILE_OPTIONS = {
    "xla_backend_optimization_level": 0,
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_parallel_codegen_split_count": 1,
}


def _on(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() not in ("", "0", "false", "no")


def opted_out() -> bool:
    return _on(OPT_OUT)


def fast_compile() -> bool:
    """Whether `ADAMATCHER_JAX_FAST_COMPILE` asks for fast compiles."""
    return _on(FAST_COMPILE)


def supported(options: dict) -> bool:
    """Whether the installed XLA knows these options (the names are those of `XLA_FLAGS` too,
    where an unknown one aborts the process)."""
    return _supported(tuple(sorted(options.items())))


@functools.cache
def _supported(options: tuple) -> bool:
    """Whether the installed XLA knows the options (it raises INVALID_ARGUMENT otherwise)."""
    import jax

    try:
        x = jax.device_put(1.0, jax.local_devices(backend="cpu")[0])
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(x).compile()
    except Exception:  # noqa: BLE001 -- older jaxlib: unknown option / no compiler_options
        return False
    return True


def _cpu(platform: str | None) -> bool:
    if platform is None:
        import jax

        platform = jax.default_backend()
    return platform == "cpu"


def fast_compile_options(platform: str | None = None) -> dict:
    """The fast-compile part of `compiler_options` alone: `FAST_COMPILE_OPTIONS` where
    `ADAMATCHER_JAX_FAST_COMPILE` asks for them, on the CPU, less any that `XLA_FLAGS` sets or
    the installed XLA does not know."""
    if not fast_compile() or not _cpu(platform):
        return {}
    flags = os.environ.get("XLA_FLAGS", "")
    return {k: v for k, v in FAST_COMPILE_OPTIONS.items() if k not in flags and supported({k: v})}


def unoptimised_codegen(platform: str | None = None) -> bool:
    """Whether the library's programs on `platform` (default backend) are compiled at LLVM's
    optimisation level 0: on the CPU, with `--xla_backend_optimization_level=0` in `XLA_FLAGS`, or
    with fast compiles (`ADAMATCHER_JAX_FAST_COMPILE`, where this XLA knows the option) unless
    `XLA_FLAGS` sets another level. Code chosen by its speed asks this at trace time
    (`adamatcher_jax.nn.layers.same_conv`): programs that take no compile options (`jax.pmap`, a
    plain `jax.jit`) compile at `XLA_FLAGS`' level, so with fast compiles alone they get the level-0
    form at the default level (slower, same results)."""
    if not _cpu(platform):
        return False
    level = re.findall(r"--xla_backend_optimization_level=[\"']?(\d+)", os.environ.get("XLA_FLAGS", ""))
    if level:  # XLA reads the last one
        return int(level[-1]) == 0
    return fast_compile() and fast_compile_options(platform).get("xla_backend_optimization_level") == 0


def compiler_options(platform: str | None = None) -> dict:
    """Compile options for a jitted function of this library on `platform` (default backend)."""
    if not _cpu(platform):
        return {}
    opts = {}
    if not opted_out() and OPTION not in os.environ.get("XLA_FLAGS", "") and supported(CPU_OPTIONS):
        opts.update(CPU_OPTIONS)
    return opts | fast_compile_options(platform)


def jit(fn, *, platform: str | None = None, **kw):
    """`jax.jit(fn, **kw)` with `compiler_options(platform)`."""
    import jax

    opts = compiler_options(platform)
    return jax.jit(fn, compiler_options=opts, **kw) if opts else jax.jit(fn, **kw)
