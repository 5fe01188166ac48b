"""The guard around the shared fixtures: a missing folder skips (or, when asked, fails) loudly."""

from types import SimpleNamespace

import pytest

from . import conftest


def test_missing_fixture_skips_by_default_and_fails_when_required(tmp_path, monkeypatch):
    missing = tmp_path / "nowhere" / "weights.npz"
    monkeypatch.delenv(conftest.STRICT_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match="nowhere"):
        conftest.require(missing)
    monkeypatch.setenv(conftest.STRICT_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match=conftest.STRICT_ENV):
        conftest.require(missing)
    monkeypatch.setenv(conftest.STRICT_ENV, "0")
    with pytest.raises(pytest.skip.Exception):
        conftest.require(missing)
    present = tmp_path / "here.npz"
    present.write_bytes(b"")
    assert conftest.require(present) == present


def test_summary_counts_only_fixture_skips():
    lines = []
    reporter = SimpleNamespace(
        stats={
            "skipped": [
                SimpleNamespace(longrepr=("f.py", 1, f"Skipped: /x not present ({conftest.MISSING_REASON})")),
                SimpleNamespace(longrepr=("f.py", 2, f"Skipped: /y not present ({conftest.MISSING_REASON})")),
                SimpleNamespace(longrepr=("f.py", 3, "Skipped: torch not installed")),
            ]
        },
        write_line=lambda s, **kw: lines.append(s),
    )
    conftest.pytest_terminal_summary(reporter)
    assert len(lines) == 1 and lines[0].startswith("WARNING: 2 test(s) skipped")
    reporter.stats = {"skipped": reporter.stats["skipped"][2:]}
    lines.clear()
    conftest.pytest_terminal_summary(reporter)
    assert lines == []
    assert str(conftest.SHARED) in conftest.pytest_report_header(None)
