"""Triangle meshes: static topology (faces) kept apart from per-frame vertex positions.

A `Mesh` is a pytree whose leaves are ``vertices (V, 3) float32`` and ``faces (F, 3) int32``.
Validation happens at construction on concrete arrays (never inside jit), so bad input fails
with a `ValueError` that names the problem instead of producing a wrong picture.
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import io
import os
import re

import jax
import jax.numpy as jnp
import numpy as np

from .config import traced
from .errors import COORD_MAX
from .numerics import safe_normalize

#: smallest extent of a mesh: products of two coordinate differences must stay normal
#: floats (hits are exact down to about 1e-18; the margin covers rays from farther away)
EXTENT_MIN = 1e-15

__all__ = ["Mesh", "load_mesh", "is_trimesh", "vertex_normals", "read_trimesh", "check_file",
           "validate_mesh_arrays",
           "check_vertices", "check_faces", "triangle_valid"]


def _rows_of_three(x, name, rows, kind, what) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape ({rows}, 3), got {a.shape}")
    if not np.issubdtype(a.dtype, kind):
        raise ValueError(f"{name} must be {what}, got dtype {a.dtype}")
    return a


def check_vertices(vertices, name: str = "vertices") -> None:
    """Raise ValueError unless ``vertices`` are ``(V, 3)`` finite floats the float32 test
    can use (per-frame data: checked once per frame; skipped under a trace, where the
    result code checks them on the device)."""
    if traced(vertices):
        return
    v = _rows_of_three(vertices, name, "V", np.floating, "floating point")
    if v.shape[0] == 0:
        raise ValueError(f"empty mesh: {name} has no rows")
    if not np.all(np.isfinite(v)):
        bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
        raise ValueError(f"{name} contain NaN or inf ({bad} vertices)")
    if np.max(np.abs(v)) > COORD_MAX:
        raise ValueError(f"{name} have coordinates beyond +-{COORD_MAX:.0e} (largest "
                         f"{float(np.max(np.abs(v))):.3g}), where the float32 intersection test "
                         "overflows; move the scene nearer the origin or rescale it")
    ext = float(np.max(np.ptp(v, axis=0)))          # O(V): this runs once per frame
    if 0 < ext < EXTENT_MIN:
        raise ValueError(f"the mesh spans only {ext:.3g}: below {EXTENT_MIN:.0e} the "
                         "intersection test's float32 products underflow; scale it up")


def check_faces(faces, num_vertices: int, name: str = "faces") -> None:
    """Raise ValueError unless ``faces`` are ``(F, 3)`` integer indices into
    ``num_vertices`` vertices (static data: checked once, when a mesh or scene is made, and
    when a frame renders a `Scene`, `scene.check_scene`); ``name`` names them in errors."""
    if traced(faces):
        return
    f = _rows_of_three(faces, name, "F", np.integer, "integer indices")
    if f.shape[0] == 0:
        raise ValueError(f"empty mesh: {num_vertices} vertices, 0 faces")
    if f.min() < 0 or f.max() >= num_vertices:
        what = "face indices" if name == "faces" else f"{name} indices"
        raise ValueError(
            f"{what} out of range [0, {num_vertices}): min {f.min()}, max {f.max()}")


def validate_mesh_arrays(vertices, faces) -> None:
    """Raise ValueError when (vertices, faces) cannot describe a triangle mesh."""
    if traced(vertices, faces):
        return  # inside a trace: checked when the caller built the mesh
    f = np.asarray(faces)
    if f.ndim == 2 and f.shape[-1] == 3 and f.shape[0] == 0:
        raise ValueError(f"empty mesh: {np.shape(vertices)[0]} vertices, 0 faces")
    check_vertices(vertices)
    check_faces(faces, np.shape(vertices)[0])


def triangle_valid(tris):
    """``(F,) bool``: True for triangles with non-zero area.

    A triangle whose squared cross product is tiny relative to its squared edge lengths
    (``sin^2`` of its angle at vertex 0 below 1e-12, whatever its size) is numerically
    degenerate (collinear or repeated vertices): it is kept in the mesh but never
    referenced by the grid and never hit.
    """
    # per component, not as (..., 3) vectors: XLA:CPU runs reductions over a minor axis
    # of 3 several times slower than the same arithmetic written out (BENCHMARKS.md)
    p = [[tris[..., i, c] for c in range(3)] for i in range(3)]
    e1 = [p[1][c] - p[0][c] for c in range(3)]
    e2 = [p[2][c] - p[0][c] for c in range(3)]
    # scaled to a largest component of 1 first: the test is scale-free, and |e|^4 would
    # overflow float32 for edges past 1e9 (and flush to zero below 1e-10)
    m = functools.reduce(jnp.maximum, [jnp.abs(x) for x in e1 + e2])
    m = jnp.where(m > 0, m, 1.0)
    e1, e2 = [x / m for x in e1], [x / m for x in e2]
    n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
         e1[0] * e2[1] - e1[1] * e2[0]]
    dot = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]        # noqa: E731
    return dot(n, n) > 1e-12 * (dot(e1, e1) * dot(e2, e2))


def vertex_normals(vertices, faces):
    """``(V, 3)`` area-weighted vertex normals (zero for vertices of degenerate faces only)."""
    tri = vertices[faces]
    fn = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # length = 2 * area
    acc = jnp.zeros_like(vertices).at[faces.reshape(-1)].add(jnp.repeat(fn, 3, axis=0))
    return safe_normalize(acc)


def _is_concrete(x) -> bool:
    if traced(x):
        return False
    return isinstance(x, (np.ndarray, jax.Array, list, tuple))


def is_trimesh(obj) -> bool:
    """True for a ``trimesh.Trimesh`` or ``trimesh.Scene`` (without importing trimesh)."""
    return type(obj).__module__.startswith("trimesh") and type(obj).__name__ in (
        "Trimesh", "Scene")


def _trimesh_arrays(obj):
    """``(vertices, faces)`` of a trimesh mesh, or of a scene's geometry with its
    transforms applied (all of it, as one mesh)."""
    if type(obj).__name__ == "Scene":
        if not obj.geometry:
            raise ValueError("empty mesh: the trimesh.Scene has no geometry")
        obj = obj.to_mesh()
    return (np.asarray(obj.vertices, np.float32), np.asarray(obj.faces, np.int32))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh. ``vertices (V, 3) float32`` per frame, ``faces (F, 3) int32`` static.

    ``Mesh(trimesh_mesh)`` takes a ``trimesh.Trimesh`` (or a ``trimesh.Scene``, flattened)
    as it is."""

    vertices: jax.Array
    faces: jax.Array = None

    def __post_init__(self):
        if self.faces is None and is_trimesh(self.vertices):
            v, f = _trimesh_arrays(self.vertices)
            object.__setattr__(self, "vertices", v)
            object.__setattr__(self, "faces", f)
        elif self.faces is None and _is_concrete(self.vertices):
            raise TypeError("Mesh(vertices, faces): faces are missing (or pass a "
                            "trimesh.Trimesh)")
        v, f = self.vertices, self.faces
        if not (_is_concrete(v) and _is_concrete(f)):
            return  # unflattened inside a transformation: leaves are tracers or placeholders
        validate_mesh_arrays(v, f)
        object.__setattr__(self, "vertices", jnp.asarray(v, jnp.float32))
        object.__setattr__(self, "faces", jnp.asarray(f, jnp.int32))

    @property
    def num_triangles(self) -> int:
        return int(self.faces.shape[0])

    @property
    def triangles(self):
        """``(F, 3, 3)`` vertex positions per triangle."""
        return self.vertices[self.faces]

    def with_vertices(self, vertices) -> "Mesh":
        """Same topology, new positions (an animation frame)."""
        return Mesh(vertices=vertices, faces=self.faces)


