"""Huge pages for XLA:CPU's large buffers: the tunable's environment handling, when a restart helps,
and that `adamatcher-jax` and `train.py` restart once with it (adamatcher_jax/runtime.py)."""

import os
import subprocess
import sys

import pytest

from adamatcher_jax import runtime

from .conftest import REPO

# whether the commands restart on this machine (from an environment without the tunable)
HELPS = runtime.huge_pages_help({k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"})


def test_the_tunable_is_added_to_the_others_once():
    assert runtime.with_huge_pages({})["GLIBC_TUNABLES"] == "glibc.malloc.hugetlb=1"
    env = runtime.with_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2", "PATH": "/bin"})
    assert env == {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1", "PATH": "/bin"}
    assert runtime.with_huge_pages(env) == env  # idempotent
    # a value the user chose is kept (0 included: their choice)
    assert runtime.with_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) == {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}
    assert runtime.tunable_set({"GLIBC_TUNABLES": "a.b=1:glibc.malloc.hugetlb=2"})
    assert runtime.tunable_set({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"})  # set (to off): the user's choice
    assert not runtime.tunable_set({"GLIBC_TUNABLES": "glibc.malloc.hugetlbx=1"}) and not runtime.tunable_set({})


@pytest.mark.parametrize(
    "mode,glibc,env,expected",
    [
        ("madvise", (2, 36), {}, True),
        ("always", (2, 36), {}, False),  # the kernel already backs large mappings with huge pages
        ("never", (2, 36), {}, False),
        ("", (2, 36), {}, False),  # no /sys entry: nothing known
        ("madvise", (2, 31), {}, False),  # glibc without the tunable
        ("madvise", (2, 36), {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, False),  # already on
    ],
)
def test_when_a_restart_helps(mode, glibc, env, expected):
    if not sys.platform.startswith("linux"):
        expected = False
    assert runtime.huge_pages_help(env, mode=mode, glibc=glibc) is expected


def test_a_tunable_set_to_off_is_reported_off(monkeypatch):
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=0")
    assert runtime.huge_pages() != "on"
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=1")
    assert runtime.huge_pages() in ("on", "always") or runtime.huge_pages().startswith("off (transparent")


def test_thp_mode_reads_the_bracketed_word(tmp_path):
    f = tmp_path / "enabled"
    f.write_text("always [madvise] never\n")
    assert runtime.thp_mode(f) == "madvise"
    f.write_text("[always] madvise never\n")
    assert runtime.thp_mode(f) == "always"
    f.write_text("garbage\n")
    assert runtime.thp_mode(f) is None
    assert runtime.thp_mode(tmp_path / "missing") is None


def _starts(tmp_path, cmd, **env_extra):
    """Run `cmd` with a sitecustomize that records every interpreter start's (tunables, marker)."""
    log = tmp_path / "starts.log"
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(
        "import os, sys\n"
        f"with open({str(log)!r}, 'a') as f:\n"
        "    f.write(repr((os.environ.get('GLIBC_TUNABLES'), os.environ.get('ADAMATCHER_JAX_RESTARTED'), sys.orig_argv[1:])) + '\\n')\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", runtime.RESTARTED, runtime.OPT_OUT)}
    env.update(PYTHONPATH=os.pathsep.join([str(site), str(REPO)]), **env_extra)
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    starts = [eval(line) for line in log.read_text().splitlines()]  # noqa: S307 -- our own repr
    assert all(s[2] == starts[0][2] for s in starts), starts  # the same interpreter options and arguments
    return [s[:2] for s in starts], r.stdout


@pytest.mark.skipif(not HELPS, reason="huge pages would not help on this machine (needs Linux, glibc >= 2.35, THP 'madvise')")
@pytest.mark.parametrize(
    "cmd",
    [
        [sys.executable, "-u", "-m", "adamatcher_jax.cli", "--version"],
        [sys.executable, os.path.join(os.path.dirname(sys.executable), "adamatcher-jax"), "--version"],
        [sys.executable, "train.py", "--config", "configs/tiny_smoke.json", "--out", "x", "--print-config"],
    ],
    ids=["cli", "console-script", "train"],
)
def test_the_commands_restart_once_with_huge_pages(tmp_path, cmd):
    starts, out = _starts(tmp_path, cmd)
    assert starts == [(None, None), ("glibc.malloc.hugetlb=1", "1")], starts
    assert out.strip()  # the restarted process did the work (version / config printed once)
    assert out.count("adamatcher-jax") <= 1 and out.count('"model"') <= 1
    # the user's tunables are kept; the opt-out leaves the process alone
    (tmp_path / "a").mkdir()
    starts, _ = _starts(tmp_path / "a", cmd, GLIBC_TUNABLES="glibc.malloc.arena_max=2")
    assert starts[-1] == ("glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1", "1"), starts
    (tmp_path / "b").mkdir()
    starts, _ = _starts(tmp_path / "b", cmd, ADAMATCHER_JAX_HUGE_PAGES="0")
    assert starts == [(None, None)], starts


def test_a_call_from_python_never_restarts(monkeypatch, capsys):
    """`cli.main(...)` from a program (tests, notebooks) must not replace that process; only the
    command's entry point (`cli.entry`, the console script and `python -m`) restarts."""
    from adamatcher_jax import cli

    calls = []
    monkeypatch.setattr(runtime, "restart_with_huge_pages", lambda: calls.append(1))
    monkeypatch.setattr(sys, "argv", ["adamatcher-jax", "--version"])
    for call in (lambda: cli.main(["--version"]), cli.main):
        with pytest.raises(SystemExit):
            call()
    assert calls == []
    with pytest.raises(SystemExit):  # the console script's entry point restarts first
        cli.entry()
    assert calls == [1]
    assert "adamatcher-jax" in capsys.readouterr().out
