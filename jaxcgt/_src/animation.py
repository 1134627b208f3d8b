"""Animation sources: keyframes, rigid motion, procedural scenes, composites.

An `Animation` is a static `Scene` plus functions of time for the per-frame data (vertex
positions, camera, lights). Vertex shapes never change, so every frame of one animation
reuses the same compiled build, traversal and shading. Sources:

- `Keyframes`: fixed-topology vertex sequences (the ``.npz`` bakes and pose series), linearly
  interpolated at any time.
- `RigidMotion`: per-object rotations and translations of rest vertices (the paper's Toys).
- procedural callables ``t -> (V, 3)`` (Marbles, a deforming hand).
- `compose`: several parts, each with its own material and motion, into one scene (a static
  environment with animated characters in it, like the paper's Fairy Forest).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .camera import Camera
from .gltf import read_gltf
from .mesh import Mesh, check_file, read_trimesh
from .scene import (Frame, Lights, Material, Scene, headlight, load_scene, make_scene,
                    trimesh_parts)

__all__ = ["Animation", "Keyframes", "RigidMotion", "compose", "interpolate_keyframes",
           "load_animation", "connected_components", "flying_objects", "orbit_camera"]


#: what tracing a NumPy (or otherwise untraceable) motion raises
_NOT_TRACEABLE = (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
                  jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError)


def interpolate_keyframes(times, keys, t, loop: bool = False):
    """Linear interpolation of ``keys (K, ...)`` at ``times (K,)`` (increasing) at time ``t``.

    Exactly ``keys[i]`` at ``t == times[i]``; clamped outside ``[times[0], times[-1]]``, or
    wrapped into it when ``loop``. Pure `jax.numpy`: jittable and differentiable in ``keys``
    and ``t``.
    """
    times = jnp.asarray(times, jnp.float32)
    keys = jnp.asarray(keys)
    t = jnp.asarray(t, jnp.float32)
    if keys.shape[0] == 1:
        return keys[0]
    if loop:                      # wrap times outside the keys; keep the last key itself
        span = times[-1] - times[0]
        wrapped = times[0] + jnp.mod(t - times[0], jnp.where(span > 0, span, 1.0))
        t = jnp.where((t < times[0]) | (t > times[-1]), wrapped, t)
    t = jnp.clip(t, times[0], times[-1])
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, keys.shape[0] - 2)
    w = (t - times[i]) / (times[i + 1] - times[i])
    w = jnp.where(t >= times[-1], 1.0, w)
    a, b = keys[i], keys[i + 1]
    out = a + w * (b - a)
    # exact at the keys (a + 0 * (b - a) is a; a + 1 * (b - a) need not be b)
    return jnp.where(w == 0, a, jnp.where(w == 1, b, out))


@dataclasses.dataclass(frozen=True)
class Keyframes:
    """Vertex keyframes ``keys (K, V, 3)`` at ``times (K,)``; callable ``t -> (V, 3)``."""

    times: np.ndarray
    keys: np.ndarray
    loop: bool = True

    def __post_init__(self):
        t = np.asarray(self.times, np.float32)
        k = np.asarray(self.keys, np.float32)
        if k.ndim != 3 or k.shape[-1] != 3 or len(t) != len(k) or len(k) < 1:
            raise ValueError(f"keyframes need keys (K, V, 3) and times (K,), got {k.shape} "
                             f"and {t.shape}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("keyframe times must be strictly increasing")
        if not np.all(np.isfinite(k)):
            raise ValueError("keyframes contain NaN or inf")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "keys", k)

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def __call__(self, t):
        return interpolate_keyframes(self.times, self.keys, t, self.loop)


def rotation(axis, angle):
    """``(n, 3, 3)`` rotations about ``axis (n, 3)`` (fixed, normalised here) by ``angle
    (n,)`` (Rodrigues), in `jax.numpy`: ``angle`` may be traced (motion runs compiled)."""
    axis = np.asarray(axis, np.float64)
    axis = (axis / np.linalg.norm(axis, axis=-1, keepdims=True)).astype(np.float32)
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    angle = jnp.asarray(angle, jnp.float32)
    c, s = jnp.cos(angle), jnp.sin(angle)
    C = 1 - c
    return jnp.stack([jnp.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s], -1),
                      jnp.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s], -1),
                      jnp.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C], -1)], -2)


@dataclasses.dataclass(frozen=True)
class RigidMotion:
    """Rigid per-object motion: ``pose(t) -> (R (n, 3, 3), T (n, 3))`` moves each object's
    rest vertices about its ``pivot``: ``x(t) = R (x0 - pivot) + pivot + T``. Written in
    `jax.numpy` (a ``pose`` in it too runs compiled on the device, `Animation.vertices_at`);
    a NumPy ``pose`` still works, on the host."""

    rest: np.ndarray            # (V, 3)
    labels: np.ndarray          # (V,) object of each vertex
    pose: Callable

    @property
    def pivots(self):
        n = int(self.labels.max()) + 1
        cnt = np.bincount(self.labels, minlength=n)[:, None]
        acc = np.zeros((n, 3))
        np.add.at(acc, self.labels, self.rest)
        return acc / np.maximum(cnt, 1)

    @functools.cached_property
    def _local(self):
        """Rest vertices about their object's pivot, and the pivots (float32)."""
        piv = self.pivots
        local = np.asarray(self.rest, np.float64) - piv[self.labels]
        return local.astype(np.float32), piv.astype(np.float32)

    def __call__(self, t):
        R, T = self.pose(t)
        x, piv = self._local
        Rv = jnp.asarray(R, jnp.float32)[self.labels]                     # (V, 3, 3)
        # three explicit products: XLA:CPU runs a reduction over a minor axis of 3 slowly
        out = Rv[:, :, 0] * x[:, 0:1] + Rv[:, :, 1] * x[:, 1:2] + Rv[:, :, 2] * x[:, 2:3]
        return out + (piv + jnp.asarray(T, jnp.float32))[self.labels]


