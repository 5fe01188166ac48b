"""QuadTree-B and ASpanFormer attention against fixtures of the original code (PyTorch, float64;
shared/reference/variants, whose README gives each computation step by step, the keys and the
float32 tolerances used here: about 10x the error of the original code itself run in float32).

Port layout: the originals' channels are head-major (c = h * D + d) on raster tokens, so
[B, C, h, w] -> [B, L, H, D] is `x.reshape(B, H, D, L).transpose(0, 3, 1, 2)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adamatcher_jax.nn.quadtree import quadtree_levels

from .conftest import REFERENCE, require

VARIANTS = REFERENCE / "variants"
QUADTREE = ["quadtree_16x16_h8d4_k16-8-8", "quadtree_24x32_h8d4_k16-8-8", "quadtree_16x16_h4d8_k4-3-3_b2"]


def _load(name):
    with np.load(require(VARIANTS / f"{name}.npz")) as z:
        return {k: z[k] for k in z.files}


def to_port(x, nhead):
    """[B, C, h, w] or [B, C, L] (head-major channels) -> [B, L, H, D] float32."""
    b, c = x.shape[:2]
    return jnp.asarray(x.reshape(b, nhead, c // nhead, -1).transpose(0, 3, 1, 2), jnp.float32)


def from_port(x, like):
    """[B, L, H, D] -> the original's layout `like` ([B, C, h, w] or [B, C, L])."""
    x = np.asarray(x)
    b, l, h, d = x.shape
    return x.transpose(0, 2, 3, 1).reshape(like.shape)


@pytest.fixture(scope="module", params=QUADTREE)
def qt(request):
    z = _load(request.param)
    nh = int(z["meta/nhead"])
    hw = tuple(int(v) for v in z["meta/grid_hw"])
    topk = tuple(int(v) for v in z["meta/topks"][:2])  # the finest level's selection is unused
    w = jnp.asarray(z["param/py_att.weight"], jnp.float32)
    q, k, v = (to_port(z[f"in/{n}"], nh) for n in "qkv")

    @jax.jit
    def run(q, k, v, w, r):
        def f(q, k, v, w):
            with jax.default_matmul_precision("highest"):
                return quadtree_levels(q, k, v, hw, hw, topk=topk, level_weights=w)

        (out, msgs, sel), vjp = jax.vjp(f, q, k, v, w)
        return out, msgs, sel, vjp((r, *jax.tree.map(jnp.zeros_like, (msgs, sel))))

    out, msgs, sel, grads = run(q, k, v, w, jnp.asarray(z["in/vjp_r"], jnp.float32))
    return dict(z=z, nh=nh, out=out, msgs=msgs, sel=sel, grads=grads, hw=hw, topk=topk)


def test_quadtree_output_and_level_messages_equal_the_original(qt):
    z = qt["z"]
    np.testing.assert_allclose(qt["out"], z["out/out"], atol=2e-5, rtol=1e-5)
    for msg, key in zip(qt["msgs"], ("msg_coarse", "msg_mid", "msg_fine"), strict=True):
        np.testing.assert_allclose(msg, z[f"out/{key}"], atol=2e-5, rtol=1e-5, err_msg=key)


def test_quadtree_selects_the_original_keys(qt):
    """The top-K keys of every coarse and mid-level query, per head, as sets (the stored margins
    between the K-th and (K+1)-th probability are >= 6.4e-7, far above float32 rounding)."""
    z = qt["z"]
    for ours, key in zip(qt["sel"], ("topk_idx_coarse", "topk_idx_mid"), strict=True):
        want = np.sort(z[f"out/{key}"].transpose(0, 3, 1, 2), -1)  # [B, L, K, H] -> [B, H, L, K]
        np.testing.assert_array_equal(np.sort(np.asarray(ours), -1), want, err_msg=key)


def test_quadtree_gradients_equal_the_original(qt):
    z = qt["z"]
    gq, gk, gv, gw = qt["grads"]
    for g, n in ((gq, "q"), (gk, "k"), (gv, "v")):
        np.testing.assert_allclose(from_port(g, z[f"vjp/grad_{n}"]), z[f"vjp/grad_{n}"], atol=2e-5, rtol=1e-5, err_msg=n)
    np.testing.assert_allclose(gw, z["vjp/grad_weight"], rtol=2e-5, atol=1e-6)


