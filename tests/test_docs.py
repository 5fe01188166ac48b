"""The documentation names only what exists, and speaks of the project, not of how its work was organised.

Checked in README.md, CHANGELOG.md, every Markdown file under docs/, configs/ and benchmarks/, and the
`_doc` of every config: each Markdown link or image resolves, and each repository path
(`adamatcher_jax/...`, `configs/...`, `benchmarks/...`, `docs/...`, `tests/...`, `notebooks/...`)
is a file or folder of the repository. Paths with placeholders or globs (`RUN`, `{a,b}`, `*`) and
outputs that are not committed (`benchmarks/results/`) are not paths to check.
"""

import json
import re
import subprocess
import sys

import pytest

from .conftest import REPO

TOP = ("adamatcher_jax", "configs", "benchmarks", "docs", "tests", "notebooks")
PATH = re.compile(r"(?<![\w./-])((?:" + "|".join(TOP) + r")/[\w./@+-]*[\w])")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
SKIP = re.compile(r"[*{}<>]|[A-Z]{2,}|benchmarks/results/|\.\.\.")
NUMBERED_WORK = re.compile(r"\b(?:sessions?|issues?|tickets?|sprints?)[ _#-]?\d+|\bsession\b|#\d+\b", re.I)


def _documents():
    docs = [REPO / "README.md", REPO / "CHANGELOG.md", REPO / "CONTRIBUTING.md"]
    for folder in ("docs", "configs", "benchmarks"):
        docs += sorted((REPO / folder).rglob("*.md"))
    return docs


def _config_docs():
    return {p: json.loads(p.read_text()).get("_doc", "") for p in sorted((REPO / "configs").rglob("*.json"))}


def _missing(text, base):
    missing = []
    for target in LINK.findall(text):
        if target.startswith(("http://", "https://", "#", "mailto:")):
            continue
        target = target.split("#")[0]
        if target and not (base / target).exists():
            missing.append(target)
    for m in PATH.finditer(text):
        path, after = m.group(1), text[m.end() : m.end() + 1]
        if SKIP.search(path) or after in "{*<[":  # a pattern, not a path
            continue
        path = path.rstrip(".")
        module = REPO / (path.split(".")[0] + ".py")  # tests/conftest.steps_on_one_pair names a function
        if not (REPO / path).exists() and not module.exists():
            missing.append(path)
    return missing


@pytest.mark.parametrize("doc", _documents(), ids=lambda p: str(p.relative_to(REPO)))
def test_named_paths_exist(doc):
    missing = _missing(doc.read_text(), doc.parent)
    assert not missing, f"{doc.relative_to(REPO)} names paths that do not exist: {sorted(set(missing))}"


@pytest.mark.parametrize("folder", ["configs", "benchmarks"])
def test_folder_readmes_name_existing_files(folder):
    """configs/README.md and benchmarks/README.md name their files without the folder: each
    backticked `*.json` / `*.py` / `folder/` is somewhere below the README."""
    root = REPO / folder
    names = re.findall(r"`([\w./-]+(?:\.json|\.py|/))`", (root / "README.md").read_text())
    assert len(names) > 10

    def found(n):
        return (REPO / n).exists() or (root / n).exists() or any(root.rglob(n.rstrip("/")))

    missing = [n for n in names if not found(n)]
    assert not missing, f"{folder}/README.md names files that do not exist: {missing}"


def test_config_docs_name_existing_paths():
    bad = {str(p.relative_to(REPO)): m for p, d in _config_docs().items() if (m := _missing(d, REPO))}
    assert not bad, bad


def test_the_check_finds_a_missing_path(tmp_path):
    assert _missing("see `configs/no_such_recipe.json` and [x](nope.md)", tmp_path) == ["nope.md", "configs/no_such_recipe.json"]
    assert _missing("`configs/tiny_smoke.json`, `docs/training/{a,b}.jsonl`, benchmarks/results/x.json", tmp_path) == []


def test_no_numbered_work_periods_or_ticket_numbers():
    """README, docs, configs, benchmarks and the package describe the library, its machines (by CPU and
    date) and its results, not the way its development was organised."""
    files = [str(p.relative_to(REPO)) for p in _documents()]
    listed = subprocess.run(
        ["git", "ls-files", "adamatcher_jax", "benchmarks", "configs", "docs", "README.md", "CONTRIBUTING.md", "train.py"],
        cwd=REPO,
        capture_output=True,
        text=True,
    ).stdout.split()
    files += [f for f in listed if f.endswith((".py", ".json", ".md", ".txt"))]
    hits = []
    for f in sorted(set(files)):
        if not (REPO / f).exists():
            continue
        for i, line in enumerate((REPO / f).read_text(errors="replace").splitlines(), 1):
            if NUMBERED_WORK.search(line):
                hits.append(f"{f}:{i}: {line.strip()[:120]}")
    assert not hits, "\n".join(hits[:20])


def test_version_is_one_number_everywhere():
    import importlib.metadata

    import adamatcher_jax

    out = subprocess.run([sys.executable, "-m", "adamatcher_jax.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"adamatcher-jax {adamatcher_jax.__version__}"
    assert importlib.metadata.version("adamatcher-jax") == adamatcher_jax.__version__
    changelog = (REPO / "CHANGELOG.md").read_text()
    assert f"## {adamatcher_jax.__version__} (" in changelog, "CHANGELOG.md has no entry for the current version"
