"""The training step against the official code: the training-mode forward of the official model
teacher-forced with the official run's random draws, its discrete decisions, fine outputs, loss
terms, BatchNorm statistics and gradients (shared/reference/supervision, README sections 3-5).

The fixtures ran the official model (the parity weights, `model.train()`) on three supervised
pairs -- PZ (256x320 / 224x288), PZs (the same swapped) and TP (320x320 with masks) -- with every
random draw recorded: the 8 dropout keep masks of the co-visible query decoder and the two
`torch.randint` results of the row sampling. `ForcedDraws` replays them; BatchNorm uses batch
statistics with the official grouping (TP's equal-sized images form one backbone batch, PZ's do
not). One compiled forward + backward per case (module fixture), float32 matmuls.
"""

import functools

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import xla_options
from adamatcher_jax.convert import export_official, torch_key
from adamatcher_jax.losses import adamatcher_loss
from adamatcher_jax.matching import assignment, refinement
from adamatcher_jax.training.forward import ForcedDraws, ground_truth_for, training_loss

from .conftest import REFERENCE, require

SUP = REFERENCE / "supervision"
CASES = ["plane_zoom", "plane_zoom_swapped", "two_planes_megadepth"]


def _load(name):
    z = np.load(require(SUP / f"{name}.npz"))
    return {k: z[k] for k in z.files}


def _batch(z):
    b = {f"image{i}": z[f"input.image{i}_rgb_u8"][None].astype(np.float32) / 255 for i in (0, 1)}
    for i in (0, 1):
        b[f"depth{i}"] = z[f"input.depth{i}"]
        b[f"K{i}"] = z[f"input.K{i}"]
        b[f"scale{i}"] = z[f"input.scale{i}"]
        b[f"size{i}"] = z[f"input.scale_wh{i}"]
        if f"input.mask{i}_fullres" in z:
            b[f"mask{i}"] = z[f"input.mask{i}_fullres"][None]
    b["T_0to1"], b["T_1to0"] = z["input.T_0to1"], z["input.T_1to0"]
    return b


def _default_fusions_but_convolutions() -> dict:
    """XLA's default YNNPACK fusions less the convolutions (where this XLA takes the option; else
    its defaults): the dot and reduction fusions the tolerances below were measured with, and the
    convolutions on XLA's own kernels, as at the library's options. YNNPACK's weight gradient of the
    fine heatmap's 3x3 convolution (384 windows of 25x25) takes 8 s of PZ's 25 s step and 30 s of
    TP's 52 s, and its convolutions' rounding moved PZ's gradient norms 7e-3 from the official ones
    on an AVX2 EPYC, against 8e-4 with XLA's kernels (2026-12-25)."""
    types = "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"
    return {xla_options.OPTION: types} if xla_options.supported({xla_options.OPTION: types}) else {}


def _measured_fast_compile() -> dict:
    """The suite's fast compiles (`xla_options.fast_compile_options`) less the single LLVM module:
    the program the tolerances were measured with. Generating it as one module rounds differently,
    and one of PZ's 1008 gradients at the refined offsets is then 2.2e-3 from the official one,
    over the 2e-3 it passes with XLA's default split (2026-12-25)."""
    return {k: v for k, v in xla_options.fast_compile_options().items() if k != "xla_cpu_parallel_codegen_split_count"}


def _forced(lz, n_rows: int, n_layers: int, d: int) -> ForcedDraws:
    """The official draws in the seam's layout: dropout call n is image n // (2 * n_layers), decoder
    layer (n // 2) % n_layers, site n % 2 (self then cross attention); prediction rows read the query cell of
    the sampled proposal (`coarse.train_proposals_j` indexed by the randint result), pad rows the
    rank among the direction's ground-truth matches."""
    assert int(lz["dropout.n_calls"]) == 2 * n_layers * 2
    keep = np.stack([lz[f"dropout.call{n}.keep"].reshape(1, d) for n in range(int(lz["dropout.n_calls"]))])
    keep = keep.reshape(2, n_layers, 2, 1, d)
    n_train = int(lz["sampling.n_train"])
    pred = lz["coarse.train_proposals_j"][lz["sampling.pred_indices"]]
    n_keep = len(pred)
    pads = lz["sampling.gt_pad_indices"]
    assert n_keep + len(pads) == n_train and int(np.sum(~lz["sampling.is_gt_pad"])) == n_keep
    pred_query = np.zeros(n_rows, np.int32)
    pred_query[:n_keep] = pred
    pad_rank = np.zeros(n_rows, np.int32)
    pad_rank[n_keep:n_train] = pads
    return ForcedDraws(keep[None], pred_query[None], pad_rank[None])


