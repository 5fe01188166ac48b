"""Training: loss and gradients of the tiny preset, exact resume, checkpoint errors, data parallel."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher, tiny
from adamatcher_jax.training import loop
from adamatcher_jax.training.checkpoint import Checkpointer, TrainCheckpointError
from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs, batches, list_images
from adamatcher_jax.training.loop import train
from adamatcher_jax.training.run_config import load_config
from adamatcher_jax.training.step import init_state, make_optimizer

from .conftest import DATA, REPO, require, steps_on_one_pair


def smoke_config(**over):
    images = str(require(DATA / "natural"))
    sets = [f'data.images=["{images}"]', "train.steps=4"] + [f"{k}={v}" for k, v in over.items()]
    return load_config(REPO / "configs" / "tiny_smoke.json", sets)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """A 3-step run of the smoke config: checkpoints 2 and 3 (every 2 steps and the last)."""
    cfg = smoke_config(**{"train.steps": 3})
    a = tmp_path_factory.mktemp("straight")
    train(cfg, a, progress=False)
    return cfg, a


@pytest.fixture(scope="module")
def runs(straight, tmp_path_factory):
    """The straight run and the same run interrupted after 2 steps and resumed to 3."""
    cfg, a = straight
    b = tmp_path_factory.mktemp("resumed")
    train(cfg, b, progress=False, stop_after=2)  # interrupted after 2 steps ...
    assert Checkpointer(b / "checkpoints").latest_step() == 2
    train(cfg, b, progress=False)  # ... and resumed to 3
    # the three calls shared one jitted step, traced once (the restored state has the fresh
    # state's avals and placement: no second trace, no second executable)
    step = list(loop._STEPS.values())[-1]
    assert step._cache_size() == 1
    return cfg, a, b


def _restore(cfg, run):
    tx = make_optimizer(cfg.optim)
    _, like = init_state(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), tx)
    return Checkpointer(run / "checkpoints").restore(like, cfg.to_dict())


# (the straight run's tests first: the resumed runs' cost falls on the resume test alone)
@pytest.mark.slow
def test_tensorboard_scalars_follow_metrics(straight):
    """With tensorboard installed (the dev extra), the run writes the logged metrics as scalars."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _, a = straight
    ea = EventAccumulator(str(a / "tensorboard"))
    ea.Reload()
    rows = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    got = [(e.step, e.value) for e in ea.Scalars("train/loss")]
    assert got == [(r["step"], pytest.approx(r["loss"], rel=1e-6)) for r in rows if "loss" in r]
    assert "train/grad_norm" in ea.Tags()["scalars"]


@pytest.mark.slow
def test_gradient_finite_nonzero_and_steps_lower_the_loss(straight):
    """On ONE synthetic pair, the total loss has finite, non-zero gradients and a few AdamW steps
    lower it."""
    cfg, _ = straight
    steps_on_one_pair(tiny(), cfg.data.images)


@pytest.mark.slow
def test_resume_is_exact(runs):
    cfg, a, b = runs
    sa, da, _ = _restore(cfg, a)
    sb, db, _ = _restore(cfg, b)
    assert int(sa.step) == int(sb.step) == 3
    for x, y in zip(jax.tree.leaves((sa.params, sa.rest, sa.opt_state)), jax.tree.leaves((sb.params, sb.rest, sb.opt_state))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert da == db
    # the next batch after the restored iterator state is identical
    src = SyntheticPairs(list_images(cfg.data.images), SyntheticConfig(size=cfg.data.size), seed=cfg.data.seed)
    nxt = []
    for d in (da, db):
        it = batches(src, cfg.train.batch_size, num_threads=1)
        it.set_state(d)
        nxt.append(next(it))
    for k in nxt[0]:
        np.testing.assert_array_equal(nxt[0][k], nxt[1][k])
    with np.load(a / "model.npz") as za, np.load(b / "model.npz") as zb:
        assert za.files == zb.files
        for k in za.files:
            np.testing.assert_array_equal(za[k], zb[k])
    # metrics of the resumed run continue the straight run's numbers
    la = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (b / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lb] == [1, 2, 3]
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]


