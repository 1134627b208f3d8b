"""Hit records: the winning triangle's barycentrics, computed once per ray.

Traversals only track ``(t, prim)``; ``u, v`` are recomputed here for the winner (pbrt builds
its surface record once, for the winning hit, for the same reason). `differentiable_hits`
re-intersects the winner once more with plain arithmetic, so a query's outputs carry
derivatives (both modes) while the traversal stays outside the differentiated path, and adds
hit points and normals when asked.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import lax

from .hits import Hits
from .mesh import vertex_normals
from .numerics import fence, max_last, safe_normalize, scale_directions, sum_last
from .triangle import (STAND_IN_RAY, STAND_IN_TRIANGLE, dominant_axis, intersect_canonical,
                       original_barycentrics, permute_xyz, pick_xyz, ray_dir, split_tris,
                       split_xyz)

__all__ = ["finish_hits", "raw_hits", "frame_tris", "winner_triangles", "stand_in",
           "moller_trumbore", "differentiable_hits"]


def frame_tris(tris, perm):
    """Permute canonical ``tris (..., 3, 3)`` to the ray frame ``perm (..., 3)``."""
    return split_tris(permute_xyz(tris, perm[..., None, :]))


#: rays per chunk of `finish_hits`: fenced chunks of 8,192-16,384 rays, small enough for
#: the cache, ran 530K rays in 17 ms against 29 for the whole batch at once (Marbles, one
#: device); fenced whole-batch arrays went to memory and back (50 ms)
RECORD_CHUNK = 8192


def finish_hits(grid, origins, directions, t, prim, scale=None) -> Hits:
    """Hits with ``u, v`` of the original vertices 1 and 2 of ``prim`` (0 on a miss).

    ``t`` is recomputed for the winner in the ray's own shear frame (the frame every method
    tests it in), precisely (`triangle.intersect_canonical`), and carries derivatives
    without the traversal's loop. Rays go through in chunks of `RECORD_CHUNK`, each
    behind a conditional: a chunk without a hit (a frame's background) is passed as its
    misses, and a chunk with one is computed as before, most likely from operands the
    conditional materialises once, since it runs faster too (1M camera rays, one device:
    Hand, 16% hits, 56 -> 22 ms; 1M rays from inside a sphere, all hits, 50 -> 31;
    compacting the hits instead cost more than it saved).
    ``scale``: the rays' exponents when ``t`` is that of rays scaled by ``2 ** scale``
    (`numerics.scale_rays`, applied a chunk at a time); ``t`` stays in those units."""
    n, c = t.shape[0], RECORD_CHUNK
    rays = (origins, directions, t, prim) + (() if scale is None else (scale,))

    def finish(o, d, t, p, *k):
        return _finish(grid, o, scale_directions(d, *k), t, p)
    if n <= c:
        return finish(*rays)

    def chunk(i, out):       # the last chunk overlaps the one before (no padded copies)
        start = jnp.minimum(i * c, n - c)
        part = tuple(lax.dynamic_slice_in_dim(a, start, c) for a in rays)
        h = lax.cond(jnp.any(part[3] >= 0), lambda r: finish(*r),
                     lambda r: raw_hits(r[2], r[3]), part)
        return jax.tree.map(lambda a, b: lax.dynamic_update_slice_in_dim(a, b, start, 0),
                            out, h)
    shapes = jax.eval_shape(lambda: finish(*rays))
    out = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return lax.fori_loop(0, -(-n // c), chunk, out)


def _finish(grid, origins, directions, t, prim) -> Hits:
    """`finish_hits` of one chunk. Written per coordinate, with selects for the frame's
    permutation (the same arithmetic through ``(N, 3)`` gathers, `take_along_axis`, and
    reductions over an axis of 3 took 31 against 21 ms for 512K rays, one device), and
    fenced (`numerics.fence`) between the frame's values and the test, which XLA
    otherwise recomputes in each of about 17 fusions (611 against 435 flops a ray)."""
    hit = prim >= 0
    p = jnp.maximum(prim, 0)
    o3, d3 = split_xyz(origins), split_xyz(directions)
    kz = dominant_axis(d3)
    perm = ((kz + 1) % 3, (kz + 2) % 3, kz)
    o_p = [pick_xyz(o3, k) for k in perm]
    d_p = [pick_xyz(d3, k) for k in perm]
    shear = [d_p[0] / d_p[2], d_p[1] / d_p[2], 1.0 / d_p[2]]
    tri = split_tris(grid.tris[p])
    tri_p = [[pick_xyz(v, k) for k in perm] for v in tri]
    n_p = [pick_xyz(split_xyz(grid.normals[p]), k) for k in perm]
    # barycentrics of the winner only; the edge-on and resolution rules do not apply
    # (it already hit)
    dd = ray_dir(d_p)
    dd[3] = jnp.zeros_like(dd[3])
    o_p, shear, tri_p, n_p, dd = fence((o_p, shear, tri_p, n_p, dd), grid.tris)
    t_own, b1, b2 = intersect_canonical(o_p, shear, -jnp.inf, jnp.inf, tri_p, dd, n_p,
                                        precise=True, resolved=False)
    u, v = original_barycentrics(grid.tri_order[p], b1, b2)
    t = jnp.where(jnp.isfinite(t_own), t_own, t)
    return Hits(t=jnp.where(hit, t, jnp.inf), prim=jnp.where(hit, prim, -1),
                u=jnp.where(hit, u, 0.0), v=jnp.where(hit, v, 0.0))


def raw_hits(t, prim) -> Hits:
    """A traversal's own ``(t, prim)`` as `Hits`, without the winner's record (``u = v =
    0``; ``t`` the traversal's ordering distance, within rounding of `finish_hits`'s):
    what needs only which triangle was hit (a frame's rays, whose surface is recomputed
    from ``prim``; shadow rays) skips `finish_hits`."""
    hit = prim >= 0
    zero = jnp.zeros_like(t)
    return Hits(t=jnp.where(hit, t, jnp.inf), prim=jnp.where(hit, prim, -1), u=zero, v=zero)


def winner_triangles(grid, prim):
    """``(N, 3, 3)`` vertices of triangle ``prim`` in the mesh's own order (the grid keeps
    them sorted, `triangle.canonical_triangles`); triangle 0's for ``prim = -1``."""
    p = jnp.maximum(prim, 0)
    canon, order = grid.tris[p], grid.tri_order[p]
    pick = order[:, :, None] == jnp.arange(3, dtype=order.dtype)  # (N, sorted j, original i)
    return jnp.sum(jnp.where(pick[..., None], canon[:, :, None, :], 0.0), axis=1)


