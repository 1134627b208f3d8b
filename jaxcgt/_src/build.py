"""Host-level grid builds: choose the structure, size the buckets, grow them, never drop.

`build_grid` picks a uniform grid (`grid`) or a two-level grid (`twolevel`), by default
with `twolevel.prefers_two_levels` (``levels="auto"``). The jitted builds have static
resolutions and buckets; here the buckets are sized from exact counts, checked against
the memory budget before anything is allocated, and grown (then rebuilt) when a build
reports that it needed more. `grid_buckets` gives what a later frame needs to reuse the same
compiled build, and a build given none of it reuses a recent build's structure while the
mesh stays near the one it was chosen for (``reuse``: a plain loop over frames compiles
nothing new).
"""

from __future__ import annotations

import collections
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .config import check_devices, traced
from .devices import device_mesh
from .errors import MemoryBudgetError, memory_budget
from .grid import Grid, build_grid_static, count_references, grid_resolution
from .mesh import Mesh, is_trimesh, triangle_valid, validate_mesh_arrays
from .numerics import next_bucket
from .runtime import relieve_memory_maps
from .twolevel import TOP_DENSITY, build_two_level_static, prefers_two_levels, two_level_sizes

__all__ = ["build_grid", "build_checked", "grid_buckets", "default_resolution", "build_bytes",
           "LEVELS", "REUSE_BAND"]

#: what ``levels=`` accepts
LEVELS = (1, 2, "auto")

#: smallest bucket (references, leaves, top references)
MIN_BUCKET = 1024

#: a build without ``resolution`` or buckets reuses the structure of an earlier build of a
#: mesh of the same size while its heuristic resolution stays within this factor, per axis,
#: of the one that structure was chosen for (hysteresis: a loop over moving frames then
#: compiles nothing new, and a mesh that drifts far gets a structure of its own)
REUSE_BAND = 1.25

#: how many such structures are remembered (least recently used first out)
REUSE_SIZE = 16

_RECENT: collections.OrderedDict = collections.OrderedDict()


def build_bytes(num_triangles: int, resolution, capacity: int, leaf_capacity: int = 0,
                top_capacity: int = 0) -> int:
    """Estimated peak bytes of a jitted build (reference arrays and sort buffers, cell or
    leaf offsets, triangle copies), used to refuse a build before allocating it."""
    ncells = int(np.prod(resolution))
    return (28 * int(capacity) + 12 * (ncells + int(leaf_capacity)) + 48 * int(top_capacity)
            + 200 * int(num_triangles))


def _check_budget(num_triangles, resolution, budget, **caps):
    need = build_bytes(num_triangles, resolution, **caps)
    have = memory_budget(budget)
    if need > have:
        raise MemoryBudgetError(
            f"building a grid of {num_triangles} triangles at resolution {resolution} with "
            f"{caps['capacity']} references needs about {need / 2**30:.2f} GiB, over the "
            f"memory budget of {have / 2**30:.2f} GiB (set memory_budget= or "
            "JAXCGT_MEMORY_BUDGET, or lower cells_per_triangle)")


def default_resolution(tris, cells_per_triangle: float = 4.0):
    """`grid_resolution` of concrete ``(F, 3, 3)`` triangles, from the bounds and count of
    the valid ones (all of them when none is valid)."""
    t = np.asarray(tris)
    valid = np.asarray(triangle_valid(jnp.asarray(t)))
    pts = t[valid] if valid.any() else t
    return grid_resolution(pts.min(axis=(0, 1)), pts.max(axis=(0, 1)), int(valid.sum()),
                           cells_per_triangle)


def grid_buckets(grid: Grid) -> dict:
    """The static part of ``grid`` as `build_grid` keywords: a later frame built with them
    reuses the same compiled build (and the traversals compiled for ``grid``)."""
    out = {"levels": grid.levels, "resolution": grid.resolution, "capacity": grid.capacity}
    if grid.levels == 2:
        out.update(leaf_capacity=grid.leaf_capacity, top_capacity=grid.top_capacity)
    return out