def test_quadtree_module_with_the_original_weights_equals_quadtree_attention():
    """The original `QuadtreeAttention` module (1x1-conv projections, QTAttB, output Linear with
    bias) under its own parameter names, loaded into an `EncoderLayer` through
    `convert.QUADTREE_ATTENTION`: the layer's attention block gives the module's output."""
    from flax import nnx

    from adamatcher_jax.convert import QUADTREE_ATTENTION, CheckpointError, load_renamed
    from adamatcher_jax.nn.attention import AttentionOptions, EncoderLayer

    z = _load(QUADTREE[0])
    sd = {k[len("param/") :]: v for k, v in z.items() if k.startswith("param/")}
    c, nh = z["in/x"].shape[-1], int(z["meta/nhead"])
    hw = tuple(int(v) for v in z["meta/grid_hw"])
    layer = EncoderLayer(c, nh, rngs=nnx.Rngs(0), attention=AttentionOptions(kind="quadtree", quadtree_topk=(16, 8)))
    load_renamed(layer, sd, QUADTREE_ATTENTION, source="QuadtreeAttention fixture")
    x, t = (jnp.asarray(z[f"in/{n}"][0], jnp.float32) for n in ("x", "target"))
    with jax.default_matmul_precision("highest"):
        msg = jax.jit(lambda x, t: layer.attend(x, t, grids=(hw, hw)))(x, t)
    np.testing.assert_allclose(msg, z["out/module_out"][0], atol=2e-5, rtol=1e-5)
    with pytest.raises(CheckpointError, match=r"missing keys \(1\): proj.bias"):
        load_renamed(layer, {k: v for k, v in sd.items() if k != "proj.bias"}, QUADTREE_ATTENTION)
    with pytest.raises(CheckpointError, match=r"wrong shapes \(1\): py_att.weight"):
        load_renamed(layer, {**sd, "py_att.weight": np.zeros(4)}, QUADTREE_ATTENTION)


# ------------------------------------------------------------------ ASpanFormer

ASPAN_LAYER = ["aspan_16x16_16x24_h8_nomask", "aspan_16x24_16x16_h4_mask"]
ORDERS = ["released", "fixed"]
ATOL = 5e-5  # the README's float32 tolerance for attention messages, grads, layers, flows
HIGHEST = "highest"


def tokens(x):
    """[1, C, h, w] or [1, C, L] -> [L, C] float32."""
    return jnp.asarray(x[0].reshape(x.shape[1], -1).T, jnp.float32)


def channels_first(x):
    """Our [h, w, C] or [L, C] -> [C, h, w] / [C, L] (the originals' layout without the batch)."""
    x = np.asarray(x)
    return np.moveaxis(x, -1, 0)


def _pick(z, key, order):
    """A key of one variant: `released/...` / `fixed/...`, or the shared one."""
    for k in (f"{order}/{key}", key, f"released/{key}"):
        if k in z and (k != f"released/{key}" or order == "released" or f"fixed/{key}" not in z):
            return z[k]
    raise KeyError(key)


def _meta(z):
    hw = lambda k: tuple(int(v) for v in z[k])  # noqa: E731
    return int(z["meta/nhead"]), hw("meta/hw0"), hw("meta/hw1"), hw("meta/ds0"), hw("meta/ds1")


def _opts(z, order):
    from adamatcher_jax.nn.aspanformer import ASpanOptions

    return ASpanOptions(nsample=tuple(int(v) for v in z["meta/nsample"]), radius=float(z["meta/radius_scale"]), block_order=order)


def _masks(z, n0="in/mask0", n1="in/mask1"):
    if n0 not in z:
        return None, None
    return jnp.asarray(z[n0][0], jnp.float32), jnp.asarray(z[n1][0], jnp.float32)


def _params(z):
    return {k[len("param/") :]: v for k, v in z.items() if k.startswith("param/")}


def _loaded(module, z):
    from adamatcher_jax.convert import load_renamed, original_names

    sd = _params(z)
    load_renamed(module, sd, original_names(module), source="ASpanFormer fixture", constants=("sample_offset",))
    for k, v in sd.items():  # the original's constant sample grid is ours
        if k.endswith("sample_offset"):
            from adamatcher_jax.nn.aspanformer import _sample_offsets

            np.testing.assert_array_equal(np.asarray(_sample_offsets(8)), v)
    return module


