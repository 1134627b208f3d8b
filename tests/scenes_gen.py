"""Random scenes and ray batches for property tests, including the nasty cases: rays from
inside the grid, axis-parallel rays (zero direction components), grazing rays in a
triangle's plane, rays aimed exactly at vertices, incoherent packets with mixed signs,
rays from anywhere in any direction, direction lengths from 1e-30 to 1e30, and shadow rays
towards a point light; scenes include a furnished room with coordinates in the 1000s."""

from __future__ import annotations

import numpy as np

SCENE_KINDS = ("soup", "degenerate", "coplanar", "coincident", "slivers", "stadium", "far",
               "tiny", "spanning", "room")
RAY_KINDS = ("outside", "inside", "axis", "grazing", "vertex", "mixed", "shadow", "surface",
             "incoherent", "magnitudes")


def clustered_scene(seed: int, n_objects: int = 40, spread: float = 1.5, floor: float = 200.0,
                    subdivisions: int = 2):
    """A teapot in a stadium: ``n_objects`` small spheres (320 triangles each at the default
    ``subdivisions``) in a box of half-size ``spread`` on a floor of half-size ``floor``."""
    from jaxcgt import icosphere
    rng = np.random.default_rng(seed)
    verts = [np.array([[-floor, -spread, -floor], [floor, -spread, -floor],
                       [floor, -spread, floor], [-floor, -spread, floor]])]
    faces = [np.array([[0, 2, 1], [0, 3, 2]])]
    k = 4
    for _ in range(n_objects):
        v, f = icosphere(subdivisions, float(rng.uniform(0.08, 0.25)) * spread,
                         rng.uniform(-0.8 * spread, 0.8 * spread, 3))
        verts.append(np.asarray(v))
        faces.append(np.asarray(f) + k)
        k += len(v)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32)


