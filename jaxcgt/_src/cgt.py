"""Coherent Grid Traversal (Wald, Ize, Kensler, Knoll, Parker 2006): slice-based packets.

A packet of ``P x P`` rays is walked slice by slice along its major axis ``K`` in grid
coordinates. For slice ``j`` the packet frustum's overlap box in ``(U, V)`` follows from the
packet's extreme slopes (``u(j) = L + (j - j0) * S``: the paper's incremental box, evaluated
in closed form so it cannot drift), clamped to the grid and to the packet's footprint.

One `lax.while_loop` iteration does a packet's worth of work (the point of CGT): it fetches
``fetch`` references from a window of up to ``window`` cell runs spanning up to ``lookahead``
slices, rejects those outside the frustum (culling) or already tested (a small hashed
mailbox of the packet's tested ids), compacts the survivors, and tests up to ``test``
triangles against all rays of the packet at once. The cursor only advances past references
it has consumed, so nothing is dropped. The packet stops when every live ray's closest hit
lies before the entry of the cursor's slice, or the cursor leaves the packet's slice range.
Packets run in the slots of one persistent loop (`_trace_persistent`, `slot_widths`).

``K`` and its sign are the commonest dominant axis and sign of the packet's rays that reach
the grid. Every ray is tested in its own shear frame (its dominant axis, like the single-ray
methods), so CGT runs exactly the ray/triangle test the DDA and brute force run. A packet
that straddles a change of dominant axis or sign is walked a second time along its second
commonest (axis, sign), for those rays (``CGTConfig.two_pass``). Rays of a third, or too
shallow for a finite frustum, are traced by the single-ray DDA instead (counted as fallback
rays), and so are all rays of an incoherent packet, whose frustum would cover more cells
than its rays pass through one by one (`INCOHERENT`).

Over a two-level grid the packet walks the top level the same way, one top cell at a time,
and walks each occupied top cell's sub-grid with the same machinery, using the frustum of
the rays that cross that cell's contents (`_step2`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .config import CGTConfig
from .dda import clip_axes, dda_search
from .grid import CELL_EPS
from .hits import closest, merge
from .numerics import divmod_exact, scale_rays, zeros_of
from .record import finish_hits, raw_hits
from .runtime import usable_cores
from .triangle import (dominant_axis, frame_normals, intersect_canonical, permute_xyz,
                       pick_xyz, ray_dir, split_tris)

__all__ = ["CGTConfig", "trace_cgt", "STAT_NAMES", "packet_frustum", "slot_widths"]

#: rays whose |du/dk| or |dv/dk| exceeds this (in cells per slice) go to the DDA fallback
SLOPE_MAX = 64.0

#: a packet whose frustum covers more than this many times the cells its rays pass through
#: (summed ray by ray) is incoherent: its rays are traced by the DDA instead. A CGT cell
#: visit serves the whole packet, so some waste still pays: at 1.0, camera packets entering
#: the teapot's grid through a side face were handed over too; at 4.0 none are, while random
#: rays in a room still go to the DDA
INCOHERENT = 4.0

STAT_NAMES = ("iterations", "slices", "cells", "refs", "culled", "mailboxed", "tested",
              "ray_tests", "fallback_rays")


class _Setup(NamedTuple):
    o_p: tuple          # 3 x (1, R) origins in the packet's shear frame (kz = K)
    sh: tuple           # 3 x (1, R) shear constants
    d_p: tuple          # 4 x (1, R) permuted direction and its length
    perm: jax.Array     # (3,) the packet's shear permutation
    tmin: jax.Array     # (R,)
    tmax: jax.Array
    live: jax.Array     # (R,) bool: traced by this packet
    tin: jax.Array      # (R,) grid entry t
    tout: jax.Array
    kin: jax.Array      # (R,) mirrored-k coordinate at entry
    inv_dk: jax.Array   # (R,) 1 / (dk/dt)
    K: jax.Array        # () major axis; U, V the others
    U: jax.Array
    V: jax.Array
    sgn: jax.Array      # () +1 / -1 direction along K
    j_first: jax.Array  # () first / last slice (mirrored index)
    j_last: jax.Array
    box: jax.Array      # (8,) L_u, H_u, S_lo_u, S_hi_u, L_v, H_v, S_lo_v, S_hi_v
    foot: jax.Array     # (4,) u_lo, u_hi, v_lo, v_hi footprint of all segments
    n: jax.Array        # (3,) int32 resolution
    stride: jax.Array   # (3,) int32 cell strides
    og: list            # 3 x (R,) origins in grid coordinates
    dg: list            # 3 x (R,) directions in grid coordinates
    any_hit: jax.Array  # () bool: a ray is done at any hit (shadow rays), not its nearest


def _grid_rays(grid, o, d, tmin, tmax, active):
    """Per coordinate: the rays in grid coordinates, their clipped intervals, and each
    ray's bin (dominant world axis * 2 + its sign) and whether it reaches the grid."""
    res = jnp.asarray(grid.resolution, jnp.float32)
    # per coordinate throughout: XLA:CPU runs (R,) arithmetic several times faster than
    # the same over (R, 3) (a set-up runs for every packet a slot loads)
    o3, d3 = [o[..., i] for i in range(3)], [d[..., i] for i in range(3)]
    og = [(o3[i] - grid.lo[i]) * grid.inv_cell[i] for i in range(3)]
    dg = [d3[i] * grid.inv_cell[i] for i in range(3)]
    tin, tout, inside = clip_axes(og, dg, tmin, tmax, [res[i] for i in range(3)])
    kz = dominant_axis(d3)
    bin_ = kz * 2 + (pick_xyz(d3, kz) < 0).astype(jnp.int32)
    return o3, d3, og, dg, tin, tout, inside & active, kz, bin_


def _ranked_bin(bin_, reach):
    """A packet's commonest and second commonest bins among the rays that reach the grid
    (over the last axis), and the second one's vote."""
    ops = [((bin_ == b) & reach).astype(jnp.int32) for b in range(6)]
    add = lambda a, b: tuple(x + y for x, y in zip(a, b))            # noqa: E731
    votes = jnp.stack(lax.reduce(ops, [jnp.int32(0)] * 6, add, (ops[0].ndim - 1,)), axis=-1)
    first = jnp.argmax(votes, axis=-1)
    votes2 = jnp.where(jnp.arange(6) == first[..., None], -1, votes)
    second = jnp.argmax(votes2, axis=-1)
    return first, second, jnp.max(votes2, axis=-1)


def _setup(grid, o, d, tmin, tmax, active, rank=0, two_pass=False, split=False,
           any_hit=False):
    """A packet's frustum and rays for a walk (`_Setup`), its fallback rays, and whether
    a second walk must follow.

    ``rank`` 0 walks along the packet's commonest (dominant axis, sign) bin, ``rank`` 1
    along its second commonest. With ``two_pass`` a packet whose rays fill two bins is
    walked once per bin (the second bin's rays are not fallback rays of the first walk).
    With ``split`` too, a packet of one bin whose frustum would cover far more cells than
    its two halves' (`_halves`) is walked once per half, ``rank`` 1 the second half: the
    shadow rays of a tile across a silhouette go to two surfaces far apart, and one
    frustum spans the gap (Toys: 2% of its shadow packets took 53% of the iterations).
    Only a ``wide`` packet can be halved (its middle slice's box at least 4x the least
    one): the persistent loop runs the parts (`_walk_frame`, `_halves`, `_finish_setup`)
    itself and makes the halves only in a trip that loads a wide packet. ``any_hit`` (may
    be traced): see `trace_cgt`."""
    w = _walk_frame(grid, o, d, tmin, tmax, active, rank, two_pass, split)
    if two_pass and split:
        w = _halves(grid, w, rank)
    return _finish_setup(grid, w, tmin, tmax, rank, two_pass, any_hit)