def _read_obj_lenient(text: str):
    """Minimal OBJ reader for files trimesh rejects (e.g. the Utah Hand's ``fo`` face
    records): ``v`` and ``f``/``fo`` lines, negative indices, polygons fan-triangulated."""
    verts, faces = [], []
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] in ("f", "fo"):
            idx = []
            for p in parts[1:]:
                i = int(p.split("/")[0])
                if i == 0:
                    raise ValueError("OBJ face index 0 (indices start at 1)")
                idx.append(i - 1 if i > 0 else len(verts) + i)
            faces += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
    if not verts or not faces:
        raise ValueError("no vertices or faces")
    return np.asarray(verts, np.float32), np.asarray(faces, np.int32).reshape(-1, 3)


def check_file(path: str, what: str = "a mesh file") -> None:
    """FileNotFoundError / ValueError naming ``path`` unless it is an existing file."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a directory, not {what}")


_OBJ_ZERO_INDEX = re.compile(rb"^\s*fo?\s.*?(?<![\d.eE+-])0(?:/|\s|$)", re.MULTILINE)


def _check_obj_indices(data: bytes, path: str) -> None:
    """OBJ indices start at 1 (negative: relative); a 0 is a broken file, which trimesh
    would silently wrap to the last vertex."""
    m = _OBJ_ZERO_INDEX.search(data)
    if m is not None:
        line = data[:m.start()].count(b"\n") + 1
        raise ValueError(f"{path}: line {line}: OBJ face index 0 (indices start at 1)")


def read_trimesh(path: str, ftype: str | None = None):
    """``trimesh.load(..., force="mesh")`` of a file, with every failure turned into a
    ValueError naming the file (trimesh raises many kinds, some from optional modules)."""
    import trimesh

    check_file(path)
    gz = path.endswith(".gz")
    if ftype is None:
        ftype = os.path.splitext(path[:-3] if gz else path)[1].lstrip(".").lower()
    opener = gzip.open if gz else open
    data = None
    if gz or ftype == "obj":
        try:
            with opener(path, "rb") as fh:
                data = fh.read()
        except OSError as err:
            raise ValueError(f"{path}: cannot read ({err})") from err
    if ftype == "obj":
        _check_obj_indices(data, path)
    try:                 # from the path where possible: glTF finds its buffers beside it
        src = io.BytesIO(data) if gz else path
        tm = trimesh.load(src, file_type=ftype, force="mesh", process=False)
    except Exception as err:       # noqa: BLE001 -- trimesh's errors are of every kind
        if ftype == "obj":
            try:
                return _read_obj_lenient(data.decode("utf-8", "replace"))
            except (ValueError, IndexError):
                pass
        raise ValueError(f"{path}: cannot read as {(ftype or 'mesh').upper()} "
                         f"({type(err).__name__}: {err})") from None
    if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0:
        raise ValueError(f"{path}: no triangle geometry found")
    return tm


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Load OBJ/PLY/STL/GLB (optionally ``.gz``) with trimesh; scenes are flattened, quads
    triangulated. Returns a validated `Mesh`; a file that is missing, a directory or not a
    readable mesh raises naming it."""
    path = os.fspath(path)
    tm = read_trimesh(path)
    if isinstance(tm, tuple):                  # the lenient OBJ reader's (v, f)
        v, f = tm
    else:
        v = np.asarray(tm.vertices, np.float32)
        f = np.asarray(tm.faces, np.int32)
    try:
        return Mesh(vertices=v, faces=f)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
