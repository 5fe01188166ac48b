"""`optim.trainable`: only the named parameters are differentiated and updated; the rest runs as
at inference and keeps its values."""

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher, tiny
from adamatcher_jax.training.checkpoint import Checkpointer
from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
from adamatcher_jax.training.forward import training_loss
from adamatcher_jax.training.loop import train
from adamatcher_jax.training.run_config import load_config
from adamatcher_jax.training.step import OptimConfig, check_trainable, init_state, make_optimizer, make_train_step

from .conftest import DATA, REPO, primitives, require

# the fine module and one BatchNorm of the FPN's 1/2-resolution path (trained, so its statistics move)
TRAINABLE = ("fine_module", "backbone/layer1_outconv2_1")


def _paths(state):
    return {"/".join(map(str, k)): np.asarray(v) for k, v in state.flat_state()}


def _trained(path):
    return any(path == p or path.startswith(p + "/") for p in TRAINABLE)


@pytest.mark.slow
def test_train_updates_only_the_trainable_parameters(tmp_path):
    """Through the config and train.py's loop: after two steps the frozen parameters and the frozen
    BatchNorm statistics are bitwise the initial ones (no weight decay, no batch statistics), the
    trained ones all moved."""
    images = str(require(DATA / "natural"))
    sets = [f'data.images=["{images}"]', "train.steps=2", f"optim.trainable={list(TRAINABLE)}".replace("'", '"')]
    cfg = load_config(REPO / "configs" / "tiny_smoke.json", sets)
    assert cfg.optim.trainable == TRAINABLE
    train(cfg, tmp_path, progress=False)
    tx = make_optimizer(cfg.optim)
    _, init = init_state(AdaMatcher(cfg.model_config(), rngs=nnx.Rngs(cfg.train.seed)), tx)  # the loop's initial model
    state, _, _ = Checkpointer(tmp_path / "checkpoints").restore(init, cfg.to_dict())
    assert int(state.step) == 2
    before, after = _paths(init.params), _paths(state.params)
    moved = {p for p in before if not np.array_equal(before[p], after[p])}
    assert moved == {p for p in before if _trained(p)}, sorted(moved ^ {p for p in before if _trained(p)})[:5]
    rb, ra = _paths(init.rest), _paths(state.rest)
    stats_moved = {p for p in rb if np.asarray(rb[p]).dtype.kind == "f" and not np.array_equal(rb[p], ra[p])}
    assert stats_moved == {"backbone/layer1_outconv2_1/mean", "backbone/layer1_outconv2_1/var"}


def test_frozen_backbone_costs_no_reverse_pass():
    """With only the fine module trained, the step's program holds the forward convolutions and the
    fine module's gradients, not the backbone's (each of which would add two convolutions)."""
    require(DATA / "natural")
    batch = next(batches(SyntheticPairs(list_images(DATA / "natural"), SyntheticConfig(size=256), seed=0), 1, num_threads=1))
    tx = make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0))
    gd, state = init_state(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), tx)
    key = jax.random.key(0)

    def convs(fn):
        return list(primitives(jax.make_jaxpr(fn)(state, batch, key).jaxpr)).count("conv_general_dilated")

    forward = convs(lambda s, b, k: training_loss(nnx.merge(gd, s.params, s.rest), b, k)[0])
    full = convs(make_train_step(gd, tx))
    fine = convs(make_train_step(gd, tx, trainable=("fine_module",)))
    assert full >= 2.5 * forward, (forward, full)  # every conv's input and weight gradients
    assert forward < fine < forward + (full - forward) / 4, (forward, fine, full)


def test_unknown_trainable_prefix_is_a_clear_error():
    _, state = init_state(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), make_optimizer(OptimConfig()))
    check_trainable(state.params, TRAINABLE)  # fine
    with pytest.raises(ValueError, match=r"'fine' matches no parameter \(top-level: backbone, feature_interaction, fine_module"):
        check_trainable(state.params, ("fine",))
    with pytest.raises(ValueError, match=r"'backbone/layer9'.*under 'backbone': backbone/bn1, backbone/conv1"):
        check_trainable(state.params, ("backbone/layer9",))
    with pytest.raises(ValueError, match="optim.trainable"):
        load_config(None, ["optim.trainable=3"])