def _walk_frame(grid, o, d, tmin, tmax, active, rank, two_pass, split):
    """`_setup`'s first part: the walk's bin and frame, its live rays and their frustum,
    as a dict."""
    res = jnp.asarray(grid.resolution, jnp.float32)
    o3, d3, og, dg, tin, tout, reach, kz, bin_ = _grid_rays(grid, o, d, tmin, tmax, active)
    # major axis and sign: the commonest (dominant world axis, sign) of the rays that
    # reach the grid (misses and the empty intervals of shadow rays that need no test
    # used to vote too, and sent the rays the packet does trace to the fallback: Toys'
    # shadow rays 11,168 such rays against 2,040).
    # A ray is tested in its own shear frame (kz = its dominant axis, as in the single-ray
    # methods) or not at all: in another frame the shear (up to SLOPE_MAX) magnifies the
    # edge functions' rounding along some edges by |d| / |d_K|, which the edge-on rule and
    # the tests' tolerances are not made for. The rays of the second commonest bin are
    # walked by a second pass of the packet (``two_pass``), in their own frame too.
    first, second, second_votes = _ranked_bin(bin_, reach)
    one_bin = second_votes == 0
    split = two_pass and split
    best_bin = jnp.where((rank == 0) | (split & one_bin), first, second)
    K = best_bin // 2
    sgn = jnp.where(best_bin % 2 == 1, -1.0, 1.0)
    U = jnp.where(K == 0, 1, 0)
    V = jnp.where(K == 2, 1, 2)
    dk = pick_xyz(dg, K) * sgn
    su = pick_xyz(dg, U) / jnp.where(dk > 0, dk, 1.0)
    sv = pick_xyz(dg, V) / jnp.where(dk > 0, dk, 1.0)
    ok = ((kz == K) & (dk > 0) & (jnp.abs(su) <= SLOPE_MAX) & (jnp.abs(sv) <= SLOPE_MAX))
    live = reach & ok
    f = _frustum(og, dg, tin, tout, live, K, U, V, sgn, res)
    cells, area = _frustum_cells(f, res, U, V)
    wide = split & one_bin & (area >= 4.0 * jnp.minimum(res[U], 2.0) * jnp.minimum(res[V], 2.0))
    return dict(o3=o3, d3=d3, og=og, dg=dg, tin=tin, tout=tout, reach=reach, bin_=bin_,
                one_bin=one_bin, best_bin=best_bin, other=jnp.where(rank == 0, second, first),
                K=K, U=U, V=V, sgn=sgn, su=su, sv=sv, ok=ok, live=live, f=f, cells=cells,
                wide=wide, halve=jnp.bool_(False))


def _finish_setup(grid, w, tmin, tmax, rank, two_pass, any_hit=False):
    """`_setup`'s last part, on the dict of `_walk_frame` (or `_halves`)."""
    n = jnp.asarray(grid.resolution, jnp.int32)
    stride = jnp.asarray([1, grid.resolution[0], grid.resolution[0] * grid.resolution[1]],
                         jnp.int32)
    f, live, halve, bin_, K = w["f"], w["live"], w["halve"], w["bin_"], w["K"]
    two_bins = two_pass & (rank == 0) & ~w["one_bin"]
    again = two_bins | ((rank == 0) & halve)                # a second walk will follow
    if two_pass:      # the other walk's rays: the second bin's in the first, the rest
        mine = jnp.where(rank == 0, ~two_bins | (bin_ != w["other"]),
                         (bin_ == w["best_bin"]) & ~halve)
    else:
        mine = True
    fallback = w["reach"] & ~w["ok"] & mine
    kin, kout = f["kin"], f["kout"]
    j_first, j_last, box, foot = f["j_first"], f["j_last"], f["box"], f["foot"]
    # an incoherent packet (rays spread over many directions) has a frustum that covers far
    # more cells than its rays pass through: trace its rays one by one instead
    ray_cells = jnp.sum(jnp.where(live, (jnp.abs(kout - kin) + 1.0)
                                  * (1.0 + jnp.abs(w["su"]) + jnp.abs(w["sv"])), 0.0))
    coherent = w["cells"] <= INCOHERENT * ray_cells
    fallback = fallback | (live & ~coherent)
    live = live & coherent
    j_last = jnp.where(coherent, j_last, -1.0)
    # every ray in the packet's shear frame (kz = K; the others are not traced here)
    perm = jnp.stack([(K + 1) % 3, (K + 2) % 3, K])
    d_p = [pick_xyz(w["d3"], perm[i])[None] for i in range(3)]
    o_p = [pick_xyz(w["o3"], perm[i])[None] for i in range(3)]
    sh = [d_p[0] / d_p[2], d_p[1] / d_p[2], 1.0 / d_p[2]]
    # rays on the minor axis: (T, R) pair arrays vectorise ~2x better than (R, T) on XLA:CPU
    setup = _Setup(o_p=o_p, sh=sh, d_p=ray_dir(d_p), perm=perm, tmin=tmin, tmax=tmax,
                   live=live, tin=f["tin"], tout=f["tout"], kin=kin, inv_dk=f["inv_dk"],
                   K=K, U=w["U"], V=w["V"], sgn=w["sgn"], j_first=j_first.astype(jnp.int32),
                   j_last=j_last.astype(jnp.int32), box=box, foot=foot, n=n, stride=stride,
                   og=w["og"], dg=w["dg"], any_hit=jnp.asarray(any_hit, bool))
    return setup, fallback, again


def _frustum(og, dg, tin, tout, live, K, U, V, sgn, res):
    """The slices and the incremental overlap box of the ``live`` rays' segments
    ``[tin, tout]`` through the grid ``[0, res]`` (grid coordinates as 3 per-axis arrays,
    axes K, U, V)."""
    dk = pick_xyz(dg, K) * sgn
    su = pick_xyz(dg, U) / jnp.where(dk > 0, dk, 1.0)
    sv = pick_xyz(dg, V) / jnp.where(dk > 0, dk, 1.0)
    nK = res[K]
    kc = lambda p: jnp.where(sgn > 0, p, nK - p)                     # noqa: E731
    tin_s = jnp.where(live, tin, 0.0)
    tout_s = jnp.where(live, tout, 0.0)
    at = lambda t, k: pick_xyz(og, k) + t * pick_xyz(dg, k)          # noqa: E731
    kin, kout = kc(at(tin_s, K)), kc(at(tout_s, K))
    uin, uout, vin, vout = at(tin_s, U), at(tout_s, U), at(tin_s, V), at(tout_s, V)
    k_lo, k_hi = _extremes(live, [kin], [kout])
    j_first = jnp.clip(jnp.floor(k_lo[0] - CELL_EPS), 0, nK - 1)
    j_last = jnp.clip(jnp.floor(k_hi[0] + CELL_EPS), 0, nK - 1)
    j_last = jnp.where(jnp.any(live), j_last, -1.0)
    au = uin + (j_first - kin) * su               # u on the plane k = j_first
    av = vin + (j_first - kin) * sv
    lo, hi = _extremes(live, [au, su, av, sv, jnp.minimum(uin, uout), jnp.minimum(vin, vout)],
                       [au, su, av, sv, jnp.maximum(uin, uout), jnp.maximum(vin, vout)])
    box = jnp.stack([lo[0], hi[0], lo[1], hi[1], lo[2], hi[2], lo[3], hi[3]])
    foot = jnp.stack([lo[4], hi[4], lo[5], hi[5]])
    return {"tin": tin_s, "tout": tout_s, "kin": kin, "kout": kout, "j_first": j_first,
            "j_last": j_last, "box": box, "foot": foot, "inv_dk": 1.0 / jnp.where(live, dk, 1.0)}


