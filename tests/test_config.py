"""Presets: valid configs whose sizes grow tiny < small < outdoor; run configs load, typos are refused."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher
from adamatcher_jax.config import PRESETS, small, tiny


def _params(cfg):
    model = nnx.eval_shape(lambda: AdaMatcher(cfg))  # shapes only, no random init
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


def test_presets_are_valid_and_ordered():
    assert set(PRESETS) == {"tiny", "small", "outdoor"}
    n = {name: _params(f()) for name, f in PRESETS.items()}
    assert n["tiny"] < n["small"] < n["outdoor"]
    assert 3 * n["tiny"] < n["small"] < 6 * n["tiny"]  # "about 4x tiny's parameters"
    s = small()
    assert s.d_model == s.block_dims[2] and s.d_fine == s.block_dims[0]
    assert small(max_matches=64).max_matches == 64 and tiny().d_model < s.d_model


def test_every_shipped_run_config_loads_and_a_typo_is_refused(tmp_path):
    from adamatcher_jax.training.loop import load_config

    root = Path(__file__).resolve().parents[1] / "configs"
    names = sorted(p.name for p in root.glob("*.json"))
    assert "photos_tiny.json" in names and "synthetic_tiny.json" in names
    for name in names:
        cfg = load_config(root / name)
        assert set(cfg) == {"model", "optim", "data", "train"}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": {"stpes": 10}}))
    with pytest.raises(KeyError, match=r"bad.json: unknown config key 'train.stpes' \(known in train: .*steps"):
        load_config(bad)
    bad.write_text(json.dumps({"optim": {"gama": 0.5}}))
    with pytest.raises(KeyError, match="'optim.gama'"):
        load_config(bad)
    # optimizer fields a file may leave out can still be set from the command line; free-form sections stay free
    cfg = load_config(None, ["optim.gamma=0.25", "model.overrides.d_model=64", "optim.lr=1", "train.data_parallel=false"])
    assert cfg["optim"]["gamma"] == 0.25 and cfg["model"]["overrides"] == {"d_model": 64} and cfg["optim"]["lr"] == 1
    # a value of the wrong type is refused at once, naming the key and the expected type
    with pytest.raises(ValueError, match=r"'train.steps' must be of type int \(like 1000\), got 'abc'"):
        load_config(None, ["train.steps=abc"])
    bad.write_text(json.dumps({"data": {"size": "256"}}))
    with pytest.raises(ValueError, match="bad.json: config key 'data.size' must be of type int"):
        load_config(bad)
