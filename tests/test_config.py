"""Presets: valid configs whose sizes grow tiny < small < outdoor; run configs load, typos are refused."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax.config import PRESETS, AdaMatcherConfig, small, tiny
from adamatcher_jax.convert import abstract_model

from .conftest import REPO


def _params(cfg):
    model = abstract_model(cfg)  # shapes only, no random init
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


def test_presets_are_valid_and_ordered():
    assert set(PRESETS) == {"tiny", "small", "outdoor"}
    n = {name: _params(f()) for name, f in PRESETS.items()}
    assert n["tiny"] < n["small"] < n["outdoor"]
    assert 3 * n["tiny"] < n["small"] < 6 * n["tiny"]  # "about 4x tiny's parameters"
    s = small()
    assert s.d_model == s.block_dims[2] and s.d_fine == s.block_dims[0]
    assert small(max_matches=64).max_matches == 64 and tiny().d_model < s.d_model


# the bundled model's training chain, in order (docs/MODEL_CARD.md)
BUNDLED_CHAIN = [
    "01_synthetic_natural_256.json",
    "02_photos_256_lr5e-4.json",
    "03_photos_256_lr3e-4.json",
    "04_restart_256_seed4.json",
    "05_restart_256_seed5.json",
    "06_finetune_384.json",
    "07_finetune_512.json",
]


def test_every_shipped_run_config_loads_and_a_typo_is_refused(tmp_path):
    from adamatcher_jax.training.run_config import RunConfig, load_config

    root = Path(__file__).resolve().parents[1] / "configs"
    names = sorted(str(p.relative_to(root)) for p in root.rglob("*.json"))
    assert "experiments/photos_lr2e-3_256.json" in names and "synthetic_tiny.json" in names
    assert [n for n in names if n.startswith("bundled/")] == [f"bundled/{n}" for n in BUNDLED_CHAIN]
    for name in names:
        cfg = load_config(root / name)
        assert isinstance(cfg, RunConfig) and set(cfg.to_dict()) == {"model", "optim", "data", "train"}
        assert RunConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # the saved JSON round-trips
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": {"stpes": 10}}))
    with pytest.raises(KeyError, match=r"bad.json: unknown config key 'train.stpes' \(known in train: .*steps"):
        load_config(bad)
    bad.write_text(json.dumps({"optim": {"gama": 0.5}}))
    with pytest.raises(KeyError, match="'optim.gama'"):
        load_config(bad)
    # optimizer fields a file may leave out can still be set from the command line; free-form sections stay free
    cfg = load_config(None, ["optim.gamma=0.25", "model.overrides.d_model=64", "optim.lr=1", "train.data_parallel=false"])
    assert cfg.optim.gamma == 0.25 and cfg.model.overrides == {"d_model": 64} and cfg.optim.lr == 1.0
    assert cfg.train.data_parallel is False and isinstance(cfg.optim.lr, float)
    # a value of the wrong type is refused at once, naming the key and the expected type
    with pytest.raises(ValueError, match=r"'train.steps' must be of type int \(like 1000\), got 'abc'"):
        load_config(None, ["train.steps=abc"])
    bad.write_text(json.dumps({"data": {"size": "256"}}))
    with pytest.raises(ValueError, match="bad.json: config key 'data.size' must be of type int"):
        load_config(bad)


def test_run_config_is_typed_frozen_and_checks_nested_keys():
    import dataclasses

    from adamatcher_jax.training.run_config import RunConfig, load_config
    from adamatcher_jax.training.step import OptimConfig

    cfg = load_config(None, ['data.images="/x"', "data.image_size=[128, 96]", "optim.milestones=[10, 20]"])
    assert cfg.data.images == "/x" and cfg.data.image_size == (128, 96) and cfg.optim.milestones == (10, 20)
    assert isinstance(cfg.optim, OptimConfig)  # the optimizer section is what make_optimizer takes
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.train.steps = 3  # type: ignore[misc]
    assert cfg.override(["train.steps=3"]).train.steps == 3 and cfg.train.steps == 1000  # a new config
    # keys inside free-form dicts are checked against what they configure
    with pytest.raises(KeyError, match=r"unknown config key 'model.overrides.d_modle' \(known in model.overrides: .*d_model"):
        load_config(None, ["model.overrides.d_modle=64"])
    with pytest.raises(ValueError, match="'model.overrides.d_model' must be of type int"):
        load_config(None, ['model.overrides.d_model="64"'])
    with pytest.raises(KeyError, match="unknown config key 'data.val.scene_inf'"):
        load_config(None, ['data.val={"scene_inf": "a.npz"}'])
    assert load_config(None, ['data.val={"scene_info": "a.npz"}']).data.validation().scene_info == "a.npz"
    # closed choices, "auto"-or-bool switches, positive counts
    with pytest.raises(ValueError, match="'train.parallel' must be one of 'shard_map', 'pmap', got 'gspmd'"):
        load_config(None, ["train.parallel=gspmd"])
    with pytest.raises(ValueError, match="'model.preset' must be one of 'outdoor', 'small', 'tiny', got 'huge'"):
        load_config(None, ["model.preset=huge"])
    with pytest.raises(ValueError, match="'train.tensorboard' must be true, false or 'auto'"):
        load_config(None, ["train.tensorboard=yes"])
    with pytest.raises(ValueError, match="'train.batch_size' must be >= 1"):
        load_config(None, ["train.batch_size=0"])
    with pytest.raises(KeyError, match="unknown config section 'trian'"):
        load_config(None, ["trian.steps=3"])
    with pytest.raises(KeyError, match="unknown config key 'extra' \\(known in the top level"):
        RunConfig.from_dict({"extra": {}})
    with pytest.raises(ValueError, match="must look like section.key=value"):
        load_config(None, ["train.steps"])
    from adamatcher_jax.config import tiny

    assert RunConfig.from_dict({}) == RunConfig() and RunConfig().model_config() == tiny()


def test_attention_and_interaction_choices_are_checked_and_reach_the_model():
    from adamatcher_jax.training.run_config import load_config

    cfg = load_config(REPO / "configs" / "experiments" / "attention_quadtree_256.json", ["model.overrides.quadtree_topk=[4,2]"])
    mc = cfg.model_config()
    assert (mc.attention, mc.quadtree_topk, mc.interaction) == ("quadtree", (4, 2), "cfi")
    assert mc.attention_options.quadtree_topk == (4, 2)
    assert AdaMatcherConfig.from_dict(json.loads(mc.to_json())) == mc  # a saved config keeps the choice
    loftr = load_config(REPO / "configs" / "experiments" / "attention_loftr_256.json").model_config()
    assert (loftr.attention, loftr.interaction) == ("linear", "loftr")
    for bad, msg in (
        ({"attention": "softmax"}, "attention must be"),
        ({"interaction": "superglue"}, "interaction must be"),
        ({"quadtree_topk": ()}, "quadtree_topk"),
        ({"aspan_coarsest": (0, 26)}, "aspan_coarsest"),
        ({"aspan_block_order": "raster"}, "aspan_block_order"),
    ):
        with pytest.raises(ValueError, match=msg):
            tiny(**bad)
    # a saved config of the earlier, different 'aspan' layers is refused by name
    old = {**json.loads(tiny(attention="aspan").to_json()), "aspan_pool": 4, "aspan_group": 2}
    with pytest.raises(ValueError, match="earlier 'aspan' attention"):
        AdaMatcherConfig.from_dict(old)
