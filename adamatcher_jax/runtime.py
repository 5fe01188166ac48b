"""Process settings that speed up XLA:CPU and must be in place before the process starts.

**Huge pages for large buffers.** XLA:CPU allocates every execution's output and temporary
buffers afresh, and glibc serves allocations of more than a few MB by new `mmap` regions, so each
run touches its [L0, L1] score matrices (164 MB each at 640x640) page by page for the first time.
Where the kernel's transparent huge pages are in `madvise` mode (Debian's and Ubuntu's default)
every 4 kB page is then a page fault: on a 2-core AMD EPYC VM (2026-12-24) writing one such matrix
took 108 ms (40 000 faults) instead of 15 ms with huge pages, and the bundled model's forward pass
at 640x640 790 ms instead of 480 ms (docs/PERFORMANCE.md). glibc's tunable
`glibc.malloc.hugetlb=1` (glibc >= 2.35) makes malloc ask for huge pages for those regions; glibc
reads it only at process start (`GLIBC_TUNABLES`), so a process that is already running cannot
switch it on.

* `adamatcher-jax` and `train.py` restart themselves once with the tunable where it helps
  (`restart_with_huge_pages`): Linux, glibc >= 2.35, transparent huge pages in `madvise` mode
  (`always` already gives huge pages; `never` none), the tunable not already set. Opt out with
  `ADAMATCHER_JAX_HUGE_PAGES=0`.
* In a notebook or your own program: start Python with
  `GLIBC_TUNABLES=glibc.malloc.hugetlb=1` in the environment; `huge_pages()` says whether the
  running process has them.

Only memory placement changes: every result is bitwise the same.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

TUNABLE = "glibc.malloc.hugetlb"
SETTING = f"{TUNABLE}=1"
OPT_OUT = "ADAMATCHER_JAX_HUGE_PAGES"  # "0" / "false" / "no" / "off": leave malloc as it is
RESTARTED = "ADAMATCHER_JAX_RESTARTED"  # set in the restarted process (never restart twice)
THP_ENABLED = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def opted_out(env=None) -> bool:
    env = os.environ if env is None else env
    return env.get(OPT_OUT, "").strip().lower() in ("0", "false", "no", "off")


def thp_mode(path: Path = THP_ENABLED) -> str | None:
    """The kernel's transparent-huge-page mode ('always', 'madvise', 'never'), None if unknown."""
    try:
        text = path.read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else None


def glibc_version() -> tuple[int, int] | None:
    """(major, minor) of the C library if it is glibc, else None."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()
        major, minor = version.split(".")[:2]
        return (int(major), int(minor)) if name == "glibc" else None
    except (AttributeError, ValueError, OSError):
        return None


def _tunable_value(env) -> str | None:
    values = [item.split("=", 1) for item in env.get("GLIBC_TUNABLES", "").split(":")]
    return next((v[1] if len(v) > 1 else "" for v in values if v[0] == TUNABLE), None)


def tunable_set(env=None) -> bool:
    """Whether `GLIBC_TUNABLES` of `env` (default: this process's) sets the huge-page tunable (any value)."""
    return _tunable_value(os.environ if env is None else env) is not None


def huge_pages_help(env=None, *, mode: str | None = None, glibc: tuple[int, int] | None = None) -> bool:
    """Whether starting with the tunable would give malloc's large regions huge pages they do not get now."""
    env = os.environ if env is None else env
    mode = thp_mode() if mode is None else mode
    glibc = glibc_version() if glibc is None else glibc
    return sys.platform.startswith("linux") and glibc is not None and glibc >= (2, 35) and mode == "madvise" and not tunable_set(env)


def huge_pages() -> str:
    """How this process's large allocations are backed: 'on' (the tunable was set at start),
    'always' (the kernel gives huge pages to every large mapping), or 'off (...)' with the reason."""
    mode, value, glibc = thp_mode(), _tunable_value(os.environ), glibc_version()
    if mode == "always":
        return "always"
    if value is not None:
        if value not in ("1", "2"):
            return f"off ({TUNABLE}={value} in GLIBC_TUNABLES)"
        return "on" if mode == "madvise" else f"off (transparent huge pages: {mode or 'unknown'})"
    if glibc is None or glibc < (2, 35):
        return "off (needs glibc >= 2.35)"
    if mode != "madvise":
        return f"off (transparent huge pages: {mode or 'unknown'})"
    return f"off (start the process with GLIBC_TUNABLES={SETTING})"


def with_huge_pages(env) -> dict:
    """A copy of `env` whose GLIBC_TUNABLES also sets the huge-page tunable (others kept)."""
    env = dict(env)
    if not tunable_set(env):
        old = env.get("GLIBC_TUNABLES", "")
        env["GLIBC_TUNABLES"] = f"{old}:{SETTING}" if old else SETTING
    return env


def restart_with_huge_pages() -> None:
    """Replace this process by the same command (`sys.orig_argv`: the interpreter's options and the
    program's arguments) started with the tunable, where it helps and the user did not opt out;
    returns (doing nothing) otherwise, or if the restart cannot be made. Call it first thing in a
    program's entry point, before anything else has run: the new process starts from the
    beginning (same PID, same arguments, same standard streams)."""
    if opted_out() or os.environ.get(RESTARTED) or not huge_pages_help() or not sys.executable:
        return
    env = with_huge_pages(os.environ)
    env[RESTARTED] = "1"
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # closed or missing streams: nothing was written yet
            stream.flush()
    try:
        os.execve(sys.executable, sys.orig_argv, env)
    except (OSError, TypeError, ValueError):  # no executable to restart (embedded interpreter, ...)
        return
