"""Two-level grid (Kalojanov, Billeter, Slusallek 2011), rebuilt from scratch every frame.

A coarse uniform top level; every top cell with references gets its own uniform sub-grid,
over the bounds of what the cell holds, whose resolution follows from its reference count
(the uniform heuristic, per cell, made aware of flat bounds); the leaves hold CSR triangle
lists. A small dense object in a large space (a teapot in a
stadium) then gets fine cells where its triangles are and the empty space stays coarse.

The build is two passes of the uniform build's machinery: expand each triangle into its
top cells, count per top cell, size the sub-grids, expand each (top cell, triangle) pair
into its leaves, and sort the (leaf, triangle) keys into CSR once. Static: the top
resolution and three buckets (top references, leaves, leaf references); each grows on the
host when exceeded, never dropping a triangle. ``"auto"`` (`prefers_two_levels`) compares
the expected cost per ray of the two structures (`ray_cost`, after Kalojanov et al.) and
how concentrated the uniform grid's dense cells are (`unevenness`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .grid import (CELL_EPS, Grid, cell_ranges, expand_boxes, padded_bounds, plane_overlaps,
                   sort_into_csr, sort_mode, tri_bits)
from .mesh import triangle_valid
from .triangle import canonical_with_normals

__all__ = ["build_two_level_static", "two_level_sizes", "TOP_DENSITY",
           "LEAF_DENSITY", "MAX_SUB", "ray_cost", "unevenness", "prefers_two_levels"]

#: top cells per triangle (coarse: a top cell holds about 1 / TOP_DENSITY triangles)
TOP_DENSITY = 1.0 / 16.0
#: leaf cells per reference inside a top cell (the uniform heuristic's lambda, per cell)
LEAF_DENSITY = 2.0
#: largest sub-grid resolution along an axis
MAX_SUB = 64


def _top_level(tris, resolution, top_capacity, density, max_sub):
    valid = triangle_valid(tris)
    lo, hi = padded_bounds(tris, valid)
    inv = jnp.asarray(resolution, jnp.float32) / (hi - lo)
    nx, ny, nz = resolution
    ncells = nx * ny * nz
    cmin, ext, count = cell_ranges(tris, valid, lo, inv, resolution)
    tri, cxyz, keep, total_top = expand_boxes(cmin, ext, count, top_capacity)
    cell = cxyz[:, 0] + nx * (cxyz[:, 1] + ny * cxyz[:, 2])
    seg = jnp.where(keep, cell, ncells)
    top_count = jnp.zeros((ncells,), jnp.int32).at[seg].add(1, mode="drop")
    # each sub-grid spans the bounds of its references' boxes clipped to the cell (padded),
    # so a cluster much smaller than its top cell still gets fine leaves
    g = (tris[tri] - lo) * inv
    c0 = cxyz.astype(g.dtype)
    rlo = jnp.clip(jnp.min(g, axis=1), c0, c0 + 1.0)
    rhi = jnp.clip(jnp.max(g, axis=1), c0, c0 + 1.0)
    blo = jnp.full((ncells, 3), jnp.inf).at[seg].min(rlo, mode="drop")
    bhi = jnp.full((ncells, 3), -jnp.inf).at[seg].max(rhi, mode="drop")
    occupied = top_count > 0
    blo = jnp.where(occupied[:, None], blo, 0.0) - CELL_EPS
    bhi = jnp.where(occupied[:, None], bhi, 1.0) + CELL_EPS
    bext = bhi - blo                                              # top cells, >= 2 CELL_EPS
    m = _leaf_resolution(bext / inv, density * top_count.astype(jnp.float32), max_sub)
    m = jnp.where(occupied[:, None], m, 0)                     # empty top cell: no leaves
    sub_scale = jnp.maximum(m, 1).astype(jnp.float32) / bext
    sub_base = jnp.concatenate([jnp.zeros((1,), jnp.int32),
                                jnp.cumsum(jnp.prod(m, axis=1))]).astype(jnp.int32)
    return (valid, lo, hi, inv, tri, g, keep, cell, total_top, m, sub_base, blo, sub_scale)


def _leaf_resolution(ext, cells, max_sub):
    """Resolution ``(C, 3)`` of boxes ``ext (C, 3)`` (world units) with about ``cells (C,)``
    cubic cells of side ``h``: ``n_axis = extent_axis / h``, the uniform heuristic, except
    that an axis thinner than ``h`` gets one cell and ``h`` comes from the other axes (a
    flat box's leaves follow its area, not its vanishing volume)."""
    flat = jnp.zeros(ext.shape, bool)
    for _ in range(3):
        k = jnp.maximum(jnp.sum(~flat, axis=1), 1).astype(ext.dtype)
        spread = jnp.prod(jnp.where(flat, 1.0, ext), axis=1)
        h = (spread / jnp.maximum(cells, 1e-30)) ** (1.0 / k)
        flat = ext < h[:, None]
    return jnp.clip(jnp.round(ext / h[:, None]), 1, max_sub).astype(jnp.int32)


def _leaf_ranges(g, keep, mc, off, scale):
    """Inclusive leaf boxes of each (top cell, triangle) reference, in sub-grid cells."""
    sub = (g - off[:, None, :]) * scale[:, None, :]
    top = jnp.maximum(mc - 1, 0).astype(g.dtype)
    smin = jnp.clip(jnp.floor(jnp.min(sub, axis=1) - CELL_EPS), 0, top).astype(jnp.int32)
    smax = jnp.clip(jnp.floor(jnp.max(sub, axis=1) + CELL_EPS), 0, top).astype(jnp.int32)
    ext = smax - smin + 1
    count = jnp.where(keep, ext[:, 0] * ext[:, 1] * ext[:, 2], 0)
    return sub, smin, ext, count


def _sizes(tris, resolution, top_capacity, density, max_sub):
    out = _top_level(tris, resolution, top_capacity, density, max_sub)
    _, _, _, _, _, g, keep, cell, total_top, m, sub_base, off, scale = out
    safe = jnp.where(keep, cell, 0)
    _, _, _, count = _leaf_ranges(g, keep, m[safe], off[safe], scale[safe])
    return jnp.stack([total_top, sub_base[-1], jnp.sum(count)]).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("resolution", "top_capacity", "density",
                                             "max_sub"))
