#!/usr/bin/env python3
"""Pair the plain-text notebook sources (`NN_name.py`, percent format) with `.ipynb` files.

    python notebooks/sync.py          # write every .ipynb from its .py (outputs empty)
    python notebooks/sync.py --check  # exit 1 if an .ipynb is missing, stale or holds outputs

The .py file is the source of truth (reviewable diffs); the .ipynb is what Jupyter opens.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def cells_of(text: str) -> list[dict]:
    cells, kind, lines = [], None, []

    def flush():
        if kind is None:
            return
        body = "\n".join(lines).strip("\n")
        if kind == "markdown":
            body = "\n".join(x[2:] if x.startswith("# ") else x.lstrip("#") for x in body.splitlines())
        src = [x + "\n" for x in body.splitlines()]
        if src:
            src[-1] = src[-1].rstrip("\n")
        cell = {"cell_type": kind, "metadata": {}, "source": src}
        if kind == "code":
            cell.update(execution_count=None, outputs=[])
        cells.append(cell)

    for line in text.splitlines():
        if line.startswith("# %%"):
            flush()
            kind, lines = ("markdown" if "[markdown]" in line else "code"), []
        else:
            lines.append(line)
    flush()
    return cells


def notebook(py: Path) -> dict:
    return {
        "cells": cells_of(py.read_text()),
        "metadata": {
            "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
            "language_info": {"name": "python"},
        },
        "nbformat": 4,
        "nbformat_minor": 5,
    }


def sources() -> list[Path]:
    return sorted(p for p in HERE.glob("[0-9][0-9]_*.py"))


def main(argv) -> int:
    check = "--check" in argv
    bad = []
    for py in sources():
        nb = py.with_suffix(".ipynb")
        want = json.dumps(notebook(py), indent=1) + "\n"
        if check:
            if not nb.exists() or nb.read_text() != want:
                bad.append(nb.name)
        else:
            nb.write_text(want)
    if bad:
        print("stale or missing notebooks (run python notebooks/sync.py):", ", ".join(bad))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
