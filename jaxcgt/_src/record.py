"""Hit records: the winning triangle's barycentrics, computed once per ray.

Traversals only track ``(t, prim)``; ``u, v`` are recomputed here for the winner (pbrt builds
its surface record once, for the winning hit, for the same reason).
"""

from __future__ import annotations

import jax.numpy as jnp

from .hits import Hits
from .triangle import (intersect_canonical, original_barycentrics, permute_xyz, ray_dir,
                       ray_frame, split_tris, split_xyz, frame_normals)

__all__ = ["finish_hits", "frame_tris"]


def frame_tris(tris, perm):
    """Permute canonical ``tris (..., 3, 3)`` to the ray frame ``perm (..., 3)``."""
    return split_tris(permute_xyz(tris, perm[..., None, :]))


def finish_hits(grid, origins, directions, t, prim) -> Hits:
    """Hits with ``u, v`` of the original vertices 1 and 2 of ``prim`` (0 on a miss).

    ``t`` is recomputed for the winner in the ray's own shear frame (the frame every method
    tests it in), precisely (`triangle.intersect_canonical`), and carries derivatives
    without the traversal's loop."""
    fr = ray_frame(directions)
    hit = prim >= 0
    p = jnp.maximum(prim, 0)
    o_p = jnp.take_along_axis(origins, fr.perm, axis=-1)
    tri_p = frame_tris(grid.tris[p], fr.perm)
    d_p = ray_dir(split_xyz(jnp.take_along_axis(directions, fr.perm, axis=-1)))
    # barycentrics of the winner only; the edge-on rule does not apply (it already hit)
    d_p[3] = jnp.zeros_like(d_p[3])
    t_own, b1, b2 = intersect_canonical(split_xyz(o_p), split_xyz(fr.s), -jnp.inf, jnp.inf,
                                        tri_p, d_p, frame_normals(grid.normals[p], fr.perm),
                                        precise=True)
    u, v = original_barycentrics(grid.tri_order[p], b1, b2)
    t = jnp.where(jnp.isfinite(t_own), t_own, t)
    return Hits(t=jnp.where(hit, t, jnp.inf), prim=jnp.where(hit, prim, -1),
                u=jnp.where(hit, u, 0.0), v=jnp.where(hit, v, 0.0))
