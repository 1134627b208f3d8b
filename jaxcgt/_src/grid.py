"""Uniform grid, rebuilt from scratch every frame (Wald et al. 2006, Sec. 3).

Each triangle is referenced by every cell its (slightly padded) bounding box overlaps; the
references are stored as CSR cell lists: the triangles of cell ``c`` are
``tri_ids[cell_start[c]:cell_start[c + 1]]``, cells numbered ``x + nx * (y + ny * z)``.

Static: the resolution ``(nx, ny, nz)`` and the reference capacity (a power of two, the
length of ``tri_ids``). Per frame: bounds and everything else. So frames of an animation
reuse one compiled build as long as the references fit the capacity; when they do not, the
host-level `build.build_grid` grows the bucket and rebuilds, it never drops a triangle.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .mesh import triangle_valid
from .triangle import canonical_triangles, world_normals

__all__ = ["Grid", "build_grid_static", "grid_resolution", "count_references"]

#: padding of triangle boxes and traversal boxes, in cells: keeps every conservative test
#: conservative under float32 rounding
CELL_EPS = 1e-3


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["lo", "hi", "inv_cell", "cell_start", "tri_ids", "num_refs",
                                "tris", "normals", "tri_order", "tri_valid", "sub_res",
                                "sub_base", "sub_off", "sub_scale", "sub_need", "vertices",
                                "faces"],
                   meta_fields=["resolution", "top_capacity"])
@dataclasses.dataclass(frozen=True)
class Grid:
    """A uniform grid over a triangle soup, or a two-level grid (`twolevel`).

    Attributes:
      lo, hi: ``(3,)`` world-space bounds; inv_cell: ``(3,)`` cells per world unit.
      cell_start: ``(ncells + 1,) int32`` CSR offsets; tri_ids: ``(capacity,) int32``.
      num_refs: ``() int32`` references the build needed (``> capacity`` means overflow).
      tris: ``(F, 3, 3)`` triangle vertices in canonical (lexicographic) order, see
        `triangle.canonical_triangles`; tri_order: ``(F, 3) int32`` original slot of each.
      normals: ``(F, 3)`` unnormalised normals (for the edge-on test; `world_normals`).
      tri_valid: ``(F,) bool`` (False: degenerate, never referenced, never hit).
      resolution: static ``(nx, ny, nz)`` (of the top level for a two-level grid).

    A two-level grid (Kalojanov et al. 2011) also has ``sub_res (ncells, 3) int32``, the
    resolution of each top cell's sub-grid (0 for an empty top cell), ``sub_base (ncells +
    1,) int32``, the first leaf of each top cell (leaf ``sub_base[c] + x + mx * (y + my *
    z)``), ``sub_off``, ``sub_scale (ncells, 3) float32``, where the sub-grid lies (it spans
    the bounds of what the cell holds, not the whole cell: leaf coordinates are ``(grid
    coordinates - sub_off) * sub_scale``), and ``sub_need (2,) int32``, the top references
    and leaves its build needed (static bounds: ``top_capacity`` and ``leaf_capacity``).
    Then ``cell_start`` and ``tri_ids`` are the CSR lists of the leaves. For a uniform grid
    all of these are None.

    ``vertices (V, 3)`` and ``faces (F, 3)``: the mesh the grid was built from (`build_grid`
    keeps references to them, no copy), for what needs its topology: interpolated normals of
    a query's ``surface=True``. None for a grid of a triangle soup (`build_grid_static`).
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
    sub_res: jax.Array | None = None
    sub_base: jax.Array | None = None
    sub_off: jax.Array | None = None
    sub_scale: jax.Array | None = None
    sub_need: jax.Array | None = None
    top_capacity: int = 0
    vertices: jax.Array | None = None
    faces: jax.Array | None = None

    @property
    def levels(self) -> int:
        """1 for a uniform grid, 2 for a two-level grid."""
        return 1 if self.sub_res is None else 2

    @property
    def capacity(self) -> int:
        return int(self.tri_ids.shape[0])

    @property
    def leaf_capacity(self) -> int:
        """Leaves the CSR lists can hold (the cells of a uniform grid)."""
        return int(self.cell_start.shape[0]) - 1

    @property
    def num_cells(self) -> int:
        return int(np.prod(self.resolution))

    @property
    def num_triangles(self) -> int:
        return int(self.tris.shape[0])

    @property
    def overflowed(self):
        """True when the build needed more references than its capacity (never silently
        used: `jaxcgt.intersect` raises on such a grid). A two-level grid also overflows
        when its top references or leaves exceed their buckets."""
        over = self.num_refs > self.capacity
        if self.levels == 2:
            caps = jnp.asarray([self.top_capacity, self.leaf_capacity], jnp.int32)
            over = over | jnp.any(self.sub_need > caps)
        return over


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


