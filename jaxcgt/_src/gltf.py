"""Animated glTF 2.0: skins, morph targets and animation channels, evaluated in JAX.

`read_gltf` parses a ``.glb`` / ``.gltf`` file (pygltflib reads the container; the accessors,
node hierarchy, skins, morph targets, materials and animations are decoded here into NumPy
arrays) and returns a `Rig` and its `Clip`s plus the static scene parts (per primitive: the
rest-pose mesh, its material with texture, its UVs and vertex colours) and the perspective
cameras. Everything that moves is a pure `jax.numpy` function of arrays:

- `sample(rig, clip, t)`: the node-local pose at time ``t`` (STEP, LINEAR and CUBICSPLINE
  channels; rotations by spherical linear interpolation, as the spec says), as a `Pose`;
- `skin(rig, pose)`: node hierarchy composed, joint matrices (world joint transform times
  inverse bind matrix), morph targets blended, linear blend skinning: ``(V, 3)`` world-space
  vertices.

Both are differentiable: the gradient of a rendered image with respect to a joint's rotation
or a morph weight flows through `skin`. `GltfMotion` is the ``t -> (V, 3)`` callable an
`Animation` holds: one jitted program per rig, so frames of an animation compile nothing
after the first.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
import urllib.parse

import jax
import jax.numpy as jnp
import numpy as np

from .camera import Camera
from .errors import did_you_mean
from .mesh import Mesh, check_file
from .scene import Material

__all__ = ["Pose", "Rig", "Clip", "GltfFile", "GltfMotion", "read_gltf", "sample", "skin",
           "world_matrices", "quaternion_matrix", "quaternion_multiply",
           "axis_angle_quaternion"]

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
              5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_TRIANGLES, _STRIP, _FAN = 4, 5, 6
#: required extensions this reader honours (quantized accessors, texture transforms) or may
#: leave out (lights, material extensions: the picture changes, the geometry does not)
_UNDERSTOOD = {"KHR_mesh_quantization", "KHR_texture_transform", "KHR_materials_unlit",
               "KHR_materials_emissive_strength", "KHR_materials_ior",
               "KHR_materials_specular", "KHR_lights_punctual"}
_INTERP = {"STEP": 0, "LINEAR": 1, "CUBICSPLINE": 2}
_PATHS = ("translation", "rotation", "scale", "weights")


# --------------------------------------------------------------------------- containers

@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Pose:
    """Node-local transforms of every node and the morph weights of every morphed node.

    ``translation (N, 3)``, ``rotation (N, 4)`` (quaternions ``x, y, z, w``, as glTF stores
    them, used as written: keep them unit, e.g. by turning a joint with
    ``quaternion_multiply(axis_angle_quaternion(v), q)``), ``scale (N, 3)``, ``weights (W,)``
    (the morph weights of every morphed mesh node, in the order the scene walk meets them).
    A pytree: differentiate `skin` with respect to any field.
    """

    translation: jax.Array
    rotation: jax.Array
    scale: jax.Array
    weights: jax.Array

    def replace(self, **changes) -> "Pose":
        return dataclasses.replace(self, **changes)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Morph:
    """Position displacements ``deltas (T, V_p, 3)`` of one primitive's vertices
    ``[start, start + V_p)``, weighted by ``weights[offset:offset + T]``."""

    deltas: jax.Array
    offset: int = dataclasses.field(metadata=dict(static=True))
    start: int = dataclasses.field(metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rig:
    """What turns a `Pose` into world-space vertices (static over an animation).

    ``rest``: the nodes' own transforms (a `Pose`); ``matrix (N, 4, 4)`` and ``use_matrix
    (N,)``: nodes given by a fixed matrix instead; ``levels``: node ids per depth of the
    hierarchy, with ``parents`` (their parents, per level); ``joint_node (J,)`` and
    ``inverse_bind (J, 4, 4)``: every skin's joints in one table, plus one entry per mesh
    node for vertices moved by their node alone (unskinned meshes, and weightless vertices);
    ``influence (V, K)`` / ``influence_weight (V, K)``: each vertex's entries in that table
    and their normalised weights; ``positions (V, 3)``: bind-pose vertices before morphing;
    ``morphs``: one `Morph` per morphed primitive.
    """

    rest: Pose
    matrix: jax.Array
    use_matrix: jax.Array
    levels: tuple
    parents: tuple
    joint_node: jax.Array
    inverse_bind: jax.Array
    influence: jax.Array
    influence_weight: jax.Array
    positions: jax.Array
    morphs: tuple


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Channels:
    """The channels of one clip that animate one property, padded to a common key count.

    ``target (C, n)``: flat indices into that `Pose` field (out of range: padding, dropped);
    ``times (C, K)``; ``values (C, K, 3, n)``: per key (in-tangent, value, out-tangent);
    ``interpolation (C,)``: 0 STEP, 1 LINEAR, 2 CUBICSPLINE; ``count (C,)`` real keys.
    """

    target: jax.Array
    times: jax.Array
    values: jax.Array
    interpolation: jax.Array
    count: jax.Array
    path: str = dataclasses.field(metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Clip:
    """One glTF animation: its channels grouped by property, ``start`` and ``end`` times."""

    channels: tuple
    start: float = dataclasses.field(metadata=dict(static=True))
    end: float = dataclasses.field(metadata=dict(static=True))
    name: str = dataclasses.field(metadata=dict(static=True))

    @property
    def duration(self) -> float:
        return self.end - self.start


# --------------------------------------------------------------------------- evaluation

def quaternion_matrix(q):
    """``(..., 3, 3)`` rotation of quaternions ``q (..., 4)`` (``x, y, z, w``), used as
    given: a stored rotation a few 1e-6 off unit length scales by as much, as it does in
    three.js and Babylon.js (and in the shared bakes); interpolated ones are normalised
    where they are made."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quaternion_multiply(a, b):
    """Hamilton product ``a b`` of quaternions ``(..., 4)`` (``x, y, z, w``): rotate by
    ``b``, then by ``a``."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw,
                      aw * bw - ax * bx - ay * by - az * bz], -1)


def axis_angle_quaternion(v):
    """Unit quaternions ``(..., 4)`` of rotation vectors ``v (..., 3)`` (axis times angle in
    radians), smooth at zero: the parameters to optimise a joint's rotation with."""
    angle2 = jnp.sum(v * v, -1, keepdims=True)
    small = angle2 < 1e-12
    angle = jnp.sqrt(jnp.where(small, 1.0, angle2))
    half = 0.5 * angle
    scale = jnp.where(small, 0.5 - angle2 / 48.0, jnp.sin(half) / angle)
    w = jnp.where(small, 1.0 - angle2 / 8.0, jnp.cos(half))
    return jnp.concatenate([v * scale, w], -1)