@pytest.fixture(scope="module", params=[(f, o) for f in ASPAN_LAYER for o in ORDERS], ids=lambda p: f"{p[0]}-{p[1]}")
def aspan_attn(request):
    """The image0 -> image1 `HierachicalAttention` call of the layer fixture, from its stored
    inputs (the layer's projections and flow), with its VJP (flow constant)."""
    from adamatcher_jax.nn.aspanformer import hierarchical_attention

    name, order = request.param
    z = _load(name)
    nh, hw0, hw1, ds0, ds1 = _meta(z)
    m0, m1 = _masks(z)
    q, k, v = (tokens(z[f"attn/in/{n}"]) for n in ("query", "key", "value"))
    flow = jnp.asarray(z["out/flow0"][0].reshape(-1, 4), jnp.float32)
    p = _params(z)
    temp = jnp.asarray(p["attention.temp"], jnp.float32)
    w0, w2 = (jnp.asarray(p[f"attention.merge_head.{i}.weight"][..., 0].T, jnp.float32) for i in (0, 2))
    opts = _opts(z, order)

    @jax.jit
    def run(q, k, v, r):
        def f(q, k, v):
            with jax.default_matmul_precision(HIGHEST):
                return hierarchical_attention(q, k, v, flow, hw0, hw1, nh, temp, w0, w2, m0, m1, ds0, ds1, opts)

        (out, levels), vjp = jax.vjp(f, q, k, v)
        return out, levels, vjp((r, jax.tree.map(jnp.zeros_like, levels)))

    out, levels, grads = run(q, k, v, tokens(z["attn/in/vjp_r"]))
    return dict(z=z, order=order, out=out, levels=levels, grads=grads, hw0=hw0)


@pytest.mark.slow
def test_aspan_attention_levels_equal_the_original(aspan_attn):
    """Global, middle and fine messages (the released block order or the undone one), the fused
    output, the sample positions and (with masks) their validity."""
    z, order, lv = aspan_attn["z"], aspan_attn["order"], aspan_attn["levels"]
    np.testing.assert_allclose(channels_first(lv.msg_global), z["released/attn/msg_global"][0], atol=ATOL)
    np.testing.assert_allclose(channels_first(lv.msg_middle), _pick(z, "attn/msg_middle", order)[0], atol=ATOL)
    np.testing.assert_allclose(channels_first(lv.msg_fine), _pick(z, "attn/msg_fine", order)[0], atol=ATOL)
    out = channels_first(aspan_attn["out"]).reshape(-1, *aspan_attn["hw0"])
    np.testing.assert_allclose(out, _pick(z, "attn/out", order)[0], atol=ATOL)
    np.testing.assert_allclose(lv.pixel_middle, z["attn/sample_pixel_middle"][0], atol=ATOL)
    np.testing.assert_allclose(lv.pixel_fine, z["attn/sample_pixel_fine"][0], atol=ATOL)
    if "attn/mask_sample_fine" in z:
        np.testing.assert_array_equal(lv.valid_middle, z["attn/mask_sample_middle"][0, 0])
        np.testing.assert_array_equal(lv.valid_fine, z["attn/mask_sample_fine"][0, 0])
        assert not lv.valid_fine.all() and lv.valid_fine.any()
    else:
        assert lv.valid_fine is None


