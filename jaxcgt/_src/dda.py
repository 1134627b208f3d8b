"""Single-ray 3D-DDA grid traversal (Amanatides & Woo 1987): the paper's baseline.

Over a uniform grid or a two-level grid (one DDA per level, nested in one loop).

One loop iteration visits ``chunk`` references of the current cell. A ray is a state and
a step (`_dda_ray`, `_dda_ray2`); `dda_search` runs them in persistent lanes: one
`lax.while_loop` steps ``batch`` rays at once, and lanes whose ray has finished take the
next rays, so a batch of rays of very different lengths does not wait for its longest.
A ray stops once its closest hit lies before the exit of the current cell, so a triangle
hit beyond the cell (found because the triangle also overlaps this cell) can never end the
ray early.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from .hits import closest, merge
from .numerics import scale_rays, zeros_of
from .record import finish_hits, frame_tris, raw_hits
from .triangle import frame_normals, intersect_canonical, ray_dir, ray_frame, split_xyz

__all__ = ["trace_dda", "dda_search", "clip_to_grid", "clip_axes"]


def clip_to_grid(og, dg, tmin, tmax, res):
    """Slab test of grid-space rays against the box ``[0, res]``; returns ``tin, tout, alive``."""
    return clip_axes([og[..., i] for i in range(3)], [dg[..., i] for i in range(3)], tmin,
                     tmax, [res[..., i] for i in range(3)])


def clip_axes(og, dg, tmin, tmax, res):
    """`clip_to_grid` with origins, directions and resolution as 3 per-axis arrays (XLA:CPU
    runs arithmetic per coordinate several times faster than over a minor axis of 3)."""
    lo_t, hi_t, alive = [], [], True
    for o_, d_, r_ in zip(og, dg, res):
        nz = d_ != 0
        inv = jnp.where(nz, 1.0 / jnp.where(nz, d_, 1.0), 0.0)
        t0 = jnp.where(nz, (0.0 - o_) * inv, -jnp.inf)
        t1 = jnp.where(nz, (r_ - o_) * inv, jnp.inf)
        lo_t.append(jnp.minimum(t0, t1))
        hi_t.append(jnp.maximum(t0, t1))
        alive = alive & jnp.where(nz, True, (o_ >= 0) & (o_ <= r_))
    tin = jnp.maximum(tmin, jnp.maximum(jnp.maximum(lo_t[0], lo_t[1]), lo_t[2]))
    tout = jnp.minimum(tmax, jnp.minimum(jnp.minimum(hi_t[0], hi_t[1]), hi_t[2]))
    return tin, tout, alive & (tin <= tout)


def _chunk_test(grid, o, d, tmin, tmax, any_hit, chunk):
    """``test(start, end, cursor, best) -> (best, done)``: one ray against references
    ``start + cursor ..`` (up to ``chunk`` of them, below ``end``) of a cell's list, in the
    ray's own shear frame; ``done`` when the list is used up."""
    fr = ray_frame(d)
    o_p = split_xyz(jnp.take_along_axis(o, fr.perm, axis=-1))
    sh = split_xyz(fr.s)
    d_p = ray_dir(split_xyz(jnp.take_along_axis(d, fr.perm, axis=-1)))
    lane = jnp.arange(chunk, dtype=jnp.int32)

    def test(start, end, cursor, best):
        idx = start + cursor + lane
        ok = idx < end
        ids = jnp.where(ok, grid.tri_ids[jnp.where(ok, idx, 0)], 0)
        t_hi = jnp.where(any_hit, tmax, jnp.minimum(tmax, best[0]))
        tri_p = frame_tris(grid.tris[ids], fr.perm)
        n_p = frame_normals(grid.normals[ids], fr.perm)
        t, _, _ = intersect_canonical(o_p, sh, tmin, t_hi, tri_p, d_p, n_p)
        t = jnp.where(ok, t, jnp.inf)
        return merge(*best, *closest(t, ids)), start + cursor + chunk >= end
    return test