def connected_components(faces, num_vertices: int):
    """``(V,)`` component label of each vertex (vertices joined by faces share a label)."""
    parent = np.arange(num_vertices)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a
    for f in np.asarray(faces):
        ra, rb, rc = find(f[0]), find(f[1]), find(f[2])
        r = min(ra, rb, rc)
        parent[ra] = parent[rb] = parent[rc] = r
    roots = np.array([find(i) for i in range(num_vertices)])
    _, labels = np.unique(roots, return_inverse=True)
    return labels.astype(np.int32)


@dataclasses.dataclass
class Animation:
    """A `Scene` plus per-frame data as functions of time ``t`` in seconds.

    ``vertices(t) -> (V, 3)``; ``camera`` and ``lights`` are fixed or callables of ``t``.
    ``duration`` (seconds) and ``fps`` set the default frame times.
    """

    scene: Scene
    vertices: Callable
    camera: Camera | Callable
    lights: Lights | Callable
    duration: float = 2.0
    fps: float = 24.0
    name: str = "animation"

    def times(self, num_frames: int | None = None):
        """Frame times: ``num_frames`` evenly over the duration (default: ``duration * fps``)."""
        n = num_frames if num_frames is not None else max(1, round(self.duration * self.fps))
        if n < 1:
            raise ValueError(f"num_frames must be positive, got {n}")
        return np.arange(n, dtype=np.float64) * (self.duration / n)

    _compiled: tuple = dataclasses.field(default=(None, None), init=False, repr=False,
                                         compare=False)

    def vertices_at(self, t):
        """``vertices(t)`` as float32, by one compiled program traced once per animation:
        the frame's motion runs on the device, with no host work or vertex transfer per
        frame. A ``vertices`` that cannot be traced (NumPy code, Python branches on ``t``)
        is called on the host instead (`motion_on_device` then says False)."""
        fn, compiled = self._compiled
        if fn is not self.vertices:                    # first call, or a new ``vertices``
            fn, compiled = self.vertices, jax.jit(
                lambda t, f=self.vertices: jnp.asarray(f(t), jnp.float32))
            self._compiled = (fn, compiled)
        if compiled is not None:
            try:
                return compiled(np.float32(t))
            except _NOT_TRACEABLE:
                self._compiled = (fn, None)
        return jnp.asarray(self.vertices(t), jnp.float32)

    def __getstate__(self):                 # the compiled motion stays in its process
        return {**self.__dict__, "_compiled": (None, None)}

    @property
    def motion_on_device(self) -> bool:
        """Whether `vertices_at` runs ``vertices`` compiled (traced once) on the device."""
        self.vertices_at(0.0)
        return self._compiled[1] is not None

    def frame(self, t) -> Frame:
        cam = self.camera(t) if callable(self.camera) else self.camera
        lights = self.lights(t) if callable(self.lights) else self.lights
        return Frame(vertices=self.vertices_at(t), camera=cam, lights=lights)

    def bounds(self, samples: int = 8):
        """World bounds ``(lo, hi)`` over a few frames."""
        vs = [np.asarray(self.vertices_at(t)) for t in
              np.linspace(0, self.duration, samples, endpoint=False)]
        return (np.min([v.min(0) for v in vs], 0), np.max([v.max(0) for v in vs], 0))


