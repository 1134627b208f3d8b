"""Scenes: static structure (topology, materials, textures) apart from per-frame data.

What is static, said once: a `Scene` holds everything that does not change from frame to
frame of an animation -- face indices, per-face material ids, per-vertex texture coordinates,
the material table with its textures, the ambient term and the background colour. A `Frame`
holds what does: vertex positions, the `Camera` and the `Lights`. Both are pytrees whose
leaves are arrays, so all of them can be differentiated (issue 7) and frames of one scene
share compiled code (their shapes never change).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from .camera import Camera
from .config import traced
from .mesh import (Mesh, check_faces, is_trimesh, load_mesh, read_trimesh,
                   validate_mesh_arrays)

__all__ = ["Material", "Materials", "Lights", "Scene", "Frame", "make_scene", "load_scene",
           "point_lights", "check_lights", "check_scene", "headlight"]


@dataclasses.dataclass(frozen=True)
class Material:
    """One surface description (host side; `make_scene` packs them into `Materials`).

    ``diffuse`` RGB albedo, ``specular`` RGB Blinn-Phong weight with exponent ``shininess``,
    an optional ``texture`` image ``(H, W, 3)`` in [0, 1] (linear) that multiplies the
    diffuse albedo, read with the per-vertex UVs; ``smooth``: interpolate vertex normals
    (False: flat, geometric normals).
    """

    diffuse: tuple = (0.8, 0.8, 0.8)
    specular: tuple = (0.0, 0.0, 0.0)
    shininess: float = 32.0
    texture: np.ndarray | None = None
    smooth: bool = True


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Materials:
    """Material table, ``M`` entries. Textures are padded to one ``(M, Ht, Wt, 3)`` array
    (so every texel is a differentiable leaf); ``texture_size (M, 2) int32`` holds each
    texture's true ``(H, W)``, ``(0, 0)`` for no texture."""

    diffuse: jax.Array
    specular: jax.Array
    shininess: jax.Array
    smooth: jax.Array
    texture: jax.Array
    texture_size: jax.Array

    @property
    def count(self) -> int:
        return int(self.diffuse.shape[0])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Lights:
    """Point lights: ``position (L, 3)``, RGB ``intensity (L, 3)``. The irradiance from a
    light at distance ``r`` is ``intensity / r**2``."""

    position: jax.Array
    intensity: jax.Array

    @property
    def count(self) -> int:
        return int(self.position.shape[0])


def point_lights(positions, intensities=1.0) -> Lights:
    """`Lights` from ``(L, 3)`` (or ``(3,)``) positions; ``intensities`` a scalar, an RGB
    ``(3,)`` for every light, ``(L, 1)`` per-light greys or ``(L, 3)``."""
    p = jnp.atleast_2d(jnp.asarray(positions, jnp.float32))
    if p.ndim != 2 or p.shape[-1] != 3:
        raise ValueError(f"light positions must have shape (L, 3), got {p.shape}")
    i = jnp.asarray(intensities, jnp.float32)
    try:
        i = jnp.broadcast_to(i, p.shape)
    except ValueError:
        raise ValueError(f"light intensities of shape {i.shape} do not fit {p.shape[0]} "
                         "lights (scalar, (3,), (L, 1) or (L, 3))") from None
    if not traced(i) and bool(jnp.any(i < 0)):
        raise ValueError("light intensities must be non-negative")
    return Lights(position=p, intensity=i)


def check_lights(lights) -> None:
    """Raise unless ``lights`` are finite with non-negative intensities (values under a
    trace are checked on the device, see `errors.result_code`)."""
    if not isinstance(lights, Lights):
        raise TypeError(f"lights must be jaxcgt.Lights (see point_lights), got {type(lights)}")
    if traced(lights.position, lights.intensity):
        return
    if not (np.all(np.isfinite(np.asarray(lights.position)))
            and np.all(np.isfinite(np.asarray(lights.intensity)))):
        raise ValueError("lights contain NaN or inf")
    if np.any(np.asarray(lights.intensity) < 0):
        raise ValueError("light intensities must be non-negative")


def _finite_fields(scene):
    m = scene.materials
    return {"uvs": scene.uvs, "colors": scene.colors, "materials.diffuse": m.diffuse,
            "materials.specular": m.specular, "materials.shininess": m.shininess,
            "materials.texture": m.texture, "ambient": scene.ambient,
            "background": scene.background}