def _extremes(live, lows, highs):
    """The minima of ``lows`` and maxima of ``highs`` over the ``live`` entries (last
    axis), in one variadic reduction: XLA:CPU fuses no select into a reduction, so each
    masked ``jnp.min`` writes its masked copy and runs a kernel of its own."""
    big = jnp.float32(3e38)
    ops = [jnp.where(live, x, big) for x in lows] + [jnp.where(live, x, -big) for x in highs]
    m = len(lows)

    def pick(a, b):
        return tuple([jnp.minimum(x, y) for x, y in zip(a[:m], b[:m])]
                     + [jnp.maximum(x, y) for x, y in zip(a[m:], b[m:])])
    out = lax.reduce(ops, [big] * m + [-big] * len(highs), pick, (ops[0].ndim - 1,))
    return list(out[:m]), list(out[m:])


def _frustum_cells(f, res, U, V):
    """About how many cells a `_frustum` covers, and its middle slice's box: the slices
    times the box (at least one cell a side, at most the grid)."""
    box, foot = f["box"], f["foot"]
    span = jnp.maximum(f["j_last"] - f["j_first"] + 1.0, 0.0)
    mid = 0.5 * jnp.maximum(span - 1.0, 0.0)
    width = lambda lo_, hi_, slo, shi, flo, fhi, m: jnp.clip(          # noqa: E731
        jnp.minimum(fhi, hi_ + mid * shi) - jnp.maximum(flo, lo_ + mid * slo) + 2.0, 1.0, m)
    area = (width(box[0], box[1], box[2], box[3], foot[0], foot[1], res[U])
            * width(box[4], box[5], box[6], box[7], foot[2], foot[3], res[V]))
    return span * area, area


#: a wide packet (see `_setup`) is walked as two halves when their frusta cover fewer than
#: this share of the cells of the whole packet's (shadow rays, 1024x1024: Fairy 159.5K
#: iterations and 561-617 ms at 0.75, 164.7K and 593-630 ms at 0.5, 158.9K at 0.9)
SPLIT = 0.75


def _halves(grid, w, rank):
    """`_setup`'s split of a wide packet: the dict of `_walk_frame` with the frustum, live
    rays and cells of walk ``rank``'s half where halving pays (`SPLIT`). The halves part
    the live rays at the middle of their wider slope range (the same in both walks)."""
    res = jnp.asarray(grid.resolution, jnp.float32)
    live, su, sv, U, V = w["live"], w["su"], w["sv"], w["U"], w["V"]
    (u_lo, v_lo), (u_hi, v_hi) = _extremes(live, [su, sv], [su, sv])
    wider_u = u_hi - u_lo >= v_hi - v_lo
    s = jnp.where(wider_u, su, sv)
    low = s <= 0.5 * (jnp.where(wider_u, u_lo, v_lo) + jnp.where(wider_u, u_hi, v_hi))
    # both halves in one batch: a set-up's cost follows its operations more than their width
    f2 = jax.vmap(lambda m: _frustum(w["og"], w["dg"], w["tin"], w["tout"], m, w["K"], U, V,
                                     w["sgn"], res))(jnp.stack([live & low, live & ~low]))
    c2 = jax.vmap(lambda f: _frustum_cells(f, res, U, V)[0])(f2)
    halve = w["wide"] & (c2[0] + c2[1] < SPLIT * w["cells"])
    pick = lambda x, c: jnp.where(halve, jnp.where(rank == 0, x[0], x[1]), c)  # noqa: E731
    mine = jnp.where(rank == 0, low, ~low)
    return w | dict(f=jax.tree.map(pick, f2, w["f"]), live=jnp.where(halve, live & mine, live),
                    halve=halve, cells=pick(c2, w["cells"]))


def _slice_spans(s: _Setup, j):
    """Float overlap boxes ``(u0, u1, v0, v1)`` of slices ``j (S,)``, padded."""
    dk = (j - s.j_first).astype(jnp.float32)
    b, f = s.box, s.foot
    eps = CELL_EPS
    u0 = jnp.maximum(b[0] + dk * b[2] + jnp.minimum(b[2], 0.0), f[0]) - eps
    u1 = jnp.minimum(b[1] + dk * b[3] + jnp.maximum(b[3], 0.0), f[1]) + eps
    v0 = jnp.maximum(b[4] + dk * b[6] + jnp.minimum(b[6], 0.0), f[2]) - eps
    v1 = jnp.minimum(b[5] + dk * b[7] + jnp.maximum(b[7], 0.0), f[3]) + eps
    return u0, u1, v0, v1


def _slice_boxes(s: _Setup, j):
    """Integer overlap boxes ``(u0, u1, v0, v1)`` of slices ``j (S,)`` (inclusive)."""
    u0, u1, v0, v1 = _slice_spans(s, j)
    nu, nv = s.n[s.U], s.n[s.V]
    fl = lambda x, m: jnp.clip(jnp.floor(x), -1, m.astype(x.dtype)).astype(jnp.int32)
    u0, u1 = jnp.maximum(fl(u0, nu), 0), jnp.minimum(fl(u1, nu), nu - 1)
    v0, v1 = jnp.maximum(fl(v0, nv), 0), jnp.minimum(fl(v1, nv), nv - 1)
    return u0, u1, v0, v1


class _State(NamedTuple):
    j: jax.Array        # cursor slice (mirrored index)
    g: jax.Array        # cursor segment within the slice
    r: jax.Array        # cursor reference offset within the segment
    mail: jax.Array     # (M,) mailbox: tested ids, each at entry id & (M - 1)
    best: tuple         # (t (R,), prim (R,))
    done: jax.Array     # () bool
    stats: jax.Array    # (len(STAT_NAMES),) int32 (shape (0,) when stats are off)


def _packet_finished(s: _Setup, best, j):
    """Packet done: cursor past the last slice, or every live ray hit before slice ``j``
    (any hit at all with ``s.any_hit``)."""
    t_enter = s.tin + ((j.astype(jnp.float32) - CELL_EPS) - s.kin) * s.inv_dk
    ray_done = jnp.where(s.any_hit, best[0] < jnp.inf, best[0] <= t_enter)
    return (j > s.j_last) | jnp.all(ray_done | ~s.live)


class _Window(NamedTuple):
    """The cell runs (segments) one fetch can see, from the cursor on."""
    sw: jax.Array       # (W + 1,) slice offset of each window position (S: past the window)
    gw: jax.Array       # (W + 1,) segment index within its slice
    in_win: jax.Array   # (W + 1,) bool
    ncell: jax.Array    # (W + 1,) cells per segment
    rs: jax.Array       # (W,) first reference of each segment (the cursor's offset applied)
    seg_len: jax.Array  # (W,) references per segment
    pinc: jax.Array     # (W,) inclusive prefix sum of seg_len
    pexc: jax.Array     # (W,) exclusive prefix sum


def _positions(avail, start, count: int):
    """Items with ``avail (S,)`` entries each (the first one's counted from ``start``)
    flattened into ``count`` positions: ``(item, entry, in_window)`` of each; positions
    past the items have ``item == S`` and entry 0."""
    S = avail.shape[0]
    cum = jnp.cumsum(avail)
    w = jnp.arange(count, dtype=jnp.int32)
    item = jnp.sum(cum[None, :] <= w[:, None], axis=1)
    inside = item < S
    ic = jnp.minimum(item, S - 1)
    entry = w - (cum[ic] - avail[ic]) + jnp.where(item == 0, start, 0)
    return item, jnp.where(inside, entry, 0), inside


