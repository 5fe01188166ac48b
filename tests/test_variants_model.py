"""Every attention variant and the LoFTR interaction inside the model: two training steps lower
the loss (with the variant's own loss terms), the saved config keeps the choice, inference runs
batched (`match_batch`) and exported."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher, tiny, xla_options
from adamatcher_jax.api import functional
from adamatcher_jax.convert import abstract_model, save_npz

from .conftest import DATA, require, steps_on_one_pair

VARIANTS = [
    ("quadtree", "cfi", {}),
    ("aspan", "cfi", {}),
    # the ablation's baseline row: LoFTR's interaction with one-to-one assignment and the fixed
    # window (here with full attention, which the CFI decoder also runs at inference below)
    ("full", "loftr", {"assignment": "one_to_one", "scale_alignment": False}),
]


# the parameters each attention adds to the official tree (`test_parameters_of_each_variant`)
OWN = {"quadtree": ("level_weights", "merge.bias"), "aspan": ("flow_decoder", "pos_transform", "flow_init"), "full": ()}


@pytest.mark.slow
@pytest.mark.parametrize("attention,interaction,extra", VARIANTS)
def test_variant_trains(attention, interaction, extra):
    cfg = tiny(attention=attention, interaction=interaction, **extra)
    # the loss after one update is below the first (2026-12-24: quadtree 4.60 -> 4.44, aspan 21.7 -> 8.2,
    # loftr 3.97 -> 3.92)
    gd, state, batch, m = steps_on_one_pair(cfg, require(DATA / "natural"), steps=2)
    # and the variant's own parameters received gradients: Adam's first moment is non-zero on each
    adam = [
        x
        for x in jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
        if isinstance(x, optax.ScaleByAdamState)
    ]
    mu = {".".join(map(str, p)): float(np.abs(np.asarray(v.get_value())).max()) for p, v in nnx.to_flat_state(adam[0].mu)}
    own = OWN[attention] + (("feature_interaction.layers.",) if interaction == "loftr" else ())  # all of LoFTR's
    mine = {k: v for k, v in mu.items() if any(n in k for n in own)}
    assert len(adam) == 1 and (mine or not own) and all(v > 0 for v in mine.values()), (
        sorted(mine)[:5],
        [k for k, v in mine.items() if v == 0],
    )
    if interaction == "loftr":
        assert float(m["cas"]) == 0.0, "the LoFTR interaction predicts no co-visibility: no L_cas"
    else:
        assert float(m["cas"]) > 0.0
    if attention == "aspan":
        assert np.isfinite(float(m["flow"])) and float(m["flow"]) > 0.0
    else:
        assert "flow" not in m
    if extra.get("assignment") == "one_to_one":
        # the one-to-one objective ran (only it reports its positives), in direction 0
        assert float(m["matching_direction"]) == 0 and float(m["one_to_one_positives"]) > 0 and float(m["fine_rows"]) > 0
        # inference of the trained ablation: direction 0, only valid finite matches
        trained = nnx.merge(gd, state.params, state.rest)
        trained.eval()
        apply, variables = functional(trained)
        out = xla_options.jit(apply)(variables, jnp.asarray(batch["image0"][0]), jnp.asarray(batch["image1"][0]))
        assert int(out.direction) == 0 and np.isfinite(np.asarray(out.keypoints0)).all()


def test_parameters_of_each_variant():
    """The variants add exactly their own parameters to the official tree."""

    def names(**kw):
        m = abstract_model(tiny(**kw))  # the structure of a model built with nnx.Rngs (test_convert)
        return {".".join(map(str, p)) for p, _ in nnx.to_flat_state(nnx.state(m, nnx.Param))}

    base = names()
    assert names(attention="full") == base
    qt = names(attention="quadtree") - base
    assert qt == {f"feature_interaction.layers{s}.{i}.{n}" for s in (1, 3) for i in (0, 1) for n in ("level_weights", "merge.bias")}
    asp = names(attention="aspan")
    assert {n for n in asp if "flow_decoder" in n} == {
        f"feature_interaction.layers{s}.1.flow_decoder_{j}.kernel" for s in (1, 3) for j in (0, 2)
    }, "flow heads on the cross (span) layers only"
    assert {n.split(".")[1] for n in asp - base} == {"pos_transform", "flow_init", "layers1", "layers3"}
    assert {n for n in base - asp if n.startswith("feature_interaction.layers1.0")} == set(), "self layers stay the official ones"
    la = names(interaction="loftr", attention="aspan")
    assert {n.split(".")[2] for n in la if n.startswith("feature_interaction.transformer.")} == {"pos_transform", "ini_layer", "layers"}
    loftr = names(interaction="loftr")
    assert not any("decoder" in n or "cas_module" in n for n in loftr)
    assert len({n.split(".")[2] for n in loftr if n.startswith("feature_interaction.layers.")}) == 8


@pytest.mark.slow
def test_saved_config_keeps_the_variant_and_batched_and_exported_matching_agree(tmp_path):
    attention, interaction = "quadtree", "cfi"  # the grid variant with its own parameters
    from adamatcher_jax import Matcher
    from adamatcher_jax.export import export_matcher

    # an untrained model: a low proposal threshold so that it proposes matches at all
    model = AdaMatcher(tiny(attention=attention, interaction=interaction, max_matches=64, inference_conf_threshold=0.05), rngs=nnx.Rngs(1))
    model.eval()
    save_npz(model, tmp_path / "m.npz")
    matcher = Matcher.from_weights(tmp_path / "m.npz", compilation_cache=False)
    assert (matcher.model.cfg.attention, matcher.model.cfg.interaction) == (attention, interaction)
    rng = np.random.default_rng(0)
    a = (rng.random((64, 96, 3)) * 255).astype(np.uint8)
    b = np.ascontiguousarray(a[:, ::-1])
    one = matcher.match(a, b, resize=96)
    both = matcher.match_batch([(a, b), (b, a)], resize=96)
    assert len(one) > 0
    np.testing.assert_allclose(both[0].keypoints0, one.keypoints0, atol=1e-3)
    np.testing.assert_allclose(both[0].keypoints1, one.keypoints1, atol=1e-3)
    # exported (jax.export), the program gives the matcher's matches
    exp = export_matcher(matcher.model, (96, 96))
    _, _, p0, p1 = matcher.prepare(a, b, resize=96)
    out = exp.call(p0.image, p1.image, p0.mask, p1.mask, p0.scale, p1.scale)
    v = np.asarray(out["valid"])
    np.testing.assert_allclose(np.asarray(out["keypoints0"])[v], one.keypoints0, atol=1e-3)


@pytest.mark.parametrize("interaction", ["cfi", "loftr"])
def test_aspan_model_saves_and_loads(tmp_path, interaction):
    """An aspan model (layer norms with `affine`, the scalar temperatures) round-trips through
    model.npz with its config, as train.py writes it."""
    from adamatcher_jax.convert import export_official, load_official

    model = AdaMatcher(tiny(attention="aspan", interaction=interaction, aspan_block_order="released"), rngs=nnx.Rngs(2))
    save_npz(model, tmp_path / "m.npz")
    back = load_official(tmp_path / "m.npz")
    assert back.cfg == model.cfg
    a, b = export_official(model), export_official(back)
    assert a.keys() == b.keys() and any(k.endswith("attention.temp") for k in a)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
