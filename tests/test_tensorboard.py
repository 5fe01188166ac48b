"""TensorBoard scalars of the training loop (tensorboard's own writer; no TensorFlow)."""

import pytest

from adamatcher_jax.training import tensorboard as tbm

pytest.importorskip("tensorboard")


def _read(log_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(log_dir))
    ea.Reload()
    return {tag: [(e.step, e.value) for e in ea.Scalars(tag)] for tag in ea.Tags()["scalars"]}


def test_scalars_round_trip(tmp_path):
    w = tbm.open_writer("auto", tmp_path / "tb", log=lambda *a: None)
    w.scalars(1, {"loss": 2.5, "flag": True, "name": "x", "steps_per_s": 3}, prefix="train/")
    w.scalars(2, {"loss": 1.25}, prefix="train/")
    w.close()
    got = _read(tmp_path / "tb")
    assert got == {"train/loss": [(1, 2.5), (2, 1.25)], "train/steps_per_s": [(1, 3.0)]}  # bools / strings skipped


def test_modes(tmp_path, monkeypatch):
    assert tbm.open_writer(False, tmp_path) is None
    with pytest.raises(ValueError, match="train.tensorboard must be 'auto', true or false"):
        tbm.open_writer("yes", tmp_path)
    monkeypatch.setattr(tbm, "available", lambda: False)
    assert tbm.open_writer("auto", tmp_path) is None  # silently off without the package
    with pytest.raises(ImportError, match=r"pip install 'adamatcher-jax\[tensorboard\]'"):
        tbm.open_writer(True, tmp_path)
