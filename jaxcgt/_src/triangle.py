"""Watertight ray/triangle intersection (Woop, Benthin, Wald, JCGT 2013).

A ray is mapped by a shear onto the ``+z`` axis through its origin, and triangles are tested
with 2D edge functions in that frame. The shear axis ``kz`` is any axis with ``d[kz] != 0``
(the largest component for single rays, the packet's major axis for CGT packets).

Watertightness does not rely on the paper's double-precision fallback. Triangles are stored
with their vertices in lexicographic order of world position (`canonical_triangles`), and the
edge functions are always evaluated as ``e(Vi, Vj)`` with ``i < j``: two triangles sharing an
edge compute it from the same two points in the same order, so their signs are exact opposites
whatever FMA contraction XLA applies, and a ray through a shared edge hits at least one of
its triangles. The vertex order is ray-independent, so the test needs no per-pair selects.

Which triangle a ray hits is decided by the edge functions; the distance ``t`` is taken
along the triangle's unit normal ``n`` (computed once per build from the two edges at the
largest angle, `unit_normals`): ``t = n.(p - o) / n.d`` for the hit point ``p``. The edge
functions' own ``t = sum(w_i z_i) / det`` projects ``p`` on the shear axis, so the
barycentrics' rounding (large on a sliver, whose projected area is small) moves it along
the triangle and into ``t``; along the normal that motion cancels. The winner's ``t`` (see
``precise``) is within about ``eps * max|v_i - o| / (|d| cos)`` for the angle between the
ray and the normal; the traversals compare candidates by ``n.(v0 - o) / n.d``, which on a
sliver can be off by its aspect ratio times that.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["STAND_IN_TRIANGLE", "STAND_IN_RAY", "RayFrame", "ray_frame", "permute_xyz",
           "intersect_canonical",
           "canonical_triangles", "canonical_with_normals", "original_barycentrics",
           "intersect_triangles",
           "split_xyz", "split_tris", "unit_normals", "world_normals", "frame_normals",
           "ray_dir", "pick_xyz", "dominant_axis", "EDGE_ON", "UNRESOLVED"]


#: |cos| between a ray and a triangle's plane normal below which the triangle is seen
#: edge-on and not hit: there the edge functions are pure rounding noise and t is garbage
EDGE_ON = 3e-7


#: a triangle whose edge functions sum (twice its area in the ray's frame) to at most this
#: times ``(sum |x_i|) (sum |y_i|)`` of its vertices there is not resolved in float32: that
#: bounds the edge functions' own rounding, so their signs say nothing. It happens when a
#: small triangle is seen from far away: relative to the ray's origin its vertices round onto
#: (nearly) one point or line. Found by a fuzz: a 7e-5 triangle 3,000 units away, hit by a
#: ray that passed 0.63 units (2,600 ulps of the origin) from it. No ray hits such a triangle
UNRESOLVED = 2.0 ** -22


#: what a ray that hit nothing is re-intersected with (`record.differentiable_hits`,
#: `shading.surface`): a unit right triangle hit square on. The values there are thrown
#: away; computing them on constants keeps every derivative there exactly zero and finite
STAND_IN_TRIANGLE = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
STAND_IN_RAY = ((0.25, 0.25, 1.0), (0.0, 0.0, -1.0))


class RayFrame(NamedTuple):
    """Per-ray shear: ``perm (..., 3)`` = ``(kx, ky, kz)`` and ``s (..., 3)`` =
    ``(d_kx / d_kz, d_ky / d_kz, 1 / d_kz)``."""

    perm: jnp.ndarray
    s: jnp.ndarray


def ray_frame(directions, kz=None) -> RayFrame:
    d = jnp.asarray(directions, jnp.float32)
    if kz is None:
        kz = jnp.argmax(jnp.abs(d), axis=-1)
    kz = jnp.broadcast_to(kz, d.shape[:-1])
    perm = jnp.stack([(kz + 1) % 3, (kz + 2) % 3, kz], axis=-1)
    dp = jnp.take_along_axis(d, perm, axis=-1)
    dz = dp[..., 2]
    return RayFrame(perm, jnp.stack([dp[..., 0] / dz, dp[..., 1] / dz, 1.0 / dz], axis=-1))


def pick_xyz(x3, k):
    """Component ``k`` (an int array broadcasting with them) of 3 per-axis arrays, by
    selects (no gather, no ``(..., 3)`` layout)."""
    return jnp.where(k == 0, x3[0], jnp.where(k == 1, x3[1], x3[2]))


def dominant_axis(d3):
    """Index of the largest ``|d_c|`` of 3 per-axis arrays (the first of equals, as
    ``argmax``)."""
    ax, ay, az = (jnp.abs(x) for x in d3)
    return jnp.where((ax >= ay) & (ax >= az), 0, jnp.where(ay >= az, 1, 2))


def permute_xyz(x, perm):
    """``x[..., perm]`` for ``x (..., 3)`` and ``perm (..., 3)`` (broadcast, by selects)."""
    x0, x1, x2 = x[..., 0:1], x[..., 1:2], x[..., 2:3]
    return jnp.where(perm == 0, x0, jnp.where(perm == 1, x1, x2))


def intersect_canonical(o_p, s, tmin, tmax, tri_p, d_p, n_p, precise=False,
                        resolved=True):
    """Core test in ray-frame coordinates, structure of arrays.

    Args:
      o_p: 3 arrays (the origin's ``kx, ky, kz`` coordinates); s: 3 arrays (the shear).
      tmin, tmax: inclusive ray interval.
      tri_p: 3 x 3 nested arrays ``tri_p[vertex][coord]`` of canonical triangles
        (`canonical_triangles`), coordinates permuted like the origin.
      d_p: ``(dx, dy, dz, |d|)`` of the ray, permuted; n_p: ``(nx, ny, nz)`` unit triangle
        normals in the same frame (`ray_dir`, `frame_normals`), for the edge-on test and
        the plane's ``t``.
      precise: refine ``t`` with the barycentrics (see below; for one pair per ray).
      resolved: refuse triangles that float32 does not resolve in the ray's frame
        (`UNRESOLVED`); False for a winner's record, which hit already.
      Everything broadcasts (e.g. rays ``(R, 1)`` against triangles ``(1, T)``); keeping the
      big dimension innermost and coordinates apart lets XLA:CPU vectorise (about 2x faster
      than ``(..., 3)`` layouts).
    Returns:
      ``t, b1, b2``: ``t = inf`` on a miss; ``b1, b2`` weights of canonical vertices 1, 2.
    """
    x, y = [], []
    for i in range(3):
        ax, ay, az = tri_p[i][0] - o_p[0], tri_p[i][1] - o_p[1], tri_p[i][2] - o_p[2]
        if i == 0:
            a0 = (ax, ay, az)
        x.append(ax - s[0] * az)
        y.append(ay - s[1] * az)
    e01 = x[0] * y[1] - y[0] * x[1]
    e02 = x[0] * y[2] - y[0] * x[2]
    e12 = x[1] * y[2] - y[1] * x[2]
    w0, w1, w2 = e12, -e02, e01            # cyclic: e(1,2), e(2,0), e(0,1)
    neg = (w0 < 0) | (w1 < 0) | (w2 < 0)
    pos = (w0 > 0) | (w1 > 0) | (w2 > 0)
    det = w0 + w1 + w2
    # a ray (nearly) in the triangle's plane sees it edge-on: its edge functions are then
    # rounding noise, so the (well-conditioned) world-space n.d decides
    ndot = n_p[0] * d_p[0] + n_p[1] * d_p[1] + n_p[2] * d_p[2]
    ok = ~(neg & pos) & (det != 0) & (jnp.abs(ndot) > EDGE_ON * d_p[3])
    if resolved:
        # with FMA contraction e(A, B) and e(B, A) round differently, so vertices that
        # rounded onto one point give residues that can all share a sign (a false hit)
        # (the small factor first: coordinates near COORD_MAX must not overflow to inf)
        sx = UNRESOLVED * (jnp.abs(x[0]) + jnp.abs(x[1]) + jnp.abs(x[2]))
        ok = ok & (jnp.abs(det) > sx * (jnp.abs(y[0]) + jnp.abs(y[1]) + jnp.abs(y[2])))
    # t = n.(p - o) / n.d, measured along the normal. The traversals take p = v0; with
    # ``precise`` (the winner's record, `intersect_triangles`) p = v0 + b1 e1 + b2 e2, whose
    # n.e1 and n.e2 vanish in exact arithmetic but cancel the rounding of n along the
    # triangle (on a sliver, eps times its aspect ratio). That costs a third of the DDA's
    # speed when paid for every pair, so the loops order hits by the cheaper t.
    dot = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]       # noqa: E731
    inv = 1.0 / jnp.where(ok, det, 1.0)
    b1, b2 = w1 * inv, w2 * inv
    num = dot(n_p, a0)
    if precise:
        e1 = [tri_p[1][c] - tri_p[0][c] for c in range(3)]
        e2 = [tri_p[2][c] - tri_p[0][c] for c in range(3)]
        num = num + b1 * dot(n_p, e1) + b2 * dot(n_p, e2)
    t = num / jnp.where(ok, ndot, 1.0)
    hit = ok & (t >= tmin) & (t <= tmax)
    return jnp.where(hit, t, jnp.inf), b1, b2


def unit_normals(tri_p):
    """Unit normals ``(nx, ny, nz)`` of ``[vertex][coord]`` triangles (zero if degenerate).

    The cross product is taken of the two edges at the triangle's largest angle (those
    beside its longest edge): its rounding error relative to ``|n|`` is about
    ``eps / sin(angle)``, so a sliver's normal stays accurate and the edge-on test
    (``n.d`` near 0) still recognises a ray lying in its plane. It is scaled by its largest
    component before it is squared, so neither huge (``|n|^2`` past 3e38) nor tiny
    triangles lose it. The shear permutations are rotations, so normals of permuted
    triangles are permuted normals."""
    v0, v1, v2 = tri_p
    e01 = [v1[c] - v0[c] for c in range(3)]
    e02 = [v2[c] - v0[c] for c in range(3)]
    e12 = [v2[c] - v1[c] for c in range(3)]

    def cross(a, b):
        return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0]]

    def sq(e):
        return e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    l01, l02, l12 = sq(e01), sq(e02), sq(e12)
    # e01 x e02 == e01 x e12 == e02 x e12 in exact arithmetic (same orientation)
    at0 = (l12 >= l01) & (l12 >= l02)              # longest edge 1-2: the angle at vertex 0
    at1 = ~at0 & (l02 >= l01)                      # longest edge 0-2: the angle at vertex 1
    n0, n1, n2 = cross(e01, e02), cross(e01, e12), cross(e02, e12)
    n = [jnp.where(at0, a, jnp.where(at1, b, c)) for a, b, c in zip(n0, n1, n2)]
    m = jnp.maximum(jnp.maximum(jnp.abs(n[0]), jnp.abs(n[1])), jnp.abs(n[2]))
    m = jnp.where(m > 0, m, 1.0)
    n = [c / m for c in n]
    inv = 1.0 / jnp.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    inv = jnp.where(jnp.isfinite(inv), inv, 0.0)
    return [c * inv for c in n]


def world_normals(tris):
    """``(F, 3)`` unit normals of ``(F, 3, 3)`` triangles (see `unit_normals`), computed
    once per grid build."""
    return jnp.stack(unit_normals(split_tris(tris)), axis=-1)


def frame_normals(normals, perm):
    """World normals ``(..., 3)`` permuted to a ray frame ``perm``: ``(nx, ny, nz)``."""
    return split_xyz(permute_xyz(normals, perm))


def ray_dir(d_p):
    """``(dx, dy, dz, |d|)`` from 3 arrays of a permuted direction."""
    d = list(d_p)
    return d + [jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])]


def split_xyz(x):
    """``(..., 3)`` -> list of 3 arrays."""
    return [x[..., i] for i in range(3)]


def split_tris(tri_p):
    """``(..., 3, 3)`` -> nested ``[vertex][coord]`` arrays."""
    return [[tri_p[..., i, c] for c in range(3)] for i in range(3)]


def _lex_less(a, b):
    """``a < b`` lexicographically, for ``[x, y, z]`` lists of arrays."""
    return (a[0] < b[0]) | ((a[0] == b[0]) & ((a[1] < b[1]) | ((a[1] == b[1]) & (a[2] < b[2]))))


def canonical_triangles(tris):
    """Sort each triangle's vertices lexicographically by position.

    Returns ``(tris_sorted (F, 3, 3), order (F, 3) int32)`` where ``order[f, i]`` is the
    original vertex slot of sorted vertex ``i`` (ties broken by slot). Written per
    component with selects (no gather, no reduction over an axis of 3).
    """
    v = split_tris(tris)
    rank = []
    for i in range(3):
        r = 0
        for j in range(3):
            if j != i:
                lt = _lex_less(v[j], v[i])
                eq = ~lt & ~_lex_less(v[i], v[j])
                r = r + (lt | (eq & (j < i))).astype(jnp.int32)
        rank.append(r)                                     # sorted slot of vertex i
    out, order = [], []
    for k in range(3):
        at0, at1 = rank[0] == k, rank[1] == k
        out.append(jnp.stack([jnp.where(at0, v[0][c], jnp.where(at1, v[1][c], v[2][c]))
                              for c in range(3)], axis=-1))
        order.append(jnp.where(at0, 0, jnp.where(at1, 1, 2)).astype(jnp.int32))
    return jnp.stack(out, axis=-2), jnp.stack(order, axis=-1)


def canonical_with_normals(tris):
    """``(canonical tris, order, world normals)`` of ``tris (F, 3, 3)``, as a build stores
    them. The canonical triangles are made once, behind a barrier: fused into the normals,
    XLA:CPU recomputed the vertex ranks per output (1.09M triangles: 76 ms against 22 + 8
    apart; a build 8-14% faster, bit for bit the same; BENCHMARKS.md)."""
    canon, order = lax.optimization_barrier(canonical_triangles(tris))
    return canon, order, world_normals(canon)


def original_barycentrics(order, b1, b2):
    """Map weights of canonical vertices back to ``(u, v)`` of original vertices 1 and 2
    (``order (..., 3)``, see `canonical_triangles`). Per slot, not stacked and reduced over
    an axis of 3 (see `record.finish_hits`)."""
    w = (1.0 - b1 - b2, b1, b2)
    u = sum(jnp.where(order[..., i] == 1, w[i], 0.0) for i in range(3))
    v = sum(jnp.where(order[..., i] == 2, w[i], 0.0) for i in range(3))
    return u, v


def intersect_triangles(origins, directions, tris, tmin=0.0, tmax=jnp.inf):
    """Convenience test of rays ``(..., 3)`` against arbitrary triangles ``(..., 3, 3)``
    (broadcast). Returns ``t, u, v`` with ``u, v`` for original vertices 1 and 2.
    Compiled once per shape: run op by op it took 8.6 ms for 1,000 rays (0.1 compiled)."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)                   # noqa: E731
    return _intersect_triangles(origins, directions, tris, f32(tmin), f32(tmax))


@jax.jit
def _intersect_triangles(origins, directions, tris, tmin, tmax):
    tris = jnp.asarray(tris, jnp.float32)
    shape = jnp.broadcast_shapes(tris.shape, jnp.shape(origins)[:-1] + (3, 3))
    canon, order = canonical_triangles(jnp.broadcast_to(tris, shape).reshape(-1, 3, 3))
    canon = canon.reshape(shape)
    order = order.reshape(shape[:-1])
    fr = ray_frame(directions)
    o_p = jnp.take_along_axis(jnp.asarray(origins, jnp.float32), fr.perm, axis=-1)
    tri_p = permute_xyz(canon, fr.perm[..., None, :])
    tri_s = split_tris(tri_p)
    d_p = jnp.take_along_axis(jnp.asarray(directions, jnp.float32), fr.perm, axis=-1)
    t, b1, b2 = intersect_canonical(split_xyz(o_p), split_xyz(fr.s), tmin, tmax, tri_s,
                                    ray_dir(split_xyz(d_p)), unit_normals(tri_s), precise=True)
    u, v = original_barycentrics(order, b1, b2)
    return t, u, v