def check_scene(scene, values: bool = True) -> None:
    """Raise unless the `Scene`'s tables agree: faces that index its vertices, a material in
    the table for every face, texture coordinates (and colours) for every vertex, texture
    sizes within the padded texture array, all of it finite. `make_scene` always makes
    such a scene; one made by hand or changed with `dataclasses.replace` may not, and would
    render a wrong picture (indices are clamped on the device). ``values=False``: shapes
    and types only, nothing read from the device; arrays a caller traces are not read
    either (a `grad` over the materials still has its material ids checked). The values
    are read by NumPy: that works inside a caller's trace (a compiled check would be
    staged into it) and costs less than a compiled pass did (Fairy's 3 x 1024 x 1024
    texels: 2.3 against 5.5 ms)."""
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a jaxcgt.Scene (see make_scene), got {type(scene)}")
    m = scene.materials
    if not isinstance(m, Materials):
        raise TypeError(f"scene.materials must be jaxcgt.Materials, got {type(m)}")
    fshape = tuple(np.shape(scene.faces))
    if len(fshape) != 2 or fshape[1] != 3 or fshape[0] == 0:
        raise ValueError(f"scene.faces must have shape (F, 3) with F > 0, got {fshape}")
    F, V, M = fshape[0], np.shape(scene.uvs)[0], np.shape(m.diffuse)[0]
    shapes = {"face_material": (scene.face_material, (F,)), "uvs": (scene.uvs, (V, 2)),
              "materials.diffuse": (m.diffuse, (M, 3)),
              "materials.specular": (m.specular, (M, 3)),
              "materials.shininess": (m.shininess, (M,)), "materials.smooth": (m.smooth, (M,)),
              "materials.texture_size": (m.texture_size, (M, 2)),
              "ambient": (scene.ambient, (3,)), "background": (scene.background, (3,))}
    if scene.colors is not None:
        shapes["colors"] = (scene.colors, (V, 3))
    for name, (a, want) in shapes.items():
        if tuple(np.shape(a)) != want:
            raise ValueError(f"scene.{name} must have shape {want}, got {tuple(np.shape(a))}")
    tex = tuple(np.shape(m.texture))
    if len(tex) != 4 or tex[0] != M or tex[-1] != 3:
        raise ValueError(f"scene.materials.texture must have shape ({M}, H, W, 3), got {tex}")
    for name, a in (("faces", scene.faces), ("face_material", scene.face_material),
                    ("materials.texture_size", m.texture_size)):
        if not jnp.issubdtype(jnp.result_type(a), jnp.integer):
            raise ValueError(f"scene.{name} must be integers, got {jnp.result_type(a)}")
    if not values:
        return
    check_faces(scene.faces, V, "scene.faces")          # V: the scene's uvs' rows
    if not traced(scene.face_material):
        fm = np.asarray(scene.face_material)
        if fm.min() < 0 or fm.max() >= M:
            raise ValueError(f"scene.face_material must index the {M} materials, got values "
                             f"{int(fm.min())} .. {int(fm.max())}")
    if not traced(m.texture_size):
        size = np.asarray(m.texture_size)
        if np.any(size < 0) or np.any(size > np.array(tex[1:3])):
            raise ValueError(f"scene.materials.texture_size must lie within the padded "
                             f"textures' {tex[1:3]}, got values {int(size.min())} .. "
                             f"{int(size.max())}")
    for name, a in _finite_fields(scene).items():
        if a is not None and not traced(a) and not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"scene.{name} contains NaN or inf")