@pytest.mark.slow
def test_pair_loops_give_the_same_loss_per_pair():
    """`training_loss` over two different pairs, unrolled (what training runs) and vmapped (the
    single-device reference of tests/test_parallel.py): the same loss terms for each pair. A loop
    that fed one pair's inputs to both copies would give two equal rows."""
    from adamatcher_jax import xla_options
    from adamatcher_jax.training.forward import training_loss

    src = SyntheticPairs(list_images(require(DATA / "natural")), SyntheticConfig(size=256), seed=0)  # the smallest size
    batch = jax.tree.map(jax.numpy.asarray, next(batches(src, 2, num_threads=1)))
    gd, params, rest = nnx.split(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), nnx.Param, ...)

    def terms(pairs):
        def f(params, rest, batch, key):
            model = nnx.merge(gd, params, rest)
            model.train()
            with jax.default_matmul_precision("highest"):
                loss, aux = training_loss(model, batch, key, pairs=pairs)
            return loss, aux["terms"]

        loss, t = xla_options.jit(f)(params, rest, batch, jax.random.key(3))
        return float(loss), {k: np.asarray(v) for k, v in t.items()}

    (lu, tu), (lv, tv) = terms("unroll"), terms("vmap")
    assert tu.keys() == tv.keys() and all(v.shape == (2,) for v in tu.values())
    assert abs(lu - lv) <= 1e-5 * abs(lu), (lu, lv)
    for k in tu:
        np.testing.assert_allclose(tv[k], tu[k], rtol=1e-5, atol=1e-6, err_msg=k)
    assert abs(tu["matching"][0] - tu["matching"][1]) > 1e-3 * abs(tu["matching"][0]), tu["matching"]
    with pytest.raises(ValueError, match="pairs must be one of unroll, vmap"):
        training_loss(nnx.merge(gd, params, rest), batch, jax.random.key(3), pairs="scan")
    with pytest.raises(ValueError, match="needs pairs='unroll'"):
        training_loss(nnx.merge(gd, params, rest), batch, jax.random.key(3), pairs="vmap", details=True)


@pytest.mark.slow
def test_incompatible_or_corrupt_checkpoint_is_refused(runs, tmp_path):
    cfg, _, b = runs
    with pytest.raises(TrainCheckpointError, match="different 'optim'"):
        train(cfg.override(["optim.lr=0.5"]), b, progress=False)
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(b, broken)
    for f in (broken / "checkpoints" / "3" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 1000:
            f.write_bytes(b"garbage")
    with pytest.raises(TrainCheckpointError, match="unreadable"):
        _restore(cfg, broken)


@pytest.mark.slow
def test_weights_from_a_run_checkpoint(straight, tmp_path, capsys):
    """`RUN@STEP` (and a run still training: its latest checkpoint) load as weights everywhere
    load_official does (Matcher, the CLI's --weights, convert)."""
    import shutil

    from adamatcher_jax.cli import main
    from adamatcher_jax.convert import export_official, load_official

    _, a = straight

    def arrays(weights):
        return export_official(load_official(weights))

    def same(x, y):
        return x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)

    last = arrays(f"{a}@3")
    with np.load(a / "model.npz") as z:
        assert same(last, {k: z[k] for k in z.files if not k.startswith("__")})
    mid = arrays(f"{a}@2")
    assert not same(mid, last)  # step 2's own weights, not the newest file (nor the 2nd checkpoint)
    live = tmp_path / "live"  # a run without model.npz yet: the latest checkpoint
    shutil.copytree(a / "checkpoints", live / "checkpoints")
    assert same(arrays(live), last)
    assert load_official(f"{a}@2").cfg == load_official(a / "model.npz").cfg  # the run's saved config

    with pytest.raises(FileNotFoundError, match=r"no checkpoint 1 \(checkpoints: 2, 3\)"):
        load_official(f"{a}@1")
    with pytest.raises(FileNotFoundError, match="not a train.py run directory"):
        load_official(f"{tmp_path}@1")
    out = tmp_path / "w.npz"
    assert main(["convert", f"{a}@2", str(out)]) == 0
    assert same(arrays(out), mid)
    assert main(["convert", f"{a}@7", str(out)]) == 2
    assert "no checkpoint 7 (checkpoints: 2, 3)" in capsys.readouterr().err