def padded_bounds(tris, valid):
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


def cell_ranges(tris, valid, lo, inv_cell, res):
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
    lo, hi = padded_bounds(tris, valid)
    inv = jnp.asarray(resolution, jnp.float32) / (hi - lo)
    _, _, count = cell_ranges(tris, valid, lo, inv, resolution)
    return jnp.sum(count)


def plane_overlaps(g_tri, cell_xyz):
    """Conservative triangle-plane vs unit cell box test (one SAT axis), grid coordinates."""
    e1 = g_tri[:, 1] - g_tri[:, 0]
    e2 = g_tri[:, 2] - g_tri[:, 0]
    nrm = jnp.cross(e1, e2)
    center = cell_xyz.astype(jnp.float32) + 0.5
    dist = jnp.sum(nrm * (center - g_tri[:, 0]), axis=-1)
    radius = (0.5 + CELL_EPS) * jnp.sum(jnp.abs(nrm), axis=-1)
    return jnp.abs(dist) <= radius * (1 + 1e-5) + 1e-6 * jnp.max(jnp.abs(nrm), axis=-1)


def expand_boxes(cmin, ext, count, capacity):
    """One slot per (item, cell of its box): item ``i`` owns slots ``[excl_i, excl_i +
    count_i)`` of a prefix sum. Returns ``owner (capacity,)``, the cell ``xyz (capacity, 3)``,
    ``keep`` (slot in use) and the slots needed (``> capacity``: overflow)."""
    incl = jnp.cumsum(count)
    excl = incl - count
    total = incl[-1]
    slot = jnp.arange(capacity, dtype=jnp.int32)
    start_at = jnp.where(count > 0, excl, capacity)
    marker = jnp.zeros((capacity,), jnp.int32).at[start_at].max(
        jnp.arange(count.shape[0], dtype=jnp.int32), mode="drop")
    owner = lax.cummax(marker)                                   # owner item of each slot
    local = slot - excl[owner]
    ex, ey = ext[owner, 0], ext[owner, 1]
    ix = local % ex
    iy = (local // ex) % ey
    iz = local // (ex * ey)
    xyz = cmin[owner] + jnp.stack([ix, iy, iz], axis=-1)
    return owner, xyz, slot < total, total


def sort_into_csr(cell, tri, ncells: int, tri_bits: int, packed: bool):
    """CSR lists ``(cell_start (ncells + 1,), tri_ids)`` from (cell, triangle) references
    (unused slots have ``cell == ncells`` and sort last, ``tri_ids`` -1 there).

    A triangle appears at most once per cell, so (cell, tri) is unique and, packed into one
    int32 (``packed``), carries its own payload: a one-operand sort is ~7x faster on
    XLA:CPU than a keyed two-operand sort."""
    if packed:
        key = lax.sort((cell << tri_bits) | tri)
        cell_sorted = key >> tri_bits
        tri_sorted = key & ((1 << tri_bits) - 1)
    else:
        cell_sorted, tri_sorted = lax.sort((cell, tri), num_keys=2)
    counts = jnp.zeros((ncells + 1,), jnp.int32).at[cell_sorted].add(1)
    cell_start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts[:ncells])])
    tri_ids = jnp.where(cell_sorted < ncells, tri_sorted, -1).astype(jnp.int32)
    return cell_start.astype(jnp.int32), tri_ids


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
    lo, hi = padded_bounds(tris, valid)
    inv = jnp.asarray(resolution, jnp.float32) / (hi - lo)
    cmin, ext, count = cell_ranges(tris, valid, lo, inv, resolution)

    owner, cxyz, keep, total = expand_boxes(cmin, ext, count, capacity)
    tri = owner
    cell = cxyz[:, 0] + nx * (cxyz[:, 1] + ny * cxyz[:, 2])
    if tighten:
        g_tri = (tris[tri] - lo) * inv
        keep = keep & plane_overlaps(g_tri, cxyz)
    cell = jnp.where(keep, cell, ncells)                          # sentinel sorts last
    cell_start, tri_ids = sort_into_csr(cell, tri, ncells, tri_bits,
                                        packed_fits and sort != "keyed")
    canon, order = canonical_triangles(tris)
    return Grid(lo=lo, hi=hi, inv_cell=inv, cell_start=cell_start,
                tri_ids=tri_ids, num_refs=total.astype(jnp.int32), tris=canon,
                normals=world_normals(canon),
                tri_order=order, tri_valid=valid, resolution=tuple(int(r) for r in resolution))
