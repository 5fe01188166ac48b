"""The README's code blocks run as written (python and bash blocks; `text` blocks are synopses).

A block preceded by `<!-- readme-test: skip (reason) -->` is not run (installs, hours of
training, a server); the reason is required and such blocks stay few. The README's first command
(the main job) is run without its set-up part, which CI itself performs.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .conftest import REPO, SHARED

README = (REPO / "README.md").read_text()
BLOCK = re.compile(r"(?:<!-- readme-test: skip \((?P<why>.*?)\) -->\n)?```(?P<lang>[a-z]*)\n(?P<code>.*?)\n```", re.S)
BLOCKS = [(m.group("lang"), m.group("code"), m.group("why"), README[: m.start()].count("\n") + 1) for m in BLOCK.finditer(README)]
FIRST_LINE = 3  # the block of the two commands for a fresh machine


def _runnable(lang):
    return [(code, line) for lg, code, why, line in BLOCKS if lg == lang and why is None and line != FIRST_LINE]


@pytest.fixture
def sandbox(tmp_path):
    """A working directory that looks like the repository root (with ../shared beside it) so the
    README's relative paths resolve, while everything the blocks write stays in tmp_path."""
    work = tmp_path / "repo"
    work.mkdir()
    for name in ("adamatcher_jax", "configs", "train.py", "notebooks", "docs"):
        (work / name).symlink_to(REPO / name)
    if SHARED.exists():
        (tmp_path / "shared").symlink_to(SHARED)
    env = dict(os.environ, PATH=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    return work, env


def test_blocks_are_marked():
    assert BLOCKS[0][3] == FIRST_LINE and BLOCKS[0][0] == "bash"
    first = BLOCKS[0][1].splitlines()
    assert len(first) == 2 and "adamatcher-jax match" in first[0] and "pytest" in first[1]
    ci = (REPO / ".ci" / "run").read_text()
    assert first[1] in ci, "`.ci/run` must run the README's test command"
    for lang, _, why, line in BLOCKS:
        assert lang in ("python", "bash", "text"), f"README line {line}: code block without a language ({lang!r})"
        assert why is None or why.strip(), f"README line {line}: a skipped block needs a reason"
    assert sum(why is not None for *_, why, _l in BLOCKS) <= 4
    assert _runnable("python") and _runnable("bash")


@pytest.mark.slow
def test_main_job_command(sandbox):
    work, env = sandbox
    cmd = BLOCKS[0][1].splitlines()[0]
    main_job = cmd.split(" && ")[-1].replace(".venv/bin/", "")
    assert main_job.startswith("adamatcher-jax match ")
    p = subprocess.run(main_job, shell=True, cwd=work, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    z = np.load(work / "matches.npz")
    assert len(z["confidence"]) > 20 and (work / "matches.png").stat().st_size > 10_000
    assert "compiling for" in p.stderr and " matches" in p.stdout


@pytest.mark.slow
def test_python_blocks_run(sandbox):
    work, env = sandbox
    code = "\n\n".join(c for c, _ in _runnable("python"))
    p = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "matches" in p.stdout


def test_bash_blocks_run(sandbox):
    work, env = sandbox
    for code, line in _runnable("bash"):
        p = subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=work, env=env, capture_output=True, text=True)
        assert p.returncode == 0, (f"README line {line}", p.stdout[-2000:], p.stderr[-3000:])