@pytest.mark.slow
def test_train_cli_config_and_errors(tmp_path):
    run = [sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs" / "tiny_smoke.json"), "--out", str(tmp_path)]
    p = subprocess.run(run + ["--set", "train.steps=3", "--print-config"], capture_output=True, text=True)
    assert p.returncode == 0 and json.loads(p.stdout)["train"]["steps"] == 3
    # --set given twice: both apply (argparse's default would keep only the last)
    p = subprocess.run(
        run + ["--set", "train.steps=3", "--set", "data.size=320", "optim.lr=1e-4", "--print-config"], capture_output=True, text=True
    )
    c = json.loads(p.stdout)
    assert p.returncode == 0 and (c["train"]["steps"], c["data"]["size"], c["optim"]["lr"]) == (3, 320, 1e-4)
    p = subprocess.run(run + ["--set", "train.stepz=3"], capture_output=True, text=True)
    assert p.returncode == 2 and "unknown config key" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(run + ["--set", 'data.images=["/nonexistent"]'], capture_output=True, text=True)
    assert p.returncode == 2 and "image folder not found" in p.stderr


def test_unsupported_data_kind_is_a_clear_error(tmp_path):
    """An unknown data kind and the shipped real-data recipes without their data fail with a
    message naming the problem, not deep inside."""
    with pytest.raises(ValueError, match="'data.kind' must be one of 'synthetic', 'megadepth', 'scannet', got 'yfcc'"):
        load_config(REPO / "configs" / "megadepth_outdoor.json", ["model.preset=tiny", "data.kind=yfcc"])
    for name, what in (("megadepth_outdoor", "MegaDepth root not found"), ("scannet_indoor", "ScanNet root not found")):
        cfg = load_config(REPO / "configs" / f"{name}.json", ["model.preset=tiny", f"data.root={tmp_path / 'nope'}"])
        with pytest.raises(FileNotFoundError, match=what):
            train(cfg, tmp_path / name, progress=False)


@pytest.mark.slow
def test_training_starts_from_given_weights(tmp_path):
    """`model.init` loads a model.npz of ours (its embedded config is not a weight) or official
    weights; with no step taken, the run's model.npz holds exactly those weights."""
    from adamatcher_jax.bundled import DEFAULT_MODEL

    if not DEFAULT_MODEL.exists():
        pytest.skip("no bundled default model in this checkout")
    train(smoke_config(**{"model.init": f'"{DEFAULT_MODEL}"'}), tmp_path, progress=False, stop_after=0)
    with np.load(DEFAULT_MODEL) as a, np.load(tmp_path / "model.npz") as b:
        floats = [k for k in a.files if a[k].dtype.kind == "f"]
        assert len(floats) > 100 and set(floats) <= set(b.files)
        for k in floats:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_homography_validation_of_the_bundled_model():
    """Validation on held-out synthetic pairs reports sane figures for the bundled model, at the
    512 px of its last training stage (measured on these 6 pairs with its saved 0.2 threshold:
    precision@3px 0.27 with 600 matches per pair; 0.12 at 256 px, below the sizes it now works
    at; the first stage at step 5500 gave 0.33 with 20 matches at 256 px and the official 0.5)."""
    from adamatcher_jax.bundled import DEFAULT_MODEL
    from adamatcher_jax.convert import load_official
    from adamatcher_jax.training.loop import validate

    if not DEFAULT_MODEL.exists():
        pytest.skip("no bundled default model in this checkout")
    gd, params, rest = nnx.split(load_official(DEFAULT_MODEL), nnx.Param, ...)
    pairs = SyntheticPairs(list_images(require(DATA / "natural")), SyntheticConfig(size=512), seed=12345, length=6)
    v = validate(gd, type("S", (), {"params": params, "rest": rest}), pairs)
    assert set(v) == {"precision@3px", "homography_acc@3px", "homography_acc@5px", "matches"}
    assert v["matches"] > 5 and 0.15 < v["precision@3px"] <= 1.0
    assert 0.0 <= v["homography_acc@3px"] <= v["homography_acc@5px"] <= 1.0
    # train.val_threshold: the validation matches at the given proposal threshold
    strict = validate(gd, type("S", (), {"params": params, "rest": rest}), pairs, threshold=0.8)
    assert strict["matches"] < v["matches"]


def test_synthetic_max_upsample_keeps_views_sharp(tmp_path, monkeypatch):
    """`data.max_upsample`: no view covers fewer than size / max_upsample photo pixels (the zoom
    is capped instead) where the photo is large enough; off (0), views are magnified up to 10x and
    the draws are those of the earlier stream; a photo too small for it gives its whole short side."""
    from adamatcher_jax.training import data
    from adamatcher_jax.training.loop import build_data

    sides = []
    real_view = data._view
    monkeypatch.setattr(data, "_view", lambda rng, c, side, *a: sides.append(side) or real_view(rng, c, side, *a))
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 255, (600, 800, 3), np.uint8)

    def views(n=40, **over):
        sides.clear()
        cfg = SyntheticConfig(size=256, **over)
        pairs = [data.make_pair(photo, np.random.default_rng(i), cfg) for i in range(n)]
        return np.array(sides).reshape(n, 2), pairs

    off, pairs_off = views()
    assert (256 / off.min(1)).max() > 2.5  # unconstrained: strongly magnified views
    on, pairs_on = views(max_upsample=1.5)
    assert on.min() >= 256 / 1.5 - 1e-9 and on.max() <= 600
    zoom_on = on.max(1) / on.min(1)
    assert zoom_on.max() <= 600 / (256 / 1.5) + 1e-9 and zoom_on.max() > 2  # capped, not removed
    changed = np.abs(on - off).max(1) > 1e-9
    assert changed.any() and not changed.all()  # only the views that were too small move
    for a, b, c in zip(pairs_off, pairs_on, changed):  # the same draws: equal pairs where no view moved
        same = all(np.array_equal(a[k], b[k]) for k in ("image0", "image1", "H_0to1"))
        assert same != c
    sides.clear()
    small = photo[:100, :120]
    data.make_pair(small, np.random.default_rng(3), SyntheticConfig(size=256, max_upsample=1.5))
    assert sides == [100, 100]
    # the run config reaches the source, and bad values name the key
    import cv2

    cv2.imwrite(str(tmp_path / "p.png"), photo)
    cfg = load_config(REPO / "configs" / "tiny_smoke.json", [f'data.images=["{tmp_path}"]', "data.max_upsample=1.5"])
    src = build_data(cfg.override(["data.load_side=512"]))
    assert src.cfg.max_upsample == 1.5 and src.photo(0).shape == (384, 512, 3)
    assert load_config(REPO / "configs" / "experiments/sharp_views_384.json").data.max_upsample == 1.5
    with pytest.raises(ValueError, match="max_upsample must be >= 0"):
        build_data(cfg.override(["data.max_upsample=-1"]))


