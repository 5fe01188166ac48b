"""Bad input: clear errors at the boundary, or a valid empty result (never NaN in a valid slot)."""

import jax
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax.api import functional
from adamatcher_jax.config import AdaMatcherConfig, tiny
from adamatcher_jax.nn.model import AdaMatcher


@pytest.fixture(scope="module")
def model():
    return AdaMatcher(tiny(max_matches=32, fine_chunk=16, fine_canvas_sizes=(5, 25)), rngs=nnx.Rngs(0))


@pytest.mark.parametrize(
    "im0, match",
    [
        (np.zeros((64, 96), np.float32), "must be an \\[H, W, 3\\] RGB array"),
        (np.zeros((1, 64, 96, 3), np.float32), "must be an \\[H, W, 3\\] RGB array"),
        (np.zeros((64, 96, 1), np.float32), "must have 3 channels"),
        (np.zeros((3, 64, 96), np.float32), "must have 3 channels"),
        (np.zeros((60, 96, 3), np.float32), "multiples of 32"),
        (np.zeros((64, 100, 3), np.float32), "multiples of 32"),
        (np.zeros((64, 96, 3), np.uint8), "floating point"),
    ],
)
def test_shape_errors(model, im0, match):
    with pytest.raises(ValueError, match=match):
        model(im0, np.zeros((64, 96, 3), np.float32))


def test_mask_and_scale_errors(model):
    im = np.zeros((64, 96, 3), np.float32)
    with pytest.raises(ValueError, match="mask for image0 must have shape"):
        model(im, im, mask0=np.ones((32, 96), bool))
    with pytest.raises(ValueError, match="scale for image1"):
        model(im, im, scale1=np.ones((3,), np.float32))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["nan", "constant", "zeros"])
def test_degenerate_images_give_valid_empty_or_finite(model, kind):
    apply, var = functional(model)
    im = {
        "nan": np.full((64, 96, 3), np.nan, np.float32),
        "constant": np.full((64, 96, 3), 0.5, np.float32),
        "zeros": np.zeros((64, 96, 3), np.float32),
    }[kind]
    out = jax.jit(apply)(var, im, im)
    v = np.asarray(out.valid)
    for x in (out.keypoints0, out.keypoints1, out.confidence, out.std):
        assert np.isfinite(np.asarray(x)[v]).all()
    if kind == "nan":
        assert not v.any()
    # constant images still differ by the positional encoding: matches may appear, finite ones
    if kind != "nan":
        assert np.isfinite(np.asarray(out.scale)) and np.isfinite(np.asarray(out.covisibility0)).all()


def test_config_validation():
    with pytest.raises(ValueError, match="fine_canvas_sizes"):
        AdaMatcherConfig(fine_canvas_sizes=(5, 10))
    with pytest.raises(ValueError, match="d_model"):
        AdaMatcherConfig(d_model=128)
    cfg = tiny()
    assert AdaMatcherConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown AdaMatcherConfig keys"):
        AdaMatcherConfig.from_dict({"nope": 1})