@pytest.mark.slow
def test_aspan_attention_gradients_equal_the_original(aspan_attn):
    z, order = aspan_attn["z"], aspan_attn["order"]
    for g, n in zip(aspan_attn["grads"], ("query", "key", "value"), strict=True):
        np.testing.assert_allclose(channels_first(g), _pick(z, f"attn/grad_{n}", order)[0], atol=ATOL, err_msg=n)


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("name", ASPAN_LAYER)
def test_aspan_layer_equals_the_original(name, order):
    """One span cross layer (`messageLayer_gla`) under the original's parameter names: the flow
    heads, both directions' visual and flow-feature updates, and the image1 -> image0 fused output."""
    from flax import nnx

    from adamatcher_jax.nn.aspanformer import ASpanLayer

    z = _load(name)
    nh, hw0, hw1, ds0, ds1 = _meta(z)
    d, f = int(z["meta/d_model"]), int(z["meta/d_flow"])
    layer = _loaded(ASpanLayer(d, f, nh, rngs=nnx.Rngs(0), opts=_opts(z, order)), z)
    m0, m1 = _masks(z)
    args = [tokens(z[k]) for k in ("in/x0", "in/x1", "in/flow_feature0", "in/flow_feature1", "in/pos0", "in/pos1")]
    with jax.default_matmul_precision(HIGHEST):
        x0, x1, ff0, ff1, fl0, fl1, (_, (msg1, _)) = jax.jit(lambda *a: layer(*a, hw0, hw1, m0, m1, ds0, ds1))(*args)
    for ours, key in ((x0, "x0_new"), (x1, "x1_new"), (ff0, "flow_feature0_new"), (ff1, "flow_feature1_new")):
        np.testing.assert_allclose(
            channels_first(ours), _pick(z, f"layer/{key}", order)[0].reshape(ours.shape[1], -1), atol=ATOL, err_msg=key
        )
    for ours, key in ((fl0, "out/flow0"), (fl1, "out/flow1")):
        np.testing.assert_allclose(ours, z[key][0].reshape(-1, 4), atol=ATOL, err_msg=key)
    np.testing.assert_allclose(channels_first(msg1), _pick(z, "attn1/out", order)[0].reshape(d, -1), atol=ATOL)


@pytest.fixture(scope="module", params=ORDERS)
def aspan_transformer(request):
    from flax import nnx

    from adamatcher_jax.nn.aspanformer import ASpanTransformer

    z = _load("aspan_transformer_16x16_16x24_h8_mask")
    nh, hw0, hw1, ds0, ds1 = _meta(z)
    d, f = int(z["meta/d_model"]), int(z["meta/d_flow"])
    model = ASpanTransformer(
        d, f, nh, rngs=nnx.Rngs(0), init_layers=int(z["meta/ini_layer_num"]), layers=int(z["meta/layer_num"]), opts=_opts(z, request.param)
    )
    _loaded(model, z)
    m0, m1 = (jnp.asarray(z[f"in/mask{i}"][0]) for i in (0, 1))
    args = [tokens(z[k]) for k in ("in/feat0", "in/feat1", "in/pos_encoding0", "in/pos_encoding1")]
    with jax.default_matmul_precision(HIGHEST):
        out = jax.jit(lambda *a: model(*a, hw0, hw1, m0, m1, ds0, ds1))(*args)
    return z, request.param, out, d


@pytest.mark.slow
def test_aspan_flow_initializer_equals_the_original(aspan_transformer):
    z, _, out, d = aspan_transformer
    f0, f1, ff0, ff1, trace, (dec0, dec1) = out.init
    for j, (s0, s1) in enumerate(trace):
        for ours, i in ((s0, 0), (s1, 1)):
            np.testing.assert_allclose(channels_first(ours), z[f"ini/layers_coarse{j}/sub_feat{i}"][0].reshape(d, -1), atol=ATOL)
    for ours, key in (
        (dec0, "decoupled0"),
        (dec1, "decoupled1"),
        (f0, "feat0"),
        (f1, "feat1"),
        (ff0, "flow_feature0"),
        (ff1, "flow_feature1"),
    ):
        np.testing.assert_allclose(channels_first(ours), z[f"ini/{key}"][0].reshape(ours.shape[1], -1), atol=ATOL, err_msg=key)


@pytest.mark.slow
def test_aspan_transformer_equals_the_original(aspan_transformer):
    """The whole coarse transformer with masks: every span layer's outputs and flows, the final
    features and the flow lists (the README's tolerance for two span layers: 2e-4)."""
    z, order, out, _ = aspan_transformer
    for i, (x0, x1, ff0, ff1, fl0, fl1, _) in enumerate(out.layers):
        pairs = [(x0, "x0_new"), (x1, "x1_new"), (fl0, "flow0"), (fl1, "flow1")]
        if ff0 is not None:
            pairs += [(ff0, "flow_feature0_new"), (ff1, "flow_feature1_new")]
        else:
            assert f"{order}/layers{i}/flow_feature0_new" not in z
        for ours, key in pairs:
            want = z[f"{order}/layers{i}/{key}"][0]
            got = np.asarray(ours) if key.startswith("flow") and ours.shape[-1] == 4 else channels_first(ours)
            np.testing.assert_allclose(got, want.reshape(got.shape), atol=2e-4, err_msg=f"layer {i} {key}")
    np.testing.assert_allclose(out.feat0, z[f"{order}/out/feat0"][0], atol=2e-4)
    np.testing.assert_allclose(out.feat1, z[f"{order}/out/feat1"][0], atol=2e-4)
    np.testing.assert_allclose(out.flows0, z[f"{order}/out/flow_list0"][:, 0].reshape(out.flows0.shape), atol=2e-4)
    np.testing.assert_allclose(out.flows1, z[f"{order}/out/flow_list1"][:, 0].reshape(out.flows1.shape), atol=2e-4)