def compose(parts, *, camera=None, lights=None, duration=2.0, fps=24.0, name="scene",
            ambient=(0.05, 0.05, 0.05), background=(0.1, 0.1, 0.12)) -> Animation:
    """One `Animation` from parts ``(mesh, material, motion)``, ``(mesh, material, motion,
    uvs)`` or ``(mesh, material, motion, uvs, colors)``; ``motion`` is None (static: the
    mesh's own vertices) or a callable ``t -> (V_i, 3)``. Default camera: a fixed view of
    what a few frames hold; default light: a headlight."""
    scene, v0 = make_scene([tuple(p[:2]) + tuple(p[3:5]) for p in parts],
                           ambient=ambient, background=background)
    statics = [np.asarray(p[0].vertices if isinstance(p[0], Mesh) else p[0][0], np.float32)
               for p in parts]
    motions = [p[2] for p in parts]

    def vertices(t):
        return jnp.concatenate([jnp.asarray(m(t) if m is not None else s, jnp.float32)
                                for m, s in zip(motions, statics)])
    anim = Animation(scene=scene, vertices=vertices, camera=camera, lights=lights,
                     duration=duration, fps=fps, name=name)
    return _default_view(anim)


def _default_view(anim: Animation) -> Animation:
    """Fill in a missing camera (fixed, framing what a few frames hold) and a headlight."""
    if anim.camera is None or anim.lights is None:
        lo, hi = anim.bounds()
        pts = np.concatenate([np.asarray(anim.vertices_at(t)) for t in
                              np.linspace(0, anim.duration, 4, endpoint=False)])
        cam = view_camera(lo, hi, points=pts)
        if anim.camera is None:
            anim.camera = cam
        if anim.lights is None:
            anim.lights = headlight(cam, float(np.linalg.norm(hi - lo)), bounds=(lo, hi))
    return anim


