"""Uniform grid, rebuilt from scratch every frame (Wald et al. 2006, Sec. 3).

Each triangle is referenced by every cell its (slightly padded) bounding box overlaps; the
references are stored as CSR cell lists: the triangles of cell ``c`` are
``tri_ids[cell_start[c]:cell_start[c + 1]]``, cells numbered ``x + nx * (y + ny * z)``.

Static: the resolution ``(nx, ny, nz)`` and the reference capacity (a bucket, the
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

from . import hostsort
from .mesh import triangle_valid
from .numerics import divmod_exact, prefix_max, prefix_sum
from .triangle import canonical_with_normals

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


def bound_extremes(tris, valid):
    """``(lo, hi, any_valid)``: the extremes of the valid triangles, or of all of them when
    none is valid (per shard of a sharded build, then combined with ``pmin`` / ``pmax``).
    One full reduction per coordinate (faster on XLA:CPU than reducing ``(F, 3, 3)`` to a
    minor axis of 3)."""
    any_valid = jnp.any(valid)
    use = jnp.where(any_valid, valid, True)[:, None]
    lo = jnp.stack([jnp.min(jnp.where(use, tris[:, :, c], jnp.inf)) for c in range(3)])
    hi = jnp.stack([jnp.max(jnp.where(use, tris[:, :, c], -jnp.inf)) for c in range(3)])
    return lo, hi, any_valid


def pad_bounds(lo, hi):
    """Grid bounds: the extremes padded (a flat mesh still gets cells of non-zero size)."""
    ext = hi - lo
    mag = jnp.maximum(jnp.max(jnp.abs(lo)), jnp.max(jnp.abs(hi)))
    m = jnp.maximum(jnp.max(ext), jnp.maximum(1e-6 * mag, 1e-20))
    ext = jnp.maximum(ext, 1e-3 * m)
    center = 0.5 * (lo + hi)
    half = 0.5 * ext * (1.0 + 1e-3) + 1e-6 * mag
    return center - half, center + half


def padded_bounds(tris, valid):
    """Padded world bounds of the valid triangles (all triangles when none is valid)."""
    lo, hi, _ = bound_extremes(tris, valid)
    return pad_bounds(lo, hi)


def cell_ranges(tris, valid, lo, inv_cell, res):
    """Inclusive integer cell boxes ``(F, 3)`` of each triangle and its reference count."""
    cmin, ext = [], []
    for c in range(3):
        g = [(tris[:, i, c] - lo[c]) * inv_cell[c] for i in range(3)]   # grid coordinates
        top = jnp.asarray(res[c] - 1, g[0].dtype)
        a = jnp.floor(jnp.minimum(jnp.minimum(g[0], g[1]), g[2]) - CELL_EPS)
        b = jnp.floor(jnp.maximum(jnp.maximum(g[0], g[1]), g[2]) + CELL_EPS)
        a = jnp.clip(a, 0, top).astype(jnp.int32)
        b = jnp.clip(b, 0, top).astype(jnp.int32)
        cmin.append(a)
        ext.append(b - a + 1)
    count = jnp.where(valid, ext[0] * ext[1] * ext[2], 0)
    return jnp.stack(cmin, axis=-1), jnp.stack(ext, axis=-1), count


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


def expand_boxes(cmin, ext, count, capacity, first=0):
    """One slot per (item, cell of its box): item ``i`` owns slots ``[excl_i, excl_i +
    count_i)`` of a prefix sum. Returns, for the ``capacity`` slots from slot ``first`` on,
    ``owner (capacity,)``, the cell ``xyz (capacity, 3)``, ``keep`` (slot in use) and the
    slots needed in all (``> capacity``: overflow)."""
    incl = prefix_sum(count)
    excl = incl - count
    total = incl[-1]
    slot = first + jnp.arange(capacity, dtype=jnp.int32)
    items = jnp.arange(count.shape[0], dtype=jnp.int32)
    start_at = jnp.where((count > 0) & (excl >= first), excl - first, capacity)
    marker = jnp.zeros((capacity,), jnp.int32).at[start_at].max(items, mode="drop")
    # the item whose run covers slot ``first`` (it may start before it)
    covering = jnp.minimum(jnp.searchsorted(incl, first, side="right"), count.shape[0] - 1)
    marker = marker.at[0].max(covering.astype(jnp.int32))
    owner = prefix_max(marker)                                   # owner item of each slot
    local = slot - excl[owner]
    # exact, without integer divisions (XLA:CPU divides int32 lanes one by one: the two
    # divisions were 20 of 48 ms of Buddha's 3.15M slots)
    q, ix = divmod_exact(local, ext[owner, 0])
    iz, iy = divmod_exact(q, ext[owner, 1])
    xyz = jnp.stack([cmin[owner, 0] + ix, cmin[owner, 1] + iy, cmin[owner, 2] + iz], axis=-1)
    return owner, xyz, slot < total, total


#: how `build_grid_static` sorts references: ``"packed"`` (cell and triangle in one int32
#: key, when they fit 31 bits), ``"wide"`` (one int64 key, any size), ``"keyed"`` (a keyed
#: two-operand int32 sort, kept to measure against), all three by XLA's sort; ``"host"``
#: (the packed key, int64 past 31 bits, sorted by NumPy on a CPU: `hostsort`), ``"auto"``
#: (host where `hostsort.available`, else packed or wide)
SORTS = ("auto", "packed", "wide", "keyed", "host")


def sort_mode(ncells: int, num_tris: int, sort: str = "auto") -> str:
    """The sort `sort_into_csr` runs for ``ncells`` cells (plus the sentinel) of
    ``num_tris`` triangles."""
    if sort not in SORTS:
        raise ValueError(f"sort must be one of {SORTS}, got {sort!r}")
    fits = not _wide(ncells, tri_bits(num_tris))
    if sort == "packed" and not fits:
        raise ValueError("cells x triangles do not fit a packed 31-bit sort key")
    if sort == "auto":
        return "host" if hostsort.available() else "packed" if fits else "wide"
    return sort


def tri_bits(num_tris: int) -> int:
    return max(1, int(num_tris - 1).bit_length())


def _wide(ncells: int, bits: int) -> bool:
    return int(ncells).bit_length() + bits > 31


def _x64():
    ctx = getattr(jax, "enable_x64", None)
    if ctx is None:                                       # jax < 0.8
        from jax.experimental import enable_x64 as ctx
    return ctx(True)


def sort_references(cell, tri, bits: int, mode: str, ncells: int):
    """``(cell, tri)`` pairs sorted by cell, then triangle (``cell <= ncells``, the
    sentinel included).

    A triangle appears at most once per cell, so (cell, tri) is unique, and packed into one
    integer key it carries its own payload: a one-operand sort is ~4-7x faster on XLA:CPU
    than a keyed two-operand sort (BENCHMARKS.md, "Grid build"), and an int64 one as fast as
    an int32 one. The int64 key is built and sorted with 64-bit types enabled for those few
    operations only (outside them JAX's default stays 32-bit). Unique keys make any sort
    stable, so NumPy's (``"host"``, 8-13x faster than XLA:CPU's) gives the same lists."""
    if mode == "keyed":
        return lax.sort((cell, tri), num_keys=2)
    sort = hostsort.sort if mode == "host" else lax.sort
    if mode == "packed" or (mode == "host" and not _wide(ncells, bits)):
        key = sort((cell << bits) | tri)
        return key >> bits, key & ((1 << bits) - 1)
    with _x64():
        key = sort((cell.astype(jnp.int64) << bits) | tri.astype(jnp.int64))
        return ((key >> bits).astype(jnp.int32),
                (key & ((1 << bits) - 1)).astype(jnp.int32))


def cell_counts(cell, ncells: int):
    """``(ncells + 1,)`` references per cell (the last entry: the unused slots)."""
    return jnp.zeros((ncells + 1,), jnp.int32).at[cell].add(1)


def cell_starts(counts):
    """CSR offsets ``(ncells + 1,)`` from `cell_counts` (the unused slots' count dropped)."""
    return jnp.concatenate([jnp.zeros((1,), jnp.int32), prefix_sum(counts[:-1])])


def sort_into_csr(cell, tri, ncells: int, bits: int, mode: str):
    """CSR lists ``(cell_start (ncells + 1,), tri_ids)`` from (cell, triangle) references
    (unused slots have ``cell == ncells`` and sort last, ``tri_ids`` -1 there)."""
    cell_sorted, tri_sorted = sort_references(cell, tri, bits, mode, ncells)
    cell_start = cell_starts(cell_counts(cell_sorted, ncells))
    tri_ids = jnp.where(cell_sorted < ncells, tri_sorted, -1).astype(jnp.int32)
    return cell_start.astype(jnp.int32), tri_ids


def _references(tris, cmin, ext, count, lo, inv, resolution, capacity, tighten, first=0):
    """Reference slots ``[first, first + capacity)`` (`expand_boxes`) as ``(cell, owner,
    total)``, unused and tightened-away slots with the sentinel cell ``ncells``."""
    nx, ny, nz = resolution
    owner, cxyz, keep, total = expand_boxes(cmin, ext, count, capacity, first)
    cell = cxyz[:, 0] + nx * (cxyz[:, 1] + ny * cxyz[:, 2])
    if tighten:
        keep = keep & plane_overlaps((tris[owner] - lo) * inv, cxyz)
    return jnp.where(keep, cell, nx * ny * nz), owner, total


def _check_resolution(resolution):
    if int(np.prod(resolution)) >= (1 << 31) - 1:
        raise ValueError(f"resolution {resolution} has too many cells for int32 offsets")


def build_grid_static(tris, resolution, capacity, tighten=False, sort="auto",
                      mesh=None) -> Grid:
    """Jitted build from ``tris (F, 3, 3)`` with static resolution and capacity.

    Count, prefix sum, scatter, sort by cell id (Sec. 3 of the paper: no refit, a full
    rebuild). Check ``grid.overflowed`` (or use `build_grid`, which grows the bucket).
    ``sort``: one of `SORTS` (``"auto"``: one int32 key when cell and triangle fit 31
    bits, else one int64 key, sorted by NumPy on a CPU, `hostsort`, by XLA elsewhere).
    ``mesh``: a 1-D device mesh (`devices.device_mesh`) to share the build over
    (`_build_sharded`); the grid is the same, bit for bit, and (outside a trace) on the
    mesh's first device, as a one-device build's is: a grid that spans devices would make
    every later computation with it a multi-device one.
    """
    grid = build_static(tris, resolution, capacity, tighten, sort, mesh)
    if mesh is None or mesh.size == 1:
        return grid
    return jax.tree.map(_first_shard, grid)


def _first_shard(a):
    """The first device's copy of a replicated array, as an uncommitted array (as a
    one-device jit's result of uncommitted inputs is, so later computations may still move
    it), without a copy where JAX allows."""
    if not isinstance(a, jax.Array) or isinstance(a, jax.core.Tracer) or \
            len(a.sharding.device_set) == 1:
        return a
    if not a.sharding.is_fully_replicated:
        return jnp.asarray(np.asarray(a))
    shard = a.addressable_data(0)
    try:
        from jax._src.array import ArrayImpl
        return ArrayImpl(shard.aval, shard.sharding, [shard], committed=False)
    except (ImportError, TypeError, AttributeError):      # a JAX without it: one copy
        return jnp.asarray(np.asarray(shard))


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5))
def build_static(tris, resolution, capacity, tighten=False, sort="auto", mesh=None) -> Grid:
    """The jitted program of `build_grid_static` (its result replicated over ``mesh``)."""
    tris = jnp.asarray(tris, jnp.float32)
    _check_resolution(resolution)
    ncells = int(np.prod(resolution))
    mode = sort_mode(ncells, tris.shape[0], sort)
    build = (functools.partial(_build_sharded, mesh=mesh) if mesh is not None and mesh.size > 1
             else _build_one)
    lo, hi, inv, cell_start, tri_ids, num_refs, valid, canon, order, normals = build(
        tris, resolution, capacity, tighten, mode)
    return Grid(lo=lo, hi=hi, inv_cell=inv, cell_start=cell_start, tri_ids=tri_ids,
                num_refs=num_refs.astype(jnp.int32), tris=canon, normals=normals,
                tri_order=order, tri_valid=valid, resolution=tuple(int(r) for r in resolution))


