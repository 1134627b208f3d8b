"""Uniform grid, rebuilt from scratch every frame (Wald et al. 2006, Sec. 3).

Each triangle is referenced by every cell its (slightly padded) bounding box overlaps; the
references are stored as CSR cell lists: the triangles of cell ``c`` are
``tri_ids[cell_start[c]:cell_start[c + 1]]``, cells numbered ``x + nx * (y + ny * z)``.

Static: the resolution ``(nx, ny, nz)`` and the reference capacity (a power of two, the
length of ``tri_ids``). Per frame: bounds and everything else. So frames of an animation
reuse one compiled build as long as the references fit the capacity; when they do not, the
host-level `build_grid` grows the bucket and rebuilds, it never drops a triangle.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .errors import MemoryBudgetError, memory_budget
from .mesh import Mesh, triangle_valid, validate_mesh_arrays
from .numerics import next_pow2
from .triangle import canonical_triangles, world_normals

__all__ = ["Grid", "build_grid", "build_grid_static", "grid_resolution", "count_references",
           "build_bytes"]

#: padding of triangle boxes and traversal boxes, in cells: keeps every conservative test
#: conservative under float32 rounding
CELL_EPS = 1e-3


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["lo", "hi", "inv_cell", "cell_start", "tri_ids", "num_refs",
                                "tris", "normals", "tri_order", "tri_valid"],
                   meta_fields=["resolution"])
@dataclasses.dataclass(frozen=True)
class Grid:
    """A uniform grid over a triangle soup.

    Attributes:
      lo, hi: ``(3,)`` world-space bounds; inv_cell: ``(3,)`` cells per world unit.
      cell_start: ``(ncells + 1,) int32`` CSR offsets; tri_ids: ``(capacity,) int32``.
      num_refs: ``() int32`` references the build needed (``> capacity`` means overflow).
      tris: ``(F, 3, 3)`` triangle vertices in canonical (lexicographic) order, see
        `triangle.canonical_triangles`; tri_order: ``(F, 3) int32`` original slot of each.
      normals: ``(F, 3)`` unnormalised normals (for the edge-on test; `world_normals`).
      tri_valid: ``(F,) bool`` (False: degenerate, never referenced, never hit).
      resolution: static ``(nx, ny, nz)``.
    """

    lo: jax.Array
    hi: jax.Array
    inv_cell: jax.Array
    cell_start: jax.Array
    tri_ids: jax.Array
    num_refs: jax.Array
    tris: jax.Array
    normals: jax.Array
    tri_order: jax.Array
    tri_valid: jax.Array
    resolution: tuple

    @property
    def capacity(self) -> int:
        return int(self.tri_ids.shape[0])

    @property
    def num_cells(self) -> int:
        return int(np.prod(self.resolution))

    @property
    def num_triangles(self) -> int:
        return int(self.tris.shape[0])

    @property
    def overflowed(self):
        """True when the build needed more references than its capacity (never silently
        used: `jaxcgt.intersect` raises on such a grid)."""
        return self.num_refs > self.capacity


def grid_resolution(lo, hi, num_triangles: int, density: float = 4.0,
                    max_axis: int = 512, max_cells: int = 1 << 24) -> tuple:
    """Standard heuristic ``n_axis = extent_axis * cbrt(density * N / volume)``.

    Flat or degenerate bounds are clamped (an axis of zero extent gets one cell), and the
    total number of cells is capped at ``max_cells``.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    ext = np.maximum(hi - lo, 0.0)
    m = float(ext.max())
    if not np.isfinite(m) or m <= 0:
        return (1, 1, 1)
    ext = np.maximum(ext, 1e-3 * m)
    scale = (density * max(num_triangles, 1) / float(np.prod(ext))) ** (1.0 / 3.0)
    n = np.clip(np.round(ext * scale), 1, max_axis).astype(np.int64)
    while int(np.prod(n)) > max_cells:
        n = np.maximum(1, np.floor(n * 0.9)).astype(np.int64)
    return tuple(int(a) for a in n)