def _local_matrices(rig: Rig, pose: Pose):
    rs = quaternion_matrix(pose.rotation) * pose.scale[:, None, :]
    top = jnp.concatenate([rs, pose.translation[:, :, None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], top.dtype), top[:, :1].shape)
    trs = jnp.concatenate([top, bottom], -2)
    return jnp.where(rig.use_matrix[:, None, None], rig.matrix.astype(trs.dtype), trs)


def world_matrices(rig: Rig, pose: Pose):
    """``(N, 4, 4)`` node-to-world transforms: the hierarchy composed level by level."""
    local = _local_matrices(rig, pose)
    world = local
    for nodes, parents in zip(rig.levels[1:], rig.parents[1:]):
        world = world.at[nodes].set(world[parents] @ local[nodes])
    return world


def skin(rig: Rig, pose: Pose):
    """``(V, 3)`` world-space vertices of ``rig`` in ``pose``: morph targets blended, then
    linear blend skinning (a vertex of an unskinned mesh follows its node)."""
    world = world_matrices(rig, pose)
    joints = world[rig.joint_node] @ rig.inverse_bind.astype(world.dtype)      # (J, 4, 4)
    p = rig.positions.astype(world.dtype)
    for m in rig.morphs:
        n, count = m.deltas.shape[1], m.deltas.shape[0]
        w = pose.weights[m.offset:m.offset + count].astype(world.dtype)
        p = p.at[m.start:m.start + n].add(jnp.tensordot(w, m.deltas.astype(world.dtype), 1))
    blend = jnp.einsum("vk,vkij->vij", rig.influence_weight.astype(world.dtype),
                       joints[rig.influence])                                 # (V, 4, 4)
    return jnp.einsum("vij,vj->vi", blend[:, :3, :3], p) + blend[:, :3, 3]


def _slerp(a, b, u):
    """Spherical linear interpolation along the shorter arc (normalised lerp where the
    keys nearly coincide, where slerp's division loses precision)."""
    d = jnp.sum(a * b, -1, keepdims=True)
    b = jnp.where(d < 0, -b, b)
    d = jnp.abs(d)
    near = d > 0.9995
    theta = jnp.arccos(jnp.where(near, 0.5, jnp.clip(d, -1.0, 1.0)))   # safe under grad
    s = jnp.sin(theta)
    wa = jnp.where(near, 1 - u, jnp.sin((1 - u) * theta) / s)
    wb = jnp.where(near, u, jnp.sin(u * theta) / s)
    q = wa * a + wb * b
    return q / jnp.sqrt(jnp.maximum(jnp.sum(q * q, -1, keepdims=True), 1e-30))