def _build_one(tris, resolution, capacity, tighten, mode):
    """The build on one device: its arrays, in `Grid` order."""
    valid = triangle_valid(tris)
    lo, hi = padded_bounds(tris, valid)
    inv = jnp.asarray(resolution, jnp.float32) / (hi - lo)
    cmin, ext, count = cell_ranges(tris, valid, lo, inv, resolution)
    cell, tri, num_refs = _references(tris, cmin, ext, count, lo, inv, resolution, capacity,
                                      tighten)
    cell_start, tri_ids = sort_into_csr(cell, tri, int(np.prod(resolution)),
                                        tri_bits(tris.shape[0]), mode)
    canon, order, normals = canonical_with_normals(tris)
    return lo, hi, inv, cell_start, tri_ids, num_refs, valid, canon, order, normals


def _build_sharded(tris, resolution, capacity, tighten, mode, mesh):
    """A build shared by the ``D`` devices of ``mesh``: each device boxes a contiguous
    ``1/D`` of the triangles; one all-gather of the boxes gives every device the prefix sum
    of reference counts, and device ``d`` makes and sorts reference slots ``[d * S, (d + 1)
    * S)`` (``S = ceil(capacity / D)``, so every device sorts as many, however the
    triangles differ in size). One all-gather of the per-cell counts then gives every
    reference its place: ``cell_start`` of its cell, plus that cell's references on lower
    devices, plus its rank on its own device; one sum assembles the lists. Slots are in
    triangle order and each device sorts by (cell, triangle), so the lists are those of one
    device, bit for bit. The per-triangle outputs are all-gathered from the blocks."""
    ndev = mesh.size
    axis = mesh.axis_names[0]
    num_tris = tris.shape[0]
    ncells = int(np.prod(resolution))
    per = -(-num_tris // ndev)
    slots = -(-capacity // ndev)
    bits = tri_bits(num_tris)
    # (D, per, 3, 3) blocks; padding repeats triangle 0 and is masked out
    pad = jnp.concatenate([tris, jnp.broadcast_to(tris[:1], (per * ndev - num_tris, 3, 3))])
    blocks = pad.reshape(ndev, per, 3, 3)

    def body(t, whole):
        t = t[0]
        d = lax.axis_index(axis)
        real = jnp.arange(per, dtype=jnp.int32) + d * per < num_tris
        valid = triangle_valid(t) & real
        lo, hi, any_valid = bound_extremes(t, valid)
        lo_all, hi_all, _ = bound_extremes(t, real)
        any_valid = lax.pmax(any_valid.astype(jnp.int32), axis) > 0
        lo = jnp.where(any_valid, lax.pmin(lo, axis), lax.pmin(lo_all, axis))
        hi = jnp.where(any_valid, lax.pmax(hi, axis), lax.pmax(hi_all, axis))
        lo, hi = pad_bounds(lo, hi)
        inv = jnp.asarray(resolution, jnp.float32) / (hi - lo)
        boxes = cell_ranges(t, valid, lo, inv, resolution)
        cmin, ext, count = (lax.all_gather(x, axis, tiled=True) for x in boxes)
        cell, tri, total = _references(whole, cmin, ext, count, lo, inv, resolution, slots,
                                       tighten, first=d * slots)
        cell = jnp.where(d * slots + jnp.arange(slots) < capacity, cell, ncells)
        cell, tri = sort_references(cell, tri, bits, mode, ncells)
        counts = cell_counts(cell, ncells)
        every = lax.all_gather(counts, axis)                             # (D, ncells + 1)
        cell_start = cell_starts(jnp.sum(every, axis=0))
        lower = jnp.sum(jnp.where(jnp.arange(ndev)[:, None] < d, every, 0), axis=0)
        first = prefix_sum(counts) - counts                  # own first slot of each cell
        pos = cell_start[cell] + lower[cell] + jnp.arange(slots, dtype=jnp.int32) - first[cell]
        pos = jnp.where(cell < ncells, pos, capacity)
        placed = jnp.zeros((capacity,), jnp.int32).at[pos].set(tri + 1, mode="drop")
        tri_ids = lax.psum(placed, axis) - 1
        canon, order, normals = canonical_with_normals(t)
        whole_f = lambda x: lax.all_gather(x, axis, tiled=True)[:num_tris]   # noqa: E731
        return (lo, hi, inv, cell_start.astype(jnp.int32), tri_ids, total, whole_f(valid),
                whole_f(canon), whole_f(order), whole_f(normals))

    spec, rep = jax.sharding.PartitionSpec(axis), jax.sharding.PartitionSpec()
    whole = tris if tighten else jnp.zeros((1, 3, 3), jnp.float32)    # tighten reads owners
    return jax.shard_map(body, mesh=mesh, in_specs=(spec, rep), out_specs=rep,
                         check_vma=False)(blocks, whole)
