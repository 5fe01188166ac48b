"""Functional entry points: pure (variables, images) -> Matches functions for jit / vmap / grad."""

from __future__ import annotations

from flax import nnx

from .nn.model import AdaMatcher


def functional(model: AdaMatcher, *, differentiable: bool = False, return_intermediates: bool = False, batch_axis: str | None = None):
    """Split `model` into a pure function and its variables.

    Returns (apply, variables) with variables = (params, rest) (rest: BatchNorm statistics) and
    `apply(variables, image0, image1, mask0=None, mask1=None, scale0=None, scale1=None)`, a pure
    function of one pair: `jax.jit(apply)` compiles once per input shape, `jax.vmap(apply,
    in_axes=(None, 0, 0))` matches a batch of same-size pairs, and `jax.grad` differentiates it
    (use differentiable=True to refine every slot in one reverse-mode friendly pass).
    batch_axis: when `apply` runs under `jax.vmap(..., axis_name=batch_axis)`, pairs share one
    refinement canvas (the largest the batch needs) instead of every canvas being evaluated.
    """
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def apply(variables, image0, image1, mask0=None, mask1=None, scale0=None, scale1=None):
        p, r = variables
        m = nnx.merge(graphdef, p, r)
        return m(
            image0,
            image1,
            mask0,
            mask1,
            scale0,
            scale1,
            differentiable=differentiable,
            return_intermediates=return_intermediates,
            batch_axis=batch_axis,
        )

    return apply, (params, rest)