def build_grid(vertices, faces=None, *, levels=None, resolution=None,
               cells_per_triangle: float = 4.0, capacity: int | None = None,
               leaf_capacity: int | None = None, top_capacity: int | None = None,
               tighten: bool = False, density: float | None = None,
               memory_budget=None, reuse: bool = True, devices=None) -> Grid:
    """Build a `Grid` over a mesh; grows its buckets instead of dropping triangles.

    Args:
      vertices: ``(V, 3)`` float positions, or a `Mesh` or ``trimesh.Trimesh`` (then
        ``faces`` is omitted).
      faces: ``(F, 3)`` int vertex indices.
      levels: ``1`` (a uniform grid), ``2`` (a two-level grid: a coarse top level whose
        occupied cells hold sub-grids sized by their reference counts) or ``"auto"`` (the
        default: `twolevel.prefers_two_levels`, which takes two levels only where a small
        dense object sits in a large sparse space, the case they are measured to pay in).
        ``"auto"`` with an explicit ``resolution`` or ``capacity``, or under ``jit`` /
        ``vmap``, is ``1``. Under an eager ``jax.grad`` / ``jax.jacfwd`` the vertex values
        are known, and the build sizes itself from them as it does outside.
      resolution: ``(nx, ny, nz)`` (of the top level when ``levels=2``); by default
        `grid_resolution` with ``cells_per_triangle`` (the heuristic's lambda, about 3 to
        5; ``density`` is an alias), or `twolevel.TOP_DENSITY` for a top level. Pass it (and
        the buckets, see `grid_buckets`) to keep one compiled build across frames.
      capacity: reference bucket (of the leaves when ``levels=2``); rounded up to a
        quarter octave (`numerics.next_bucket`); grown when exceeded. ``leaf_capacity``,
        ``top_capacity``: a two-level grid's buckets of leaves and of top references,
        likewise.
      tighten: also drop references whose cell the triangle's plane misses.
      memory_budget: bytes (or "8G") a build may use; default ``$JAXCGT_MEMORY_BUDGET`` or
        3/4 of physical memory. A build over budget raises `MemoryBudgetError` before
        allocating (`build_bytes` is the estimate).
      reuse: with neither ``resolution`` nor buckets given, take the structure (levels,
        resolution, buckets as a floor) of a recent build of a mesh with as many triangles
        while the heuristic resolution stays within `REUSE_BAND` of the one it was chosen
        for, so that ``build_grid(v_k, faces)`` over the frames of an animation, and the
        traversals of those grids, compile nothing after the first frames. It changes
        speed, never a hit. False: size every build afresh.
      devices: local devices a uniform build is shared over (`grid._build_sharded`): None
        (default: every local accelerator, `SHARDED_BUILD_PLATFORMS`; one CPU device, where
        sharing was measured slower; one inside a caller's ``jit`` / ``vmap``), ``"all"`` or
        an int. The grid is the same, bit for bit, on any number.
    """
    relieve_memory_maps()
    if faces is None and is_trimesh(vertices):
        vertices = Mesh(vertices)
    if isinstance(vertices, Mesh):
        if faces is not None:
            raise ValueError("pass either a Mesh or (vertices, faces), not both")
        vertices, faces = vertices.vertices, vertices.faces       # checked when made
    elif faces is None:
        raise ValueError("faces is required when vertices is an array")
    else:
        validate_mesh_arrays(vertices, faces)
    return build_checked(vertices, faces, levels=levels, resolution=resolution,
                         cells_per_triangle=cells_per_triangle, capacity=capacity,
                         leaf_capacity=leaf_capacity, top_capacity=top_capacity,
                         tighten=tighten, density=density, memory_budget=memory_budget,
                         reuse=reuse, devices=devices)


