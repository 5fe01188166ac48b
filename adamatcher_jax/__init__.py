"""adamatcher-jax: AdaMatcher (Huang et al., CVPR 2023) detector-free matching in JAX / Flax NNX.

Public names:
    AdaMatcherConfig, outdoor, tiny      configuration and presets
    AdaMatcher                           the NNX model (one pair per call, static shapes)
    functional                           pure (variables, images) -> Matches for jit / vmap / grad
    Matches, Intermediates               result pytrees
    Matcher, match_images, MatchResult   high-level matching of paths / arrays
    load_official, export_official       official checkpoint <-> parameters

The names are imported on first use, so `import adamatcher_jax` (and the command line's `--help`)
does not import jax.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "functional": "api",
    "AdaMatcherConfig": "config",
    "outdoor": "config",
    "tiny": "config",
    "CheckpointError": "convert",
    "export_official": "convert",
    "load_official": "convert",
    "read_state_dict": "convert",
    "Matcher": "matcher",
    "MatchResult": "matcher",
    "match_images": "matcher",
    "AdaMatcher": "nn.model",
    "Intermediates": "types",
    "Matches": "types",
}

_SUBMODULES = {
    "api", "bundled", "cli", "compile_cache", "config", "convert", "evaluation", "export", "geometry", "io", "losses",
    "matcher", "matching", "nn", "supervision", "training", "types", "viz", "xla_options",
}  # fmt: skip

__all__ = sorted(_WHERE)
__version__ = "0.3.0"  # the single source: pyproject.toml reads it, CHANGELOG.md describes it


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'adamatcher_jax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