def _dda_ray(grid, o, d, tmin, tmax, any_hit, chunk):
    """``(init_state, step)`` of one ray's DDA over a uniform grid: ``step`` is one loop
    iteration (up to ``chunk`` references of the current cell, then the next cell); the
    state's ``done`` says when the ray is finished, ``best`` is its ``(t, prim)``."""
    n = jnp.asarray(grid.resolution, jnp.int32)
    res = n.astype(jnp.float32)
    nx, ny = grid.resolution[0], grid.resolution[1]
    og = (o - grid.lo) * grid.inv_cell
    dg = d * grid.inv_cell
    tin, tout, alive = clip_to_grid(og, dg, tmin, tmax, res)
    nzd = dg != 0
    inv = jnp.where(nzd, 1.0 / jnp.where(nzd, dg, 1.0), 0.0)
    p = og + jnp.where(jnp.isfinite(tin), tin, 0.0) * dg
    cell = jnp.clip(jnp.floor(p), 0, (n - 1).astype(p.dtype)).astype(jnp.int32)
    step = jnp.where(dg > 0, 1, jnp.where(dg < 0, -1, 0)).astype(jnp.int32)
    tnext = jnp.where(nzd, ((cell + (dg > 0).astype(jnp.int32)).astype(og.dtype) - og) * inv,
                      jnp.inf)
    tdelta = jnp.where(nzd, jnp.abs(inv), jnp.inf)
    test = _chunk_test(grid, o, d, tmin, tmax, any_hit, chunk)

    def body(s):
        cell, tnext, cursor, best, done, iters = s
        c = cell[0] + nx * (cell[1] + ny * cell[2])
        best, cell_done = test(grid.cell_start[c], grid.cell_start[c + 1], cursor, best)
        texit = jnp.min(tnext)
        finished = cell_done & ((best[0] <= texit) | (texit >= tout))
        finished = finished | (any_hit & (best[0] < jnp.inf))
        axis = jnp.argmin(tnext)
        onehot = jnp.arange(3) == axis
        ncell = cell + jnp.where(onehot, step, 0)
        ntnext = tnext + jnp.where(onehot, tdelta, 0.0)
        out = jnp.any((ncell < 0) | (ncell >= n))
        advance = cell_done & ~finished
        done = finished | (cell_done & out)
        cell = jnp.where(advance, ncell, cell)
        tnext = jnp.where(advance, ntnext, tnext)
        cursor = jnp.where(cell_done, 0, cursor + chunk)
        return cell, tnext, cursor, best, done, iters + 1

    init = (cell, tnext, jnp.int32(0), (jnp.float32(jnp.inf), jnp.int32(-1)), ~alive,
            jnp.int32(0))
    return init, body


