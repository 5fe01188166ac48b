"""Checkpoint conversion: round trip, clear errors for missing / unexpected / mis-shaped keys."""

import importlib.util

import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import convert
from adamatcher_jax.config import AdaMatcherConfig, tiny
from adamatcher_jax.nn.model import AdaMatcher

from .conftest import REFERENCE, require


def test_round_trip_official_weights(tmp_path):
    sd = convert.read_state_dict(require(REFERENCE / "weights.npz"))
    assert len(sd) == 250
    model = convert.load_official(REFERENCE / "weights.npz")
    exported = convert.export_official(model)
    assert set(exported) == set(sd)
    for k in sd:
        if not k.endswith("num_batches_tracked"):
            np.testing.assert_array_equal(exported[k].astype(sd[k].dtype), sd[k])
    path = tmp_path / "again.npz"
    convert.save_npz(model, path)
    again = convert.load_official(path)
    a = nnx.to_flat_state(nnx.state(model))
    b = dict(nnx.to_flat_state(nnx.state(again)))
    for p, v in a:
        np.testing.assert_array_equal(np.asarray(v.get_value()), np.asarray(b[p].get_value()))
    n_params = sum(int(np.prod(v.shape)) for p, v in a if isinstance(v, nnx.Param))
    assert n_params == 10_910_450  # spec section 19


def test_models_of_one_config_share_the_traced_structure_but_no_state(tmp_path, monkeypatch):
    """Loading twice traces the architecture once (`convert.abstract_model`'s cache) and gives two
    models whose variables are distinct objects: changing one leaves the other as loaded."""
    import jax

    convert._abstract_split.cache_clear()
    traces = []
    eval_shape = nnx.eval_shape
    monkeypatch.setattr(nnx, "eval_shape", lambda f: traces.append(1) or eval_shape(f))
    cfg = tiny()
    path = tmp_path / "tiny.npz"
    convert.save_npz(AdaMatcher(cfg, rngs=nnx.Rngs(0)), path)
    a, b = convert.load_official(path), convert.load_official(path)
    assert len(traces) == 1
    va, vb = (dict(nnx.to_flat_state(nnx.state(m))) for m in (a, b))
    assert set(va) == set(vb) and all(va[k] is not vb[k] for k in va)
    key = next(k for k in va if isinstance(va[k], nnx.Param))
    before = np.asarray(vb[key].get_value()).copy()
    va[key].set_value(va[key].get_value() + 1.0)
    np.testing.assert_array_equal(np.asarray(dict(nnx.to_flat_state(nnx.state(b)))[key].get_value()), before)
    abstract = dict(nnx.to_flat_state(nnx.state(convert.abstract_model(cfg))))
    assert all(isinstance(v.get_value(), jax.ShapeDtypeStruct) for v in abstract.values()), "the cached structure holds shapes only"
    listed = convert.abstract_model(tiny(block_dims=[16, 24, 32]))  # unhashable fields: no cache, same model
    assert {k: v.shape for k, v in nnx.to_flat_state(nnx.state(listed))} == {k: v.shape for k, v in abstract.items()}


@pytest.mark.parametrize(
    "kw",
    [{}, {"attention": "quadtree"}, {"attention": "aspan"}, {"interaction": "loftr"}, {"interaction": "loftr", "attention": "aspan"}],
    ids=["official", "quadtree", "aspan", "loftr", "loftr_aspan"],
)
def test_abstract_model_has_the_structure_of_a_model_built_with_rngs(kw):
    """`abstract_model` traces the architecture with a key source that keeps no counter: the
    graph (modules, static fields, variable types) and every variable's shape and dtype are those
    of the model built with `nnx.Rngs`, for the official architecture and each variant."""
    cfg = tiny(**kw)
    graphdef, state = convert._abstract_split(cfg)
    ref_graphdef, ref_state = nnx.split(nnx.eval_shape(lambda: AdaMatcher(cfg, rngs=nnx.Rngs(0))))
    assert graphdef == ref_graphdef
    shapes = {p: (v.get_value().shape, v.get_value().dtype, type(v)) for p, v in nnx.to_flat_state(state)}
    assert shapes == {p: (v.get_value().shape, v.get_value().dtype, type(v)) for p, v in nnx.to_flat_state(ref_state)}


def test_prefixes_are_stripped():
    model = AdaMatcher(tiny(), rngs=nnx.Rngs(0))
    sd = {"matcher." + k: v for k, v in convert.export_official(model).items()}
    convert.load_official_into(AdaMatcher(tiny(), rngs=nnx.Rngs(1)), sd)


