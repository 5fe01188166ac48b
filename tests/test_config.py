"""Presets: valid configs whose sizes grow tiny < small < outdoor."""

import jax
import numpy as np
from flax import nnx

from adamatcher_jax import AdaMatcher
from adamatcher_jax.config import PRESETS, small, tiny


def _params(cfg):
    model = nnx.eval_shape(lambda: AdaMatcher(cfg))  # shapes only, no random init
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


def test_presets_are_valid_and_ordered():
    assert set(PRESETS) == {"tiny", "small", "outdoor"}
    n = {name: _params(f()) for name, f in PRESETS.items()}
    assert n["tiny"] < n["small"] < n["outdoor"]
    assert 3 * n["tiny"] < n["small"] < 6 * n["tiny"]  # "about 4x tiny's parameters"
    s = small()
    assert s.d_model == s.block_dims[2] and s.d_fine == s.block_dims[0]
    assert small(max_matches=64).max_matches == 64 and tiny().d_model < s.d_model