def make_scene(seed: int, kind: str, n_tris: int = 64):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, size=(n_tris, 1, 3))
    tris = c + rng.normal(size=(n_tris, 3, 3)) * rng.uniform(0.05, 0.5)
    if kind == "degenerate":
        k = n_tris // 4
        tris[:k, 2] = tris[:k, 1]                           # repeated vertex
        tris[k:2 * k, 2] = 2 * tris[k:2 * k, 1] - tris[k:2 * k, 0]   # collinear
    elif kind == "coplanar":
        tris[..., 2] = 0.25                                  # all in one plane z = 0.25
    elif kind == "coincident":
        tris[n_tris // 2:] = tris[:n_tris // 2]              # exact duplicates: exact ties
    elif kind == "slivers":
        k = n_tris // 3
        a = rng.uniform(-1, 1, (k, 3))
        b = -a
        tris[:k] = np.stack([a, b, b + rng.normal(size=(k, 3)) * 0.01], 1)   # long and thin
    elif kind == "stadium":                                  # a teapot in a stadium
        tris = c * 1e-3 + rng.normal(size=(n_tris, 3, 3)) * 1e-3
        tris[0] = [[-1e3, -0.01, -1e3], [1e3, -0.01, -1e3], [0.0, -0.01, 1e3]]
        tris[1] = [[-1e3, -1e3, 2.0], [1e3, -1e3, 2.0], [0.0, 1e3, 2.0]]
    elif kind == "far":                                      # a 1e6 offset
        tris = tris * 10.0 + np.array([1e6, -2e6, 5e5])
    elif kind == "tiny":                                     # a scene of size 1e-6
        tris = tris * 1e-6
    elif kind == "spanning":                                 # thin triangles across it all
        k = n_tris // 4
        axis = rng.integers(0, 3, k)
        a = rng.uniform(-1, 1, (k, 3))
        b = a.copy()
        a[np.arange(k), axis], b[np.arange(k), axis] = -1.5, 1.5
        tris[:k] = np.stack([a, b, b + rng.normal(size=(k, 3)) * 0.02], 1)
    elif kind == "room":                                     # a furnished room, ~1000s
        size = np.array([2000.0, 800.0, 1500.0])
        corner = rng.uniform(-1500, 500, 3)
        walls = []
        for ax in range(3):
            for side in (0.0, 1.0):
                a, b = (ax + 1) % 3, (ax + 2) % 3
                q = np.zeros((4, 3))
                q[:, ax] = side * size[ax]
                q[[1, 2], a] = size[a]
                q[[2, 3], b] = size[b]
                walls += [q[[0, 1, 2]], q[[0, 2, 3]]]
        k = n_tris - 12
        c = rng.uniform(0.05, 0.95, (k, 1, 3)) * size
        furniture = c + rng.normal(size=(k, 3, 3)) * rng.uniform(1, 60, (k, 1, 1))
        s = k // 3                                           # slivers: long and 0.01 thin
        a, b = furniture[:s, 0], furniture[:s, 1]
        furniture[:s, 2] = a + (b - a) * rng.uniform(0, 1, (s, 1)) + rng.normal(
            size=(s, 3)) * 0.01
        tris = np.concatenate([np.asarray(walls), furniture]) + corner
    tris = tris.astype(np.float32)
    return tris.reshape(-1, 3), np.arange(3 * n_tris, dtype=np.int32).reshape(-1, 3)


def make_rays(seed: int, kind: str, verts, faces, n: int = 256):
    """``origins, directions, tmin, tmax`` float32 arrays for ``n`` rays."""
    rng = np.random.default_rng(seed + 1000)
    tris = verts[faces].astype(np.float64)
    lo, hi = verts.min(0), verts.max(0)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    tmin = np.zeros(n)
    tmax = np.full(n, np.inf)
    if kind == "outside":
        eye = c + rng.normal(size=3) / 1.0 * r
        o = np.broadcast_to(eye, (n, 3)) + rng.normal(size=(n, 3)) * 1e-3 * r
        d = rng.uniform(lo, hi, (n, 3)) - o
    elif kind == "inside":
        o = rng.uniform(lo, hi, (n, 3))
        d = rng.normal(size=(n, 3))
    elif kind == "axis":
        o = rng.uniform(lo - 0.2 * r, hi + 0.2 * r, (n, 3))
        d = np.zeros((n, 3))
        ax = rng.integers(0, 3, n)
        d[np.arange(n), ax] = rng.choice([-1.0, 1.0], n)
        two = rng.random(n) < 0.4                       # two zero components or one
        ax2 = (ax + 1) % 3
        d[two, ax2[two]] = rng.normal(size=two.sum())
        o[:, ax] = np.where(rng.random(n) < 0.5, c[ax] - d[np.arange(n), ax] * r, o[:, ax])
    elif kind == "grazing":
        i = rng.integers(0, len(tris), n)
        t = tris[i]
        p = t[:, 0] + rng.random((n, 1)) * (t[:, 1] - t[:, 0]) + rng.random((n, 1)) * (t[:, 2] - t[:, 0])
        e = t[:, 1] - t[:, 0]
        o = p - e * 2.0
        d = e
    elif kind == "vertex":
        eye = c + np.array([0.7, 0.5, 1.1]) * r
        o = np.broadcast_to(eye, (n, 3)).copy()
        d = verts[rng.integers(0, len(verts), n)] - o
    elif kind == "mixed":
        o = rng.uniform(lo - r, hi + r, (n, 3))
        d = rng.normal(size=(n, 3))
        d[rng.random((n, 3)) < 0.15] = 0.0
        d[np.all(d == 0, axis=1), 0] = 1.0
    elif kind == "incoherent":                           # anywhere in and around, any way
        o = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (n, 3))
        d = rng.normal(size=(n, 3))
    elif kind == "magnitudes":                           # direction lengths 1e-30 .. 1e30
        eye = c + rng.normal(size=3) * r
        o = np.broadcast_to(eye, (n, 3)) + rng.normal(size=(n, 3)) * 1e-2 * r
        d = rng.uniform(lo, hi, (n, 3)) - o
        d = d / np.linalg.norm(d, axis=1, keepdims=True) * 10.0 ** rng.uniform(-30, 30, (n, 1))
    elif kind == "surface":                              # starting exactly on a triangle
        i = rng.integers(0, len(tris), n)
        w = rng.dirichlet([1, 1, 1], n)
        o = np.einsum("nk,nkc->nc", w, tris[i]).astype(np.float32)
        d = rng.normal(size=(n, 3))
    elif kind == "shadow":
        i = rng.integers(0, len(tris), n)
        w = rng.dirichlet([1, 1, 1], n)
        o = np.einsum("nk,nkc->nc", w, tris[i])
        light = c + np.array([0.3, 1.5, 0.2]) * r
        d = light - o
        tmin = np.full(n, 1e-4)
        tmax = np.full(n, 1.0 - 1e-4)
    else:
        raise ValueError(kind)
    d = np.asarray(d, np.float64)
    d[np.all(d == 0, axis=1), 2] = 1.0
    return (np.asarray(o, np.float32), d.astype(np.float32), tmin.astype(np.float32),
            tmax.astype(np.float32))