def _window(grid, cfg: CGTConfig, s: _Setup, j, g, r, base=0) -> _Window:
    """Segments of slices ``j .. j+S-1`` inside the frustum, from the cursor ``(j, g, r)``
    on: a run of consecutive cells per row when U is the grid's fastest axis, else one
    cell each (cell ids offset by ``base``: a sub-grid's first leaf)."""
    S, W = cfg.lookahead, cfg.window
    contig = s.U == 0           # cells along U are adjacent in memory: one run per row
    nK = s.n[s.K]
    js = j + jnp.arange(S, dtype=jnp.int32)
    u0, u1, v0, v1 = _slice_boxes(s, js)
    nu = jnp.maximum(u1 - u0 + 1, 0)
    nv = jnp.maximum(v1 - v0 + 1, 0)
    nseg = jnp.where((js <= s.j_last) & (nu > 0) & (nv > 0), jnp.where(contig, nv, nu * nv), 0)
    avail = nseg - jnp.where(jnp.arange(S) == 0, g, 0)
    sw, gw, in_win = _positions(avail, g, W + 1)
    swc = jnp.minimum(sw, S - 1)
    # segment -> first/last cell
    nu_w = nu[swc]
    gv, gu = divmod_exact(gw, jnp.maximum(nu_w, 1))
    useg = jnp.where(contig, u0[swc], u0[swc] + gu)
    vseg = jnp.where(contig, v0[swc] + gw, v0[swc] + gv)
    kreal = jnp.where(s.sgn > 0, js[swc], nK - 1 - js[swc])
    first = base + kreal * s.stride[s.K] + useg * s.stride[s.U] + vseg * s.stride[s.V]
    last = first + jnp.where(contig, nu_w - 1, 0)
    seg_ok = in_win[:W]
    rs = jnp.where(seg_ok, grid.cell_start[jnp.where(in_win, first, 0)[:W]], 0)
    re = jnp.where(seg_ok, grid.cell_start[jnp.where(in_win, last + 1, 0)[:W]], 0)
    rs = rs + jnp.where(jnp.arange(W) == 0, r, 0)
    seg_len = jnp.maximum(re - rs, 0)
    pinc = jnp.cumsum(seg_len)
    return _Window(sw=sw, gw=gw, in_win=in_win, ncell=jnp.where(contig, nu_w, 1), rs=rs,
                   seg_len=seg_len, pinc=pinc, pexc=pinc - seg_len)


def _fetch(grid, cfg: CGTConfig, win: _Window):
    """The next ``C`` references of the window: ``(tri (C,), fetched (C,) bool)``."""
    C, W = cfg.fetch, cfg.window
    c = jnp.arange(C, dtype=jnp.int32)
    wc = jnp.minimum(jnp.sum(win.pinc[None, :] <= c[:, None], axis=1), W - 1)
    fetched = c < win.pinc[-1]
    ref = jnp.where(fetched, win.rs[wc] + c - win.pexc[wc], 0)
    return jnp.where(fetched, grid.tri_ids[ref], 0), fetched


def _cull(grid, cfg: CGTConfig, s: _Setup, best, tri, fetched, off=0.0, scale=1.0):
    """Frustum culling (Dmitriev et al. 2004): ``(C,)`` True for fetched triangles wholly
    outside one of the packet's ten planes (four slopes, four footprint sides, the packet's
    nearest entry and farthest useful exit along K), in the coordinates of ``s``: the
    grid's, or a sub-grid's (``(grid coordinates - off) * scale``, as its build has them)."""
    if not cfg.cull:
        return jnp.zeros(tri.shape, bool)
    nK = s.n[s.K]
    gt = ((grid.tris[tri] - grid.lo) * grid.inv_cell - off) * scale     # (C, 3, 3)
    kv = jnp.where(s.sgn > 0, gt[..., s.K], nK.astype(jnp.float32) - gt[..., s.K])
    uv, vv = gt[..., s.U], gt[..., s.V]
    dk = kv - s.j_first.astype(jnp.float32)
    b, f, e = s.box, s.foot, CELL_EPS
    t_far = jnp.where(s.any_hit, s.tout, jnp.minimum(best[0], s.tout))
    (k_near,), (k_far,) = _extremes(s.live, [s.kin], [s.kin + (t_far - s.tin) / s.inv_dk])
    outside = [uv < b[0] + dk * b[2] - e, uv > b[1] + dk * b[3] + e,
               vv < b[4] + dk * b[6] - e, vv > b[5] + dk * b[7] + e,
               uv < f[0] - e, uv > f[1] + e, vv < f[2] - e, vv > f[3] + e,
               kv < k_near - e, kv > k_far + e]
    # all three vertices outside one plane, as ands (not reductions over a minor axis of 3)
    out = functools.reduce(jnp.logical_or, [x[:, 0] & x[:, 1] & x[:, 2] for x in outside])
    return fetched & out


def _mailbox(cfg: CGTConfig, mail, tri, cand):
    """Mailboxing (Kirk & Arvo 1991): ``(C,)`` True for candidates this packet already
    tested or that repeat an earlier candidate of the same fetch. ``mail`` is a table of
    ``mailbox_size`` ids indexed by an id's low bits: a collision only forgets an entry (a
    triangle may be tested twice, never skipped). Repeats within the fetch are found by a
    scatter-min of positions per table entry. Measured 8-10% faster per frame than
    comparing the fetch with a list of recent ids and with itself (32 x 64 + 32 x 32
    comparisons per packet and iteration)."""
    if not cfg.mailbox:
        return jnp.zeros(tri.shape, bool)
    H = cfg.mailbox_size
    h = tri & (H - 1)
    seen = mail[h] == tri
    c = jnp.arange(tri.shape[0], dtype=jnp.int32)
    first = jnp.full((H,), tri.shape[0], jnp.int32).at[jnp.where(cand, h, H)].min(c, mode="drop")
    f = first[h]
    dup = (f < c) & (tri[jnp.minimum(f, tri.shape[0] - 1)] == tri)
    return cand & (seen | dup)


def _compact(cfg: CGTConfig, tri, cand, total):
    """The longest prefix of the fetch whose candidates fit the test buffer:
    ``(buf (T,) ids or -1, cut, used (C,) bool)``; the k-th slot takes the (k+1)-th
    candidate (compaction by comparison)."""
    C, T = cfg.fetch, cfg.test
    ccum = jnp.cumsum(cand.astype(jnp.int32))
    cut = jnp.minimum(jnp.sum(ccum <= T), total)
    used = jnp.arange(C, dtype=jnp.int32) < cut
    k = jnp.arange(T, dtype=jnp.int32)
    src = jnp.sum(ccum[None, :] < (k[:, None] + 1), axis=1)              # (T,)
    nsel = jnp.minimum(ccum[-1], T)
    buf = jnp.where((k < nsel) & (src < cut), tri[jnp.minimum(src, C - 1)], -1)
    return buf, cut, used


def _test(grid, cfg: CGTConfig, s: _Setup, best, buf):
    """The packet-wide ray/triangle test of the buffer, merged into ``best``."""
    bvalid = buf >= 0
    bid = jnp.maximum(buf, 0)
    t_hi = jnp.where(s.any_hit, s.tmax, jnp.minimum(s.tmax, best[0]))
    tri_p = split_tris(permute_xyz(grid.tris[bid], s.perm)[:, None])   # [vertex][coord] (T, 1)
    n_p = frame_normals(grid.normals[bid], s.perm)
    t, _, _ = intersect_canonical(s.o_p, s.sh, s.tmin[None], t_hi[None], tri_p, s.d_p,
                                  [x[:, None] for x in n_p])              # (T, R)
    t = jnp.where(bvalid[:, None] & s.live[None], t, jnp.inf)
    return merge(*best, *closest(t, bid[:, None], axis=0))


