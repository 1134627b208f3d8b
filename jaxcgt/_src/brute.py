"""Brute-force tracer: every ray against every triangle, chunked so memory stays bounded.

The reference every fast traversal is compared with in jitted form (the tests also have a
float64 NumPy reference of their own).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from .hits import Hits, closer, empty_hits
from .triangle import intersect_triangles, ray_shear

__all__ = ["trace_brute"]


@functools.partial(jax.jit, static_argnames=("any_hit", "ray_chunk", "tri_chunk"))
def trace_brute(tris, tri_valid, origins, directions, tmin, tmax, any_hit=False,
                ray_chunk=256, tri_chunk=512) -> Hits:
    """Closest (or any) hit of ``origins/directions (N, 3)`` against ``tris (F, 3, 3)``."""
    n = origins.shape[0]
    f = tris.shape[0]
    nr = -(-n // ray_chunk) * ray_chunk
    nt = -(-f // tri_chunk) * tri_chunk
    pad = lambda a, m, v: jnp.concatenate([a, jnp.full((m - a.shape[0],) + a.shape[1:], v,
                                                       a.dtype)])
    o = pad(origins, nr, 0.0).reshape(-1, ray_chunk, 3)
    d = pad(directions, nr, 1.0).reshape(-1, ray_chunk, 3)
    t0 = pad(tmin, nr, 0.0).reshape(-1, ray_chunk)
    t1 = pad(tmax, nr, -1.0).reshape(-1, ray_chunk)
    tr = pad(tris, nt, 0.0).reshape(-1, tri_chunk, 3, 3)
    tv = pad(tri_valid, nt, False).reshape(-1, tri_chunk)
    ids = jnp.arange(nt, dtype=jnp.int32).reshape(-1, tri_chunk)

    def ray_block(args):
        o, d, t0, t1 = args
        sh = ray_shear(d)
        sh1 = type(sh)(*(m[:, None] for m in sh))

        def tri_block(best, blk):
            tt, vv, ii = blk
            t1_eff = jnp.minimum(t1, best.t) if not any_hit else t1
            t, u, v = intersect_triangles(o[:, None], sh1, t0[:, None], t1_eff[:, None],
                                          tt[None])
            t = jnp.where(vv[None], t, jnp.inf)
            prim = jnp.broadcast_to(ii[None], t.shape)
            return closer(best, t, prim, u, v), None

        best, _ = lax.scan(tri_block, empty_hits((ray_chunk,)), (tr, tv, ids))
        return best

    out = lax.map(ray_block, (o, d, t0, t1))
    return jax.tree.map(lambda a: a.reshape(-1)[:n], out)