def two_level_sizes(tris, resolution, top_capacity, density=LEAF_DENSITY, max_sub=MAX_SUB):
    """``(top references, leaves, leaf references)`` a build needs; the last two are exact
    only when the first fits ``top_capacity``."""
    return _sizes(jnp.asarray(tris, jnp.float32), resolution, top_capacity, density, max_sub)


@functools.partial(jax.jit, static_argnames=("resolution", "top_capacity", "leaf_capacity",
                                             "capacity", "density", "max_sub", "tighten"))
def build_two_level_static(tris, resolution, top_capacity, leaf_capacity, capacity,
                           density=LEAF_DENSITY, max_sub=MAX_SUB, tighten=False) -> Grid:
    """Jitted two-level build from ``tris (F, 3, 3)`` with static top resolution and
    buckets; check ``grid.overflowed`` (or use `jaxcgt.build_grid`, which grows them)."""
    tris = jnp.asarray(tris, jnp.float32)
    num_tris = tris.shape[0]
    if int(np.prod(resolution)) >= (1 << 31) - 1 or leaf_capacity >= (1 << 31) - 1:
        raise ValueError(f"resolution {resolution} has too many cells for int32 offsets")
    out = _top_level(tris, resolution, top_capacity, density, max_sub)
    valid, lo, hi, inv, tri, g, keep, cell, total_top, m, sub_base, sub_off, sub_scale = out
    safe = jnp.where(keep, cell, 0)
    mc = m[safe]
    sub, smin, ext, count = _leaf_ranges(g, keep, mc, sub_off[safe], sub_scale[safe])
    owner, sxyz, keep2, total = expand_boxes(smin, ext, count, capacity)
    mo = mc[owner]
    leaf = sub_base[safe[owner]] + sxyz[:, 0] + mo[:, 0] * (sxyz[:, 1] + mo[:, 1] * sxyz[:, 2])
    if tighten:
        keep2 = keep2 & plane_overlaps(sub[owner], sxyz)
    keep2 = keep2 & (leaf < leaf_capacity)
    leaf = jnp.where(keep2, leaf, leaf_capacity)
    cell_start, tri_ids = sort_into_csr(leaf, tri[owner], leaf_capacity, tri_bits(num_tris),
                                        sort_mode(leaf_capacity, num_tris))
    canon, order, normals = canonical_with_normals(tris)
    return Grid(lo=lo, hi=hi, inv_cell=inv, cell_start=cell_start, tri_ids=tri_ids,
                num_refs=total.astype(jnp.int32), tris=canon, normals=normals,
                tri_order=order, tri_valid=valid, resolution=tuple(int(r) for r in resolution),
                sub_res=m, sub_base=sub_base, sub_off=sub_off, sub_scale=sub_scale,
                sub_need=jnp.stack([total_top, sub_base[-1]]).astype(jnp.int32),
                top_capacity=int(top_capacity))