def headlight(camera: Camera, extent: float, strength: float = 1.0, bounds=None) -> Lights:
    """One white point light that sees what the camera sees, for a scene of size ``extent``
    (the diagonal of its bounds).

    Seen from outside: above and right of the eye, its intensity chosen so a surface facing
    it at the near side of the scene's bounding sphere gets about 0.8 of its albedo (it
    does not blow out a close-up). With ``bounds = (lo, hi)`` and the eye inside them (an
    interior: a room, a cathedral), the light sits at the eye, where it lights every
    surface the camera sees, however near the walls are."""
    right, up, fwd = camera.basis()
    dist = jnp.linalg.norm(camera.target - camera.eye)
    near = jnp.maximum(dist - 0.5 * extent, 0.25 * dist)
    pos = camera.eye + 0.3 * dist * (right + up)
    power = strength * 0.8 * near * dist
    if bounds is not None:
        lo, hi = (jnp.asarray(b, jnp.float32) for b in bounds)
        inside = jnp.all(camera.eye > lo) & jnp.all(camera.eye < hi)
        pos = jnp.where(inside, camera.eye, pos)
        power = jnp.where(inside, strength * (0.3 * extent) ** 2, power)
    return point_lights(pos, power)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scene:
    """Static scene structure.

    Attributes:
      faces: ``(F, 3) int32`` vertex indices of all meshes, concatenated.
      face_material: ``(F,) int32`` index into ``materials``.
      uvs: ``(V, 2) float32`` per-vertex texture coordinates (zeros where a mesh has none).
      materials: the `Materials` table.
      ambient: ``(3,)`` ambient radiance (multiplied by the albedo).
      background: ``(3,)`` radiance of rays that hit nothing.
      colors: ``(V, 3) float32`` linear per-vertex colours multiplying the albedo (glTF's
        ``COLOR_0``; ones where a mesh has none), or None when no mesh has any (then
        shading gathers nothing for them).
    """

    faces: jax.Array
    face_material: jax.Array
    uvs: jax.Array
    materials: Materials
    ambient: jax.Array
    background: jax.Array
    colors: jax.Array | None = None

    @property
    def num_vertices(self) -> int:
        return int(self.uvs.shape[0])

    @property
    def num_triangles(self) -> int:
        return int(self.faces.shape[0])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frame:
    """Per-frame data: ``vertices (V, 3)``, the `Camera` and the `Lights`."""

    vertices: jax.Array
    camera: Camera
    lights: Lights

    def __post_init__(self):
        v = self.vertices
        if isinstance(v, (np.ndarray, list, tuple)):
            object.__setattr__(self, "vertices", jnp.asarray(v, jnp.float32))


def _pack_textures(textures):
    """``(M, Ht, Wt, 3)`` zero-padded stack and ``(M, 2)`` true sizes."""
    sizes = [(0, 0) if t is None else t.shape[:2] for t in textures]
    ht = max([1] + [s[0] for s in sizes])
    wt = max([1] + [s[1] for s in sizes])
    out = np.zeros((len(textures), ht, wt, 3), np.float32)
    for k, t in enumerate(textures):
        if t is not None:
            out[k, :t.shape[0], :t.shape[1]] = t
    return out, np.asarray(sizes, np.int32).reshape(-1, 2)


def _as_texture(img) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4) or min(a.shape[:2]) < 1:
        raise ValueError(f"texture must have shape (H, W, 3), got {a.shape}")
    a = a[..., :3]
    if np.issubdtype(a.dtype, np.integer):
        a = (a.astype(np.float32) / 255.0) ** 2.2        # 8-bit images are sRGB-encoded
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise ValueError("texture contains NaN or inf")
    return a


