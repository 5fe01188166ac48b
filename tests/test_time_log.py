"""The suite's time log (`ADAMATCHER_TEST_TIME_LOG`, tests/conftest.py; CONTRIBUTING.md): one JSON
line per test with its wall time and the JAX events of its process, by function."""

import json
import types

import jax
import jax.numpy as jnp

from . import conftest


def _drive(item):
    """Run the logging hook around a body, as pytest does (a wrapper: one yield)."""
    gen = conftest.pytest_runtest_protocol(item, None)
    next(gen)
    fn = jax.jit(lambda x: jnp.sin(x) * 2 + 1)  # a fresh function: traced, lowered and compiled here
    jax.block_until_ready(fn(jnp.arange(7.0)))
    try:
        gen.send(True)
    except StopIteration as stop:
        return stop.value


def test_each_test_gets_a_line_with_its_jax_events(tmp_path, monkeypatch):
    log = tmp_path / "times.jsonl"
    monkeypatch.setenv(conftest.TIME_LOG_ENV, str(log))
    ours = not conftest._listening  # already listening when the suite itself runs with the log
    conftest.listen_to_jax()
    try:
        for name in ("a", "b"):
            assert _drive(types.SimpleNamespace(nodeid=f"tests/x.py::{name}")) is True  # the result passes through
    finally:
        if ours:
            jax.monitoring.unregister_event_duration_listener(conftest._jax_event)
            conftest._listening = False
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert [x["test"] for x in lines] == ["tests/x.py::a", "tests/x.py::b"]
    for x in lines:
        assert x["wall"] > 0
        count, seconds = x["jax"]["backend_compile"]["jit(<lambda>)"]
        assert count == 1 and seconds > 0  # each test's own events: cleared between tests
        assert x["jax"]["jaxpr_trace"]["<lambda>"][0] == 1


def test_without_the_variable_nothing_is_written(tmp_path, monkeypatch):
    monkeypatch.delenv(conftest.TIME_LOG_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    assert _drive(types.SimpleNamespace(nodeid="tests/x.py::c")) is True
    assert list(tmp_path.iterdir()) == []