def _bounds(tris, valid):
    """Padded world bounds of the valid triangles (all triangles when none is valid)."""
    any_valid = jnp.any(valid)
    use = jnp.where(any_valid, valid, True)[:, None, None]
    lo = jnp.min(jnp.where(use, tris, jnp.inf), axis=(0, 1))
    hi = jnp.max(jnp.where(use, tris, -jnp.inf), axis=(0, 1))
    ext = hi - lo
    mag = jnp.maximum(jnp.max(jnp.abs(lo)), jnp.max(jnp.abs(hi)))
    m = jnp.maximum(jnp.max(ext), jnp.maximum(1e-6 * mag, 1e-20))
    ext = jnp.maximum(ext, 1e-3 * m)
    center = 0.5 * (lo + hi)
    half = 0.5 * ext * (1.0 + 1e-3) + 1e-6 * mag
    return center - half, center + half


def _cell_ranges(tris, valid, lo, inv_cell, res):
    """Inclusive integer cell boxes ``(F, 3)`` of each triangle and its reference count."""
    n = jnp.asarray(res, jnp.int32)
    g = (tris - lo) * inv_cell                                   # grid coordinates
    cmin = jnp.floor(jnp.min(g, axis=1) - CELL_EPS)
    cmax = jnp.floor(jnp.max(g, axis=1) + CELL_EPS)
    top = (n - 1).astype(cmin.dtype)
    cmin = jnp.clip(cmin, 0, top).astype(jnp.int32)
    cmax = jnp.clip(cmax, 0, top).astype(jnp.int32)
    ext = cmax - cmin + 1
    count = jnp.where(valid, ext[:, 0] * ext[:, 1] * ext[:, 2], 0)
    return cmin, ext, count


@functools.partial(jax.jit, static_argnames=("resolution",))
def count_references(tris, resolution):
    """Number of references a build at ``resolution`` needs (no capacity involved)."""
    valid = triangle_valid(tris)
    lo, hi = _bounds(tris, valid)
    inv = jnp.asarray(resolution, jnp.float32) / (hi - lo)
    _, _, count = _cell_ranges(tris, valid, lo, inv, resolution)
    return jnp.sum(count)


def _plane_overlaps(g_tri, cell_xyz):
    """Conservative triangle-plane vs unit cell box test (one SAT axis), grid coordinates."""
    e1 = g_tri[:, 1] - g_tri[:, 0]
    e2 = g_tri[:, 2] - g_tri[:, 0]
    nrm = jnp.cross(e1, e2)
    center = cell_xyz.astype(jnp.float32) + 0.5
    dist = jnp.sum(nrm * (center - g_tri[:, 0]), axis=-1)
    radius = (0.5 + CELL_EPS) * jnp.sum(jnp.abs(nrm), axis=-1)
    return jnp.abs(dist) <= radius * (1 + 1e-5) + 1e-6 * jnp.max(jnp.abs(nrm), axis=-1)