def _sample_channels(ch: Channels, t):
    """``(C, n)`` values of every channel in ``ch`` at time ``t`` (clamped to its keys)."""
    K = ch.times.shape[1]

    def one(times, values, interp, count):
        last = count - 1
        tc = jnp.clip(t, times[0], times[last])
        real = jnp.arange(K, dtype=count.dtype) < count
        below = jnp.sum((times <= tc) & real, dtype=count.dtype)
        k = jnp.clip(below - 1, 0, jnp.maximum(count - 2, 0))
        k1 = jnp.minimum(k + 1, last)
        t0, t1 = times[k], times[k1]
        dt = t1 - t0
        u = jnp.where(dt > 0, (tc - t0) / jnp.where(dt > 0, dt, 1.0), 0.0)
        u = jnp.where(tc >= times[last], 1.0, u)
        p0, p1 = values[k, 1], values[k1, 1]
        if ch.path == "rotation":
            lin = _slerp(p0, p1, u)
        else:
            lin = p0 + u * (p1 - p0)
        m0, m1 = dt * values[k, 2], dt * values[k1, 0]
        u2, u3 = u * u, u * u * u
        cubic = ((2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0
                 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1)
        if ch.path == "rotation":
            cubic = cubic / jnp.sqrt(jnp.maximum(jnp.sum(cubic * cubic), 1e-30))
        step = jnp.where(u >= 1.0, p1, p0)
        out = jnp.where(interp == 0, step, jnp.where(interp == 1, lin, cubic))
        # exactly the key at a key's time (as the keyframes are)
        return jnp.where(u == 0, p0, jnp.where((u == 1) & (interp != 0), p1, out))
    return jax.vmap(one)(ch.times, ch.values, ch.interpolation, ch.count)


def sample(rig: Rig, clip: Clip, t) -> Pose:
    """The `Pose` of ``clip`` at time ``t`` (seconds; clamped to the clip's keys): the rig's
    rest pose with every animated property replaced by its sampled value."""
    t = jnp.asarray(t, jnp.float32)
    fields = {p: getattr(rig.rest, p) for p in _PATHS}
    for ch in clip.channels:
        v = _sample_channels(ch, t).astype(fields[ch.path].dtype)
        flat = fields[ch.path].reshape(-1)
        flat = flat.at[ch.target.reshape(-1)].set(v.reshape(-1), mode="drop")
        fields[ch.path] = flat.reshape(fields[ch.path].shape)
    return Pose(**fields)


@jax.jit
def _pose_at(rig, clip, t):
    return sample(rig, clip, t)


@jax.jit
def _vertices_at(rig, clip, t):
    return skin(rig, sample(rig, clip, t))


_skin = jax.jit(skin)
_world_at = jax.jit(world_matrices)


@dataclasses.dataclass(frozen=True)
class GltfMotion:
    """``t -> (V, 3)`` world-space vertices of a glTF scene playing one clip (jitted: one
    program per rig, reused by every frame). ``t`` counts seconds from the clip's first
    key; ``loop``: times past the clip's end wrap to its start, otherwise they hold its
    last pose.

    ``pose(t)`` gives the clip's `Pose` at ``t`` and ``skin(pose)`` the vertices of any
    pose, differentiably: the gradient of a render with respect to a joint's rotation or a
    morph weight is ``jax.grad`` of a loss on ``render(scene, Frame(motion.skin(pose),
    ...))``.
    """

    rig: Rig
    clip: Clip | None
    loop: bool = True
    clips: tuple = ()
    node_names: tuple = ()
    cameras: tuple = ()

    @property
    def duration(self) -> float:
        return self.clip.duration if self.clip is not None else 0.0

    def camera(self, t, which: int = 0, distance: float = 1.0) -> Camera:
        """The file's perspective camera ``which`` (in scene order) at time ``t``, moving
        with its node: it looks down the node's -Z with +Y up (the spec), its target
        ``distance`` ahead."""
        if not self.cameras:
            raise ValueError("the file has no perspective camera")
        node, fov = self.cameras[which]
        m = _world_at(self.rig, self.pose(t))[node]
        fwd = -m[:3, 2] / jnp.linalg.norm(m[:3, 2])
        up = m[:3, 1] / jnp.linalg.norm(m[:3, 1])
        return Camera(eye=m[:3, 3], target=m[:3, 3] + jnp.float32(distance) * fwd, up=up,
                      fov=jnp.float32(fov))

    def _time(self, t):
        if self.clip is None:
            return np.float32(0.0)
        xp = jnp if isinstance(t, jax.Array) else np     # a frame's time: no device work
        t = xp.asarray(t, np.float32)
        if self.loop and self.clip.duration > 0:
            t = xp.mod(t, np.float32(self.clip.duration))
        return np.float32(self.clip.start) + t

    def pose(self, t) -> Pose:
        if self.clip is None:
            return self.rig.rest
        return _pose_at(self.rig, self.clip, self._time(t))

    def skin(self, pose: Pose):
        return _skin(self.rig, pose)

    def node(self, name: str) -> int:
        """The index of the node called ``name`` (a joint, to perturb in a `Pose`)."""
        if name not in self.node_names:
            raise ValueError(f"no node {name!r}" + did_you_mean(name, [n for n in
                                                                        self.node_names if n]))
        return self.node_names.index(name)

    def __call__(self, t):
        if self.clip is None:
            return _skin(self.rig, self.rig.rest)
        return _vertices_at(self.rig, self.clip, self._time(t))


# --------------------------------------------------------------------------- reading

class _Document:
    """A parsed glTF file: its JSON (pygltflib) and its buffers' bytes."""

    def __init__(self, path: str):
        import pygltflib

        check_file(path, "a glTF file")
        self.path = path
        kind = "GLB" if path.lower().endswith(".glb") else "GLTF"
        self._json = None
        try:
            self.gltf = pygltflib.GLTF2().load(path)
            if self.gltf is None:
                raise ValueError("no glTF content")
            self.raw()
        except Exception as err:       # noqa: BLE001 -- JSON, struct and schema errors alike
            raise ValueError(f"{path}: cannot read as {kind} ({type(err).__name__}: "
                             f"{err})") from None
        required = set(self.gltf.extensionsRequired or ()) - _UNDERSTOOD
        if required:
            hint = (" (Draco-compressed: decompress it first, e.g. `gltf-transform copy`)"
                    if "KHR_draco_mesh_compression" in required else "")
            raise ValueError(f"{path}: needs glTF extensions this reader does not support: "
                             f"{', '.join(sorted(required))}{hint}")
        self._buffers = {}

    def raw(self) -> dict:
        """The file's JSON as written (pygltflib's schema drops a few properties, such as
        a node's morph ``weights``)."""
        if self._json is None:
            with open(self.path, "rb") as fh:
                data = fh.read()
            if data[:4] == b"glTF":
                length = struct.unpack_from("<I", data, 12)[0]
                data = data[20:20 + length]
            self._json = json.loads(data.decode("utf-8"))
        return self._json

    def fail(self, what):
        raise ValueError(f"{self.path}: {what}")

    def buffer(self, i: int) -> bytes:
        if i not in self._buffers:
            if not 0 <= i < len(self.gltf.buffers):
                self.fail(f"buffer {i} does not exist")
            uri = self.gltf.buffers[i].uri
            if uri is None:
                data = self.gltf.binary_blob()
            elif uri.startswith("data:"):
                data = self.gltf.decode_data_uri(uri)
            else:
                data = self._file(uri)
            if data is None:
                self.fail(f"buffer {i} has no data")
            self._buffers[i] = bytes(data)
        return self._buffers[i]

    def _file(self, uri):
        p = os.path.join(os.path.dirname(os.path.abspath(self.path)), urllib.parse.unquote(uri))
        try:
            with open(p, "rb") as fh:
                return fh.read()
        except OSError as err:
            self.fail(f"cannot read {uri!r} ({err})")

    def view(self, i: int) -> tuple:
        """``(bytes, offset, stride, length)`` of buffer view ``i``."""
        if not 0 <= i < len(self.gltf.bufferViews):
            self.fail(f"buffer view {i} does not exist")
        bv = self.gltf.bufferViews[i]
        return self.buffer(bv.buffer), bv.byteOffset or 0, bv.byteStride or 0, bv.byteLength

    def _read(self, view, offset, dtype, width, count):
        data, base, stride, length = self.view(view)
        itemsize = np.dtype(dtype).itemsize * width
        stride = stride or itemsize
        start = base + offset
        if count and (start + stride * (count - 1) + itemsize > min(len(data), base + length)):
            self.fail(f"an accessor runs past its buffer view {view}")
        raw = np.frombuffer(data, np.uint8, count=stride * max(count - 1, 0) + itemsize
                            if count else 0, offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, (count, itemsize), (stride, 1))
        return rows.copy().view(dtype).reshape(count, width)

    def accessor(self, i, normalize: bool = True) -> np.ndarray:
        """``(count, width)`` array of accessor ``i``: float64 for float or normalised
        integer data, integers otherwise (sparse accessors applied)."""
        if i is None or not 0 <= i < len(self.gltf.accessors):
            self.fail(f"accessor {i} does not exist")
        a = self.gltf.accessors[i]
        if a.componentType not in _COMPONENT or a.type not in _WIDTH:
            self.fail(f"accessor {i} has unknown type {a.componentType} {a.type}")
        dtype, width = _COMPONENT[a.componentType], _WIDTH[a.type]
        out = (np.zeros((a.count, width), dtype) if a.bufferView is None else
               self._read(a.bufferView, a.byteOffset or 0, dtype, width, a.count))
        if a.sparse is not None and a.sparse.count:
            s = a.sparse
            idx = self._read(s.indices.bufferView, s.indices.byteOffset or 0,
                             _COMPONENT[s.indices.componentType], 1, s.count)[:, 0]
            val = self._read(s.values.bufferView, s.values.byteOffset or 0, dtype, width,
                             s.count)
            if np.any(idx.astype(np.int64) >= a.count):
                self.fail(f"accessor {i}: sparse indices out of range")
            out = out.copy()
            out[idx.astype(np.int64)] = val
        if np.issubdtype(dtype, np.floating):
            return out.astype(np.float64)
        if a.normalized and normalize:
            m = float(np.iinfo(dtype).max)
            return np.maximum(out.astype(np.float64) / m, -1.0)
        return out

    def image(self, index):
        """The RGB ``(H, W, 3) uint8`` image of texture ``index``, or None."""
        from PIL import Image

        g = self.gltf
        if index is None or not 0 <= index < len(g.textures):
            return None
        src = g.textures[index].source
        if src is None or not 0 <= src < len(g.images):
            return None
        im = g.images[src]
        if im.bufferView is not None:
            data, base, _, length = self.view(im.bufferView)
            blob = data[base:base + length]
        elif im.uri is not None and im.uri.startswith("data:"):
            blob = g.decode_data_uri(im.uri)
        elif im.uri is not None:
            blob = self._file(im.uri)
        else:
            return None
        try:
            with Image.open(io.BytesIO(blob)) as img:
                return np.asarray(img.convert("RGB"))
        except Exception as err:    # noqa: BLE001 -- PIL raises several kinds
            self.fail(f"image {src} is not readable ({type(err).__name__}: {err})")


def _texture_transform(uv, move):
    """``KHR_texture_transform`` of ``uv (V, 2)`` (glTF's v-down space): offset, rotation
    (radians, counter-clockwise in the image) and scale, as the extension composes them."""
    if not move:
        return uv
    ox, oy = move.get("offset", (0.0, 0.0))
    sx, sy = move.get("scale", (1.0, 1.0))
    r = float(move.get("rotation", 0.0))
    c, s = np.cos(r), np.sin(r)
    m = np.array([[c, s, ox], [-s, c, oy]]) @ np.diag([sx, sy, 1.0])
    return np.c_[uv, np.ones(len(uv))] @ m.T


def _triangles(mode, idx):
    """``(F, 3)`` triangles of a primitive's indices in ``mode`` (list, strip or fan)."""
    if mode == _TRIANGLES:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    n = len(idx) - 2
    if n < 1:
        return np.zeros((0, 3), idx.dtype)
    k = np.arange(n)
    if mode == _STRIP:                      # every other triangle flipped to keep winding
        even = (k % 2 == 0)
        return np.stack([idx[k], np.where(even, idx[k + 1], idx[k + 2]),
                         np.where(even, idx[k + 2], idx[k + 1])], -1)
    return np.stack([np.full(n, idx[0]), idx[k + 1], idx[k + 2]], -1)


@dataclasses.dataclass
class GltfFile:
    """What `read_gltf` returns: the `Rig`, the `Clip`s (by name, in file order), the scene
    ``parts`` (``(Mesh, Material, uvs, colors)`` per primitive, rest pose; ``uvs`` and
    ``colors`` None where it has none: `make_scene` takes them as they are), the node
    names and the perspective ``cameras`` (``(node, vertical fov in degrees)``, in scene
    order)."""

    rig: Rig
    clips: dict
    parts: list
    node_names: tuple
    cameras: tuple = ()

    def clip(self, which=None) -> Clip | None:
        """Clip ``which`` (a name or an index; None: the first, or None without any)."""
        names = list(self.clips)
        if which is None:
            return self.clips[names[0]] if names else None
        if isinstance(which, (int, np.integer)) and not isinstance(which, bool):
            if not -len(names) <= which < len(names):
                raise ValueError(f"clip {which} out of range: the file has {len(names)} "
                                 f"animation(s): {names}")
            return self.clips[names[which]]
        if which not in self.clips:
            raise ValueError(f"no animation named {which!r}; the file has {names}"
                             + did_you_mean(str(which), names))
        return self.clips[which]

    def motion(self, clip=None, loop: bool = True) -> GltfMotion:
        return GltfMotion(rig=self.rig, clip=self.clip(clip), loop=loop,
                          clips=tuple(self.clips), node_names=self.node_names,
                          cameras=self.cameras)


def read_gltf(path, material: Material | None = None) -> GltfFile:
    """Parse an animated ``.glb`` / ``.gltf`` file into a `GltfFile`.

    The default scene's nodes are walked depth-first; every triangle primitive (lists,
    strips and fans) of every mesh node becomes one part, in that order (the order of the
    shared ``.npz`` bakes). ``material`` gives the properties glTF does not have
    (specular, shininess); the diffuse colour and texture come from each primitive's
    ``baseColorFactor`` and ``baseColorTexture``.
    """
    path = os.fspath(path)
    doc = _Document(path)
    g = doc.gltf
    material = material or Material()
    nodes = g.nodes or []
    N = len(nodes)
    if N == 0:
        doc.fail("no nodes, so no geometry")
    trs = np.zeros((N, 10))
    trs[:, 6] = 1.0                               # w of the identity rotation
    trs[:, 7:] = 1.0
    matrix = np.tile(np.eye(4), (N, 1, 1))
    use_matrix = np.zeros(N, bool)
    parent = np.full(N, -1)
    for i, n in enumerate(nodes):
        if n.matrix is not None and not np.allclose(n.matrix, np.eye(4).ravel()):
            matrix[i] = np.asarray(n.matrix, np.float64).reshape(4, 4).T     # column-major
            use_matrix[i] = True
        trs[i, 0:3] = n.translation if n.translation is not None else 0.0
        trs[i, 3:7] = n.rotation if n.rotation is not None else (0.0, 0.0, 0.0, 1.0)
        trs[i, 7:10] = n.scale if n.scale is not None else 1.0
        for c in n.children or []:
            if not 0 <= c < N or parent[c] >= 0 or c == i:
                doc.fail(f"node {c} has more than one parent, or does not exist")
            parent[c] = i
    # depth of every node (parent chains must end: no cycles)
    depth = np.full(N, -1)
    for i in range(N):
        chain, j = [], i
        while j >= 0 and depth[j] < 0:
            if j in chain:
                doc.fail("the node hierarchy has a cycle")
            chain.append(j)
            j = parent[j]
        d = depth[j] if j >= 0 else -1
        for k in reversed(chain):
            d += 1
            depth[k] = d
    levels = tuple(np.flatnonzero(depth == d).astype(np.int32) for d in range(depth.max() + 1))
    parents = tuple(parent[lv].astype(np.int32) for lv in levels)

    # the default scene's mesh nodes, depth-first in children order
    scenes = g.scenes or []
    roots = (scenes[g.scene or 0].nodes or []) if scenes else \
        [i for i in range(N) if parent[i] < 0]
    order = []

    def walk(i):
        order.append(i)
        for c in nodes[i].children or []:
            walk(c)
    for r in roots:
        walk(r)

    skins = []
    joint_node, inverse_bind = [], []
    for s_i, s in enumerate(g.skins or []):
        joints = np.asarray(s.joints or [], np.int64)
        if len(joints) == 0 or np.any((joints < 0) | (joints >= N)):
            doc.fail(f"skin {s_i} has no joints or joints that are not nodes")
        if s.inverseBindMatrices is not None:
            ibm = doc.accessor(s.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
            if len(ibm) < len(joints):
                doc.fail(f"skin {s_i}: {len(ibm)} inverse bind matrices for "
                         f"{len(joints)} joints")
            if not np.all(np.isfinite(ibm)):
                doc.fail(f"skin {s_i}: inverse bind matrices hold NaN or inf")
        else:
            ibm = np.tile(np.eye(4), (len(joints), 1, 1))
        skins.append((len(joint_node), len(joints)))
        joint_node.extend(joints.tolist())
        inverse_bind.extend(ibm[:len(joints)])

    weight_offset = np.zeros(N, np.int64)
    weight_count = {}                             # morphed mesh node -> its target count
    rest_weights = []
    positions, influences, influence_w, morphs, parts = [], [], [], [], []
    node_joint = {}                               # mesh node -> its own table entry
    start = 0
    for i in order:
        n = nodes[i]
        if n.mesh is None:
            continue
        if not 0 <= n.mesh < len(g.meshes or []):
            doc.fail(f"node {i} refers to mesh {n.mesh}, which does not exist")
        mesh = g.meshes[n.mesh]
        if i not in node_joint:
            node_joint[i] = len(joint_node)
            joint_node.append(i)
            inverse_bind.append(np.eye(4))
        own = node_joint[i]
        prims = mesh.primitives or []
        targets = max((len(p.targets or []) for p in prims), default=0)
        if targets:
            w0 = doc.raw()["nodes"][i].get("weights", mesh.weights)
            w0 = np.zeros(targets) if w0 is None else np.asarray(w0, np.float64)
            if len(w0) != targets:
                doc.fail(f"node {i}: {len(w0)} morph weights for {targets} targets")
            weight_offset[i] = sum(len(w) for w in rest_weights)
            weight_count[i] = targets
            rest_weights.append(w0)
        for p in prims:
            mode = _TRIANGLES if p.mode is None else p.mode
            if mode not in (_TRIANGLES, _STRIP, _FAN) or p.attributes.POSITION is None:
                continue                                   # points and lines: no surface
            if p.extensions and "KHR_draco_mesh_compression" in p.extensions:
                doc.fail("Draco-compressed primitives are not supported; decompress first")
            pos = doc.accessor(p.attributes.POSITION)
            nv = len(pos)
            idx = (doc.accessor(p.indices)[:, 0].astype(np.int64) if p.indices is not None
                   else np.arange(nv))
            faces = _triangles(mode, idx)
            if len(faces) == 0:
                continue
            if faces.max() >= nv or faces.min() < 0:
                doc.fail(f"mesh {n.mesh}: indices beyond its {nv} vertices")
            # skinning influences: the skin's joints, or the node itself
            sets, k = [], 0
            while getattr(p.attributes, f"JOINTS_{k}", None) is not None and \
                    getattr(p.attributes, f"WEIGHTS_{k}", None) is not None:
                sets.append((doc.accessor(getattr(p.attributes, f"JOINTS_{k}"),
                                          normalize=False).astype(np.int64),
                             doc.accessor(getattr(p.attributes, f"WEIGHTS_{k}"))))
                k += 1
            if n.skin is not None and sets:
                if not 0 <= n.skin < len(skins):
                    doc.fail(f"node {i} refers to skin {n.skin}, which does not exist")
                first, count = skins[n.skin]
                J = np.concatenate([s[0] for s in sets], 1)
                Wt = np.concatenate([s[1] for s in sets], 1)
                if len(J) != nv or len(Wt) != nv or J.shape != Wt.shape:
                    doc.fail(f"mesh {n.mesh}: JOINTS/WEIGHTS do not match its vertices")
                Wt = np.where(Wt > 0, Wt, 0.0)
                if np.any(J[Wt > 0] >= count) or np.any(J < 0):
                    doc.fail(f"mesh {n.mesh}: joint indices beyond skin {n.skin}'s {count}")
                total = Wt.sum(1, keepdims=True)
                J = np.where(Wt > 0, J + first, own)
                Wt = np.where(total > 0, Wt / np.where(total > 0, total, 1.0), 0.0)
                lone = total[:, 0] <= 0                   # weightless: follows its node
                Wt[lone, 0] = 1.0
                J[lone, 0] = own
            else:
                J = np.full((nv, 1), own)
                Wt = np.ones((nv, 1))
            # morph targets (positions only: normals come from the geometry)
            ts = p.targets or []
            if ts:
                deltas = np.stack([doc.accessor(t["POSITION"]) if t.get("POSITION") is not None
                                   else np.zeros((nv, 3)) for t in ts])
                if deltas.shape[1] != nv:
                    doc.fail(f"mesh {n.mesh}: morph targets do not match its vertices")
                w0 = rest_weights[-1][:len(ts)]
                morphs.append(Morph(deltas=jnp.asarray(deltas, jnp.float32),
                                    offset=int(weight_offset[i]), start=start))
            positions.append(pos)
            influences.append(J)
            influence_w.append(Wt)
            # material: the base colour and its texture, UVs as load_scene reads them
            mat, uv = material, None
            if p.material is not None and 0 <= p.material < len(g.materials or []):
                pbr = g.materials[p.material].pbrMetallicRoughness
                factor = (pbr.baseColorFactor if pbr is not None and pbr.baseColorFactor
                          is not None else [1.0, 1.0, 1.0, 1.0])
                info = pbr.baseColorTexture if pbr is not None else None
                tex = None
                if info is not None:
                    move = (info.extensions or {}).get("KHR_texture_transform", {})
                    index = move.get("texCoord", info.texCoord or 0)
                    attr = getattr(p.attributes, f"TEXCOORD_{index}", None)
                    if attr is not None:
                        uvs = _texture_transform(doc.accessor(attr)[:, :2], move)
                        uv = np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], -1).astype(np.float32)
                        tex = doc.image(info.index)
                mat = dataclasses.replace(material, diffuse=tuple(float(c) for c in factor[:3]),
                                          texture=tex if uv is not None else None)
            color = None                      # COLOR_0: linear RGB(A), floats or normalised
            if getattr(p.attributes, "COLOR_0", None) is not None:
                color = doc.accessor(p.attributes.COLOR_0)[:, :3].astype(np.float32)
                if len(color) != nv:
                    doc.fail(f"mesh {n.mesh}: COLOR_0 does not match its vertices")
            rest = pos + (np.tensordot(w0, deltas, 1) if ts else 0.0)
            parts.append([rest, faces.astype(np.int32), mat, uv, color])
            start += nv
    if not parts:
        doc.fail("no triangle geometry found")
    K = max(j.shape[1] for j in influences)
    pad = lambda a, v: np.pad(a, ((0, 0), (0, K - a.shape[1])), constant_values=v)  # noqa
    weights = np.concatenate(rest_weights) if rest_weights else np.zeros(0)
    rest_pose = Pose(translation=jnp.asarray(trs[:, 0:3], jnp.float32),
                     rotation=jnp.asarray(trs[:, 3:7], jnp.float32),
                     scale=jnp.asarray(trs[:, 7:10], jnp.float32),
                     weights=jnp.asarray(weights, jnp.float32))
    rig = Rig(rest=rest_pose, matrix=jnp.asarray(matrix, jnp.float32),
              use_matrix=jnp.asarray(use_matrix),
              levels=tuple(jnp.asarray(lv) for lv in levels),
              parents=tuple(jnp.asarray(pv) for pv in parents),
              joint_node=jnp.asarray(np.asarray(joint_node, np.int32)),
              inverse_bind=jnp.asarray(np.stack(inverse_bind), jnp.float32),
              influence=jnp.asarray(np.concatenate([pad(j, 0) for j in influences]), jnp.int32),
              influence_weight=jnp.asarray(np.concatenate([pad(w, 0.0) for w in influence_w]),
                                           jnp.float32),
              positions=jnp.asarray(np.concatenate(positions), jnp.float32),
              morphs=tuple(morphs))
    # the rest pose's world-space vertices, split back into parts
    rest_v = np.asarray(_skin(rig, rig.rest))
    out, s = [], 0
    for rest, faces, mat, uv, color in parts:
        nv = len(rest)
        try:
            out.append((Mesh(vertices=rest_v[s:s + nv], faces=faces), mat, uv, color))
        except ValueError as err:
            doc.fail(f"part {len(out)}: {err}")
        s += nv
    clips = {}
    for a_i, anim in enumerate(g.animations or []):
        name = anim.name or f"animation_{a_i}"
        if name in clips:
            name = f"{name}_{a_i}"
        clips[name] = _clip(doc, anim, name, use_matrix, weight_offset, weight_count, N)
    names = tuple(n.name or "" for n in nodes)
    cameras = tuple((i, float(np.degrees(g.cameras[nodes[i].camera].perspective.yfov)))
                    for i in order if nodes[i].camera is not None
                    and 0 <= nodes[i].camera < len(g.cameras or [])
                    and g.cameras[nodes[i].camera].perspective is not None
                    and g.cameras[nodes[i].camera].perspective.yfov)
    return GltfFile(rig=rig, clips=clips, parts=out, node_names=names, cameras=cameras)