def _dda_ray2(grid, o, d, tmin, tmax, any_hit, chunk):
    """The DDA over a two-level grid: a DDA over the top level and, in each occupied top
    cell, one over its sub-grid, as one loop: an iteration tests up to ``chunk``
    references of the current leaf, then steps to the next leaf, or out of the top cell
    to the next occupied one's entry leaf. Empty top cells cost one step each. Returns
    ``(init_state, step)`` like `_dda_ray`."""
    n = jnp.asarray(grid.resolution, jnp.int32)
    res = n.astype(jnp.float32)
    nx, ny = grid.resolution[0], grid.resolution[1]
    og = (o - grid.lo) * grid.inv_cell
    dg = d * grid.inv_cell
    tin, tout, alive = clip_to_grid(og, dg, tmin, tmax, res)
    nzd = dg != 0
    inv = jnp.where(nzd, 1.0 / jnp.where(nzd, dg, 1.0), 0.0)
    pos = dg > 0
    step = jnp.where(pos, 1, jnp.where(dg < 0, -1, 0)).astype(jnp.int32)
    t_start = jnp.where(jnp.isfinite(tin), tin, 0.0)
    cell = jnp.clip(jnp.floor(og + t_start * dg), 0, (n - 1).astype(og.dtype)).astype(jnp.int32)
    tnext = jnp.where(nzd, ((cell + pos.astype(jnp.int32)).astype(og.dtype) - og) * inv,
                      jnp.inf)
    tdelta = jnp.where(nzd, jnp.abs(inv), jnp.inf)
    test = _chunk_test(grid, o, d, tmin, tmax, any_hit, chunk)

    def enter(cell, t, t_exit):
        """Sub-grid of top cell ``cell`` for the ray's part ``[t, t_exit]`` in it: ``(m,
        base, leaf xyz, its exit t's, sub-grid origin and 1 / direction)``; ``m`` is 0
        when the cell is empty or the ray misses the bounds its sub-grid spans."""
        c = cell[0] + nx * (cell[1] + ny * cell[2])
        m = grid.sub_res[c]
        mf = jnp.maximum(m, 1).astype(og.dtype)
        scale = grid.sub_scale[c]
        os_ = (og - grid.sub_off[c]) * scale             # as the build computes leaves
        ds = dg * scale
        inv_s = jnp.where(nzd, 1.0 / jnp.where(nzd, ds, 1.0), 0.0)
        tb0, _, hit_box = clip_to_grid(os_, ds, t, t_exit, mf)
        m = jnp.where(hit_box, m, 0)
        tb = jnp.where(hit_box, tb0, t)
        sub = jnp.clip(jnp.floor(os_ + tb * ds), 0, mf - 1).astype(jnp.int32)
        stn = jnp.where(nzd, ((sub + pos.astype(jnp.int32)).astype(og.dtype) - os_) * inv_s,
                        jnp.inf)
        return m, grid.sub_base[c], sub, stn, os_, inv_s

    def body(s):
        cell, tnext, m, base, sub, stn, os_, inv_s, cursor, best, done, iters = s
        leaf = base + sub[0] + m[0] * (sub[1] + m[1] * sub[2])
        empty = m[0] == 0
        start = jnp.where(empty, 0, grid.cell_start[jnp.where(empty, 0, leaf)])
        end = jnp.where(empty, 0, grid.cell_start[jnp.where(empty, 0, leaf + 1)])
        best, leaf_done = test(start, end, cursor, best)
        t_top = jnp.min(tnext)
        texit = jnp.minimum(jnp.min(stn), t_top)
        finished = leaf_done & ((best[0] <= texit) | (texit >= tout))
        finished = finished | (any_hit & (best[0] < jnp.inf))
        # next leaf in this top cell, or the next top cell's entry leaf
        sa = jnp.arange(3) == jnp.argmin(stn)
        nsub = sub + jnp.where(sa, step, 0)
        nstn = jnp.where(nzd, ((nsub + pos.astype(jnp.int32)).astype(og.dtype) - os_) * inv_s,
                         jnp.inf)                                # from the boundary: no drift
        leave = empty | jnp.any((nsub < 0) | (nsub >= m)) | (jnp.min(stn) >= t_top)
        ta = jnp.arange(3) == jnp.argmin(tnext)
        ncell = cell + jnp.where(ta, step, 0)
        ntnext = tnext + jnp.where(ta, tdelta, 0.0)
        out = jnp.any((ncell < 0) | (ncell >= n))
        em, ebase, esub, estn, eos, einv = enter(jnp.clip(ncell, 0, n - 1), t_top,
                                                 jnp.min(ntnext))
        advance = leaf_done & ~finished
        top_step = advance & leave
        done = finished | (leaf_done & leave & out)
        pick = lambda a, b, c: jnp.where(top_step, a, jnp.where(advance, b, c))  # noqa: E731
        cell, tnext = pick(ncell, cell, cell), pick(ntnext, tnext, tnext)
        m, base = pick(em, m, m), pick(ebase, base, base)
        sub, stn = pick(esub, nsub, sub), pick(estn, nstn, stn)
        os_, inv_s = pick(eos, os_, os_), pick(einv, inv_s, inv_s)
        cursor = jnp.where(leaf_done, 0, cursor + chunk)
        return cell, tnext, m, base, sub, stn, os_, inv_s, cursor, best, done, iters + 1

    init = (cell, tnext, *enter(cell, t_start, jnp.min(tnext)), jnp.int32(0),
            (jnp.float32(jnp.inf), jnp.int32(-1)), ~alive, jnp.int32(0))
    return init, body


#: a ray's state: ``(..., best, done, iters)`` (best is ``(t, prim)``), so these are fixed
_BEST, _DONE, _ITERS = -3, -2, -1

#: refill lanes once this share of them has finished (a refill costs about one step)
REFILL_SHARE = 8