def _advance(cfg: CGTConfig, j, r, win: _Window, cut):
    """The cursor ``(j, g, r)`` past the consumed references, and the first unfinished
    window position."""
    S, W = cfg.lookahead, cfg.window
    wstar = jnp.sum(win.pinc <= cut)                              # first unfinished segment
    wsel = jnp.minimum(wstar, W)
    off = cut - jnp.where(wstar < W, win.pexc[jnp.minimum(wstar, W - 1)], win.pinc[-1])
    r_new = jnp.where(wstar == 0, r, 0) + off
    r_new = jnp.where(wstar < W, r_new, 0)
    j_new = jnp.where(win.in_win[wsel], j + win.sw[wsel], j + S)
    g_new = jnp.where(win.in_win[wsel], win.gw[wsel], 0)
    return j_new, g_new, r_new, wstar


def _walk(grid, cfg: CGTConfig, s: _Setup, rays: _Setup, mail, best, j, g, r, base=0,
          off=0.0, scale=1.0):
    """One window of a walk through a grid's or a sub-grid's cells (frustum ``s``, cell
    ids from ``base``, coordinates ``(grid coordinates - off) * scale``): window, fetch,
    cull, mailbox, compact, test against the packet's ``rays``, advance. The cursor only
    moves past references it consumed, so none is dropped. Returns ``(best, mail, (j, g,
    r), counts)``, ``counts`` the stat increments after the first two (None without stats)."""
    M, W = cfg.mailbox_size, cfg.window
    win = _window(grid, cfg, s, j, g, r, base)
    tri, fetched = _fetch(grid, cfg, win)
    culled = _cull(grid, cfg, s, best, tri, fetched, off, scale)
    mailboxed = _mailbox(cfg, mail, tri, fetched & ~culled)
    cand = fetched & ~culled & ~mailboxed
    buf, cut, used = _compact(cfg, tri, cand, win.pinc[-1])
    if cfg.mailbox:
        mail = mail.at[jnp.where(buf >= 0, buf & (M - 1), M)].set(buf, mode="drop")
    best = _test(grid, cfg, rays, best, buf)
    j, g, r, wstar = _advance(cfg, j, r, win, cut)
    counts = None
    if cfg.stats:
        i32 = lambda x: jnp.sum(x).astype(jnp.int32)             # noqa: E731
        ntest = i32(cand & used)
        seen = win.in_win[:W] & (jnp.arange(W) < wstar)
        counts = jnp.stack([i32(jnp.where(seen, win.ncell[:W], 0)), cut,
                            i32(culled & used), i32(mailboxed & used), ntest,
                            ntest * i32(rays.live)])
    return best, mail, (j, g, r), counts


def _count(cfg: CGTConfig, stats, slices, counts):
    """``stats`` plus one iteration that advanced ``slices`` slices (see `STAT_NAMES`)."""
    if not cfg.stats:
        return stats
    return stats + jnp.concatenate([jnp.stack([jnp.int32(1), slices]), counts,
                                    jnp.zeros((1,), jnp.int32)])


def _step(grid, cfg: CGTConfig, s: _Setup, st: _State) -> _State:
    """One loop iteration of a packet: one window of its walk (`_walk`)."""
    best, mail, (j, g, r), counts = _walk(grid, cfg, s, s, st.mail, st.best, st.j, st.g, st.r)
    done = _packet_finished(s, best, j)
    return _State(j=j, g=g, r=r, mail=mail, best=best, done=done,
                  stats=_count(cfg, st.stats, j - st.j, counts))


# ---- two-level grids -------------------------------------------------------------------
# The packet walks the top level slice by slice as above, one top cell at a time; in an
# occupied top cell it walks that cell's sub-grid with the same machinery (slices, box,
# window, culling, mailboxing), using the frustum of only the rays that cross the cell,
# until every such ray hit before the current sub-slice (or left the cell). Empty top
# cells cost nothing: the scan passes over up to ``top_window`` of them in one iteration.

class _Sub(NamedTuple):
    """The frustum of the rays that cross one top cell, in its sub-grid's coordinates."""
    tin: jax.Array      # (R,)
    tout: jax.Array
    kin: jax.Array
    inv_dk: jax.Array
    live: jax.Array
    j_first: jax.Array  # () sub-slices; j_last -1: nothing to walk
    j_last: jax.Array
    box: jax.Array
    foot: jax.Array
    n: jax.Array        # (3,) int32 sub-grid resolution
    stride: jax.Array   # (3,) int32 leaf strides
    off: jax.Array      # (3,) where the sub-grid lies: leaf coordinates are
    scale: jax.Array    # (3,)   (grid coordinates - off) * scale
    base: jax.Array     # () int32 its first leaf


class _State2(NamedTuple):
    j: jax.Array        # top cursor: the top cell being walked, or the next one to look at
    g: jax.Array
    in_sub: jax.Array   # () bool: walking the sub-grid of top cell (j, g)
    sub: _Sub
    sj: jax.Array       # sub-grid cursor
    sg: jax.Array
    sr: jax.Array
    mail: jax.Array
    best: tuple
    done: jax.Array
    stats: jax.Array


def _sub_frustum(grid, s: _Setup, top, best) -> _Sub:
    m = grid.sub_res[top]
    mf = m.astype(jnp.float32)
    off, scale = grid.sub_off[top], grid.sub_scale[top]
    og = [(s.og[i] - off[i]) * scale[i] for i in range(3)]   # as the build computes leaves
    dg = [s.dg[i] * scale[i] for i in range(3)]
    tin, tout, inside = clip_axes(og, dg, s.tmin, s.tmax, [mf[i] for i in range(3)])
    open_ = jnp.where(s.any_hit, best[0] == jnp.inf, best[0] > tin)   # may still get closer
    live = s.live & inside & open_ & (m[0] > 0)
    f = _frustum(og, dg, tin, tout, live, s.K, s.U, s.V, s.sgn, mf)
    return _Sub(tin=f["tin"], tout=f["tout"], kin=f["kin"], inv_dk=f["inv_dk"], live=live,
                j_first=f["j_first"].astype(jnp.int32), j_last=f["j_last"].astype(jnp.int32),
                box=f["box"], foot=f["foot"], n=m, stride=jnp.stack([1, m[0], m[0] * m[1]]),
                off=off, scale=scale, base=grid.sub_base[top])


def _sub_setup(s: _Setup, sub: _Sub) -> _Setup:
    return s._replace(tin=sub.tin, tout=sub.tout, kin=sub.kin, inv_dk=sub.inv_dk,
                      live=sub.live, j_first=sub.j_first, j_last=sub.j_last, box=sub.box,
                      foot=sub.foot, n=sub.n, stride=sub.stride)