def test_errors_list_the_keys():
    model = AdaMatcher(tiny(), rngs=nnx.Rngs(0))
    sd = convert.export_official(model)
    del sd["fine_module.down_proj.weight"]
    sd["backbone.extra.weight"] = np.zeros(3, np.float32)
    sd["backbone.conv1.weight"] = np.zeros((8, 3, 7, 7), np.float32)
    with pytest.raises(convert.CheckpointError) as e:
        convert.load_official_into(AdaMatcher(tiny(), rngs=nnx.Rngs(1)), sd, source="my.npz")
    msg = str(e.value)
    assert "my.npz" in msg and "fine_module.down_proj.weight" in msg
    assert "backbone.extra.weight" in msg and "backbone.conv1.weight: checkpoint (8, 3, 7, 7)" in msg


def test_wrong_architecture_official_into_tiny():
    with pytest.raises(convert.CheckpointError, match="wrong shapes"):
        convert.load_official(require(REFERENCE / "weights.npz"), tiny())


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        convert.read_state_dict(tmp_path / "nope.npz")
    with pytest.raises(IsADirectoryError):
        convert.read_state_dict(tmp_path)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(convert.CheckpointError, match="cannot read"):
        convert.read_state_dict(bad)
    with pytest.raises(convert.CheckpointError, match="unsupported weights format"):
        convert.read_state_dict(_touch(tmp_path / "w.bin"))


def _touch(p):
    p.write_bytes(b"")
    return p


@pytest.mark.skipif(importlib.util.find_spec("torch") is not None, reason="torch is installed")
def test_ckpt_without_torch_explains(tmp_path):
    with pytest.raises(ImportError, match="needs PyTorch"):
        convert.read_state_dict(_touch(tmp_path / "model.ckpt"))


def test_saved_config_selects_the_architecture(tmp_path):
    model = AdaMatcher(tiny(max_matches=64), rngs=nnx.Rngs(3))
    path = tmp_path / "tiny.npz"
    convert.save_npz(model, path)
    again = convert.load_official(path)  # no cfg: the file's config (a tiny network) is used
    assert again.cfg == model.cfg
    (tmp_path / "run").mkdir()
    convert.save_npz(model, tmp_path / "run" / "model.npz")
    assert convert.load_official(tmp_path / "run").cfg == model.cfg  # a train.py run directory
    runtime = convert.load_official(path, AdaMatcherConfig(max_matches=128))  # runtime fields from the caller
    assert runtime.cfg.block_dims == model.cfg.block_dims and runtime.cfg.max_matches == 128
    a = dict(nnx.to_flat_state(nnx.state(model)))
    for p, v in nnx.to_flat_state(nnx.state(again)):
        np.testing.assert_array_equal(np.asarray(v.get_value()), np.asarray(a[p].get_value()))


def test_saved_config_keeps_what_the_caller_asks_for(tmp_path):
    """A .npz with its config: the caller's fields (runtime fields of cfg, non-default fields of
    cfg, overrides) win over the saved ones, and `log` is told which; unknown fields are refused."""
    path = tmp_path / "m.npz"
    convert.save_npz(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), path)
    plain = convert.load_official(path)
    assert plain.cfg == tiny()  # the saved architecture, not the default outdoor one
    said = []
    m = convert.load_official(
        path, AdaMatcherConfig(max_matches=77, inference_conf_threshold=0.3), overrides={"assignment": "one_to_one"}, log=said.append
    )
    assert (m.cfg.max_matches, m.cfg.inference_conf_threshold, m.cfg.assignment) == (77, 0.3, "one_to_one")
    assert m.cfg.d_model == tiny().d_model
    assert len(said) == 1 and "assignment='one_to_one' (saved 'adaptive')" in said[0] and "max_matches=77" in said[0]
    with pytest.raises(ValueError, match="unknown model config field 'assignmnet'"):
        convert.load_official(path, overrides={"assignmnet": "one_to_one"})


def test_convert_sets_config_fields(tmp_path, capsys):
    from adamatcher_jax.cli import main

    src = tmp_path / "m.npz"
    convert.save_npz(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), src)
    out = tmp_path / "tuned.npz"
    assert main(["convert", str(src), str(out), "--set", "inference_conf_threshold=0.25", "--set", "assignment=one_to_one"]) == 0
    assert "inference_conf_threshold=0.25 (saved 0.5)" in capsys.readouterr().err
    m = convert.load_official(out)
    assert (m.cfg.inference_conf_threshold, m.cfg.assignment, m.cfg.d_model) == (0.25, "one_to_one", tiny().d_model)
    assert main(["convert", str(src), str(out), "--set", "thresold=0.2"]) == 2
    assert "unknown model config field 'thresold'" in capsys.readouterr().err