def build_checked(vertices, faces, *, levels=None, resolution=None,
                  cells_per_triangle: float = 4.0, capacity: int | None = None,
                  leaf_capacity: int | None = None, top_capacity: int | None = None,
                  tighten: bool = False, density: float | None = None,
                  memory_budget=None, reuse: bool = True, devices=None,
                  deferred: bool = False) -> Grid:
    """`build_grid` over arrays that were validated already (a `Scene`'s faces when it was
    made, a frame's vertices by its per-frame check): no host copy of them here.

    ``deferred`` (with static buckets, as under jit): nothing is read back, not even the
    reference count, so the build never waits for the device; the caller must check
    ``grid.overflowed`` before it uses what the grid gave (`AnimationRenderer.submit`
    checks it with the frame's image and renders an overflowed frame again)."""
    levels = "auto" if levels is None else levels
    if levels not in LEVELS:
        raise ValueError(f"levels must be one of {LEVELS}, got {levels!r}")
    if density is not None:
        cells_per_triangle = density
    if not cells_per_triangle > 0:
        raise ValueError(f"cells_per_triangle must be positive, got {cells_per_triangle}")
    in_trace = traced(vertices, faces)
    mesh = build_mesh(devices, in_trace)
    if in_trace and (resolution is None or capacity is None):
        primal = known_value(vertices), known_value(faces)
        if all(x is not None for x in primal):
            # under an eager grad / jacfwd the values are known: size the buckets from
            # them (the grid the primal builds), then build with the derivatives
            buckets = grid_buckets(build_checked(
                *primal, levels=levels, resolution=resolution,
                cells_per_triangle=cells_per_triangle, capacity=capacity,
                leaf_capacity=leaf_capacity, top_capacity=top_capacity, tighten=tighten,
                memory_budget=memory_budget, devices=devices))
            return build_checked(vertices, faces, tighten=tighten,
                                 memory_budget=memory_budget, devices=devices, **buckets)
    vertices = jnp.asarray(vertices, jnp.float32)
    faces = jnp.asarray(faces, jnp.int32)
    with jax.enable_x64(False):         # 32 bits inside, as the traversals (a float64
        tris = vertices[faces]                                         # gradient check)
        free = (resolution is None and capacity is None and leaf_capacity is None
                and top_capacity is None)
        if reuse and free and not in_trace:
            grid = _build_reusing(tris, levels, cells_per_triangle, tighten, memory_budget,
                                  mesh)
        else:
            grid = _build(tris, in_trace or deferred, levels, resolution, cells_per_triangle,
                          capacity, leaf_capacity, top_capacity, tighten, memory_budget,
                          mesh)
    return dataclasses.replace(grid, vertices=vertices, faces=faces)


def _build_reusing(tris, levels, cells_per_triangle, tighten, budget, mesh):
    """`_build` with the structure of a recent build of as many triangles while the
    heuristic resolution stays within `REUSE_BAND` of the one it was chosen for."""
    want = default_resolution(tris, cells_per_triangle)
    key = (int(tris.shape[0]), levels, float(cells_per_triangle), bool(tighten))
    old = _RECENT.get(key)
    near = old is not None and all(
        max(a, b) <= REUSE_BAND * min(a, b) for a, b in zip(old["chosen_for"], want))
    if near:
        b = old["buckets"]
        grid = (_build_uniform(tris, b["resolution"], cells_per_triangle, b["capacity"],
                               tighten, budget, False, mesh) if b["levels"] == 1 else
                _build_two_level(tris, b["resolution"], b["capacity"], b["leaf_capacity"],
                                 b["top_capacity"], tighten, budget, False))
        anchor = old["chosen_for"]
    else:
        grid = _build(tris, False, levels, None, cells_per_triangle, None, None, None,
                      tighten, budget, mesh, heuristic=want)
        anchor = want
    _RECENT[key] = {"chosen_for": anchor, "buckets": grid_buckets(grid)}
    _RECENT.move_to_end(key)
    while len(_RECENT) > REUSE_SIZE:
        _RECENT.popitem(last=False)
    return grid


#: where ``build_grid(devices=None)`` shares a uniform build over the local devices: not on
#: CPU host devices, where it was measured slower than one device (their collectives move
#: about 1 GB/s and both share one memory bus; BENCHMARKS.md, "Grid build")
SHARDED_BUILD_PLATFORMS = ("gpu", "cuda", "rocm", "tpu")


def build_mesh(devices, traced: bool):
    """The local device mesh a build is shared over (None: one device). ``devices=None``:
    every local device where `SHARDED_BUILD_PLATFORMS` says it pays, one inside a caller's
    trace (as for the traversals, `devices.shard_rays`); an int: that many. The build's
    inputs are process-local, so it never spans processes."""
    if devices is None:
        if traced or jax.local_devices()[0].platform not in SHARDED_BUILD_PLATFORMS:
            return None
        devices = "all"
    check_devices(devices)
    n = len(jax.local_devices()) if devices == "all" else int(devices)
    return device_mesh(n)


