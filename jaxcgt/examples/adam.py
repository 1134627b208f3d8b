"""Adam (Kingma and Ba, 2015) over any pytree of parameters: the optimiser the examples
share, a few lines rather than a dependency."""

from __future__ import annotations

import jax
import jax.numpy as jnp

B1, B2, EPS = 0.9, 0.999, 1e-8


def init(params):
    """The first and second moment estimates, zero."""
    zeros = jax.tree.map(jnp.zeros_like, params)
    return zeros, zeros


def step(params, grads, state, k: int, lr: float):
    """Step ``k`` (from 1): ``(params, state)`` after one bias-corrected Adam update."""
    m, s = state
    m = jax.tree.map(lambda a, b: B1 * a + (1 - B1) * b, m, grads)
    s = jax.tree.map(lambda a, b: B2 * a + (1 - B2) * b * b, s, grads)
    params = jax.tree.map(
        lambda p, a, b: p - lr * (a / (1 - B1 ** k)) / (jnp.sqrt(b / (1 - B2 ** k)) + EPS),
        params, m, s)
    return params, (m, s)