def make_scene(parts, *, ambient=(0.05, 0.05, 0.05), background=(0.1, 0.1, 0.12)):
    """Concatenate meshes into one `Scene` and its first vertex positions.

    Args:
      parts: a sequence of ``(mesh, material)``, ``(mesh, material, uvs)`` or ``(mesh,
        material, uvs, colors)``: ``mesh`` a `Mesh` (or ``(vertices, faces)``),
        ``material`` a `Material`, ``uvs (V_i, 2)`` or None, ``colors (V_i, 3)`` linear
        per-vertex colours (``(V_i, 4)``: alpha dropped) or None.
    Returns:
      ``(scene, vertices (V, 3))``; ``offsets`` of each part's vertices are in the order given.
    """
    faces, fmat, uvs, verts, mats, colors = [], [], [], [], [], []
    off = 0
    if not parts:
        raise ValueError("a scene needs at least one mesh")
    for k, part in enumerate(parts):
        mesh, material = part[0], part[1]
        uv = part[2] if len(part) > 2 else None
        color = part[3] if len(part) > 3 else None
        if is_trimesh(mesh):
            mesh = Mesh(mesh)
        if isinstance(mesh, Mesh):                 # checked when it was made
            v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        else:
            v, f = np.asarray(mesh[0]), np.asarray(mesh[1])
            validate_mesh_arrays(v, f)
        if material is None:
            material = Material()
        if not isinstance(material, Material):
            raise TypeError(f"part {k}: material must be a jaxcgt.Material, got {type(material)}")
        if uv is None:
            uv = np.zeros((len(v), 2), np.float32)
        uv = np.asarray(uv, np.float32)
        if uv.shape != (len(v), 2):
            raise ValueError(f"part {k}: uvs must have shape ({len(v)}, 2), got {uv.shape}")
        if color is not None:
            color = np.asarray(color, np.float32)
            if color.ndim != 2 or color.shape[0] != len(v) or color.shape[1] not in (3, 4):
                raise ValueError(f"part {k}: colors must have shape ({len(v)}, 3), got "
                                 f"{color.shape}")
            color = color[:, :3]
            if not np.all(np.isfinite(color)) or np.any(color < 0):
                raise ValueError(f"part {k}: colors must be finite and non-negative")
        colors.append(color)
        faces.append(f.astype(np.int32) + off)
        fmat.append(np.full(len(f), k, np.int32))
        uvs.append(uv)
        verts.append(v.astype(np.float32))
        mats.append(material)
        off += len(v)
    tex, size = _pack_textures([None if m.texture is None else _as_texture(m.texture)
                                for m in mats])

    def col(x, name):
        a = np.broadcast_to(np.asarray(x, np.float32), (3,))
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf")
        return a

    materials = Materials(
        diffuse=jnp.asarray(np.stack([col(m.diffuse, "diffuse") for m in mats])),
        specular=jnp.asarray(np.stack([col(m.specular, "specular") for m in mats])),
        shininess=jnp.asarray(np.array([m.shininess for m in mats], np.float32)),
        smooth=jnp.asarray(np.array([bool(m.smooth) for m in mats])),
        texture=jnp.asarray(tex), texture_size=jnp.asarray(size))
    scene = Scene(faces=jnp.asarray(np.concatenate(faces)),
                  face_material=jnp.asarray(np.concatenate(fmat)),
                  uvs=jnp.asarray(np.concatenate(uvs)), materials=materials,
                  ambient=jnp.asarray(col(ambient, "ambient")),
                  background=jnp.asarray(col(background, "background")),
                  colors=None if all(c is None for c in colors) else jnp.asarray(
                      np.concatenate([np.ones((len(v), 3), np.float32) if c is None else c
                                      for c, v in zip(colors, verts)])))
    return scene, jnp.asarray(np.concatenate(verts))


def trimesh_parts(tm, default: Material):
    """``(mesh, material, uvs)`` of one trimesh.Trimesh, with its texture if it has one."""
    v = np.asarray(tm.vertices, np.float32)
    f = np.asarray(tm.faces, np.int32)
    uv, tex, diffuse = None, None, default.diffuse
    vis = getattr(tm, "visual", None)
    if vis is not None and getattr(vis, "kind", None) == "texture":
        if getattr(vis, "uv", None) is not None and len(vis.uv) == len(v):
            uv = np.asarray(vis.uv, np.float32)
        mat = getattr(vis, "material", None)
        img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
        if img is not None and uv is not None:
            tex = _as_texture(np.asarray(img.convert("RGB")))
        factor = getattr(mat, "baseColorFactor", None)
        if factor is not None:
            diffuse = tuple(np.asarray(factor[:3], np.float32) / 255.0)
    return (Mesh(vertices=v, faces=f),
            dataclasses.replace(default, texture=tex, diffuse=diffuse), uv)


def load_scene(path, material: Material | None = None, **scene_kwargs):
    """Load a mesh file (OBJ/PLY/GLB/glTF, textures and UVs where trimesh finds them) as a
    one-part `Scene`. Returns ``(scene, vertices)``."""
    path = os.fspath(path)
    material = material or Material()
    if path.endswith(".gz") or not path.lower().endswith((".obj", ".glb", ".gltf")):
        return make_scene([(load_mesh(path), material)], **scene_kwargs)
    tm = read_trimesh(path)
    if isinstance(tm, tuple):                  # the lenient OBJ reader's (v, f): no UVs
        return make_scene([(Mesh(vertices=tm[0], faces=tm[1]), material)], **scene_kwargs)
    return make_scene([trimesh_parts(tm, material)], **scene_kwargs)
