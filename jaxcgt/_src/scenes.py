"""Built-in procedural scenes that need no files."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from .animation import (RigidMotion, compose, flying_objects, load_animation,
                        rotation)
from .camera import Camera
from .errors import did_you_mean
from .mesh import Mesh, load_mesh
from .scene import Material, headlight, point_lights

__all__ = ["icosphere", "builtin_scene", "BUILTIN_SCENES", "default_camera", "scene_camera",
           "VIEWS"]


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


def _cluster(n: int = 40, seed: int = 0):
    """A teapot in a stadium: a 400 x 400 floor (2 triangles) and ``n`` small spheres
    (320 triangles each) clustered in a 3 x 2 x 3 box in its middle."""
    rng = np.random.default_rng(seed)
    verts = [np.array([[-200, 0, -200], [200, 0, -200], [200, 0, 200], [-200, 0, 200]],
                      np.float64)]
    faces = [np.array([[0, 2, 1], [0, 3, 2]])]
    k = 4
    for _ in range(n):
        v, f = icosphere(2, float(rng.uniform(0.15, 0.35)),
                         rng.uniform([-1.5, 0.35, -1.5], [1.5, 2.0, 1.5]))
        verts.append(np.asarray(v, np.float64))
        faces.append(np.asarray(f) + k)
        k += len(v)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32)


#: (eye, target[, fov]) of the scenes a bounding-box view would misrepresent: the built-in
#: scene whose bounds are mostly empty space, and a shared interior seen from inside (the
#: Sibenik cathedral's nave, also the ``fairy`` animation's camera)
VIEWS = {"cluster": ((4.5, 3.0, 5.5), (0.0, 1.0, 0.0)),
         "sibenik": ((-17.5, -9.0, 0.0), (0.0, -11.5, 0.0), 60.0)}


BUILTIN_SCENES = {
    "marbles": lambda: _marbles(),
    "cluster": lambda: _cluster(),
    "icosphere": lambda: icosphere(4),
}


def builtin_scene(name: str) -> Mesh:
    """A built-in scene by name (see `BUILTIN_SCENES`)."""
    if name not in BUILTIN_SCENES:
        raise ValueError(f"unknown built-in scene {name!r}; choose from {sorted(BUILTIN_SCENES)}")
    v, f = BUILTIN_SCENES[name]()
    return Mesh(vertices=v, faces=f)


def scene_camera(name: str, mesh: Mesh, fov: float = 40.0) -> Camera:
    """The camera a scene is seen with, by name: its view in `VIEWS` (framing what is there
    rather than the bounds; with the view's own ``fov`` where it has one), else
    `default_camera`."""
    if name not in VIEWS:
        return default_camera(mesh, fov)
    eye, target = (np.asarray(x, np.float32) for x in VIEWS[name][:2])
    fov = VIEWS[name][2] if len(VIEWS[name]) > 2 else fov
    return Camera(eye=eye, target=target, up=np.array([0, 1, 0], np.float32),
                  fov=np.float32(fov))


def default_camera(mesh: Mesh, fov: float = 40.0) -> Camera:
    """A camera looking at the mesh from the front-right-above diagonal, framing its
    bounding sphere (centred on the bounding box, through the farthest vertex) with a 5%
    margin. ``mesh``: a `Mesh`, a ``trimesh.Trimesh`` or ``(V, 3)`` vertices."""
    v = np.asarray(getattr(mesh, "vertices", mesh), np.float64).reshape(-1, 3)
    lo, hi = v.min(0), v.max(0)
    c = 0.5 * (lo + hi)
    r = max(float(np.sqrt(np.max(np.sum((v - c) ** 2, axis=1)))), 1e-30)
    dist = r / np.sin(np.deg2rad(fov) / 2) * 1.05
    direction = np.array([0.25, 0.3, 1.0])
    eye = c + dist * direction / np.linalg.norm(direction)
    return Camera(eye=eye.astype(np.float32), target=c.astype(np.float32),
                  up=np.array([0, 1, 0], np.float32), fov=np.float32(fov))


# --------------------------------------------------------------------------------------
# Animated built-in scenes (no files needed): the paper's Marbles, Toys and a hand
# --------------------------------------------------------------------------------------

def checker_texture(n: int = 8, texels: int = 8, a=(0.9, 0.9, 0.9), b=(0.15, 0.15, 0.2)):
    """``(n * texels, n * texels, 3)`` checkerboard of ``n x n`` squares (linear RGB)."""
    i = np.arange(n * texels) // texels
    mask = (i[:, None] + i[None, :]) % 2 == 0
    return np.where(mask[..., None], np.asarray(a, np.float32), np.asarray(b, np.float32))


def quad(corner, edge_u, edge_v, uv_repeat: float = 1.0):
    """Two triangles spanning ``corner + [0, 1] edge_u + [0, 1] edge_v``, facing
    ``edge_u x edge_v``, with UVs (``u`` along ``edge_u``, ``v`` along ``edge_v``):
    ``(vertices (4, 3), faces (2, 3), uvs (4, 2))``."""
    c, eu, ev = (np.asarray(x, np.float32) for x in (corner, edge_u, edge_v))
    v = np.stack([c, c + eu, c + eu + ev, c + ev])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32) * uv_repeat
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32), uv


def _open_box(lo, hi, uv_repeat=4.0):
    """Inward-facing box without its +z side, one quad per side (flat, UV-mapped)."""
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    e = hi - lo
    X, Y, Z = (np.diag(e)[i] for i in range(3))
    sides = [quad(lo, X, Z, uv_repeat),                      # floor   (y = lo, normal +y)
             quad(lo + Y, Z, X, uv_repeat),                  # ceiling (normal -y)
             quad(lo, Y, X, uv_repeat),                      # back    (z = lo, normal +z)
             quad(lo, Z, Y, uv_repeat),                      # left    (x = lo, normal +x)
             quad(lo + X, Y, Z, uv_repeat)]                  # right   (normal -x)
    vs, fs, uvs = zip(*sides)
    return (np.concatenate(vs), np.concatenate([f + 4 * k for k, f in enumerate(fs)]),
            np.concatenate(uvs))


def _triangle_wave(x, a, b):
    """Reflect ``x`` into ``[a, b]`` (a ball bouncing between two walls)."""
    L = b - a
    u = jnp.mod(x - a, 2 * L)
    return a + L - jnp.abs(u - L)


_PALETTE = [(0.8, 0.2, 0.2), (0.2, 0.6, 0.9), (0.9, 0.75, 0.2), (0.3, 0.8, 0.4),
            (0.7, 0.4, 0.9), (0.95, 0.5, 0.2)]


def marbles_animation(n_side: int = 3, subdivisions: int = 2, seed: int = 0,
                      duration: float = 4.0, fps: float = 24.0):
    """Marbles (the paper's 8.8K scene): ``n_side**3`` spinning spheres bouncing in an open,
    checker-textured box; the camera looks in through the open side."""

    rng = np.random.default_rng(seed)
    r = 0.28 / (n_side / 3)
    n = n_side ** 3
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    c0 = (grid + 0.5) / n_side * 2 - 1 + rng.uniform(-0.1, 0.1, (n, 3))
    vel = rng.normal(size=(n, 3)) * 0.6
    axes, rates = rng.normal(size=(n, 3)), rng.uniform(-3, 3, n)
    sv, sf = icosphere(subdivisions, radius=r)
    rest = (sv[None] + c0[:, None]).reshape(-1, 3)
    labels = np.repeat(np.arange(n), len(sv))
    faces = (sf[None] + len(sv) * np.arange(n)[:, None, None]).reshape(-1, 3)
    wall = 1.4

    def pose(t):
        c = _triangle_wave(c0 + vel * t, -wall + r, wall - r)
        return rotation(axes, rates * t), c - c0

    parts = []
    by_colour = [np.flatnonzero(np.arange(n) % len(_PALETTE) == k) for k in range(len(_PALETTE))]
    for k, idx in enumerate(by_colour):       # one part (material) per colour
        sel = np.isin(labels, idx)
        vid = np.flatnonzero(sel)
        remap = np.full(len(rest), -1)
        remap[vid] = np.arange(len(vid))
        fsel = np.isin(labels[faces[:, 0]], idx)
        motion = RigidMotion(rest=rest[vid], labels=np.searchsorted(idx, labels[vid]),
                             pose=lambda t, idx=idx: tuple(a[idx] for a in pose(t)))
        parts.append((Mesh(vertices=rest[vid], faces=remap[faces[fsel]]),
                      Material(diffuse=_PALETTE[k], specular=(0.5, 0.5, 0.5),
                               shininess=48.0), motion))
    bv, bf, buv = _open_box([-wall] * 3, [wall] * 3)
    parts.append((Mesh(vertices=bv, faces=bf), Material(diffuse=(1, 1, 1), smooth=False,
                                                        texture=checker_texture()), None, buv))
    cam = Camera(eye=np.array([0.9, 0.8, 4.6], np.float32), target=np.zeros(3, np.float32),
                 up=np.array([0, 1, 0], np.float32), fov=np.float32(45.0))
    lights = point_lights([[0.6, 1.2, 2.2]], 5.0)
    return compose(parts, camera=cam, lights=lights, duration=duration, fps=fps,
                   name="marbles", ambient=(0.08, 0.08, 0.08))


def torus(R=1.0, r=0.35, n_major=24, n_minor=12):
    """Closed torus around the y axis: ``(vertices, faces)``, ``2 n_major n_minor`` faces."""
    a = np.arange(n_major) * 2 * np.pi / n_major
    b = np.arange(n_minor) * 2 * np.pi / n_minor
    A, B = np.meshgrid(a, b, indexing="ij")
    v = np.stack([(R + r * np.cos(B)) * np.cos(A), r * np.sin(B),
                  (R + r * np.cos(B)) * np.sin(A)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    p00 = i * n_minor + j
    p10 = ((i + 1) % n_major) * n_minor + j
    p01 = i * n_minor + (j + 1) % n_minor
    p11 = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    f = np.concatenate([np.stack([p00, p01, p11], -1).reshape(-1, 3),
                        np.stack([p00, p11, p10], -1).reshape(-1, 3)])
    return v.astype(np.float32), f.astype(np.int32)


def toys_animation(n_side: int = 6, seed: int = 1, duration: float = 4.0, fps: float = 24.0):
    """Toys (the paper's 11K rigid-body scene): ``n_side**2`` tori, spheres and boxes
    tumbling and hopping over a checker-textured floor."""

    rng = np.random.default_rng(seed)
    n = n_side * n_side
    shapes = [torus(0.3, 0.12, 24, 12), icosphere(2, 0.3), _box([-0.25] * 3, [0.25] * 3,
                                                                inward=False)]
    parts = []
    spacing = 1.0
    base = (np.stack(np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij"), -1)
            .reshape(-1, 2) - (n_side - 1) / 2) * spacing
    centres = np.stack([base[:, 0], np.full(n, 0.6), base[:, 1]], -1)
    for k, (sv, sf) in enumerate(shapes):
        idx = np.flatnonzero(np.arange(n) % len(shapes) == k)
        m = len(idx)
        rest = (sv[None] + centres[idx, None]).reshape(-1, 3)
        labels = np.repeat(np.arange(m), len(sv))
        faces = (sf[None] + len(sv) * np.arange(m)[:, None, None]).reshape(-1, 3)
        axes, rates = rng.normal(size=(m, 3)), rng.uniform(1.0, 3.0, m)
        hop, phase = rng.uniform(0.3, 0.8, m), rng.uniform(0, 2 * np.pi, m)

        def pose(t, axes=axes, rates=rates, hop=hop, phase=phase, m=m):
            y = hop * jnp.abs(jnp.sin(np.pi * t / duration * 4 + phase))
            drift = 0.2 * jnp.stack([jnp.cos(2 * np.pi * t / duration + phase), y / 0.2,
                                     jnp.sin(2 * np.pi * t / duration + phase)], -1)
            return rotation(axes, rates * t), drift
        parts.append((Mesh(vertices=rest, faces=faces),
                      Material(diffuse=_PALETTE[k], specular=(0.4, 0.4, 0.4),
                               smooth=(k != 2)),
                      RigidMotion(rest=rest, labels=labels, pose=pose)))
    half = n_side * spacing / 2 + 0.5
    fv, ff, fuv = quad([-half, 0, half], [2 * half, 0, 0], [0, 0, -2 * half], n_side / 2)
    parts.append((Mesh(vertices=fv, faces=ff), Material(texture=checker_texture(),
                                                        smooth=False), None, fuv))
    cam = Camera(eye=np.array([0.0, 4.0, 1.9 * half + 2.0], np.float32),
                 target=np.array([0, 0.4, 0], np.float32), up=np.array([0, 1, 0], np.float32),
                 fov=np.float32(50.0))
    lights = point_lights([[2.0, 6.0, 3.0]], 60.0)
    return compose(parts, camera=cam, lights=lights, duration=duration, fps=fps, name="toys",
                   ambient=(0.08, 0.08, 0.08))


def _finger(rings, segs):
    """Topology and rest parameters of a capped tube: ring ``s`` in [0, 1], angle ``a``."""
    s = np.linspace(0, 1, rings)
    a = np.arange(segs) * 2 * np.pi / segs
    i, j = np.meshgrid(np.arange(rings - 1), np.arange(segs), indexing="ij")
    p00 = i * segs + j
    p01 = i * segs + (j + 1) % segs
    p10, p11 = p00 + segs, p01 + segs
    side = np.concatenate([np.stack([p00, p10, p11], -1).reshape(-1, 3),
                           np.stack([p00, p11, p01], -1).reshape(-1, 3)])
    base, tip = rings * segs, rings * segs + 1
    jj = np.arange(segs)
    caps = np.concatenate([np.stack([np.full(segs, base), (jj + 1) % segs, jj], -1),
                           np.stack([np.full(segs, tip), (rings - 1) * segs + jj,
                                     (rings - 1) * segs + (jj + 1) % segs], -1)])
    return s, a, np.concatenate([side, caps]).astype(np.int32)


def hand_animation(rings: int = 48, segs: int = 20, duration: float = 3.0, fps: float = 24.0):
    """A deforming hand (about 15K triangles, like the paper's 16K Hand): an ellipsoid palm
    and five capped tubes whose three joints curl in a wave; topology never changes."""

    pv, pf = icosphere(4)
    pv = pv * np.array([0.9, 0.22, 1.0], np.float32)
    fingers = [  # base (x, y, z), heading about y (rad), length, radius, phase
        ((-0.55, 0.0, 0.75), 0.05, 1.05, 0.13, 0.0),
        ((-0.18, 0.0, 0.9), 0.0, 1.25, 0.14, 0.5),
        ((0.2, 0.0, 0.9), -0.03, 1.15, 0.135, 1.0),
        ((0.55, 0.0, 0.75), -0.1, 0.9, 0.12, 1.5),
        ((-0.85, -0.02, 0.0), 0.9, 0.85, 0.15, 2.0)]            # thumb
    s, a, ff = _finger(rings, segs)
    joints = np.array([0.05, 0.42, 0.72])

    def finger_vertices(t, base, heading, length, radius, phase):
        curl = 0.5 - 0.5 * jnp.cos(2 * np.pi * t / duration - phase)
        theta = curl * np.array([0.7, 0.9, 0.7], np.float32)
        sig = (1 / (1 + np.exp(-(s[:, None] - joints[None]) / 0.03))).astype(np.float32)
        phi = theta[0] * sig[:, 0] + theta[1] * sig[:, 1] + theta[2] * sig[:, 2]
        fwd = np.array([np.sin(heading), 0.0, np.cos(heading)], np.float32)
        up = np.array([0.0, 1.0, 0.0], np.float32)
        side = np.cross(up, fwd)
        tang = jnp.cos(phi)[:, None] * fwd - jnp.sin(phi)[:, None] * up
        nrm = jnp.sin(phi)[:, None] * fwd + jnp.cos(phi)[:, None] * up
        ds = length / (rings - 1)
        centre = np.asarray(base, np.float32) + jnp.concatenate(
            [jnp.zeros((1, 3)), jnp.cumsum(0.5 * (tang[1:] + tang[:-1]) * ds, 0)])
        r = (radius * (1.0 - 0.25 * s)).astype(np.float32)  # tapering towards the tip
        ca, sa = np.cos(a).astype(np.float32), np.sin(a).astype(np.float32)
        ring = (centre[:, None] + r[:, None, None] * (ca[None, :, None] * side
                                                      + sa[None, :, None] * nrm[:, None]))
        caps = jnp.stack([centre[0] - 0.02 * tang[0], centre[-1] + radius * 0.6 * tang[-1]])
        return jnp.concatenate([ring.reshape(-1, 3), caps]).astype(jnp.float32)

    parts = [(Mesh(vertices=pv, faces=pf), Material(diffuse=(0.85, 0.65, 0.55),
                                                    specular=(0.15, 0.15, 0.15)), None)]
    for fdef in fingers:
        v0 = finger_vertices(0.0, *fdef)
        parts.append((Mesh(vertices=v0, faces=ff),
                      Material(diffuse=(0.85, 0.65, 0.55), specular=(0.15, 0.15, 0.15)),
                      lambda t, fdef=fdef: finger_vertices(t, *fdef)))
    cam = Camera(eye=np.array([1.2, 2.6, 3.4], np.float32),
                 target=np.array([0.0, -0.2, 0.6], np.float32),
                 up=np.array([0, 1, 0], np.float32), fov=np.float32(45.0))
    lights = point_lights([[1.5, 3.0, 2.5], [-2.0, 1.5, 1.0]], [[8.0] * 3, [3.0] * 3])
    return compose(parts, camera=cam, lights=lights, duration=duration, fps=fps, name="hand",
                   ambient=(0.06, 0.06, 0.07))


BUILTIN_ANIMATIONS = {
    "marbles": marbles_animation,
    "toys": toys_animation,
    "hand": hand_animation,
}


def builtin_animation(name: str, **kwargs):
    """A built-in animated scene by name (see `BUILTIN_ANIMATIONS`); needs no files."""
    if name not in BUILTIN_ANIMATIONS:
        raise ValueError(f"unknown built-in animation {name!r}; choose from "
                         f"{sorted(BUILTIN_ANIMATIONS)}")
    return BUILTIN_ANIMATIONS[name](**kwargs)


# --------------------------------------------------------------------------------------
# Animated scenes from the shared meshes (files are read in place, never copied)
# --------------------------------------------------------------------------------------

def shared_root(root=None) -> str:
    """Folder of the shared test scenes: ``root``, ``$JAXCGT_SHARED`` or ``../shared/scenes``
    (relative to the working directory or to this checkout)."""
    cands = [root, os.environ.get("JAXCGT_SHARED"), os.path.join("..", "shared", "scenes"),
             os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "scenes")]
    for c in cands:
        if c and os.path.isdir(c):
            return os.path.abspath(c)
    raise FileNotFoundError("shared scenes not found: pass root= or set JAXCGT_SHARED")


def _placed(motion, scale, heading0, path):
    """A keyframed character scaled, and moved along ``path(t) -> (position, heading)``."""

    def at(t):
        v = jnp.asarray(motion(t), jnp.float32) * scale
        pos, heading = path(t)
        R = rotation(np.array([[0.0, 1.0, 0.0]]), jnp.reshape(heading + heading0, (1,)))[0]
        return v[:, 0:1] * R[:, 0] + v[:, 1:2] * R[:, 1] + v[:, 2:3] * R[:, 2] + pos
    return at


def shared_animation(name: str, root=None):
    """Animated scenes built from the shared meshes:

    ``toasters`` (the 56 rigid parts of utah_toasters flying about: the paper's Toys),
    ``horse_poses`` (16.8K deforming keyframes, Hand-sized), ``brainstem`` (62K skinned
    glTF: Poser-sized), ``fox`` (skinned and textured glTF, its "Run" clip),
    ``horse_gallop`` (a morph-target glTF) and ``fairy`` (a static cathedral,
    ``mcguire_sibenik``, with the fox and the horse running through it: Fairy-Forest-like).
    The glTF characters are skinned and morphed in JAX every frame (`jaxcgt.read_gltf`).
    """

    r = shared_root(root)
    p = lambda *a: os.path.join(r, *a)                               # noqa: E731
    if name == "toasters":
        return flying_objects(load_mesh(p("utah_toasters", "Toasters004.obj")), speed=0.05,
                              name=name)
    if name == "horse_poses":
        return load_animation(p("sumner_horse_poses", "horse_poses_frames.npz"), fps=4.0)
    if name == "brainstem":
        return load_animation(p("gltf_brainstem", "BrainStem_nodraco.glb"))
    if name == "fox":
        return load_animation(p("gltf_fox", "Fox.glb"), fps=30.0, clip="Run")
    if name == "horse_gallop":
        return load_animation(p("gltf_threejs_horse_morph", "Horse.glb"), fps=30.0)
    if name == "fairy":
        env = load_mesh(p("mcguire_sibenik", "sibenik.ply"))
        fox = load_animation(p("gltf_fox", "Fox.glb"), fps=30.0, clip="Run")
        horse = load_animation(p("gltf_threejs_horse_morph", "Horse.glb"), fps=30.0)
        floor = -12.9
        duration = 4.0

        def circle(radius, centre, speed, phase):
            def path(t):
                a = phase + speed * t
                return (jnp.stack([centre[0] + radius * jnp.cos(a), jnp.full_like(a, floor),
                                   centre[1] + radius * jnp.sin(a)]), -a)
            return path
        fox_motion = _placed(fox.vertices, 0.03, np.pi, circle(3.0, (-6.0, 0.0), 1.2, 0.0))
        horse_motion = _placed(horse.vertices, 0.012, np.pi, circle(4.0, (4.0, 0.0), -0.9, 1.0))
        parts = [(env, Material(diffuse=(0.75, 0.7, 0.62), smooth=False), None),
                 (Mesh(vertices=fox_motion(0.0), faces=fox.scene.faces),
                  Material(diffuse=(1, 1, 1), texture=_first_texture(fox.scene)), fox_motion,
                  np.asarray(fox.scene.uvs)),
                 (Mesh(vertices=horse_motion(0.0), faces=horse.scene.faces),
                  Material(diffuse=(0.55, 0.35, 0.2), specular=(0.2, 0.2, 0.2)), horse_motion)]
        cam = scene_camera("sibenik", env)                 # its nave (`VIEWS`)
        lights = point_lights([[-8.0, 2.0, 0.0], [8.0, 2.0, 0.0]], [[90.0] * 3, [90.0] * 3])
        return compose(parts, camera=cam, lights=lights, duration=duration, fps=24.0,
                       name=name, ambient=(0.12, 0.12, 0.12))
    raise ValueError(f"unknown shared animation {name!r}; choose from {sorted(SHARED_ANIMATIONS)}")


def _first_texture(scene):
    size = np.asarray(scene.materials.texture_size[0])
    if size[0] == 0:
        return None
    return np.asarray(scene.materials.texture[0, :size[0], :size[1]])


SHARED_ANIMATIONS = ("toasters", "horse_poses", "brainstem", "fox", "horse_gallop", "fairy")


def animation_by_name(name: str, clip=None):
    """The `Animation` a command line or a farm worker means by ``name``: a built-in
    animation or scene, an ``.npz`` bake or mesh file, or a shared-mesh scene. ``clip``:
    which animation of a glTF file (name or index)."""
    if clip is not None and not (os.path.exists(name) and
                                 name.lower().endswith((".glb", ".gltf"))):
        raise ValueError(f"a clip ({clip!r}) chooses an animation of a .glb / .gltf file, "
                         f"and {name!r} is not one")


    if name in BUILTIN_ANIMATIONS:
        return BUILTIN_ANIMATIONS[name]()
    if name in BUILTIN_SCENES:
        mesh = builtin_scene(name)
        view = {}
        if name in VIEWS:                    # framed on what is there, lit for its size
            cam = scene_camera(name, mesh)
            view = {"camera": cam, "lights": headlight(cam, 4.0)}
        return compose([(mesh, Material(specular=(0.3, 0.3, 0.3)), None)], name=name, **view)
    if os.path.exists(name):
        return load_animation(name, clip=clip)
    if name in SHARED_ANIMATIONS:
        return shared_animation(name)
    check_scene_name(name)


def check_scene_name(name: str) -> None:
    """Raise ValueError (with a did-you-mean) unless `animation_by_name` knows ``name``,
    without building or loading anything."""
    names = sorted(set(BUILTIN_ANIMATIONS) | set(BUILTIN_SCENES))
    if name in names or name in SHARED_ANIMATIONS or os.path.exists(name):
        return
    raise ValueError(f"{name!r} is neither a built-in scene ({', '.join(names)}), "
                     f"a shared scene ({', '.join(SHARED_ANIMATIONS)}) nor a file"
                     + did_you_mean(name, names + list(SHARED_ANIMATIONS)))
