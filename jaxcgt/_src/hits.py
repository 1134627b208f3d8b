"""The hit record: four 32-bit values per ray, as in pbrt and tinybvh, and the surface
(points, normals) when a query asks for it."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Hits", "closest", "merge", "BIG_ID"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Hits:
    """Closest hits of ``N`` rays.

    Attributes:
      t: ``(N,) float32`` ray parameter of the hit, ``inf`` on a miss.
      prim: ``(N,) int32`` triangle index, ``-1`` on a miss.
      u, v: ``(N,) float32`` barycentric weights of the triangle's vertices 1 and 2.
      point, geometric_normal, normal: ``(N, 3)`` hit point, the face's unit normal (by
        its winding, not turned towards the ray) and the normal interpolated from the
        mesh's area-weighted vertex normals (same side), ``0`` at a miss; None unless the
        query was made with ``surface=True``.

    A query of a single ``(3,)`` ray gives scalars (and ``(3,)`` vectors).
    """

    t: jax.Array
    prim: jax.Array
    u: jax.Array
    v: jax.Array
    point: jax.Array | None = None
    geometric_normal: jax.Array | None = None
    normal: jax.Array | None = None

    @property
    def hit(self):
        """``(N,) bool`` True where the ray hit something."""
        return self.prim >= 0

    def numpy(self) -> dict:
        """The record as NumPy arrays: ``{"t", "prim", "u", "v", "hit"}`` and, when
        computed, ``"point"``, ``"geometric_normal"`` and ``"normal"``."""
        out = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)
               if getattr(self, f.name) is not None}
        out["hit"] = out["prim"] >= 0
        return out


BIG_ID = 1 << 30


def closest(t, ids, axis=-1):
    """Reduce candidate hits ``t`` with triangle ``ids`` (broadcast) along ``axis``: smallest
    ``t``, and on an exact tie the lowest triangle id (a deterministic rule that every
    method shares). Two plain reductions vectorise far better on XLA:CPU than an argmin."""
    tb = jnp.min(t, axis=axis)
    pb = jnp.min(jnp.where(t == jnp.expand_dims(tb, axis), ids, BIG_ID), axis=axis)
    return tb, jnp.where(tb < jnp.inf, pb, -1)


def merge(t_best, p_best, t, p):
    """Keep the closer of two (t, prim) candidates; the lower id wins exact ties."""
    better = (t < t_best) | ((t == t_best) & (t < jnp.inf) & (p < p_best))
    return jnp.where(better, t, t_best), jnp.where(better, p, p_best)