@functools.partial(jax.jit, static_argnames=("resolution", "capacity", "tighten", "sort"))
def build_grid_static(tris, resolution, capacity, tighten=False, sort="auto") -> Grid:
    """Jitted build from ``tris (F, 3, 3)`` with static resolution and capacity.

    Count, prefix sum, scatter, sort by cell id (Sec. 3 of the paper: no refit, a full
    rebuild). Check ``grid.overflowed`` (or use `build_grid`, which grows the bucket).
    ``sort``: ``"auto"`` packs ``(cell, tri)`` into one int32 key when it fits and falls back
    to a keyed two-operand sort (``"keyed"``) otherwise.
    """
    tris = jnp.asarray(tris, jnp.float32)
    nx, ny, nz = resolution
    ncells = nx * ny * nz
    num_tris = tris.shape[0]
    if ncells >= (1 << 31) - 1:
        raise ValueError(f"resolution {resolution} has too many cells for int32 offsets")
    tri_bits = max(1, int(num_tris - 1).bit_length())
    packed_fits = int(ncells).bit_length() + tri_bits <= 31
    if sort not in ("auto", "packed", "keyed"):
        raise ValueError(f"sort must be 'auto', 'packed' or 'keyed', got {sort!r}")
    if sort == "packed" and not packed_fits:
        raise ValueError("cells x triangles do not fit a packed 31-bit sort key")
    valid = triangle_valid(tris)
    lo, hi = _bounds(tris, valid)
    inv = jnp.asarray(resolution, jnp.float32) / (hi - lo)
    cmin, ext, count = _cell_ranges(tris, valid, lo, inv, resolution)

    # prefix sum of counts: reference slots [excl[i], excl[i] + count[i]) belong to tri i
    incl = jnp.cumsum(count)
    excl = incl - count
    total = incl[-1]
    slot = jnp.arange(capacity, dtype=jnp.int32)
    start_at = jnp.where(count > 0, excl, capacity)
    marker = jnp.zeros((capacity,), jnp.int32).at[start_at].max(
        jnp.arange(num_tris, dtype=jnp.int32), mode="drop")
    tri = lax.cummax(marker)                                     # owner triangle of slot
    local = slot - excl[tri]
    ex, ey = ext[tri, 0], ext[tri, 1]
    ix = local % ex
    iy = (local // ex) % ey
    iz = local // (ex * ey)
    cxyz = cmin[tri] + jnp.stack([ix, iy, iz], axis=-1)
    cell = cxyz[:, 0] + nx * (cxyz[:, 1] + ny * cxyz[:, 2])
    keep = slot < total
    if tighten:
        g_tri = (tris[tri] - lo) * inv
        keep = keep & _plane_overlaps(g_tri, cxyz)
    cell = jnp.where(keep, cell, ncells)                          # sentinel sorts last

    # sort by cell id; a triangle appears at most once per cell, so (cell, tri) is unique
    # and, packed into one int32, carries its own payload (a one-operand sort is ~7x faster
    # on XLA:CPU than a keyed two-operand sort)
    if packed_fits and sort != "keyed":
        key = lax.sort((cell << tri_bits) | tri)
        cell_sorted = key >> tri_bits
        tri_sorted = key & ((1 << tri_bits) - 1)
    else:
        cell_sorted, tri_sorted = lax.sort((cell, tri), num_keys=2)
    counts = jnp.zeros((ncells + 1,), jnp.int32).at[cell_sorted].add(1)
    cell_start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts[:ncells])])
    tri_ids = jnp.where(cell_sorted < ncells, tri_sorted, -1).astype(jnp.int32)
    canon, order = canonical_triangles(tris)
    return Grid(lo=lo, hi=hi, inv_cell=inv, cell_start=cell_start.astype(jnp.int32),
                tri_ids=tri_ids, num_refs=total.astype(jnp.int32), tris=canon,
                normals=world_normals(canon),
                tri_order=order, tri_valid=valid, resolution=tuple(int(r) for r in resolution))


def build_bytes(num_triangles: int, resolution, capacity: int) -> int:
    """Estimated peak bytes of `build_grid_static` (reference arrays and sort buffers,
    cell offsets, triangle copies), used to refuse a build before allocating it."""
    ncells = int(np.prod(resolution))
    return 28 * int(capacity) + 12 * ncells + 200 * int(num_triangles)


def _check_budget(num_triangles, resolution, capacity, budget):
    need = build_bytes(num_triangles, resolution, capacity)
    have = memory_budget(budget)
    if need > have:
        raise MemoryBudgetError(
            f"building a grid of {num_triangles} triangles at resolution {resolution} with "
            f"{capacity} references needs about {need / 2**30:.2f} GiB, over the memory "
            f"budget of {have / 2**30:.2f} GiB (set memory_budget= or JAXCGT_MEMORY_BUDGET, "
            "or lower cells_per_triangle)")


