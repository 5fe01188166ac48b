"""The one-to-one (LoFTR) ablation of adaptive assignment, and the scale-binned evaluation set."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import AdaMatcher, tiny, xla_options
from adamatcher_jax.losses import dual_softmax_loss
from adamatcher_jax.matching import assignment, refinement
from adamatcher_jax.supervision import homography_ground_truth, one_to_one_targets

from .conftest import DATA, REPO, require

ZOOM2 = np.array([[2.0, 0, -64.0], [0, 2.0, -64.0], [0, 0, 1]], np.float32)  # 2x zoom about the centre of 128x128


def test_one_to_one_targets_are_mutual_nearest_cells():
    gt = homography_ground_truth(ZOOM2, (128, 128), (128, 128))
    c = gt.coarse
    valid, target = (np.asarray(x) for x in one_to_one_targets(c))
    v0, t0, v1, t1 = (np.asarray(x) for x in (c.valid0, c.target0, c.valid1, c.target1))
    assert valid.sum() > 0
    i = np.nonzero(valid)[0]
    # every positive is a many-to-one positive both ways, and points back to its own cell
    assert v0[i].all() and (target[i] == t0[i]).all() and v1[target[i]].all() and (t1[target[i]] == i).all()
    assert len(set(target[i].tolist())) == len(i)  # no two image-0 cells share a partner
    # the many-to-one ground truth has many image-1 cells per image-0 cell under a 2x zoom
    assert v1.sum() > 2 * valid.sum()
    # without a scale change both assignments agree
    same = homography_ground_truth(np.eye(3, dtype=np.float32), (128, 128), (128, 128)).coarse
    vs, ts = one_to_one_targets(same)
    np.testing.assert_array_equal(np.asarray(vs), np.asarray(same.valid0))
    np.testing.assert_array_equal(np.asarray(ts)[np.asarray(vs)], np.asarray(same.target0)[np.asarray(same.valid0)])


@pytest.mark.slow
def test_dual_softmax_loss_and_rows():
    cfg = tiny(assignment="one_to_one", scale_alignment=False)
    gt = homography_ground_truth(ZOOM2, (256, 256), (256, 256))
    valid, target = one_to_one_targets(gt.coarse)
    k = jax.random.split(jax.random.key(0), 2)
    y0 = jax.random.normal(k[0], (1024, cfg.d_model))
    y1 = jax.random.normal(k[1], (1024, cfg.d_model))
    m = jnp.ones((32, 32), bool)

    def loss(y0):
        s = assignment.coarse_scores(y0, y1, cfg.temperature)
        return dual_softmax_loss(s.p0, s.p1, gt, m, m)[0]

    val, grad = xla_options.jit(jax.value_and_grad(loss))(y0)  # one program (eagerly: ~250 compiles)
    assert np.isfinite(float(val)) and float(val) > 0
    assert np.isfinite(np.asarray(grad)).all() and float(jnp.abs(grad).max()) > 0
    # a perfect dual softmax on the positives costs (almost) nothing
    p = np.zeros((1024, 1024), np.float32)
    p[np.nonzero(valid)[0], np.asarray(target)[np.asarray(valid)]] = 1.0
    assert float(dual_softmax_loss(jnp.asarray(p.T), jnp.asarray(p), gt, m, m)[0]) < float(val) * 1e-3
    # rows: direction 0, predictions are mutual nearest neighbours, padded with ground truth
    s = assignment.coarse_scores(y0, y1, cfg.temperature)
    n_rows = assignment.num_train_rows(1024, 1024)
    rows = xla_options.jit(
        lambda s, key: assignment.one_to_one_training_rows(s, valid, target, m, m, key, n_rows, cfg.one_to_one_threshold)
    )
    r = rows(s, jax.random.key(1))
    assert int(r.direction) == 0 and r.query.shape == (n_rows,) and int(r.valid.sum()) == n_rows
    q, t = np.asarray(r.query), np.asarray(r.partner)
    pads = np.asarray(r.valid) & (np.asarray(valid)[q]) & (np.asarray(target)[q] == t)
    assert pads.sum() >= assignment.MIN_GT_PADS  # random features: the rows are ground-truth pads
    # the refinement of the ablation has a fixed 5x5 window
    assert refinement.refine_canvases(cfg) == (5,) and float(refinement.refine_scale(jnp.float32(3.0), cfg)) == 1.0
    assert float(refinement.refine_scale(jnp.float32(3.0), tiny())) == 3.0 and len(refinement.refine_canvases(tiny())) > 1


# The one-to-one training steps (loss falls, direction 0, the trained model matches) run with the
# LoFTR interaction in tests/test_variants_model.py::test_variant_trains (the ablation's baseline row).


def test_shipped_paper_effect_configs_differ_only_in_assignment():
    from adamatcher_jax.training.run_config import load_config

    a = load_config(REPO / "configs" / "ablation_adaptive.json").to_dict()
    b = load_config(REPO / "configs" / "ablation_one_to_one.json").to_dict()
    assert b["model"]["overrides"] == {"assignment": "one_to_one", "scale_alignment": False}
    assert a["model"]["overrides"] == {}
    a["model"]["overrides"] = b["model"]["overrides"] = {}
    assert a == b  # same data stream, seed, preset, steps, optimizer


def test_scale_binned_pairs_are_deterministic_and_in_their_bins():
    from adamatcher_jax.evaluation.scale_pairs import (
        SCALE_BINS,
        ScaleBinnedPairs,
        ScaleSetConfig,
        homography_scale,
        pair_metrics,
        scale_bin,
        summarize,
    )

    photos = require(DATA / "homography")
    cfg = ScaleSetConfig(size=128, per_bin=2, seed=3)
    a, b = ScaleBinnedPairs(photos, cfg), ScaleBinnedPairs(photos, cfg)
    assert len(a) == 2 * len(SCALE_BINS)
    recs = []
    for i in range(len(a)):
        p, q = a[i], b[i]
        np.testing.assert_array_equal(p["image0"], q["image0"])
        np.testing.assert_array_equal(p["H_0to1"], q["H_0to1"])
        lo, hi = SCALE_BINS[p["bin"]]
        assert p["bin"] == i // 2 and lo <= p["ratio"] <= hi
        assert scale_bin(homography_scale(p["H_0to1"], (63.5, 63.5))) == p["bin"]
        # perfect matches: every one correct, the homography recovered
        g = np.stack(np.meshgrid(np.arange(8, 120, 16.0), np.arange(8, 120, 16.0)), -1).reshape(-1, 2)
        from adamatcher_jax.evaluation.metrics import warp_points

        r = pair_metrics(g, warp_points(g, p["H_0to1"]), p["H_0to1"], (128, 128))
        assert r["precision"] == 1.0 and r["correct"] == len(g) and r["corner_error"] < 0.1 and r["mean_reprojection_error"] < 1e-3
        recs.append({"bin": p["bin"], **r})
    assert a[0]["ratio"] != ScaleBinnedPairs(photos, ScaleSetConfig(size=128, per_bin=2, seed=4))[0]["ratio"]
    # a harder variant (more rotation and noise): same bins, other images, a noisier view
    h = ScaleBinnedPairs(photos, ScaleSetConfig(size=128, per_bin=2, seed=3, max_rotation=45.0, max_noise=0.2))
    assert h[0]["bin"] == 0 and not np.array_equal(h[0]["H_0to1"], a[0]["H_0to1"])
    lap = [
        float(np.abs(np.diff(x[0]["image1"], axis=1)).mean())
        for x in (a, ScaleBinnedPairs(photos, ScaleSetConfig(size=128, per_bin=2, seed=3, max_noise=0.5)))
    ]
    assert lap[1] > 2 * lap[0]
    rows = summarize(recs + [{"bin": 0, **pair_metrics(np.zeros((0, 2)), np.zeros((0, 2)), np.eye(3), (128, 128))}])
    assert [r["pairs"] for r in rows] == [3, 2, 2, 2]
    assert rows[0]["homography_acc@3px"] == pytest.approx(2 / 3) and rows[1]["homography_acc@5px"] == 1.0
    # corner-error AUC: two exact pairs of three (the empty one fails), every pair of bin 1 exact
    assert rows[0]["homography_auc@3px"] == pytest.approx(2 / 3, abs=0.03) and rows[1]["homography_auc@10px"] > 0.99
    assert rows[0]["correct_per_pair"] == pytest.approx(2 * len(g) / 3)
    assert scale_bin(0.9) is None and scale_bin(5.0) == 3 and scale_bin(1.5) == 1


@pytest.mark.slow
def test_paper_effect_script_tables_both_models(tmp_path):
    """benchmarks/paper_effect.py on two (untrained) tiny models, one of them given as a run
    directory: per-bin rows for both models, the plots, and the run's training hours."""
    import importlib.util
    import json

    from adamatcher_jax.convert import save_npz

    spec = importlib.util.spec_from_file_location("paper_effect", REPO / "benchmarks" / "paper_effect.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ada = tmp_path / "ada.npz"
    save_npz(AdaMatcher(tiny(max_matches=64), rngs=nnx.Rngs(0)), ada)
    run = tmp_path / "run"
    run.mkdir()
    save_npz(AdaMatcher(tiny(max_matches=64, assignment="one_to_one", scale_alignment=False), rngs=nnx.Rngs(0)), run / "model.npz")
    logs = [{"step": s, "loss": 3.0 - s / 100, "steps_per_s": 0.5} for s in range(10, 60, 10)]
    logs += [{"step": 40, "loss": 2.6, "steps_per_s": 0.5}, {"step": 50, "loss": 2.5, "steps_per_s": 0.5}]  # resumed after step 30
    logs.append({"step": 50, "val": {"precision@3px": 0.2}})
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in logs) + "\n")
    out = tmp_path / "pe.json"
    argv = [
        "--model",
        f"adaptive={ada}",
        "--model",
        f"one_to_one={run}",
        "--per-bin",
        "1",
        "--size",
        "128",
        "--real",
        "",
        "--threshold",
        "0.0",
        "--max-matches",
        "8",
        "--max-rotation",
        "40",
    ]
    assert mod.main(argv + ["--output", str(out), "--plots", str(tmp_path)]) == 0
    res = json.loads(out.read_text())
    for name in ("adaptive", "one_to_one"):
        rows = res["summary"]["synthetic"][name]
        assert [r["bin"] for r in rows] == ["[1, 1.5)", "[1.5, 2.5)", "[2.5, 3.5)", "[3.5, 5]"] and all(r["pairs"] == 1 for r in rows)
        assert len(res["pairs"]["synthetic"][name]) == 4
    assert res["meta"]["training_compute_hours"]["one_to_one"] == pytest.approx(5 * 10 / 0.5 / 3600)
    assert res["meta"]["threshold"] == 0.0 and res["meta"]["max_matches"] == 8
    assert res["meta"]["synthetic"]["max_rotation"] == 40.0 and res["meta"]["synthetic"]["max_noise"] == 0.03
    # --max-matches overrides the models' own 64 slots (threshold 0: every pair fills them)
    counts = [r["matches"] for n in ("adaptive", "one_to_one") for r in res["pairs"]["synthetic"][n]]
    assert max(counts) == 8
    # NAME=RUN@STEP picks a checkpoint of that run (this run has none)
    assert mod._weights(f"x={ada}", None) == ("x", None, ada, None)
    assert mod._weights(f"y={run}", None) == ("y", run, run / "model.npz", None)
    # compute hours count each log interval at its own step rate, only up to the evaluated step
    tr, _ = mod._records(run)
    assert [r["step"] for r in tr] == [10, 20, 30, 40, 50] and tr[3]["loss"] == 2.6  # resumed steps: the last record
    assert mod.training_hours(tr, 30) == pytest.approx(3 * 10 / 0.5 / 3600)
    recs = [{"step": 100, "steps_per_s": 1.0}, {"step": 150, "steps_per_s": 0.25}, {"step": 200, "steps_per_s": 2.0}]
    assert mod.training_hours(recs) == pytest.approx((100 / 1.0 + 50 / 0.25 + 50 / 2.0) / 3600)
    assert mod.training_hours(recs, 150) == pytest.approx((100 + 200) / 3600) and mod.training_hours(recs, 99) == 0
    with pytest.raises(SystemExit, match=r"no checkpoint 7 \(checkpoints: none\)"):
        mod._weights(f"z={run}@7", None)
    (run / "checkpoints" / "20").mkdir(parents=True)
    (run / "checkpoints" / "10").mkdir()
    with pytest.raises(SystemExit, match=r"no checkpoint 15 \(checkpoints: 10, 20\)"):  # names the steps it has
        mod._weights(f"z={run}@15", None)
    for f in ("paper_effect_synthetic.png", "paper_effect_training.png"):
        assert (tmp_path / f).stat().st_size > 1000
    # the evaluation matcher keeps the saved assignment unless told otherwise
    from adamatcher_jax.evaluation.runner import AdaMatcherMatcher

    assert AdaMatcherMatcher(run / "model.npz", resize=128).settings["assignment"] == "one_to_one"
    assert AdaMatcherMatcher(run / "model.npz", resize=128, assignment="adaptive").cfg.assignment == "adaptive"
    assert AdaMatcherMatcher(ada, resize=128).settings["assignment"] == "adaptive"