@pytest.fixture(scope="module", params=CASES)
def run(request, official_model):
    return compute(request.param, official_model)


def compute(case, model):
    """Our teacher-forced training step on a fixture case (forward, loss, gradients, statistics)."""
    z, lz = _load(f"supervision_{case}"), _load(f"loss_{case}")
    batch = _batch(z)
    cfg = model.cfg
    H0, W0 = batch["image0"].shape[1:3]
    H1, W1 = batch["image1"].shape[1:3]
    n_rows = assignment.num_train_rows(H0 * W0 // 64, H1 * W1 // 64)
    forced = _forced(lz, n_rows, cfg.num_decoder_layers, cfg.d_model)
    model.train()
    gd, params, rest = nnx.split(model, nnx.Param, ...)
    model.eval()

    # XLA's default fusions less YNNPACK's convolutions (the tolerances below were measured with
    # them; with no YNNPACK fusions at all, the library's `xla_options.compiler_options`, a few
    # co-visibility probabilities are over 1e-3 off), and the suite's fast compiles (conftest.py).
    # Measured on 2 cores: pinned to one core the default program rounded differently and PZ missed
    # these tolerances the same way (docs/TRAINING.md, "Training fidelity")
    @functools.partial(jax.jit, compiler_options=_measured_fast_compile() | _default_fusions_but_convolutions())
    def step(params, rest, batch, forced):
        m = nnx.merge(gd, params, rest)

        def loss_fn(m):
            return training_loss(m, batch, jax.random.key(0), padding="official", forced=forced, details=True)

        with jax.default_matmul_precision(cfg.precision):
            (loss, aux), grads = nnx.value_and_grad(loss_fn, has_aux=True)(m)
        # the gradients of the loss with respect to its inputs (co-visibility, coarse softmaxes,
        # refined offsets), at our forward's values: the official run recorded them
        li = aux["details"][0].loss_inputs
        gt_fn, gt_keys = ground_truth_for(batch, (H0, W0), (H1, W1), "official")
        gt = gt_fn({k: batch[k][0] for k in gt_keys})
        m0, m1 = (batch[f"mask{i}"][0, ::8, ::8] if f"mask{i}" in batch else None for i in (0, 1))

        def of_inputs(cas0, cas1, p0, p1, rel):  # sim=None: the matching term from the softmaxes, as official
            x = li._replace(cas0=cas0, cas1=cas1, p0=p0, p1=p1, sim=None, rows=li.rows._replace(rel=rel))
            return adamatcher_loss(x, gt, m0, m1, batch["scale0"][0], batch["scale1"][0])[0]

        aux["input_grads"] = jax.grad(of_inputs, argnums=(0, 1, 2, 3, 4))(li.cas0, li.cas1, li.p0, li.p1, li.rows.rel)
        aux["details"] = [d._replace(loss_inputs=None) for d in aux["details"]]
        return loss, aux, grads, nnx.state(m, nnx.BatchStat)

    loss, aux, grads, stats = jax.device_get(step(params, rest, batch, forced))
    # a copy: the model (shared by the cases) keeps its own statistics
    after = nnx.merge(gd, jax.tree.map(np.array, params), jax.tree.map(np.array, rest))
    nnx.update(after, stats)
    return dict(case=case, z=z, lz=lz, loss=loss, aux=aux, grads=grads, bn=export_official(after), n_rows=n_rows)


def _rows_of(r):
    lz, d = r["lz"], int(r["lz"]["coarse.fine_direction"])
    other = 1 - d
    q = lz[f"out.j_ids{d}_l1"]
    partner = lz[f"out.i_ids{d}_l1"]
    rel = lz[f"out.relative_kpts{other}from{d}_l2"]
    std = lz[f"out.std{other}"]
    return d, q, partner, rel, std


@pytest.mark.slow
def test_discrete_decisions_equal_official(run):
    """Co-visibility, training patches, proposals, direction, scale, window, sampled rows: exactly.
    The prediction rows' query cells are replayed (the official draw indexes its own proposal list,
    whose order our dense form does not have: `_forced` maps it to cells), so for them the test
    checks the partners; the ground-truth pads go through our own rank -> match mapping."""
    lz, (det,) = run["lz"], run["aux"]["details"]
    st, rows = det.stage, det.rows
    for i in (0, 1):
        np.testing.assert_allclose(
            np.asarray(getattr(det.interaction, f"cas{i}")).reshape(lz[f"out.cas_score{i}"].shape[1:]),
            lz[f"out.cas_score{i}"][0],
            atol=1e-3,  # the README's tolerance for probabilities (measured: 8.9e-4 in PZ)
            rtol=0,
        )
        cells = np.asarray(getattr(det.stage, f"covis_cells{i}")).reshape(-1)
        np.testing.assert_array_equal(cells, lz[f"out.pred_class{i}_l1"][0].reshape(-1), err_msg=f"co-visible cells of image {i}")
        ours = np.flatnonzero(np.asarray(getattr(st, f"covis_patches{i}")).reshape(-1))
        np.testing.assert_array_equal(ours, np.sort(lz[f"out.train_class_k{i}_l0_ids"]), err_msg=f"training patches of image {i}")
        np.testing.assert_allclose(float(getattr(st, f"overlap{i}")), float(lz[f"out.overlap_scores{i}"][0]), rtol=1e-5)
    d = int(lz["coarse.fine_direction"])
    assert int(st.direction) == d
    np.testing.assert_allclose(float(st.scale), float(lz["out.scales"][0]), rtol=1e-5)
    assert int(refinement.window_size(st.scale)) == int(np.floor(5 * np.float64(lz["out.scales"][0])))
    # proposals: the official (k, j) list maps one to one onto our dense per-query-cell form
    props = rows.proposals
    j = lz["coarse.train_proposals_j"]
    assert int(rows.num_proposals) == len(j) == int(lz["sampling.n_pred_proposals"])
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(props.valid)), np.sort(j))
    # the partner's probability: the README's 1e-3 on probabilities, 3e-3 here (measured 1.3e-3 in
    # PZ, 2.2e-3 in TP: the training-mode network is saturated, |sim| up to 7e3, and amplifies
    # float32 noise)
    np.testing.assert_allclose(np.asarray(props.score)[j], lz["coarse.train_proposals_mid16"].max(1), rtol=0, atol=3e-3)
    # rows: queries, partners (the proposals' and the ground truth's), validity
    _, q, partner, _, _ = _rows_of(run)
    n_train = int(lz["sampling.n_train"])
    assert int(rows.n_train) == n_train
    np.testing.assert_array_equal(np.asarray(rows.query)[:n_train], q)
    np.testing.assert_array_equal(np.asarray(rows.partner)[:n_train], partner)
    assert np.asarray(rows.valid)[:n_train].all() and not np.asarray(rows.valid)[n_train:].any()