@pytest.mark.slow
def test_aspan_block_orders_differ_where_the_quirk_moves_messages(aspan_transformer):
    """The two variants are different computations (the fixture holds both): a port that ignored
    `block_order` would pass only one of the comparisons above."""
    z, _, _, _ = aspan_transformer
    assert np.abs(z["released/out/feat0"] - z["fixed/out/feat0"]).max() > 1e-2


def test_aspan_flow_loss_equals_the_original():
    from adamatcher_jax.nn.aspanformer import flow_loss

    z = _load("aspan_flow_loss")
    hw0, hw1 = (tuple(int(v) for v in z[f"meta/hw{i}"]) for i in (0, 1))
    f0, f1 = (jnp.asarray(z[f"in/flow_list{i}"].reshape(*z[f"in/flow_list{i}"].shape[:2], -1, 4), jnp.float32) for i in (0, 1))
    ids = [jnp.asarray(z[f"in/spv_{n}_ids"]) for n in "bij"]
    total, per_layer, (d0, d1) = flow_loss(f0, f1, *ids, hw0, hw1, flow_weight=float(z["meta/flow_weight"]))
    np.testing.assert_allclose(d0, z["out/worker_dir0"], rtol=1e-6)
    np.testing.assert_allclose(d1, z["out/worker_dir1"], rtol=1e-6)
    np.testing.assert_allclose(per_layer, z["out/loss_flow_per_layer"], rtol=1e-6)
    np.testing.assert_allclose(total, z["out/loss_flow_total"], rtol=1e-6)
    # padded to a static size, the padding does not count
    pad = [jnp.concatenate([i, jnp.zeros(8, i.dtype)]) for i in ids]
    valid = jnp.arange(48) < 40
    np.testing.assert_allclose(flow_loss(f0, f1, *pad, hw0, hw1, flow_weight=0.1, valid=valid)[0], total, rtol=1e-6)


@pytest.mark.slow
def test_aspan_layer_attention_reads_the_stopped_flow():
    """As the original (`flow0.detach()`), the flow head learns only from the flow loss: the
    layer's features do not depend on the flow head's weights through the sample positions, the
    flows do."""
    from flax import nnx

    from adamatcher_jax.nn.aspanformer import ASpanLayer

    z = _load(ASPAN_LAYER[1])
    nh, hw0, hw1, ds0, ds1 = _meta(z)
    layer = _loaded(ASpanLayer(int(z["meta/d_model"]), int(z["meta/d_flow"]), nh, rngs=nnx.Rngs(0)), z)
    m0, m1 = _masks(z)
    args = [tokens(z[k]) for k in ("in/x0", "in/x1", "in/flow_feature0", "in/flow_feature1", "in/pos0", "in/pos1")]
    gd, params, rest = nnx.split(layer, nnx.Param, ...)

    def out(p, which):
        o = nnx.merge(gd, p, rest)(*args, hw0, hw1, m0, m1, ds0, ds1)
        return jnp.sum(o[0] ** 2) + jnp.sum(o[1] ** 2) if which == "features" else jnp.sum(o[4] ** 2) + jnp.sum(o[5] ** 2)

    for which, expect_zero in (("features", True), ("flows", False)):
        g = jax.jit(jax.grad(out), static_argnums=1)(params, which)
        head = max(float(jnp.abs(g["flow_decoder_0"]["kernel"][...]).max()), float(jnp.abs(g["flow_decoder_2"]["kernel"][...]).max()))
        assert (head == 0.0) == expect_zero, (which, head)