def dda_search(grid, origins, directions, tmin, tmax, any_hit=False, chunk=4, batch=512,
               count=None, scale=None):
    """3D-DDA over ``origins/directions (N, 3)``: ``((t, prim), iterations)`` per ray
    (over either structure of `jaxcgt.Grid`); only the first ``count`` rays (default all,
    may be traced) are traced, the rest come back as misses. ``scale (N,)``: the rays are
    traced scaled by ``2 ** scale`` (`numerics.scale_rays`, applied as a lane reads its
    ray), and ``t`` comes back in those units. ``any_hit`` (may be traced): each ray stops
    at any hit (shadow rays).

    Persistent lanes: ``batch`` rays are in flight, one per lane of one vmapped
    `lax.while_loop`; when an eighth of them has finished, their lanes take the next rays.
    So a batch costs about its rays' total steps over ``batch``, not its slowest ray's
    steps times the number of batches: random rays at a mesh vary 50-fold in their steps
    (mean 49, max 229 on the Stanford bunny), and a batch that waited for its slowest ray
    spent 3.3 times the steps its rays needed."""
    n = origins.shape[0]
    count = jnp.int32(n) if count is None else jnp.minimum(jnp.asarray(count, jnp.int32), n)
    lanes = max(1, min(batch, n))
    ray = _dda_ray if grid.levels == 1 else _dda_ray2
    rays = (origins, directions, tmin, tmax)

    def read(idx):
        return scale_rays(*(r[idx] for r in rays), None if scale is None else scale[idx])

    def start(idx):
        ok = idx < count
        o, d, t0, t1 = read(jnp.where(ok, idx, 0))
        s = jax.vmap(lambda o, d, t0, t1: ray(grid, o, d, t0, t1, any_hit, chunk)[0])(
            o, d, t0, t1)
        return _with_done(s, s[_DONE] | ~ok)

    def step(s, o, d, t0, t1):
        _, body = ray(grid, o, d, t0, t1, any_hit, chunk)
        new = body(s)
        return jax.tree.map(lambda a, b: jnp.where(s[_DONE], a, b), s, new)

    def cond(c):
        return jnp.any(c[1] < count) | (c[2] < count)

    def body(c):
        s, idx, nxt, out = c
        safe = jnp.where(idx < count, idx, 0)
        s = jax.vmap(step)(s, *read(safe))
        fin = s[_DONE] & (idx < count)
        tgt = jnp.where(fin, idx, n)
        t_out, p_out, it_out = out
        out = (t_out.at[tgt].set(s[_BEST][0], mode="drop"),
               p_out.at[tgt].set(s[_BEST][1], mode="drop"),
               it_out.at[tgt].set(s[_ITERS], mode="drop"))
        idx = jnp.where(fin, n, idx)                              # lane free
        free = idx >= count

        def refill(args):
            s, idx, nxt = args
            rank = jnp.cumsum(free.astype(jnp.int32)) - 1
            new = jnp.where(free, nxt + rank, idx)
            take = free & (new < count)
            fresh = start(jnp.where(take, new, n))
            s = jax.tree.map(lambda a, b: jnp.where(_lanes(take, a), b, a), s, fresh)
            return s, jnp.where(take, new, idx), nxt + jnp.sum(take.astype(jnp.int32))

        want = (jnp.sum(free.astype(jnp.int32)) * REFILL_SHARE >= lanes) | ~jnp.any(idx < count)
        s, idx, nxt = lax.cond(want & (nxt < count), refill, lambda a: a, (s, idx, nxt))
        return s, idx, nxt, out

    out0 = (jnp.full((n,), jnp.inf, jnp.float32), jnp.full((n,), -1, jnp.int32),
            jnp.zeros((n,), jnp.int32))
    # every lane starts free (finished, no ray) and the first trip's refill fills them: a
    # start before the loop would be a second copy of the rays' set-up code
    idx0 = jnp.full((lanes,), n, jnp.int32)
    c = (_with_done(zeros_of(start, idx0), jnp.ones((lanes,), bool)), idx0, jnp.int32(0), out0)
    _, _, _, (t, p, iters) = lax.while_loop(cond, body, c)
    return (t, p), iters


def _with_done(s, done):
    return s[:_DONE] + (done,) + s[_DONE + 1:]


def _lanes(mask, a):
    """``mask (L,)`` broadcast against a lane-major array ``a (L, ...)``."""
    return mask.reshape(mask.shape + (1,) * (a.ndim - 1))


@functools.partial(jax.jit, static_argnames=("chunk", "batch", "record"))
def trace_dda(grid, origins, directions, tmin, tmax, any_hit=False, chunk=4, batch=512,
              record=True, scale=None):
    """3D-DDA over ``origins/directions (N, 3)``; returns ``(Hits, iterations (N,))``
    (without the winner's record unless ``record``: `record.raw_hits`). ``scale``: as in
    `dda_search` (``t`` and the record in the scaled rays' units). ``any_hit`` (each ray
    stops at any hit: shadow rays) is traced: first hits and shadow rays share one program."""
    (t, prim), iters = dda_search(grid, origins, directions, tmin, tmax, any_hit, chunk, batch,
                                  scale=scale)
    if not record:
        return raw_hits(t, prim), iters
    return finish_hits(grid, origins, directions, t, prim, scale), iters