def _top_scan(grid, cfg: CGTConfig, s: _Setup, j, g):
    """The first top cell from the cursor ``(j, g)`` on, among the next ``top_window`` (over
    at most ``top_lookahead`` slices), whose contents the packet's frustum reaches: ``(j,
    g, found, cell id)``; not found: the cursor past them. Empty cells, and cells whose
    contents lie outside the frustum's box in their slice, are passed over. Narrower than
    a sub-grid's window: a scan costs what its width costs, and a narrow one adds few
    trips (the cluster 486 -> 435 ms at 8 cells over 8 slices instead of 32 over 16)."""
    S, W = cfg.top_lookahead, cfg.top_window
    nK = s.n[s.K]
    js = j + jnp.arange(S, dtype=jnp.int32)
    u0, u1, v0, v1 = _slice_boxes(s, js)
    nu = jnp.maximum(u1 - u0 + 1, 0)
    nv = jnp.maximum(v1 - v0 + 1, 0)
    ntop = jnp.where((js <= s.j_last) & (nu > 0) & (nv > 0), nu * nv, 0)
    avail = jnp.maximum(ntop - jnp.where(jnp.arange(S) == 0, g, 0), 0)
    sw, gw, in_win = _positions(avail, g, W + 1)
    swc = jnp.minimum(sw, S - 1)
    nu_w = jnp.maximum(nu[swc], 1)
    gv, gu = divmod_exact(gw, nu_w)
    uc, vc = u0[swc] + gu, v0[swc] + gv
    kreal = jnp.where(s.sgn > 0, js[swc], nK - 1 - js[swc])
    top = jnp.where(in_win, kreal * s.stride[s.K] + uc * s.stride[s.U] + vc * s.stride[s.V], 0)
    # the frustum's box in the cell's slice must overlap the bounds of the cell's contents
    t = top[:W]
    blo = grid.sub_off[t]
    bhi = blo + jnp.maximum(grid.sub_res[t], 1).astype(jnp.float32) / grid.sub_scale[t]
    fu0, fu1, fv0, fv1 = (x[swc[:W]] for x in _slice_spans(s, js))
    pick = lambda b, a: jnp.take(b, a, axis=1)                   # noqa: E731
    occupied = (in_win[:W] & (grid.sub_res[t, 0] > 0)
                & (pick(bhi, s.U) >= fu0) & (pick(blo, s.U) <= fu1)
                & (pick(bhi, s.V) >= fv0) & (pick(blo, s.V) <= fv1))
    found = jnp.any(occupied)
    p = jnp.where(found, jnp.argmax(occupied), W)
    return jnp.where(in_win[p], j + sw[p], j + S), gw[p], found, top[p]


def _step2(grid, cfg: CGTConfig, s: _Setup, st: _State2) -> _State2:
    """One iteration over a two-level grid: a window of the current top cell's sub-grid
    (`_walk`); when that walk is over, the scan to the next occupied top cell and its
    frustum."""
    # outside a sub-grid nothing is walked (the slot's sub may be a finished walk's)
    ss = _sub_setup(s, st.sub._replace(j_last=jnp.where(st.in_sub, st.sub.j_last, -1)))
    best, mail, (sj, sg, sr), counts = _walk(grid, cfg, ss, s, st.mail, st.best, st.sj,
                                             st.sg, st.sr, st.sub.base, st.sub.off,
                                             st.sub.scale)
    sub_done = _packet_finished(ss, best, sj)
    scan = ~st.in_sub | sub_done
    tj, tg, found, top = _top_scan(grid, cfg, s, st.j,
                                   st.g + (st.in_sub & sub_done).astype(jnp.int32))
    nsub = _sub_frustum(grid, s, top, best)
    keep = lambda a, b: jnp.where(scan, a, b)                    # noqa: E731
    sub = jax.tree.map(keep, nsub, st.sub)
    j, g = keep(tj, st.j), keep(tg, st.g)
    done = _packet_finished(s, best, j)
    return _State2(j=j, g=g, in_sub=keep(found, st.in_sub), sub=sub, sj=keep(sub.j_first, sj),
                   sg=keep(0, sg), sr=keep(0, sr), mail=mail, best=best, done=done,
                   stats=_count(cfg, st.stats, j - st.j, counts))


def _init_state2(grid, cfg: CGTConfig, s: _Setup, R: int) -> _State2:
    st = _init_state(cfg, s, R)
    empty = _sub_frustum(grid, s._replace(live=jnp.zeros_like(s.live)), jnp.int32(0),
                         st.best)
    return _State2(j=st.j, g=st.g, in_sub=jnp.bool_(False), sub=empty, sj=jnp.int32(0),
                   sg=jnp.int32(0), sr=jnp.int32(0), mail=st.mail, best=st.best,
                   done=st.done, stats=st.stats)


def _loop(grid, cfg: CGTConfig):
    """``(init, step, load)`` of the packet loop over ``grid``'s structure; ``load(pick,
    new, old)`` selects new walks' states into slots (``pick(new_leaf, old_leaf)``)."""
    if grid.levels == 1:
        return ((lambda s, R: _init_state(cfg, s, R)), (lambda s, st: _step(grid, cfg, s, st)),
                lambda pick, new, old: jax.tree.map(pick, new, old))
    return ((lambda s, R: _init_state2(grid, cfg, s, R)),
            (lambda s, st: _step2(grid, cfg, s, st)), _load_state2)


def _load_state2(pick, new, old):
    """A two-level slot's sub-grid frustum is left as it is: a new walk reads it only once
    it has scanned into a sub-grid (`_step2` walks it only ``in_sub``)."""
    keep = jax.tree.map(pick, new._replace(sub=None), old._replace(sub=None))
    return keep._replace(sub=old.sub)


def _init_state(cfg: CGTConfig, s: _Setup, R: int) -> _State:
    nstat = len(STAT_NAMES) if cfg.stats else 0
    best = (jnp.full((R,), jnp.inf), jnp.full((R,), -1, jnp.int32))
    return _State(j=s.j_first, g=jnp.int32(0), r=jnp.int32(0),
                  mail=jnp.full((cfg.mailbox_size,), -1, jnp.int32), best=best,
                  done=_packet_finished(s, best, s.j_first),
                  stats=jnp.zeros((nstat,), jnp.int32))


def _trace_packet(grid, cfg: CGTConfig, any_hit, o, d, tmin, tmax, active):
    s, fallback, _ = _setup(grid, o, d, tmin, tmax, active, any_hit=any_hit)
    init, step, _ = _loop(grid, cfg)
    st = lax.while_loop(lambda st: ~st.done, lambda st: step(s, st), init(s, o.shape[0]))
    return st.best, fallback, st.stats


def _touches_grid(grid, o, d, tmin, tmax, active):
    """``(Np,)`` True for packets with an active ray whose segment meets the grid's box:
    the others have nothing to trace (no live ray, no fallback ray)."""
    *_, reach, _, _ = _grid_rays(grid, o, d, tmin, tmax, active)
    return jnp.any(reach, axis=-1)


