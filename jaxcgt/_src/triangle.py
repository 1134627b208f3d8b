"""Watertight ray/triangle intersection (Woop, Benthin, Wald, JCGT 2013).

Each ray is turned into a shear transform that maps it onto the +z axis through the origin;
triangles are tested with 2D edge functions in that frame. Rays and triangles broadcast:
``origin (..., 3)`` against ``tris (..., 3, 3)``.

Gap-freeness on shared edges does not rely on the paper's double-precision fallback: each edge
function is evaluated with its two end points in a canonical (lexicographic) order and negated
when swapped, so two triangles sharing an edge compute exactly opposite values, whatever
FMA contraction XLA applies. A ray through an edge therefore hits at least one of its triangles.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

__all__ = ["RayShear", "ray_shear", "intersect_triangles"]


class RayShear(NamedTuple):
    """Per-ray rows of the shear/permutation matrix: ``x = mx . A``, ``y = my . A``,
    ``z = mz . A`` for ``A = vertex - origin``. Each ``(..., 3)``."""

    mx: jnp.ndarray
    my: jnp.ndarray
    mz: jnp.ndarray


def ray_shear(directions) -> RayShear:
    """Shear constants of Woop et al. Sec. 3 for ``directions (..., 3)`` (non-zero)."""
    d = jnp.asarray(directions, jnp.float32)
    kz = jnp.argmax(jnp.abs(d), axis=-1)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    dz = jnp.take_along_axis(d, kz[..., None], axis=-1)[..., 0]
    # swap kx, ky when d_kz < 0 to keep the winding (triangle orientation) consistent
    swap = dz < 0
    kx, ky = jnp.where(swap, ky, kx), jnp.where(swap, kx, ky)
    dx = jnp.take_along_axis(d, kx[..., None], axis=-1)[..., 0]
    dy = jnp.take_along_axis(d, ky[..., None], axis=-1)[..., 0]
    sx, sy, sz = dx / dz, dy / dz, 1.0 / dz
    eye = jnp.eye(3, dtype=jnp.float32)
    ex, ey, ez = eye[kx], eye[ky], eye[kz]
    return RayShear(ex - sx[..., None] * ez, ey - sy[..., None] * ez, sz[..., None] * ez)


def _dot3(a, m):
    return a[..., 0] * m[..., 0] + a[..., 1] * m[..., 1] + a[..., 2] * m[..., 2]


def _edge(px, py, qx, qy):
    """Antisymmetric 2D edge function ``P x Q``, evaluated in canonical vertex order."""
    swap = (qx < px) | ((qx == px) & (qy < py))
    ax, ay = jnp.where(swap, qx, px), jnp.where(swap, qy, py)
    bx, by = jnp.where(swap, px, qx), jnp.where(swap, py, qy)
    e = ax * by - ay * bx
    return jnp.where(swap, -e, e)


def intersect_triangles(origin, shear: RayShear, tmin, tmax, tris):
    """Intersect rays with triangles.

    Args:
      origin: ``(..., 3)`` ray origins; shear: from `ray_shear`, same batch shape;
      tmin, tmax: ``(...)`` valid ray interval (inclusive);
      tris: ``(..., 3, 3)`` triangle vertex positions (broadcast against the rays).
    Returns:
      ``t, u, v`` of shape ``broadcast(...)``: ``t = inf`` on a miss; ``u, v`` are the
      barycentric weights of vertices 1 and 2.
    """
    a = tris - origin[..., None, :]                    # (..., 3 vertices, 3)
    x = _dot3(a, shear.mx[..., None, :])               # (..., 3)
    y = _dot3(a, shear.my[..., None, :])
    z = _dot3(a, shear.mz[..., None, :])
    ax, bx, cx = x[..., 0], x[..., 1], x[..., 2]
    ay, by, cy = y[..., 0], y[..., 1], y[..., 2]
    # scaled barycentrics U, V, W (Woop et al. Sec. 3, edge functions)
    u_ = _edge(cx, cy, bx, by)
    v_ = _edge(ax, ay, cx, cy)
    w_ = _edge(bx, by, ax, ay)
    neg = (u_ < 0) | (v_ < 0) | (w_ < 0)
    pos = (u_ > 0) | (v_ > 0) | (w_ > 0)
    det = u_ + v_ + w_
    ok = ~(neg & pos) & (det != 0)
    tt = u_ * z[..., 0] + v_ * z[..., 1] + w_ * z[..., 2]
    inv = 1.0 / jnp.where(ok, det, 1.0)
    t = tt * inv
    hit = ok & (t >= tmin) & (t <= tmax)
    t = jnp.where(hit, t, jnp.inf)
    return t, jnp.where(hit, v_ * inv, 0.0), jnp.where(hit, w_ * inv, 0.0)