def view_camera(lo, hi, direction=(0.25, 0.3, 1.0), fov=40.0, up=(0.0, 1.0, 0.0),
                points=None) -> Camera:
    """A camera looking at the centre of the box ``[lo, hi]`` from ``direction``, as near
    as it can be with all eight corners in view (a 5% margin), or all of ``points (P, 3)``
    when given (the scene's vertices: a long, thin object seen end-on is framed by what is
    there, not by its box): a flat or long scene fills the picture, where framing the box's
    circumscribed sphere left it small."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c = 0.5 * (lo + hi)
    direction = np.asarray(direction, np.float64)
    back = direction / np.linalg.norm(direction)                 # from the target to the eye
    right = np.cross(-back, np.asarray(up, np.float64))
    right = right / max(np.linalg.norm(right), 1e-30)
    cam_up = np.cross(right, -back)
    corners = (np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)
               if points is None else np.asarray(points, np.float64).reshape(-1, 3)) - c
    half = np.tan(np.deg2rad(fov) / 2) / 1.05
    spread = np.maximum(np.abs(corners @ right), np.abs(corners @ cam_up))
    dist = float(np.max(spread / half + corners @ back))
    dist = max(dist, 1e-3 * float(np.linalg.norm(hi - lo)) + 1e-30)
    eye = c + dist * back
    return Camera(eye=eye.astype(np.float32), target=c.astype(np.float32),
                  up=np.asarray(up, np.float32), fov=np.float32(fov))


def orbit_camera(lo, hi, period: float = 4.0, fov=40.0, elevation=0.3):
    """``t -> Camera`` circling the box ``[lo, hi]`` once per ``period`` seconds."""
    def cam(t):
        a = 2 * np.pi * t / period
        return view_camera(lo, hi, (np.sin(a), elevation, np.cos(a)), fov)
    return cam


def flying_objects(mesh: Mesh, material: Material | None = None, seed: int = 0,
                   speed: float = 0.15, spin: float = 1.5, duration: float = 4.0,
                   fps: float = 24.0, static_above: float = 0.5,
                   name: str = "toys") -> Animation:
    """Every connected component of ``mesh`` tumbles about its centre and drifts (the
    paper's Toys: rigid objects, grid rebuilt every frame). ``speed`` is in scene sizes
    per second, ``spin`` in radians per second; components larger than ``static_above``
    times the scene (a floor) stay put."""
    v = np.asarray(mesh.vertices, np.float64)
    labels = connected_components(np.asarray(mesh.faces), len(v))
    n = int(labels.max()) + 1
    rng = np.random.default_rng(seed)
    size = float(np.linalg.norm(v.max(0) - v.min(0)))
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, labels, v)
    np.maximum.at(hi, labels, v)
    moving = (np.linalg.norm(hi - lo, axis=1) <= static_above * size)[:, None]
    axes = rng.normal(size=(n, 3))
    rates = spin * rng.uniform(0.5, 1.5, n) * rng.choice([-1, 1], n) * moving[:, 0]
    vel = rng.normal(size=(n, 3)) * speed * size / np.sqrt(3) * moving
    vel[:, 1] = np.abs(vel[:, 1])                      # fly up and come back down
    phase = rng.uniform(0, 2 * np.pi, n)
    w = 2 * np.pi / duration

    def pose(t):
        R = rotation(axes, rates * t)
        T = vel * (jnp.sin(w * t + phase) - np.sin(phase))[:, None] / w
        return R, T
    motion = RigidMotion(rest=v, labels=labels, pose=pose)
    return compose([(mesh, material or Material(diffuse=(0.75, 0.7, 0.6),
                                                specular=(0.3, 0.3, 0.3)), motion)],
                   duration=duration, fps=fps, name=name)


def _read_bake(path: str, fps: float):
    """``keys (K, V, 3) float32, faces (F, 3) int32, times (K,)`` of an ``.npz`` bake, each
    checked, with errors naming the file."""
    check_file(path, "an .npz bake")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as err:       # noqa: BLE001 -- zipfile, pickle and format errors
        raise ValueError(f"{path}: not a readable .npz ({type(err).__name__}: {err})") from None
    if "vertices" not in arrays or "faces" not in arrays:
        raise ValueError(f"{path}: an animation bake needs 'vertices' and 'faces'")
    keys, faces = arrays["vertices"], arrays["faces"]
    if keys.ndim == 2:
        keys = keys[None]
    if keys.ndim != 3 or keys.shape[-1] != 3 or not np.issubdtype(keys.dtype, np.floating):
        raise ValueError(f"{path}: 'vertices' must be float (frames, V, 3), got {keys.dtype} "
                         f"{keys.shape}")
    if keys.shape[0] == 0:
        raise ValueError(f"{path}: the bake has no frames")
    if np.issubdtype(faces.dtype, np.floating):
        if not np.all(np.isfinite(faces)) or np.any(faces != np.round(faces)):
            raise ValueError(f"{path}: 'faces' holds non-integer indices")
    elif not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{path}: 'faces' must be integer indices, got {faces.dtype}")
    if "times" in arrays:
        times = np.asarray(arrays["times"], np.float32).reshape(-1)
        if len(times) != len(keys) or not np.all(np.isfinite(times)) or np.any(
                np.diff(times) <= 0):
            raise ValueError(f"{path}: 'times' must be {len(keys)} increasing finite values")
    else:
        times = np.arange(len(keys), dtype=np.float32) / fps
    return keys.astype(np.float32), faces.astype(np.int32), times


def _sibling_texture(path, num_vertices):
    """The glTF beside a bake whose UVs fit its vertices (the file it was baked from), or
    None."""
    folder = os.path.dirname(os.path.abspath(path))
    for name in sorted(os.listdir(folder)):
        if not name.lower().endswith((".glb", ".gltf")):
            continue
        try:
            tm = read_trimesh(os.path.join(folder, name))
        except ValueError:
            continue
        uv = getattr(getattr(tm, "visual", None), "uv", None) if not isinstance(tm, tuple) \
            else None
        if uv is not None and len(uv) == num_vertices:
            return os.path.join(folder, name)
    return None


def load_animation(path, material: Material | None = None, fps: float = 24.0,
                   texture_from="auto", clip=None, loop: bool = True) -> Animation:
    """An `Animation` from a file.

    - ``.glb`` / ``.gltf``: the file's own animation (`jaxcgt.read_gltf`): skins, morph
      targets and node animation evaluated in JAX every frame (``anim.vertices`` is a
      `GltfMotion`: ``pose(t)`` and a differentiable ``skin(pose)``), textures and UVs as
      `load_scene` reads them. ``clip``: which animation, by name or index (default: the
      first); ``loop``: times past its end wrap round. Frame times count from the clip's
      first key. The file's first perspective camera (moving with its node) sees it where
      it has one; otherwise a fixed view of the clip, or an orbiting camera when nothing
      moves.
    - ``.npz`` bake (``faces (F, 3)``, ``vertices (K, V, 3)``, optional ``times (K,)``):
      keyframes, looped; without ``times`` the keys are ``1 / fps`` apart. ``texture_from``:
      a mesh file with the same vertex order whose UVs and texture to use (e.g. the glTF the
      bake came from); ``"auto"`` (default): a ``.glb`` / ``.gltf`` beside the bake whose UVs
      fit its vertices, if there is one; None: untextured.
    - any mesh file (OBJ/PLY/GLB/glTF, textures where trimesh finds them): static geometry
      seen by a camera orbiting it.
    """

    path = os.fspath(path)
    material = material or Material(specular=(0.2, 0.2, 0.2))
    stem = os.path.splitext(os.path.basename(path))[0]
    if path.lower().endswith((".glb", ".gltf")):
        file = read_gltf(path, material)
        motion = file.motion(clip, loop=loop)
        scene, v = make_scene(file.parts)
        name = stem if len(file.clips) < 2 else f"{stem} {motion.clip.name}"
        if file.cameras:                      # the file's own camera, moving with its node
            return _file_camera(scene, v, motion, fps, name)
        if motion.duration > 0:
            return _default_view(Animation(scene=scene, vertices=motion, camera=None,
                                           lights=None, duration=motion.duration, fps=fps,
                                           name=name))
        return _orbiting(scene, v, fps, stem)
    if path.endswith(".npz"):
        keys, faces, times = _read_bake(path, fps)
        kf = Keyframes(times - times[0], keys)
        try:
            mesh = Mesh(vertices=keys[0], faces=faces)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        uv = None
        if isinstance(texture_from, str) and texture_from == "auto":
            texture_from = _sibling_texture(path, len(keys[0]))
        if texture_from is not None:
            tm = read_trimesh(os.fspath(texture_from))
            if isinstance(tm, tuple):
                raise ValueError(f"{texture_from}: no UVs or texture found")
            _, material, uv = trimesh_parts(tm, material)
            if uv is not None and len(uv) != len(keys[0]):
                raise ValueError(f"{texture_from}: {len(uv)} UVs for {len(keys[0])} vertices")
        duration = kf.duration + (float(times[1] - times[0]) if len(times) > 1 else 1.0)
        part = (mesh, material, kf) + ((uv,) if uv is not None else ())
        return compose([part], duration=duration, fps=fps,
                       name=os.path.splitext(os.path.basename(path))[0])
    scene, v = load_scene(path, material)
    return _orbiting(scene, v, fps, stem)


def _file_camera(scene, v, motion, fps, name) -> Animation:
    """A glTF scene seen by its first perspective camera (its target at the distance of the
    rest pose's centre), with a headlight following it."""
    lo, hi = np.asarray(v).min(0), np.asarray(v).max(0)
    extent = float(np.linalg.norm(hi - lo))
    eye = np.asarray(motion.camera(0.0).eye)
    distance = max(float(np.linalg.norm(0.5 * (lo + hi) - eye)), 1e-3 * extent)

    def camera(t):
        return motion.camera(t, distance=distance)

    def lights(t):
        return headlight(camera(t), extent, bounds=(lo, hi))
    return Animation(scene=scene, vertices=motion, camera=camera, lights=lights,
                     duration=motion.duration if motion.duration > 0 else 4.0, fps=fps,
                     name=name)


def _orbiting(scene, v, fps, name) -> Animation:
    """A static scene seen by a camera circling it once in four seconds."""
    lo, hi = np.asarray(v).min(0), np.asarray(v).max(0)
    cam = orbit_camera(lo, hi)

    def lights(t):
        return headlight(cam(t), float(np.linalg.norm(hi - lo)), bounds=(lo, hi))
    return Animation(scene=scene, vertices=lambda t: v, camera=cam, lights=lights,
                     duration=4.0, fps=fps, name=name)