def _dot(a, b):
    return sum_last(a * b)


def _straight_through(exact, smooth):
    """``exact``'s value with ``smooth``'s derivatives (their difference, zero in value,
    is dropped where rounding made it non-finite)."""
    delta = smooth - lax.stop_gradient(smooth)
    return exact + jnp.where(jnp.isfinite(delta), delta, 0.0)


def stand_in(hit, tri, origins, directions):
    """``tri (N, 3, 3)``, origins and directions, with `triangle.STAND_IN_TRIANGLE` and
    `triangle.STAND_IN_RAY` where ``hit`` is False: what a miss computes is then computed
    on constants, so no value or derivative of the scene reaches it."""
    h3 = hit[:, None]
    tri = jnp.where(hit[:, None, None], tri, jnp.asarray(STAND_IN_TRIANGLE, tri.dtype))
    o = jnp.where(h3, origins, jnp.asarray(STAND_IN_RAY[0], origins.dtype))
    d = jnp.where(h3, directions, jnp.asarray(STAND_IN_RAY[1], directions.dtype))
    return tri, o, d


def moller_trumbore(tri, o, d, reciprocal=None):
    """Plain differentiable ray/triangle arithmetic for a triangle known to be hit:
    ``(t, b1, b2, e1, e2)`` (``b1, b2`` the weights of vertices 1 and 2, ``e1, e2`` the
    edges from vertex 0). ``reciprocal(det)`` defaults to ``1 / det`` (1 where det = 0)."""
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    pvec = jnp.cross(d, e2)
    det = _dot(e1, pvec)
    inv = 1.0 / jnp.where(det != 0, det, 1.0) if reciprocal is None else reciprocal(det)
    tvec = o - v0
    qvec = jnp.cross(tvec, e1)
    return _dot(e2, qvec) * inv, _dot(tvec, pvec) * inv, _dot(d, qvec) * inv, e1, e2


def differentiable_hits(grid, origins, directions, hits: Hits, surface: bool = False,
                        normals=None) -> Hits:
    """``hits`` (found by a traversal on non-differentiated inputs) with ``t, u, v``
    differentiable with respect to ``origins``, ``directions`` and the grid's vertices, by
    re-intersecting each winner (Moller-Trumbore): the values stay the traversal's
    exactly, the derivatives are the re-intersection's. With ``surface``, also the hit
    ``point`` (``o + t d``), the unit ``geometric_normal`` (``e1 x e2`` of the face's own
    vertex order) and the ``normal`` interpolated from area-weighted vertex normals (when
    the grid knows its mesh's faces; else the geometric one), all ``0`` at a miss, where
    every derivative is ``0``. ``normals``: the mesh's `mesh.vertex_normals`, when computed
    already (for rays a chunk at a time)."""
    hit = hits.hit
    h3 = hit[:, None]
    tri, o, d = stand_in(hit, winner_triangles(grid, hits.prim), origins, directions)
    # directions scaled to about unit length by a power of two (exact): nothing below
    # overflows for the magnitudes a query accepts
    scale = lax.stop_gradient(max_last(jnp.abs(d)))
    k = jnp.exp2(-jnp.floor(jnp.log2(jnp.where(scale > 0, scale, 1.0))))
    t_s, u_s, v_s, e1, e2 = moller_trumbore(tri, o, d * k[:, None])
    t_s = t_s * k
    t = jnp.where(hit, _straight_through(hits.t, t_s), jnp.inf)
    u = jnp.where(hit, _straight_through(hits.u, u_s), 0.0)
    v = jnp.where(hit, _straight_through(hits.v, v_s), 0.0)
    out = dataclasses.replace(hits, t=t, u=u, v=v)
    if not surface:
        return out
    tt = jnp.where(hit, t, 0.0)[:, None]
    point = jnp.where(h3, o + tt * d, 0.0)
    ng = safe_normalize(jnp.cross(e1, e2))
    if grid.faces is not None and grid.vertices is not None:
        vn = vertex_normals(grid.vertices, grid.faces) if normals is None else normals
        corner = vn[grid.faces[jnp.maximum(hits.prim, 0)]]            # (N, 3, 3)
        corner = jnp.where(hit[:, None, None], corner, ng[:, None, :])
        w = jnp.stack([1.0 - u - v, u, v], axis=-1)[..., None]
        raw = jnp.sum(w * corner, axis=1)
        flat = sum_last(raw * raw) < 1e-12
        ns = jnp.where(flat[:, None], ng, safe_normalize(raw))
    else:
        ns = ng
    return dataclasses.replace(out, point=point, geometric_normal=jnp.where(h3, ng, 0.0),
                               normal=jnp.where(h3, ns, 0.0))