def _clip(doc, anim, name, use_matrix, weight_offset, weight_count, N):
    """One `Clip`: the animation's channels grouped by property and padded."""
    width = {"translation": 3, "rotation": 4, "scale": 3}
    groups = {p: [] for p in _PATHS}
    lo, hi = np.inf, -np.inf
    for c_i, ch in enumerate(anim.channels or []):
        tgt = ch.target
        if tgt is None or tgt.node is None:
            continue                                       # a channel for an extension
        if tgt.path not in _PATHS:
            continue                                       # e.g. KHR_animation_pointer
        node = tgt.node
        if not 0 <= node < N:
            doc.fail(f"animation {name!r}: channel {c_i} targets node {node}, which does "
                     "not exist")
        if use_matrix[node] and tgt.path != "weights":
            doc.fail(f"animation {name!r} animates node {node}, which has a matrix (the "
                     "spec allows only TRS nodes to be animated)")
        smp = anim.samplers[ch.sampler]
        interp = smp.interpolation or "LINEAR"
        if interp not in _INTERP:
            doc.fail(f"animation {name!r}: unknown interpolation {interp!r}")
        times = doc.accessor(smp.input)[:, 0]
        if len(times) == 0 or not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
            doc.fail(f"animation {name!r}: channel {c_i} has no keys or decreasing times")
        out = doc.accessor(smp.output)
        if not np.all(np.isfinite(out)):
            doc.fail(f"animation {name!r}: channel {c_i} has NaN or inf values")
        if tgt.path == "weights":
            n = weight_count.get(node, 0)
            if n == 0:
                continue
            target = weight_offset[node] + np.arange(n)
        else:
            n = width[tgt.path]
            target = node * n + np.arange(n)
        per_key = 3 if interp == "CUBICSPLINE" else 1
        vals = out.reshape(-1)
        if vals.size != len(times) * per_key * n:
            doc.fail(f"animation {name!r}: channel {c_i} has {vals.size} output values for "
                     f"{len(times)} keys of {n}")
        vals = vals.reshape(len(times), per_key, n)
        if per_key == 1:
            z = np.zeros_like(vals)
            vals = np.concatenate([z, vals, z], 1)
        groups[tgt.path].append((target, times, vals, _INTERP[interp]))
        lo, hi = min(lo, times[0]), max(hi, times[-1])
    channels = []
    for path, chs in groups.items():
        if not chs:
            continue
        K = max(len(c[1]) for c in chs)
        n = max(c[2].shape[2] for c in chs)
        C = len(chs)
        target = np.full((C, n), np.iinfo(np.int32).max)       # past the end: dropped
        times = np.zeros((C, K))
        values = np.zeros((C, K, 3, n))
        for k, (tg, tm, vl, _) in enumerate(chs):
            target[k, :len(tg)] = tg
            times[k, :len(tm)] = tm
            times[k, len(tm):] = tm[-1]
            values[k, :len(tm), :, :vl.shape[2]] = vl
            values[k, len(tm):] = values[k, len(tm) - 1]
        channels.append(Channels(
            target=jnp.asarray(target, jnp.int32), times=jnp.asarray(times, jnp.float32),
            values=jnp.asarray(values, jnp.float32),
            interpolation=jnp.asarray([c[3] for c in chs], jnp.int32),
            count=jnp.asarray([len(c[1]) for c in chs], jnp.int32), path=path))
    if not channels:
        lo = hi = 0.0
    return Clip(channels=tuple(channels), start=float(lo), end=float(hi), name=name)