def known_value(x):
    """The value of ``x`` where it is known on the host (an array, or a tracer of an eager
    grad / jacfwd, whose primal is concrete); None under jit / vmap."""
    if not isinstance(x, jax.core.Tracer):
        return x
    p = jax.lax.stop_gradient(x)
    return None if isinstance(p, jax.core.Tracer) else p


def values_known(*trees) -> bool:
    """Whether every array of ``trees`` is known on the host (see `known_value`)."""
    return all(known_value(x) is not None for x in jax.tree.leaves(trees))


def _build(tris, traced, levels, resolution, cells_per_triangle,
           capacity, leaf_capacity, top_capacity, tighten, memory_budget, mesh=None,
           heuristic=None):
    if resolution is not None:
        resolution = tuple(int(r) for r in resolution)
        if len(resolution) != 3 or min(resolution) < 1:
            raise ValueError(f"resolution must be three positive ints, got {resolution}")
    if traced and (resolution is None or capacity is None
                   or (levels == 2 and (leaf_capacity is None or top_capacity is None))):
        need = ("resolution=, capacity=" if levels != 2 else
                "resolution=, capacity=, leaf_capacity= and top_capacity=")
        raise ValueError(f"build_grid under jit or vmap (where vertex values are unknown) "
                         f"needs static {need} (see jaxcgt.grid_buckets: they come from a "
                         "grid built outside)")
    if levels == "auto" and (traced or resolution is not None or capacity is not None):
        levels = 1
    if levels == 1:
        return _build_uniform(tris, resolution if resolution is not None else heuristic,
                              cells_per_triangle, capacity, tighten, memory_budget, traced,
                              mesh)
    if levels == 2:
        return _build_two_level(tris, resolution, capacity, leaf_capacity, top_capacity,
                                tighten, memory_budget, traced)
    one = _build_uniform(tris, heuristic, cells_per_triangle, None, tighten, memory_budget,
                         False, mesh)
    two = _build_two_level(tris, None, None, None, None, tighten, memory_budget, False)
    return two if prefers_two_levels(one, two) else one


def _bucket(n) -> int:
    return next_bucket(max(int(n), MIN_BUCKET))


def _build_uniform(tris, resolution, cells_per_triangle, capacity, tighten, budget, traced,
                   mesh=None):
    if resolution is None:
        resolution = default_resolution(tris, cells_per_triangle)
    if capacity is None:
        capacity = int(count_references(tris, resolution))
    capacity = _bucket(capacity)
    if not traced:
        _check_budget(tris.shape[0], resolution, budget, capacity=capacity)
    grid = build_grid_static(tris, resolution, capacity, tighten, mesh=mesh)
    if traced:
        return grid
    needed = int(grid.num_refs)
    if needed > capacity:                                  # grow the bucket, rebuild
        _check_budget(tris.shape[0], resolution, budget, capacity=_bucket(needed))
        grid = build_grid_static(tris, resolution, _bucket(needed), tighten, mesh=mesh)
    return grid


def _build_two_level(tris, resolution, capacity, leaf_capacity, top_capacity, tighten,
                     budget, traced):
    if resolution is None:
        resolution = default_resolution(tris, TOP_DENSITY)
    if top_capacity is None:
        top_capacity = int(count_references(tris, resolution))
    top_capacity = _bucket(top_capacity)
    if capacity is None or leaf_capacity is None:
        _, leaves, refs = (int(x) for x in two_level_sizes(tris, resolution, top_capacity))
        capacity = refs if capacity is None else capacity
        leaf_capacity = leaves if leaf_capacity is None else leaf_capacity
    caps = {"capacity": _bucket(capacity), "leaf_capacity": _bucket(leaf_capacity),
            "top_capacity": top_capacity}
    while True:
        if not traced:
            _check_budget(tris.shape[0], resolution, budget, **caps)
        grid = build_two_level_static(tris, resolution, tighten=tighten, **caps)
        if traced:
            return grid
        top_need, leaf_need = (int(x) for x in grid.sub_need)
        need = {"capacity": int(grid.num_refs), "leaf_capacity": leaf_need,
                "top_capacity": top_need}
        if all(need[k] <= caps[k] for k in caps):
            return grid
        caps = {k: max(caps[k], _bucket(need[k])) for k in caps}   # grow, rebuild