@pytest.mark.slow
def test_aspanformer_checkpoint_loads_into_the_loftr_interaction():
    """ASpanFormer's coarse transformer under its checkpoint names (`loftr_coarse.*`, also with
    Lightning's `matcher.` prefix) loads into interaction="loftr", attention="aspan" and computes
    the original's output there; a checkpoint that does not fit is one clear error."""
    from flax import nnx

    from adamatcher_jax import AdaMatcher, tiny
    from adamatcher_jax.convert import CheckpointError, load_aspanformer

    z = _load("aspan_transformer_16x16_16x24_h8_mask")
    nh, hw0, hw1, ds0, ds1 = _meta(z)
    cfg = tiny(interaction="loftr", attention="aspan", nhead=nh, aspan_block_order="released")
    model = AdaMatcher(cfg, rngs=nnx.Rngs(0))
    assert len(model.feature_interaction.transformer.layers) == 4  # ASpanFormer's layer_num
    model.feature_interaction.transformer.layers = nnx.List(list(model.feature_interaction.transformer.layers)[2:])  # the fixture has 2
    sd = {"matcher.loftr_coarse." + k: v for k, v in _params(z).items()}
    load_aspanformer(model, sd)
    m0, m1 = (jnp.asarray(z[f"in/mask{i}"][0]) for i in (0, 1))
    args = [tokens(z[k]) for k in ("in/feat0", "in/feat1", "in/pos_encoding0", "in/pos_encoding1")]
    with jax.default_matmul_precision(HIGHEST):
        out = jax.jit(lambda *a: model.feature_interaction.transformer(*a, hw0, hw1, m0, m1, ds0, ds1))(*args)
    np.testing.assert_allclose(out.feat1, z["released/out/feat1"][0], atol=2e-4)
    # the interaction itself (its own sine encoding, bool masks, ASpanFormer's pooling rule) runs
    # the transformer and hands every span layer's flows to the loss
    inter = jax.jit(lambda a, b: model.feature_interaction(a, b, hw0, hw1, m0, m1))(args[0], args[1])
    assert inter.y1.shape == (384, 32) and inter.flows0.shape == (2, 256, 4) and inter.flows1.shape == (2, 384, 4)
    assert np.isfinite(np.asarray(inter.y0)).all() and np.array_equal(np.asarray(inter.cas0).reshape(-1), np.asarray(m0, np.float32))
    with pytest.raises(CheckpointError, match=r"missing keys \(1\): loftr_coarse.layers.0.q_proj.weight"):
        load_aspanformer(model, {k: v for k, v in sd.items() if not k.endswith("layers.0.q_proj.weight")})
    with pytest.raises(CheckpointError, match="no 'loftr_coarse"):
        load_aspanformer(model, {"backbone.conv1.weight": np.zeros(1)})
    with pytest.raises(ValueError, match="interaction='loftr' and attention='aspan'"):
        load_aspanformer(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), sd)


def _quadtree_loftr_state_dict(d: int, layers: int, rng) -> dict:
    """A state dict with QuadTree-LoFTR's coarse-transformer names and shapes, read from its code
    (`FeatureMatching/src/loftr/loftr_module/transformer.py`: QuadtreeBlock = norm1, attn
    (QuadtreeAttention: 1x1-conv q/k/v without bias, py_att.weight [3], proj), norm2, mlp (fc1 to 4d,
    DWConv 3x3 depth-wise with bias, fc2)); random values."""
    shapes = {
        "norm1.weight": (d,), "norm1.bias": (d,),
        "attn.q_proj.weight": (d, d, 1, 1), "attn.k_proj.weight": (d, d, 1, 1), "attn.v_proj.weight": (d, d, 1, 1),
        "attn.py_att.weight": (3,), "attn.proj.weight": (d, d), "attn.proj.bias": (d,),
        "norm2.weight": (d,), "norm2.bias": (d,),
        "mlp.fc1.weight": (4 * d, d), "mlp.fc1.bias": (4 * d,),
        "mlp.dwconv.dwconv.weight": (4 * d, 1, 3, 3), "mlp.dwconv.dwconv.bias": (4 * d,),
        "mlp.fc2.weight": (d, 4 * d), "mlp.fc2.bias": (d,),
    }  # fmt: skip
    ones = ("norm1.weight", "norm2.weight")  # norm scales around 1
    return {
        f"loftr_coarse.layers.{i}.{k}": rng.normal(0, 0.2, s) + (1.0 if k in ones else 0.0)
        for i in range(layers)
        for k, s in shapes.items()
    }


