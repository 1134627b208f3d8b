"""Brute-force tracer: every ray against every triangle, chunked so memory stays bounded.

The reference every fast traversal is compared with in jitted form (the tests also have a
float64 NumPy reference of their own).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from .hits import closest, merge
from .record import finish_hits, frame_tris, raw_hits
from .triangle import frame_normals, intersect_canonical, ray_dir, ray_frame, split_xyz

__all__ = ["trace_brute"]


@functools.partial(jax.jit, static_argnames=("any_hit", "ray_chunk", "tri_chunk", "record"))
def trace_brute(grid, origins, directions, tmin, tmax, any_hit=False, ray_chunk=256,
                tri_chunk=512, record=True):
    """Closest (or any) hit of ``origins/directions (N, 3)`` against all of ``grid.tris``
    (without the winner's record unless ``record``: `record.raw_hits`)."""
    n = origins.shape[0]
    f = grid.tris.shape[0]
    nr = -(-n // ray_chunk) * ray_chunk
    nt = -(-f // tri_chunk) * tri_chunk
    pad = lambda a, m, v: jnp.concatenate([a, jnp.full((m - a.shape[0],) + a.shape[1:], v,
                                                       a.dtype)])
    o = pad(origins, nr, 0.0).reshape(-1, ray_chunk, 3)
    d = pad(directions, nr, 1.0).reshape(-1, ray_chunk, 3)
    t0 = pad(tmin, nr, 0.0).reshape(-1, ray_chunk)
    t1 = pad(tmax, nr, -1.0).reshape(-1, ray_chunk)
    tr = pad(grid.tris, nt, 0.0).reshape(-1, tri_chunk, 3, 3)
    tn = pad(grid.normals, nt, 0.0).reshape(-1, tri_chunk, 3)
    tv = pad(grid.tri_valid, nt, False).reshape(-1, tri_chunk)
    ids = jnp.arange(nt, dtype=jnp.int32).reshape(-1, tri_chunk)

    def ray_block(args):
        o, d, t0, t1 = args
        fr = ray_frame(d)
        o_p = split_xyz(jnp.take_along_axis(o, fr.perm, axis=-1)[:, None, :])
        s = split_xyz(fr.s[:, None, :])
        d_p = ray_dir(split_xyz(jnp.take_along_axis(d, fr.perm, axis=-1)[:, None, :]))

        def tri_block(best, blk):
            tt, nn, vv, ii = blk
            t_hi = t1 if any_hit else jnp.minimum(t1, best[0])
            tri_p = frame_tris(tt[None], fr.perm[:, None, :])
            n_p = frame_normals(nn[None], fr.perm[:, None, :])
            t, _, _ = intersect_canonical(o_p, s, t0[:, None], t_hi[:, None], tri_p, d_p, n_p)
            t = jnp.where(vv[None], t, jnp.inf)
            return merge(*best, *closest(t, ii[None])), None

        init = (jnp.full((ray_chunk,), jnp.inf), jnp.full((ray_chunk,), -1, jnp.int32))
        best, _ = lax.scan(tri_block, init, (tr, tn, tv, ids))
        return best

    t, prim = lax.map(ray_block, (o, d, t0, t1))
    t, prim = t.reshape(-1)[:n], prim.reshape(-1)[:n]
    return finish_hits(grid, origins, directions, t, prim) if record else raw_hits(t, prim)