@pytest.mark.slow
def test_fine_outputs_equal_official(run):
    """The refined offsets (in [-1, 1] window units) and their uncertainty on the official rows:
    within 2.5e-4 absolute (measured: PZ / PZs 1.5e-5 and 4.4e-5, TP 1.1e-4 and 1.4e-4 -- the
    official code itself moves them by 2.3e-6 between 1 and 2 threads, README)."""
    (det,) = run["aux"]["details"]
    _, _, _, rel, std = _rows_of(run)
    n = len(rel)
    assert n == int(run["lz"]["sampling.n_train"]) > 0
    np.testing.assert_allclose(np.asarray(det.fine.rel)[:n], rel, atol=2.5e-4, rtol=0)
    np.testing.assert_allclose(np.asarray(det.fine.std)[:n], std, atol=2.5e-4, rtol=0)


@pytest.mark.slow
def test_loss_terms_equal_official(run):
    lz, terms = run["lz"], run["aux"]["terms"]
    for ours_k, ref_k in (("cas0", "cas0"), ("cas1", "cas1"), ("refine_dir0", "refine_dir0"), ("refine_dir1", "refine_dir1")):
        np.testing.assert_allclose(float(terms[ours_k][0]), float(lz[f"loss.{ref_k}"]), rtol=1e-5, atol=1e-7, err_msg=ref_k)
    np.testing.assert_allclose(float(terms["matching"][0]), float(lz["loss.matching_per_element"][0]), rtol=1e-5)
    np.testing.assert_allclose(float(run["loss"]), float(lz["loss.total"]), rtol=1e-5)
    assert float(terms["fine_correct"][0]) == float(lz["loss.scalars.v_n"])


@pytest.mark.slow
def test_batchnorm_statistics_after_the_step(run):
    """Running statistics after the step. Means exactly as torch updates them (to float32 round-off);
    variances within 5e-4: flax's update uses the biased batch variance, torch the unbiased one
    (n / (n - 1), n = pixels x images of the backbone batch: under 1e-4 for these sizes) -- the
    normalisation itself uses the biased one in both."""
    lz, bn = run["lz"], run["bn"]
    keys = sorted(k[len("bn_after.") :] for k in lz if k.startswith("bn_after."))
    assert len(keys) == 34
    for k in keys:
        rtol = 5e-4 if k.endswith("running_var") else 1e-4
        np.testing.assert_allclose(bn[k], lz[f"bn_after.{k}"], rtol=rtol, atol=1e-6, err_msg=k)


