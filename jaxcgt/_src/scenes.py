"""Built-in procedural scenes that need no files."""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .mesh import Mesh

__all__ = ["icosphere", "builtin_scene", "BUILTIN_SCENES", "default_camera"]


def icosphere(subdivisions: int = 2, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    """Closed, consistently oriented icosphere: ``(vertices (V, 3), faces (F, 3))``,
    ``F = 20 * 4**subdivisions``; shared edges share vertex indices (watertight)."""
    t = (1.0 + 5 ** 0.5) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
         (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, np.float64) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        cache = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        nf = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = nf
    vv = np.asarray(verts) * radius + np.asarray(center, np.float64)
    return vv.astype(np.float32), np.asarray(faces, np.int32)


def _box(lo, hi, inward=True):
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    c = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], np.float32)
    v = lo + c * (hi - lo)
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]], np.int32)
    return v, (f if inward else f[:, ::-1])


def _marbles(n_side: int = 3, subdivisions: int = 2, seed: int = 0):
    """Marbles (the paper's 8.8K scene): ``n_side**3`` spheres in an open box."""
    rng = np.random.default_rng(seed)
    vs, fs, off = [], [], 0
    for i in range(n_side):
        for j in range(n_side):
            for k in range(n_side):
                c = (np.array([i, j, k]) + 0.5) / n_side * 2 - 1 + rng.uniform(-0.1, 0.1, 3)
                v, f = icosphere(subdivisions, radius=0.28 / (n_side / 3), center=c)
                vs.append(v)
                fs.append(f + off)
                off += len(v)
    bv, bf = _box([-1.4, -1.4, -1.4], [1.4, 1.4, 1.4])
    bf = np.concatenate([bf[:2], bf[4:]])        # open the +z side towards the camera
    vs.append(bv)
    fs.append(bf + off)
    return np.concatenate(vs), np.concatenate(fs)


BUILTIN_SCENES = {
    "marbles": lambda: _marbles(),
    "icosphere": lambda: icosphere(4),
}


def builtin_scene(name: str) -> Mesh:
    """A built-in scene by name (see `BUILTIN_SCENES`)."""
    if name not in BUILTIN_SCENES:
        raise ValueError(f"unknown built-in scene {name!r}; choose from {sorted(BUILTIN_SCENES)}")
    v, f = BUILTIN_SCENES[name]()
    return Mesh(vertices=v, faces=f)


def default_camera(mesh: Mesh, fov: float = 40.0) -> Camera:
    """A camera looking at the mesh's bounding box from the front-right-above diagonal."""
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    c = 0.5 * (lo + hi)
    r = 0.5 * np.linalg.norm(hi - lo)
    dist = r / np.sin(np.deg2rad(fov) / 2) * 1.05
    direction = np.array([0.25, 0.3, 1.0])
    eye = c + dist * direction / np.linalg.norm(direction)
    return Camera(eye=eye.astype(np.float32), target=c.astype(np.float32),
                  up=np.array([0, 1, 0], np.float32), fov=np.float32(fov))
