"""The hit record: four 32-bit values per ray, as in pbrt and tinybvh."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["Hits", "empty_hits", "closer"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Hits:
    """Closest hits of ``N`` rays.

    Attributes:
      t: ``(N,) float32`` ray parameter of the hit, ``inf`` on a miss.
      prim: ``(N,) int32`` triangle index, ``-1`` on a miss.
      u, v: ``(N,) float32`` barycentric weights of the triangle's vertices 1 and 2.
    """

    t: jax.Array
    prim: jax.Array
    u: jax.Array
    v: jax.Array

    @property
    def hit(self):
        """``(N,) bool`` True where the ray hit something."""
        return self.prim >= 0


def empty_hits(shape) -> Hits:
    return Hits(t=jnp.full(shape, jnp.inf, jnp.float32), prim=jnp.full(shape, -1, jnp.int32),
                u=jnp.zeros(shape, jnp.float32), v=jnp.zeros(shape, jnp.float32))


def closer(best: Hits, t, prim, u, v, axis=-1) -> Hits:
    """Merge candidate hits ``t (..., K)`` into ``best (...)``: smallest ``t`` wins, and on
    an exact tie the candidate that comes first (earlier ``axis`` position) wins."""
    j = jnp.argmin(t, axis=axis)
    take = lambda a: jnp.take_along_axis(a, j[..., None], axis=axis)[..., 0]
    tc = take(t)
    better = tc < best.t
    return Hits(t=jnp.where(better, tc, best.t),
                prim=jnp.where(better, take(prim), best.prim),
                u=jnp.where(better, take(u), best.u),
                v=jnp.where(better, take(v), best.v))