def default_resolution(tris, cells_per_triangle: float = 4.0):
    """`grid_resolution` of concrete ``(F, 3, 3)`` triangles, from the bounds and count of
    the valid ones (all of them when none is valid)."""
    t = np.asarray(tris)
    valid = np.asarray(triangle_valid(jnp.asarray(t)))
    pts = t[valid] if valid.any() else t
    return grid_resolution(pts.min(axis=(0, 1)), pts.max(axis=(0, 1)), int(valid.sum()),
                           cells_per_triangle)


def build_grid(vertices, faces=None, *, resolution=None, cells_per_triangle: float = 4.0,
               capacity: int | None = None, tighten: bool = False,
               density: float | None = None, memory_budget=None) -> Grid:
    """Build a `Grid` over a mesh; grows the reference bucket instead of dropping triangles.

    Args:
      vertices: ``(V, 3)`` float positions, or a `Mesh` (then ``faces`` is omitted).
      faces: ``(F, 3)`` int vertex indices.
      resolution: ``(nx, ny, nz)``; by default `grid_resolution` with
        ``cells_per_triangle`` (the heuristic's lambda, about 3 to 5; ``density`` is an
        alias). Pass it (and ``capacity``) to keep one compiled build across frames.
      capacity: reference bucket; rounded up to a power of two; grown when exceeded.
      tighten: also drop references whose cell the triangle's plane misses.
      memory_budget: bytes (or "8G") a build may use; default ``$JAXCGT_MEMORY_BUDGET`` or
        3/4 of physical memory. A build over budget raises `MemoryBudgetError` before
        allocating (`build_bytes` is the estimate).
    """
    if isinstance(vertices, Mesh):
        if faces is not None:
            raise ValueError("pass either a Mesh or (vertices, faces), not both")
        vertices, faces = vertices.vertices, vertices.faces       # checked when made
    elif faces is None:
        raise ValueError("faces is required when vertices is an array")
    else:
        validate_mesh_arrays(vertices, faces)
    return build_checked(vertices, faces, resolution=resolution,
                         cells_per_triangle=cells_per_triangle, capacity=capacity,
                         tighten=tighten, density=density, memory_budget=memory_budget)


def build_checked(vertices, faces, *, resolution=None, cells_per_triangle: float = 4.0,
                  capacity: int | None = None, tighten: bool = False,
                  density: float | None = None, memory_budget=None) -> Grid:
    """`build_grid` over arrays that were validated already (a `Scene`'s faces when it was
    made, a frame's vertices by its per-frame check): no host copy of them here."""
    if density is not None:
        cells_per_triangle = density
    if not cells_per_triangle > 0:
        raise ValueError(f"cells_per_triangle must be positive, got {cells_per_triangle}")
    traced = isinstance(vertices, jax.core.Tracer) or isinstance(faces, jax.core.Tracer)
    tris = jnp.asarray(vertices, jnp.float32)[jnp.asarray(faces, jnp.int32)]
    if resolution is None:
        if traced:
            raise ValueError("build_grid under a transformation (jit, grad, vmap) needs a "
                             "static resolution=")
        resolution = default_resolution(tris, cells_per_triangle)
    resolution = tuple(int(r) for r in resolution)
    if len(resolution) != 3 or min(resolution) < 1:
        raise ValueError(f"resolution must be three positive ints, got {resolution}")
    if capacity is None:
        if traced:
            raise ValueError("build_grid under a transformation (jit, grad, vmap) needs a "
                             "static capacity=")
        capacity = int(count_references(tris, resolution))
    capacity = next_pow2(max(int(capacity), 1024))
    if not traced:
        _check_budget(tris.shape[0], resolution, capacity, memory_budget)
    grid = build_grid_static(tris, resolution, capacity, tighten)
    if traced:
        return grid
    needed = int(grid.num_refs)
    if needed > capacity:                                  # grow the bucket, rebuild
        _check_budget(tris.shape[0], resolution, next_pow2(needed), memory_budget)
        grid = build_grid_static(tris, resolution, next_pow2(needed), tighten)
    return grid