def _trace_persistent(grid, cfg: CGTConfig, o, d, tmin, tmax, active, scale=None,
                      any_hit=False):
    """All packets ``(Np, R, ...)`` through ``cfg.batch`` slots of one while-loop: when a
    slot's walk finishes, its results are written out and the next walk is loaded, so the
    vmapped lanes stay busy (a plain vmapped loop idles until its slowest packet).
    Packets whose rays all miss the grid are retired before the loop: they never take a
    slot (a camera frame's background packets). With ``cfg.two_pass`` a packet whose rays
    fill two (dominant axis, sign) bins, where it straddles a change of axis, is walked
    once per bin, each ray in its own frame, and only a third bin's rays are left to the
    DDA (Marbles' shadow rays: 6,374 fallback rays, about 6 us each in the DDA, became
    791 more packet iterations: 228 -> 200 ms on one device). A first walk's set-up
    queues the second walk, so second walks run after every first walk was loaded; the
    walks of one packet write disjoint rays (the others are ``(inf, -1)``), merged by a
    scatter-min of ``t`` and a scatter-max of ``prim``. At most ``cfg.refill`` slots are
    loaded per iteration (a set-up costs about as much as a step; the others wait one).

    On a device with several cores (JAX's default of one CPU device) a trip of the loop
    runs about 450 small kernels that XLA splits over its threads, which pays when they are
    wide: 128 slots ran 1M camera rays 1.24-1.38x faster than 32 (one device, 2 cores). It
    pays only while the slots are full: once the queues are empty, the walks still in
    flight (at most ``cfg.drain``) are gathered into that many slots and finished by a loop
    of their own, so the longest walks (Ben: 354 iterations against 5 on average) do not
    keep every slot stepping; without that drain 256 slots ran Hand no faster than 32. With
    one core per device neither pays (`slot_widths`). ``scale (Np, R)``, ``any_hit``: see
    `trace_cgt`."""
    Np, R = o.shape[0], o.shape[1]
    S = min(cfg.batch, Np)
    F = min(cfg.refill, S)
    D = min(cfg.drain, S)
    nstat = len(STAT_NAMES) if cfg.stats else 0
    two = cfg.two_pass
    frame = jax.vmap(functools.partial(_walk_frame, grid, two_pass=two, split=cfg.split))
    finish = jax.vmap(functools.partial(_finish_setup, grid, two_pass=two, any_hit=any_hit))

    def setup(o, d, tmin, tmax, active, rank):
        """The set-ups of a load's walks (`_setup`), halves made only where one of them is
        wide: made in every set-up they cost 23 of 74 ms on Toys' primary rays."""
        w = frame(o, d, tmin, tmax, active, rank)
        if two and cfg.split:
            w = lax.cond(jnp.any(w["wide"]), jax.vmap(functools.partial(_halves, grid)),
                         lambda w, rank: w, w, rank)
        return finish(w, tmin, tmax, rank)
    init1, step1, load_walks = _loop(grid, cfg)
    init = jax.vmap(lambda s: init1(s, R))
    step = jax.vmap(step1)
    touch = _touches_grid(grid, *scale_rays(o, d, tmin, tmax, scale), active)
    queue = jnp.nonzero(touch, size=Np, fill_value=0)[0].astype(jnp.int32)
    nq = jnp.sum(touch.astype(jnp.int32))

    def load(first, count, queue2, n2):
        """Set-ups of walks ``first .. first+count-1`` (``count`` static): queue positions
        below ``nq`` are first walks, the next ``n2`` second walks of ``queue2``. Returns
        the set-ups, their fallback rays and states, their entries (packet + Np * rank,
        ``2 Np`` past the queues) and which want a second walk."""
        pos = first + jnp.arange(count, dtype=jnp.int32)
        first_walk = pos < nq
        ok = first_walk | (pos < nq + n2)
        q = jnp.where(first_walk, queue[jnp.minimum(pos, Np - 1)],
                      queue2[jnp.clip(pos - nq, 0, Np - 1)])
        rank = jnp.where(first_walk, 0, 1)
        rays = scale_rays(o[q], d[q], tmin[q], tmax[q], None if scale is None else scale[q])
        s, fb, again = setup(*rays, active[q] & ok[:, None], rank)
        return s, fb, init(s), jnp.where(ok, q + Np * rank, 2 * Np), again & ok

    def queue_again(queue2, n2, e, again):
        """``queue2`` with the packets of entries ``e`` that want a second walk appended."""
        pos = n2 + jnp.cumsum(again.astype(jnp.int32)) - 1
        queue2 = queue2.at[jnp.where(again, pos, Np)].set(e % Np, mode="drop")
        return queue2, n2 + jnp.sum(again.astype(jnp.int32))

    def packet(e):
        return jnp.where(e < 2 * Np, e % Np, Np)                  # Np: dropped

    queue2, n2 = jnp.zeros((Np,), jnp.int32), jnp.int32(0)
    # the loop starts with every slot free and fills them by its refills: a load before
    # the loop would be a second copy of the set-up's code (a fifth of the traversal's
    # compile time), for one trip
    s0, st0 = zeros_of(lambda *a: load(a[0], S, *a[1:])[0:3:2], jnp.int32(0), queue2, n2)
    out_t = jnp.full((Np, R), jnp.inf)
    out_p = jnp.full((Np, R), -1, jnp.int32)
    out_fb = jnp.zeros((Np, R), bool)
    out_st = jnp.zeros((Np, nstat), jnp.int32)

    def retire(pid, s, st, outs):
        """One step of every slot; the walks that finished written out and their slots
        freed (``pid`` -1)."""
        out_t, out_p, out_st = outs
        st = step(s, st)
        fin = st.done & (pid >= 0)
        tgt = jnp.where(fin, pid % Np, Np)
        # a walk's rays not its own are (inf, -1): the walks of a packet merge (with one
        # walk a packet, the same as setting its row)
        out_t = out_t.at[tgt].min(st.best[0], mode="drop")
        out_p = out_p.at[tgt].max(st.best[1], mode="drop")
        out_st = out_st.at[tgt].add(st.stats, mode="drop")
        return jnp.where(fin, -1, pid), st, (out_t, out_p, out_st)

    def refill(pid, nxt, s, st, out_fb, queue2, n2):
        """The next walks of the queues into the first F free slots, in slot order."""
        free = pid < 0
        rank = jnp.cumsum(free.astype(jnp.int32)) - 1
        ns, nfb, nst, npk, again = load(nxt, F, queue2, n2)
        take = free & (rank < F)
        take = take & (npk[jnp.clip(rank, 0, F - 1)] < 2 * Np)
        ntake = jnp.sum(take.astype(jnp.int32))
        taken = jnp.arange(F) < ntake
        out_fb = out_fb.at[jnp.where(taken, packet(npk), Np)].max(nfb, mode="drop")
        queue2, n2 = queue_again(queue2, n2, npk, again & taken)
        r = jnp.clip(rank, 0, F - 1)
        pick = lambda a, b: jnp.where(take.reshape((-1,) + (1,) * (b.ndim - 1)), a[r], b)
        s = jax.tree.map(pick, ns, s)
        st = load_walks(pick, nst, st)
        pid = jnp.where(take, npk[r], pid)
        return pid, nxt + ntake, s, st, out_fb, queue2, n2

    def queued(c):
        return c[1] < nq + c[-1]

    def body(c):
        pid, nxt, s, st, outs, out_fb, queue2, n2 = c
        pid, nxt, s, st, out_fb, queue2, n2 = refill(pid, nxt, s, st, out_fb, queue2, n2)
        pid, st, outs = retire(pid, s, st, outs)
        return pid, nxt, s, st, outs, out_fb, queue2, n2

    def cond(c):
        # the walks still in flight once the queues are empty go on in D slots (below)
        return queued(c) | (jnp.sum((c[0] >= 0).astype(jnp.int32)) > (D if D < S else 0))

    c = (jnp.full((S,), -1, jnp.int32), jnp.int32(0), s0, st0, (out_t, out_p, out_st),
         out_fb, queue2, n2)
    pid, _, s, st, outs, out_fb, _, _ = lax.while_loop(cond, body, c)
    if D < S:
        # the last walks (at most D) gathered into D slots: a trip costs about its slots,
        # and the longest walks would otherwise keep all S stepping
        keep = jnp.nonzero(pid >= 0, size=D, fill_value=0)[0]
        pid = jnp.where(jnp.arange(D) < jnp.sum((pid >= 0).astype(jnp.int32)), pid[keep], -1)
        s, st = jax.tree.map(lambda a: a[keep], (s, st))

        def drain_step(c):
            return retire(c[0], s, c[1], c[2])
        _, _, outs = lax.while_loop(lambda c: jnp.any(c[0] >= 0), drain_step, (pid, st, outs))
    out_t, out_p, out_st = outs
    return (out_t, out_p), out_fb, out_st


#: ``(slots, refills, drain slots)`` of the persistent loop on a device with one core
#: (`runtime.configure_host_devices`: one XLA device per core) and on a device with several
#: (one XLA device for the whole host, JAX's default). A trip of the loop runs about 450
#: small kernels; on a device with several cores XLA splits them over its threads, and that
#: pays only for wide ones. Hand, Ben, Marbles, Toasters, Horse, Buddha and the cluster on
#: a 2-core host, 1024x1024: one device 1.24-1.38x faster with 128 slots (and the drain)
#: than with 32; two devices within noise of 32 with 64-256 slots, with or without it
SLOTS_ONE_CORE = (32, 16, 32)
SLOTS_SEVERAL_CORES = (128, 64, 16)