# Parameters the co-visibility branch does not reach (stage 3, the CAS head, the fine module, the
# backbone's 1/2 path): their gradients are well conditioned.
DOWNSTREAM = (
    "feature_interaction.layers3.",
    "feature_interaction.cas_module.",
    "fine_module.",
    "backbone.layer1_outconv",
    "backbone.layer2_outconv",
)


@pytest.mark.slow
def test_parameter_gradients_equal_official(run):
    """The gradient norm of each of the 199 official parameters and the total norm.

    The training-mode network of these fixtures is saturated (README section 3), and the gradients
    that pass the co-visibility branch (backbone trunk, stages 1-2, query decoder) are ill
    conditioned: perturbing the input image by 1e-8 (about a float32 rounding step) moves our PZ
    gradient norms by up to 1.7e-3 and the total by 1.6e-3, by 1e-6 (a 4000th of a grey level) up
    to 3.9e-2 and 1.9 %; every operation of ours rounds differently from torch's, and the CPU's
    kernels round differently again. Measured, ours against the official ones (worst parameter /
    RMS over the branch / total), with YNNPACK's convolutions: on an AMD EPYC Zen 3 (AVX2) PZ
    7.1e-3 (decoder) / - / 6.3e-3, PZs - / - / 5e-5, TP - / - / 6.0e-3; on an AMD EPYC Zen 5
    (AVX-512, 2026-12-24) PZ 8.8e-4 / 6.9e-4 / 7.0e-4, PZs 1.03e-2 (`layers2.0.q_proj`) / 3.3e-3 /
    1.6e-3, TP 6.0e-3 / 4.4e-3 / 5.0e-3; with XLA's convolutions (this program), on an AVX2 EPYC
    (2026-12-25) PZ 8.2e-4 / 6.9e-4 / 7.4e-4, PZs 6.2e-3 / 2.7e-3 / 1.2e-3, TP 6.6e-3 / 4.9e-3 /
    5.5e-3. Our norm of PZ's `decoder.layers.0.self_attn.v_proj.bias` thus moved by >= 6.3e-3
    between two CPUs with one convolution kernel, and the same step in float64 (every discrete
    decision the official one) is 2.5e-3 / 4.6e-3 / 1.27e-2 from the official norms at its worst
    parameter, 2.4e-3 / 3.1e-4 / 1.04e-2 in the total
    (benchmarks/investigations/training_parity/float64.py, docs/TRAINING.md): 1e-3 is below what
    the official float32 numbers determine. Tolerances: 2e-2 relative per parameter of the branch
    and 1e-2 for their RMS, 3e-3 for the parameters downstream of it (`DOWNSTREAM`, measured
    <= 2e-3 on the Zen 3, 2.3e-4 on the Zen 5, 2.3e-4 with XLA's convolutions), the total within
    1e-2. A norm below 1e-6 of the total (the decoder's first self-attention, whose single query
    token makes it a constant; the heatmap bias a softmax ignores) is rounding noise in both codes:
    within 1e-6 of the total, absolute. A gradient path the official graph does not have, or one it
    has and we stop, moves whole groups beyond these: a stop-gradient on the CAS head's attention
    (tried, Zen 5) puts the branch's RMS at 0.97 / 0.26 / 0.60 and its median at 0.96 / 3.0e-2 /
    0.46 (PZ / PZs / TP), with `layers2.0.q_proj` and `k_proj` 100 % off in all three."""
    lz = run["lz"]
    ours = {torch_key(path): float(np.linalg.norm(np.asarray(v.get_value(), np.float64))) for path, v in nnx.to_flat_state(run["grads"])}
    names, norms = list(lz["grad.param_names"]), lz["grad.param_norms"]
    assert len(names) == 199 and set(names) == set(ours), sorted(set(names) ^ set(ours))[:10]
    total = float(lz["grad.total_norm"])
    bad, branch = [], []
    for name, ref in zip(names, norms):
        rel = 3e-3 if name.startswith(DOWNSTREAM) else 2e-2
        tol = 1e-6 * total if ref < 1e-6 * total else rel * ref
        if abs(ours[name] - ref) > tol:
            bad.append(f"{name}: ours {ours[name]:.6g} official {ref:.6g} ({(ours[name] - ref) / ref:+.2e})")
        if ref >= 1e-6 * total and not name.startswith(DOWNSTREAM):
            branch.append((ours[name] - ref) / ref)
    assert not bad, "\n".join(bad[:30])
    assert len(branch) > 100 and float(np.sqrt(np.mean(np.square(branch)))) <= 1e-2, np.sqrt(np.mean(np.square(branch)))
    np.testing.assert_allclose(np.sqrt(sum(v * v for v in ours.values())), total, rtol=1e-2)


