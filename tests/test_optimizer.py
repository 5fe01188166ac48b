"""The optimizer recipes against a NumPy reference of the released training loop, written here from
the documented algorithms of torch.optim.AdamW, torch.nn.utils.clip_grad_norm_, torch's
MultiStepLR (stepped once per epoch) and the Lightning module's linear warm-up in `optimizer_step`
(the LoFTR code AdaMatcher inherits). The reference is a state machine, as the original: the group
lr is set by the warm-up while step < W, multiplied by gamma when an epoch ending at a milestone
ends, and otherwise left as it is."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from adamatcher_jax.training.run_config import load_config
from adamatcher_jax.training.step import OptimConfig, learning_rate, make_optimizer

from .conftest import REPO


def reference(params: dict, grads: list[dict], cfg: OptimConfig):
    """torch + Lightning, float64: returns the parameters after each step and the lr used."""
    p = {k: np.array(v, np.float64) for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(x) for k, x in p.items()}
    group_lr = cfg.lr  # MultiStepLR's constructor: initial_lr
    base = cfg.warmup_ratio * cfg.lr
    out, lrs = [], []
    for k, g in enumerate(grads):
        g = {n: np.array(x, np.float64) for n, x in g.items()}
        # Lightning optimizer_step: linear warm-up while global_step < W
        if k < cfg.warmup_steps:
            group_lr = base + (k / cfg.warmup_steps) * abs(cfg.lr - base)
        # closure: backward, then clip_grad_norm_(max_norm) -- the multiply is always done
        total = np.sqrt(sum(np.sum(x * x) for x in g.values()))
        coef = min(cfg.clip_norm / (total + 1e-6), 1.0)
        g = {n: x * coef for n, x in g.items()}
        # torch.optim.AdamW, single-tensor path
        t = k + 1
        for n in p:
            p[n] *= 1 - group_lr * cfg.weight_decay
            m[n] = m[n] + (g[n] - m[n]) * (1 - cfg.b1)  # exp_avg.lerp_(grad, 1 - beta1)
            v[n] = v[n] * cfg.b2 + (1 - cfg.b2) * g[n] * g[n]
            denom = np.sqrt(v[n]) / np.sqrt(1 - cfg.b2**t) + cfg.eps
            p[n] = p[n] - group_lr / (1 - cfg.b1**t) * m[n] / denom
        lrs.append(group_lr)
        out.append({n: x.copy() for n, x in p.items()})
        # end of an epoch: MultiStepLR.step(), chainable form
        if cfg.steps_per_epoch and (k + 1) % cfg.steps_per_epoch == 0:
            epoch = (k + 1) // cfg.steps_per_epoch  # last_epoch after the step
            group_lr *= cfg.gamma ** list(cfg.milestones).count(epoch)
    return out, lrs


def ours(params: dict, grads: list[dict], cfg: OptimConfig):
    tx = make_optimizer(cfg)
    p = {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}
    state = tx.init(p)

    @jax.jit
    def step(p, s, g):
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), s

    out = []
    for g in grads:
        p, state = step(p, state, {k: jnp.asarray(x, jnp.float32) for k, x in g.items()})
        out.append({k: np.asarray(x, np.float64) for k, x in p.items()})
    return out


def _problem(norm: float, steps: int, seed: int = 0):
    r = np.random.default_rng(seed)
    params = {"w": r.normal(size=(3, 4)), "b": r.normal(size=(4,))}
    grads = []
    for _ in range(steps):
        g = {"w": r.normal(size=(3, 4)), "b": r.normal(size=(4,))}
        s = norm / np.sqrt(sum(np.sum(x * x) for x in g.values()))
        grads.append({k: x * s for k, x in g.items()})
    return params, grads


OFFICIAL = OptimConfig(
    recipe="official", lr=0.05, warmup_steps=4, warmup_ratio=0.1, milestones=(1, 3, 4), steps_per_epoch=3, gamma=0.5, weight_decay=0.1
)


@pytest.mark.parametrize("norm", [3.0, 0.2], ids=["clipped", "unclipped"])
def test_official_recipe_equals_torch_and_lightning(norm):
    """10 steps: the warm-up (steps 0-3; the epoch-1 milestone at step 3 falls inside it and is
    overwritten, as in the original), the held last warm-up lr, milestones at epochs 3 and 4
    (steps 9 and 12: only the first within 10 steps), with gradients above or below clip_norm."""
    params, grads = _problem(norm, 10)
    ref, lrs = reference(params, grads, OFFICIAL)
    got = ours(params, grads, OFFICIAL)
    sched = learning_rate(OFFICIAL)
    np.testing.assert_allclose([float(sched(k)) for k in range(10)], lrs, rtol=1e-6)
    # the lr sequence itself: warm-up, then held at its last value, halved from step 9 on
    base, W = 0.005, 4
    warm = [base + k / W * (0.05 - base) for k in range(W)]
    np.testing.assert_allclose(lrs, warm + [warm[-1]] * 5 + [warm[-1] * 0.5], rtol=1e-12)
    for k in (0, 9):  # after 1 and after 10 steps: the update, to float32 resolution of the parameters
        for n in params:
            delta_ref, delta = ref[k][n] - params[n], got[k][n] - params[n]
            res = 4 * (k + 1) * np.finfo(np.float32).eps * np.abs(params[n]).max()  # rounding adds up over the steps
            assert np.abs(delta - delta_ref).max() <= res < 1e-3 * np.abs(delta_ref).max(), (n, k)
    for k in range(10):  # every step, on the parameters
        for n in params:
            np.testing.assert_allclose(got[k][n], ref[k][n], rtol=1e-5, atol=1e-6)


def test_the_plain_recipe_differs_where_the_official_loop_is_special():
    """The plain recipe reaches lr at the end of the warm-up and counts milestones in steps; its
    clipping has no 1e-6. On the same problem it must not pass for the official loop (so the test
    above can tell the two apart)."""
    plain = dataclasses.replace(OFFICIAL, recipe="plain", milestones=(9,), steps_per_epoch=0)
    s = learning_rate(plain)
    assert float(s(4)) == pytest.approx(0.05) and float(s(9)) == pytest.approx(0.025)
    params, grads = _problem(3.0, 10)
    ref, _ = reference(params, grads, OFFICIAL)
    got = ours(params, grads, plain)
    assert max(float(np.abs(got[-1][n] - ref[-1][n]).max()) for n in params) > 1e-4


def test_clipping_is_torchs_clip_grad_norm():
    from adamatcher_jax.training.step import torch_clip_by_global_norm

    g = {"a": jnp.asarray([3.0, 4.0]), "b": jnp.asarray([[0.0]])}  # norm 5
    clipped, _ = torch_clip_by_global_norm(0.5).update(g, optax.EmptyState())
    np.testing.assert_allclose(np.asarray(clipped["a"]), np.array([3.0, 4.0]) * 0.5 / (5 + 1e-6), rtol=1e-6)
    # where the 1e-6 matters (tiny gradients): 1e-6 / (1e-5 + 1e-6), not optax's 1e-6 / 1e-5
    tiny = {"a": jnp.asarray([6e-6, 8e-6])}
    c, _ = torch_clip_by_global_norm(1e-6).update(tiny, optax.EmptyState())
    np.testing.assert_allclose(np.asarray(c["a"]), np.array([6e-6, 8e-6]) / 11, rtol=1e-5)
    o, _ = optax.clip_by_global_norm(1e-6).update(tiny, optax.clip_by_global_norm(1e-6).init(tiny))
    assert not np.allclose(np.asarray(o["a"]), np.asarray(c["a"]), rtol=1e-3)
    small = {"a": jnp.asarray([0.3, 0.0])}
    same, _ = torch_clip_by_global_norm(0.5).update(small, optax.EmptyState())
    np.testing.assert_array_equal(np.asarray(same["a"]), np.asarray(small["a"]))  # coefficient capped at 1


def test_megadepth_outdoor_uses_the_official_recipe():
    """configs/megadepth_outdoor.json: AdamW 4e-3 (0.9 / 0.999 / 1e-8, decay 0.1), warm-up from 0.1 lr
    over 3750 steps, x0.5 at epochs 8, 12, 16, 20, 24 of 1875 steps, clip 0.5 as torch."""
    o = load_config(REPO / "configs" / "megadepth_outdoor.json").optim
    assert (o.recipe, o.lr, o.b1, o.b2, o.eps, o.weight_decay, o.clip_norm) == ("official", 4e-3, 0.9, 0.999, 1e-8, 0.1, 0.5)
    assert (o.warmup_steps, o.warmup_ratio, o.milestones, o.gamma, o.steps_per_epoch) == (3750, 0.1, (8, 12, 16, 20, 24), 0.5, 1875)
    s = learning_rate(o)
    held = 4e-4 + 3749 / 3750 * 3.6e-3
    for k, want in ((0, 4e-4), (3749, held), (3750, held), (8 * 1875 - 1, held), (8 * 1875, held / 2), (24 * 1875, held / 32)):
        assert float(s(k)) == pytest.approx(want, rel=1e-6), k


def test_bad_recipe_settings_are_refused():
    with pytest.raises(ValueError, match="optim.recipe must be one of plain, official"):
        OptimConfig(recipe="torch")
    with pytest.raises(ValueError, match="set optim.steps_per_epoch"):
        OptimConfig(recipe="official", milestones=(8,))
    with pytest.raises(ValueError, match="optim.recipe must be one of"):
        load_config(None, ['optim.recipe="adam"'])