def slot_widths(cfg: CGTConfig, cores_per_device: int | None = None):
    """``(batch, refill, drain)`` of ``cfg``, its None fields chosen by the host cores each
    XLA CPU device has to itself (`SLOTS_ONE_CORE`, `SLOTS_SEVERAL_CORES`)."""
    if cores_per_device is None:
        cores_per_device = usable_cores() // max(1, len(jax.devices("cpu")))
    if cfg.batch is None:
        batch, refill, drain = SLOTS_SEVERAL_CORES if cores_per_device >= 2 else SLOTS_ONE_CORE
    else:
        batch, refill, drain = cfg.batch, max(1, cfg.batch // 2), cfg.batch
    return (batch, refill if cfg.refill is None else cfg.refill,
            drain if cfg.drain is None else cfg.drain)


#: rays whose packets the fallback compacts at a time (see `_trace_fallback`)
FALLBACK_CHUNK = 16384


def _trace_fallback(grid, cfg: CGTConfig, fallback, rays, best, scale=None, any_hit=False):
    """``best`` with the rays flagged in ``fallback (Np, R)`` traced by the DDA's
    persistent lanes. The packets that have any are listed, and their rays compacted and
    traced ``FALLBACK_CHUNK // R`` packets at a time, so a frame with a few such rays pays
    for those rays and a scan of the packets' flags, not for a compaction of every ray:
    compacting all of a 1M-ray batch to trace its 30 fallback rays took 31-35 ms (Marbles'
    shadow rays). Nothing is traced when there are none. ``scale``, ``any_hit``: see
    `trace_cgt`."""
    Np, R = fallback.shape
    C = max(1, min(Np, FALLBACK_CHUNK // R))
    flagged = jnp.any(fallback, axis=1)
    nflag = jnp.sum(flagged.astype(jnp.int32))
    plist = jnp.nonzero(flagged, size=Np + C, fill_value=Np)[0].astype(jnp.int32)
    lane = jnp.arange(R, dtype=jnp.int32)

    def chunk(c):
        first, best = c
        pk = lax.dynamic_slice(plist, (first,), (C,))
        pc = jnp.minimum(pk, Np - 1)
        flag = (fallback[pc] & (pk < Np)[:, None]).reshape(-1)
        count = jnp.sum(flag.astype(jnp.int32))
        ids = (pc[:, None] * R + lane).reshape(-1)[jnp.nonzero(flag, size=C * R,
                                                               fill_value=0)[0]]
        h, _ = dda_search(grid, *(r[ids] for r in rays), any_hit=any_hit,
                          batch=cfg.dda_batch, count=count,
                          scale=None if scale is None else scale[ids])
        tgt = jnp.where(jnp.arange(C * R) < count, ids, Np * R)
        return first + C, jax.tree.map(lambda b, x: b.at[tgt].set(x, mode="drop"), best, h)

    return lax.while_loop(lambda c: c[0] < nflag, chunk, (jnp.int32(0), best))[1]


@functools.partial(jax.jit, static_argnames=("cfg", "record"))
def trace_cgt(grid, origins, directions, tmin, tmax, cfg: CGTConfig = CGTConfig(),
              record: bool = True, scale=None, any_hit=None):
    """CGT over ``origins/directions (N, 3)`` taken as consecutive packets of ``P*P`` rays.

    Returns ``(Hits, stats)``; ``stats`` is ``(num_packets, len(STAT_NAMES)) int32`` when
    ``cfg.stats`` (the fallback count is per packet), else ``None``. Without ``record``
    the hits carry no winner's record (`record.raw_hits`). With ``scale`` (int32 ``(N,)``)
    the rays are traced scaled by ``2 ** scale`` (`numerics.scale_rays`), applied where a
    packet's rays are loaded, and ``t`` (and the record) come back in those units.
    ``any_hit`` (a bool, may be traced; default ``cfg.any_hit``): each ray stops at any hit
    (shadow rays). Traced, one compiled traversal serves first hits and shadow rays: a full
    frame's primary and shadow rays (`query.trace` passes it so) then compile one program.
    """
    R = cfg.packet_size ** 2
    n = origins.shape[0]
    any_hit = cfg.any_hit if any_hit is None else any_hit
    batch, refill, drain = slot_widths(cfg)
    cfg = dataclasses.replace(cfg, batch=max(1, min(batch, -(-n // R))), refill=refill,
                              drain=drain)
    per = R * cfg.batch
    nb = max(1, -(-n // per))
    npad = nb * per
    pad = lambda a, v: jnp.concatenate([a, jnp.full((npad - n,) + a.shape[1:], v, a.dtype)])
    active = jnp.arange(npad) < n
    args = (pad(origins, 0.0), pad(directions, 1.0), pad(tmin, 0.0), pad(tmax, 0.0), active)
    k = None if scale is None else pad(scale, 0)
    if cfg.persistent:
        pk = tuple(a.reshape((nb * cfg.batch, R) + a.shape[1:]) for a in args)
        best, fallback, stats = _trace_persistent(
            grid, cfg, *pk, scale=None if k is None else k.reshape(nb * cfg.batch, R),
            any_hit=any_hit)
        args = tuple(a.reshape((nb, cfg.batch, R) + a.shape[1:]) for a in args)
    else:
        args, k = (*scale_rays(*args[:4], k), args[4]), None    # scaled once, here
        args = tuple(a.reshape((nb, cfg.batch, R) + a.shape[1:]) for a in args)
        packet = jax.vmap(lambda *a: _trace_packet(grid, cfg, any_hit, *a))
        best, fallback, stats = lax.map(lambda a: packet(*a), args)
    best = jax.tree.map(lambda a: a.reshape(-1), best)
    fallback = fallback.reshape(-1)

    # rays the frustum cannot carry: traced by the DDA, a chunk of packets at a time
    rays = tuple(a.reshape((npad,) + a.shape[3:]) for a in args[:4])
    best = _trace_fallback(grid, cfg, fallback.reshape(npad // R, R), rays, best, k, any_hit)
    t, prim = best[0][:n], best[1][:n]
    best = finish_hits(grid, origins, directions, t, prim, scale) if record else raw_hits(t, prim)
    if not cfg.stats:
        return best, None
    stats = stats.reshape(nb * cfg.batch, -1)
    fb = jnp.sum(fallback.reshape(nb * cfg.batch, R), axis=1).astype(jnp.int32)
    stats = stats.at[:, -1].set(fb)
    npk = -(-n // R)
    return best, stats[:npk]


def packet_frustum(grid, origins, directions, tmin=0.0, tmax=float("inf")):
    """The slices one packet walks and its overlap box in each (for pictures and tests).

    ``origins, directions (R, 3)``: one packet. Returns a dict of NumPy values: ``axes``
    ``(K, U, V)``, and per slice walked, in walking order, ``k`` (the grid index along K)
    and the inclusive cell box ``u0, u1, v0, v1`` that CGT visits there.
    """
    o = jnp.asarray(origins, jnp.float32)
    d = jnp.asarray(directions, jnp.float32)
    r = o.shape[0]
    s, _, _ = _setup(grid, o, d, jnp.broadcast_to(jnp.float32(tmin), (r,)),
                     jnp.broadcast_to(jnp.float32(tmax), (r,)), jnp.ones((r,), bool))
    js = jnp.arange(max(grid.resolution), dtype=jnp.int32)
    u0, u1, v0, v1 = _slice_boxes(s, js)
    nK = s.n[s.K]
    walked = np.asarray((js >= s.j_first) & (js <= s.j_last) & (js < nK))
    k = jnp.where(s.sgn > 0, js, nK - 1 - js)
    pick = lambda a: np.asarray(a)[walked]                        # noqa: E731
    return {"axes": (int(s.K), int(s.U), int(s.V)), "k": pick(k), "u0": pick(u0),
            "u1": pick(u1), "v0": pick(v0), "v1": pick(v1)}