@pytest.mark.slow
def test_quadtree_loftr_checkpoint_loads_into_the_loftr_interaction():
    """QuadTree-LoFTR's coarse weights under their checkpoint names load into
    interaction="loftr", attention="quadtree" (8 QuadtreeBlocks, every key used): the block's
    attention is the original module (fixture), and the block is x + attn(norm1(x), norm1(t)), then
    x + fc2(GELU(dwconv(ReLU(fc1(norm2(x)))))) (a NumPy reference written here from the original's
    code)."""
    import math

    from flax import nnx

    from adamatcher_jax import AdaMatcher, tiny
    from adamatcher_jax.convert import CheckpointError, load_quadtree_loftr

    erf = np.vectorize(math.erf)

    z = _load(QUADTREE[0])
    c, nh = z["in/x"].shape[-1], int(z["meta/nhead"])
    hw = tuple(int(v) for v in z["meta/grid_hw"])
    model = AdaMatcher(tiny(interaction="loftr", attention="quadtree", nhead=nh), rngs=nnx.Rngs(0))
    sd = _quadtree_loftr_state_dict(c, 8, np.random.default_rng(0))
    for k, v in _params(z).items():  # layer 0's attention: the fixture's
        sd[f"loftr_coarse.layers.0.attn.{k}"] = v
    load_quadtree_loftr(model, {"matcher." + k: v for k, v in sd.items()})
    block = model.feature_interaction.layers[0]
    x, t = (jnp.asarray(z[f"in/{n}"][0], jnp.float32) for n in ("x", "target"))
    with jax.default_matmul_precision(HIGHEST):
        np.testing.assert_allclose(jax.jit(lambda a, b: block.attn(a, b, hw, hw))(x, t), z["out/module_out"][0], atol=2e-5, rtol=1e-5)
        got, att = jax.jit(lambda a, b: (block(a, b, grids=(hw, hw)), block.attn(block.norm1(a), block.norm1(b), hw, hw)))(x, t)

    p = {k[len("loftr_coarse.layers.0.") :]: v for k, v in sd.items() if k.startswith("loftr_coarse.layers.0.")}

    def ln(a, w, b):
        m = a.mean(-1, keepdims=True)
        return (a - m) / np.sqrt(((a - m) ** 2).mean(-1, keepdims=True) + 1e-5) * w + b

    y = np.asarray(x, np.float64) + np.asarray(att, np.float64)
    h = np.maximum(ln(y, p["norm2.weight"], p["norm2.bias"]) @ p["mlp.fc1.weight"].T + p["mlp.fc1.bias"], 0).reshape(*hw, -1)
    hp = np.pad(h, ((1, 1), (1, 1), (0, 0)))
    k = p["mlp.dwconv.dwconv.weight"][:, 0]  # [4d, 3, 3]
    dw = sum(hp[i : i + hw[0], j : j + hw[1]] * k[:, i, j] for i in range(3) for j in range(3)) + p["mlp.dwconv.dwconv.bias"]
    g = 0.5 * dw * (1 + erf(dw / np.sqrt(2)))
    want = y + g.reshape(-1, g.shape[-1]) @ p["mlp.fc2.weight"].T + p["mlp.fc2.bias"]
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=1e-4)
    # the interaction runs its 8 blocks as (self, cross) pairs, masks honoured
    m = jnp.arange(hw[0] * hw[1]) % hw[1] < hw[1] - 3
    inter = jax.jit(lambda a, b: model.feature_interaction(a, b, hw, hw, m, m))(x, t)
    assert np.isfinite(np.asarray(inter.y0)).all() and inter.y1.shape == x.shape
    with pytest.raises(CheckpointError, match=r"unexpected keys \(1\): loftr_coarse.layers.8.norm1.weight"):
        load_quadtree_loftr(model, {**sd, "loftr_coarse.layers.8.norm1.weight": np.ones(c)})
    with pytest.raises(ValueError, match="interaction='loftr' and attention='quadtree'"):
        load_quadtree_loftr(AdaMatcher(tiny(attention="quadtree"), rngs=nnx.Rngs(0)), sd)