def test_synthetic_noise_follows_max_noise(tmp_path):
    """`data.max_noise` sets the std of the photometric noise (uniform in [0, max_noise] per
    image): on a flat photo every other photometric change is a constant, so the std of a view is
    its noise. (That the defaults draw the stream of earlier runs bit for bit was checked against
    the previous code, docs/history/measurement_log.md, 2026-12-18; a golden hash would tie the test to one OpenCV.)"""
    from adamatcher_jax.training.data import make_pair
    from adamatcher_jax.training.loop import build_data

    photo = np.full((300, 300, 3), 128, np.uint8)

    def stds(**over):
        cfg = SyntheticConfig(size=64, max_rotation=0.0, max_perspective=0.0, max_shift=0.0, **over)
        out = []
        for i in range(24):
            p = make_pair(photo, np.random.default_rng(i), cfg)
            out += [p[f"image{v}"][p[f"valid{v}"]].std() for v in "01"]
        return np.array(out)

    assert SyntheticConfig().max_noise == load_config(REPO / "configs" / "tiny_smoke.json").data.max_noise == 0.03
    assert stds(max_noise=0.0).max() < 1e-5
    s = stds()
    assert s.max() <= 0.03 * 1.05 and s.mean() > 0.01
    s = stds(max_noise=0.2)
    assert s.max() <= 0.2 * 1.05 and s.mean() > 0.06  # uniform in [0, 0.2], a little clipped
    # heavy noise on a fraction of the images: some views noisier than max_noise, most not
    s = stds(heavy_noise_prob=0.3, heavy_noise=0.25)
    assert s.max() <= 0.25 * 1.05 and 2 <= np.sum(s > 0.04) <= 30 and np.sum(s <= 0.0315) >= 18
    # the run config reaches the source, and a bad value names the key
    import cv2

    cv2.imwrite(str(tmp_path / "p.png"), photo)
    cfg = load_config(REPO / "configs" / "tiny_smoke.json", [f'data.images=["{tmp_path}"]', "data.max_noise=0.2"])
    assert build_data(cfg).cfg.max_noise == 0.2
    assert build_data(cfg.override(["data.heavy_noise_prob=0.3", "data.heavy_noise=0.25"])).cfg.heavy_noise_prob == 0.3
    with pytest.raises(ValueError, match="max_noise must be in"):
        build_data(cfg.override(["data.max_noise=-0.1"]))
