"""Float64 NumPy reference intersector, used only by the tests (Moller-Trumbore, an
independent algorithm from the library's watertight test)."""

from __future__ import annotations

import numpy as np


def pair_test(tris, o, d):
    """Rays ``(N, 3)`` against triangles ``(N, 3, 3)`` pairwise: ``t, bmin`` (float64), where
    ``bmin`` is the smallest barycentric (negative: outside) and ``t`` is nan for parallel."""
    tris = np.asarray(tris, np.float64)
    o = np.asarray(o, np.float64)
    d = np.asarray(d, np.float64)
    v0, e1, e2 = tris[..., 0, :], tris[..., 1, :] - tris[..., 0, :], tris[..., 2, :] - tris[..., 0, :]
    p = np.cross(d, e2)
    det = np.sum(e1 * p, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tv = o - v0
        u = np.sum(tv * p, axis=-1) * inv
        q = np.cross(tv, e1)
        v = np.sum(d * q, axis=-1) * inv
        t = np.sum(e2 * q, axis=-1) * inv
        bmin = np.minimum(np.minimum(u, v), 1.0 - u - v)
    bad = ~np.isfinite(t) | (det == 0) | ~np.isfinite(bmin)
    return np.where(bad, np.nan, t), np.where(bad, -np.inf, bmin)


def triangle_valid64(tris):
    """Same degeneracy rule as the library (computed from the float32 data)."""
    tris = np.asarray(tris, np.float32)
    e1 = tris[:, 1] - tris[:, 0]
    e2 = tris[:, 2] - tris[:, 0]
    m = np.maximum(np.abs(e1).max(-1), np.abs(e2).max(-1))
    m = np.where(m > 0, m, np.float32(1))[:, None]
    e1, e2 = e1 / m, e2 / m
    n = np.cross(e1, e2)
    return np.sum(n * n, -1) > 1e-12 * np.sum(e1 * e1, -1) * np.sum(e2 * e2, -1)


def reference_intersect(tris, o, d, tmin=0.0, tmax=np.inf, any_hit=False, chunk=64):
    """Closest hit of every ray against every valid triangle: ``t (N,)``, ``prim (N,)``."""
    tris = np.asarray(tris, np.float64)
    valid = triangle_valid64(tris)
    o = np.asarray(o, np.float64)
    d = np.asarray(d, np.float64)
    n = len(o)
    tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    t_out = np.full(n, np.inf)
    p_out = np.full(n, -1, np.int64)
    vt = tris[valid]
    ids = np.nonzero(valid)[0]
    if len(vt) == 0:
        return t_out, p_out
    for s in range(0, n, chunk):
        sl = slice(s, min(n, s + chunk))
        t, bmin = pair_test(vt[None], o[sl, None], d[sl, None])
        ok = (bmin >= 0) & (t >= tmin[sl, None]) & (t <= tmax[sl, None])
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        t_out[sl] = t[np.arange(len(j)), j]
        p_out[sl] = np.where(np.isfinite(t_out[sl]), ids[j], -1)
    return t_out, p_out
