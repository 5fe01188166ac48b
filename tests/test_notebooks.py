"""Every notebook runs top to bottom on CPU (fresh process, no network) and is in sync with its
plain-text source; a cell that raises fails the test with the cell number."""

import json
import os
import subprocess
import sys

import pytest

from .conftest import DATA, REPO, require

NB = REPO / "notebooks"
NOTEBOOKS = sorted(p.name for p in NB.glob("[0-9][0-9]_*.ipynb"))

RUNNER = """
import json, sys, traceback
nb = json.load(open(sys.argv[1]))
ns = {"__name__": "__main__"}
for i, cell in enumerate(nb["cells"]):
    if cell["cell_type"] != "code":
        continue
    try:
        exec(compile("".join(cell["source"]), f"{sys.argv[1]}:cell{i}", "exec"), ns)
    except Exception:
        traceback.print_exc()
        print(f"NOTEBOOK CELL {i} FAILED", file=sys.stderr)
        sys.exit(1)
"""


def test_notebooks_in_sync_and_stripped():
    assert len(NOTEBOOKS) == 4
    p = subprocess.run([sys.executable, str(NB / "sync.py"), "--check"], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout
    for name in NOTEBOOKS:
        nb = json.loads((NB / name).read_text())
        first = nb["cells"][0]
        assert first["cell_type"] == "markdown" and "What this shows" in "".join(first["source"])
        assert all(not c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code")


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, tmp_path):
    require(DATA)
    env = dict(os.environ, ADAMATCHER_REPO=str(REPO), PYTHONPATH=os.pathsep.join([str(NB), str(REPO)]), MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, "-c", RUNNER, str(NB / name)], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-4000:])
    assert any(tmp_path.glob("*.png")), "the notebook wrote no picture"