#: cost of a cell step relative to one ray/triangle test, in the cost model below
CELL_COST = 1.0
#: cells with references a ray visits before it hits, in the cost model below
HIT_CELLS = 2.0


def ray_cost(grid: Grid) -> float:
    """Expected cost per ray of a (concrete) grid in triangle tests, as in Kalojanov et al.:
    cell steps from surface areas (a ray through the bounds crosses a cell with probability
    ``area(cell) / area(bounds)``, top cells and leaves alike) at ``CELL_COST`` each, plus
    the tests of ``HIT_CELLS`` occupied leaves. A ray that ends on geometry meets a leaf
    with probability in proportion to the references there, so a leaf costs the
    reference-weighted mean occupancy ``sum(n^2) / sum(n)``: a dense cluster in a few cells
    dominates it, as it dominates the time of the rays that see the cluster."""
    refs = np.diff(np.asarray(grid.cell_start, np.int64)).astype(np.float64)
    ext = np.asarray(grid.hi, np.float64) - np.asarray(grid.lo, np.float64)
    area = lambda e: 2.0 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2]   # noqa: E731
                            + e[..., 2] * e[..., 0])
    root = max(float(area(ext)), 1e-300)
    cell = ext / np.asarray(grid.resolution, np.float64)
    ncells = int(np.prod(grid.resolution))
    if grid.levels == 1:
        steps = ncells * float(area(cell)) / root
    else:
        m = np.asarray(grid.sub_res, np.float64)
        nleaf = np.prod(m, axis=1)
        occupied = nleaf > 0
        leaf = cell[None] / np.asarray(grid.sub_scale, np.float64)[occupied]   # world units
        leaf_area = float(np.sum(nleaf[occupied] * area(leaf)))
        steps = (ncells * float(area(cell)) + leaf_area) / root
    occupancy = float(np.sum(refs ** 2) / max(np.sum(refs), 1.0))
    return CELL_COST * steps + HIT_CELLS * occupancy


#: ``"auto"``: the two-level grid must be this many times cheaper by `ray_cost` ...
AUTO_MARGIN = 2.0
#: ... and the uniform grid's dense cells must be a concentrated tail: its reference-
#: weighted occupancy this many times the 99th percentile of its occupied cells
AUTO_TAIL = 16.0


def unevenness(grid: Grid) -> float:
    """Reference-weighted mean occupancy of a (concrete) uniform grid's cells over the 99th
    percentile of its occupied cells: about 1 when references are spread evenly, in the
    hundreds for a small dense object in a large sparse space."""
    refs = np.diff(np.asarray(grid.cell_start, np.int64)).astype(np.float64)
    occ = refs[refs > 0]
    if occ.size == 0:
        return 0.0
    return float(np.sum(occ ** 2) / np.sum(occ) / max(np.percentile(occ, 99), 1.0))


def prefers_two_levels(uniform: Grid, two: Grid) -> bool:
    """``levels="auto"``'s choice. Measured (BENCHMARKS.md): the two-level traversal pays
    where a concentrated cluster dominates (3.7-4.2x on the clustered scene) and costs
    where dense cells are spread over a mesh (Ben 0.5x, Horse 0.9x) even though the cost
    model alone favours it there, hence the second condition."""
    return (AUTO_MARGIN * ray_cost(two) < ray_cost(uniform)
            and unevenness(uniform) > AUTO_TAIL)
