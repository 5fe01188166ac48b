"""JAX's persistent compilation cache for the command line and `Matcher` (on by default).

Compiling the forward pass for one input size takes from seconds (tiny preset) to a minute or more
(the outdoor model) on a CPU; with the cache a second process matching the same sizes loads the
compiled executable from disk instead.

* Directory: `$ADAMATCHER_JAX_CACHE_DIR`, else `$XDG_CACHE_HOME/adamatcher-jax/jax`, else
  `~/.cache/adamatcher-jax/jax`. A `JAX_COMPILATION_CACHE_DIR` (or `jax_compilation_cache_dir`)
  that the user already set is respected and left as it is.
* Opt out: `ADAMATCHER_JAX_NO_CACHE=1`, `adamatcher-jax ... --no-cache`, or
  `Matcher(..., compilation_cache=False)`.
* The traced programs of `Matcher` and `CollectionMatcher` are kept in `programs/` of the same
  folder and follow the same switch (`adamatcher_jax.program_cache`).
"""

from __future__ import annotations

import os
from pathlib import Path

_LISTENING = False
_EVENTS = {"hits": 0, "requests": 0}


def default_dir() -> Path:
    if os.environ.get("ADAMATCHER_JAX_CACHE_DIR"):
        return Path(os.environ["ADAMATCHER_JAX_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "adamatcher-jax" / "jax"


def disabled_by_env() -> bool:
    return os.environ.get("ADAMATCHER_JAX_NO_CACHE", "").strip().lower() not in ("", "0", "false", "no")


def enable(directory: str | os.PathLike | None = None) -> Path | None:
    """Turn on the persistent cache (unless opted out); returns the directory in use, or None."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if disabled_by_env():
        return Path(current) if current else None
    if current and directory is None:
        path = Path(current)  # the user's own setting wins
    else:
        path = Path(directory) if directory is not None else default_dir()
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            return None  # read-only home: run without the cache rather than fail
        jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    _listen()
    return path


def _listen():
    global _LISTENING
    if _LISTENING:
        return
    import jax

    def on_event(name, **_):
        if name == "/jax/compilation_cache/cache_hits":
            _EVENTS["hits"] += 1
        elif name == "/jax/compilation_cache/compile_requests_use_cache":
            _EVENTS["requests"] += 1

    jax.monitoring.register_event_listener(on_event)
    _LISTENING = True


def counts() -> tuple[int, int]:
    """(hits, misses) of the persistent cache seen so far in this process."""
    return _EVENTS["hits"], _EVENTS["requests"] - _EVENTS["hits"]