def _rel(a, b):
    """|a - b| / |b| over the whole tensor (float64)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


@pytest.mark.slow
def test_gradients_at_the_loss_inputs_equal_official(run):
    """d loss / d (co-visibility scores, the L_M direction's softmax, the refined offsets) as the
    official run recorded them, at our forward's values, compared as whole tensors. The softmax
    gradient is taken through the dense formulation (`sim=None`); training's custom-VJP form from
    the logits equals it, value and gradient (tests/test_supervision.py). Of the recorded positives
    only 1 / 0 / 1 are non-zero here (P saturates at the clamp), so the norm carries that check.

    dL/dcas and dL/d offsets within 2e-2 and 1e-3 (measured <= 1.5e-4 except PZ's cas0, where four
    cells whose cas differs by up to 9e-4 carry gradients 1.4 % apart). dL/dP: the positives'
    values within 2e-3, the norm within 5e-2 -- it is dominated by the few negatives just below the
    clamp at 1 - 1e-6, where the gradient is ~1 / (1 - P) ~ 1e6 and float32 noise in P decides
    which side of the clamp an entry falls (TP: 2.1 %; PZ / PZs: 3e-4). The first four rows entry by
    entry within 1e-3 of their largest, but for at most one entry within 2e-2 of its own value: on
    an AMD EPYC Zen 5 one of PZ's 4032 entries is 0.9 % from the official one (0.04320 against
    0.04358, the largest 0.222), as the cas gradients above move with float32 noise in the scores."""
    lz = run["lz"]
    g_cas0, g_cas1, g_p0, g_p1, g_rel = (np.asarray(x) for x in run["aux"]["input_grads"])
    assert _rel(g_cas0, lz["grad.cas_score0"][0]) <= 2e-2 and _rel(g_cas1, lz["grad.cas_score1"][0]) <= 2e-2
    m_dir = int(lz["loss.matching_direction"])
    g_p = g_p1 if m_dir == 1 else g_p0  # mask1_scores [L0, L1] = our p1; mask0_scores [L1, L0] = our p0
    key = f"grad.mask{m_dir}_scores"
    np.testing.assert_allclose(np.linalg.norm(g_p.astype(np.float64)), float(lz[key + "@norm"]), rtol=5e-2)
    rows = lz[key + "@rows0_3"]
    err = np.abs(g_p[:4] - rows)
    off = err > 1e-3 * max(np.abs(rows).max(), np.abs(g_p[:4]).max(), 1e-12)
    assert off.sum() <= 1 and np.all(err[off] <= 2e-2 * np.abs(rows[off])), (int(off.sum()), err[off], rows[off])
    idx = lz[key + "@pos_idx"]
    np.testing.assert_allclose(g_p[idx[:, 0], idx[:, 1]], lz[key + "@pos_val"], rtol=2e-3, atol=1e-9)
    d = int(lz["coarse.fine_direction"])
    ref = lz[f"grad.relative_kpts{1 - d}from{d}_l2"]
    assert len(ref) > 0 and np.abs(ref).max() > 0
    assert _rel(g_rel[: len(ref)], ref) <= 1e-3


def test_row_budget_is_the_official_one():
    """n_train = min(int(0.3 * n_cand), 2500): n_cand = max(L0, L1) without masks (PZ: 1280 and
    1008 cells -> 384), the smaller valid area with masks (TP: 1120 -> 336)."""
    n_rows = assignment.num_train_rows(1280, 1008)
    assert n_rows == 384
    m0, m1 = np.ones((32, 40), bool), np.ones((28, 36), bool)
    assert int(assignment.train_row_budget(m0, m1, n_rows, masked=False)) == 384
    assert int(assignment.train_row_budget(m0, m1, n_rows, masked=True)) == 1008 * 3 // 10
    tp = np.zeros((40, 40), bool)
    tp[:28] = True
    assert int(assignment.train_row_budget(tp, np.ones((40, 40), bool), assignment.num_train_rows(1600, 1600), masked=True)) == 336
