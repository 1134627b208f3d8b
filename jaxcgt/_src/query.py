"""The query API: `intersect` (closest hit) and `occluded` (any hit) over a `Grid`.

Validation happens here, at the boundary. Concrete inputs are checked on the host before
anything is traced, with errors that name the argument; the traversals below are pure jitted
functions. Under a caller's `jax.jit` / `vmap` / `grad` the same value checks run on the
device as a `ResultCode` (see `errors`), raised when the computation runs or returned.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .brute import trace_brute
from .cgt import STAT_NAMES, trace_cgt
from .config import METHODS, PACKET_SIZES, TraceConfig, resolve, traced
from .dda import trace_dda
from .devices import CHUNKED_ROWS, by_pixel, on_mesh, row_plan, shard_rays
from .errors import (COORD_MAX, ERRORS, MemoryBudgetError, ResultCode, any_code,
                     memory_budget, raise_in_jit, ray_codes, result_code)
from .grid import Grid
from .hits import Hits
from .mesh import vertex_normals
from .numerics import fence, pow2, scale_rays
from .runtime import relieve_memory_maps
from .record import differentiable_hits

__all__ = ["intersect", "occluded", "trace", "run_query", "ray_bucket", "METHODS",
           "PACKET_SIZES"]


#: peak bytes per ray of a query (rays, packet-ordered copies, hits, fallback buffers): a
#: CGT query's peak RSS grew by 310 bytes per ray from 1M to 4M camera rays; 2x margin
BYTES_PER_RAY = 600


def _check_ray_budget(n: int) -> None:
    need, have = n * BYTES_PER_RAY, memory_budget()
    if need > have:
        raise MemoryBudgetError(f"{n} rays need about {need / 2**30:.1f} GiB, over the memory "
                                f"budget of {have / 2**30:.1f} GiB (trace them in batches, or "
                                "raise JAXCGT_MEMORY_BUDGET)")


#: a concrete batch is padded to the next of these sizes (``1`` and ``1.5`` times a power
#: of two, at least `MIN_RAYS`), so batches of varying length reuse compiled programs; the
#: padding rays have empty intervals and cost next to nothing
MIN_RAYS = 256


def ray_bucket(n: int) -> int:
    """The padded length of a batch of ``n`` rays (see `MIN_RAYS`)."""
    b = MIN_RAYS
    while b < n:
        b = b * 3 // 2 if b & (b - 1) == 0 else (b // 3) * 4
    return b


def _rays_in(origins, directions):
    """``(o, d, single)``: a single ``(3,)`` ray becomes a batch of one."""
    single = np.ndim(origins) == 1 and np.ndim(directions) == 1
    if single:
        origins, directions = origins[None], directions[None]
    return origins, directions, single


def _prepare(grid, origins, directions, tmin, tmax, errors="raise"):
    """Static checks (always raise), then value checks: on the host for concrete inputs
    with ``errors="raise"``, else a result code computed with the query. Returns the rays
    (all replaced by empty-interval dummies when the code fails, so a bad batch costs
    nothing and returns misses), the code (None when checked on the host) and the batch's
    length (concrete batches come back padded to `ray_bucket`)."""
    if errors not in ERRORS:
        raise ValueError(f"errors must be one of {ERRORS}, got {errors!r}")
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a jaxcgt.Grid (see build_grid), got {type(grid)}")
    for name, a in (("origins", origins), ("directions", directions)):
        shape, dtype = np.shape(a), jnp.result_type(a)
        if len(shape) != 2 or shape[-1] != 3:
            raise ValueError(f"{name} must have shape (N, 3) or (3,), got {shape}")
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got dtype {dtype}")
    if np.shape(origins) != np.shape(directions):
        raise ValueError(f"origins {np.shape(origins)} and directions {np.shape(directions)} "
                         "differ in shape")
    n = np.shape(origins)[0]
    _check_ray_budget(n)
    concrete = not traced(origins, directions, tmin, tmax, grid.num_refs)
    if errors == "return" or not concrete:
        o = jnp.asarray(origins).astype(jnp.float32)
        d = jnp.asarray(directions).astype(jnp.float32)
        t0 = jnp.broadcast_to(jnp.asarray(tmin, jnp.float32), (n,))
        t1 = jnp.broadcast_to(jnp.asarray(tmax, jnp.float32), (n,))
        return (*_guarded(grid, o, d, t0, t1), n)
    # on the host, in NumPy: no compiled program depends on the batch's length
    on = np.asarray(origins, np.float32)
    dn = np.asarray(directions, np.float32)
    try:
        t0n = np.broadcast_to(np.asarray(tmin, np.float32), (n,))
        t1n = np.broadcast_to(np.asarray(tmax, np.float32), (n,))
    except ValueError:
        raise ValueError(f"tmin {np.shape(tmin)} and tmax {np.shape(tmax)} must be scalars "
                         f"or ({n},)") from None
    pad = ray_bucket(n) - n

    def put(a, given, v):
        """``a`` padded with ``v`` on the device: a float32 JAX array free to move (not
        committed to a device) that needs no padding is used as it is, and a scalar is
        filled there (one program per bucket, whatever the length), not copied through the
        host (2 of 4 ms on 1M rays)."""
        if pad == 0 and isinstance(given, jax.Array) and not given.committed \
                and given.dtype == jnp.float32 and given.shape == a.shape:
            return given
        if np.ndim(given) == 0:
            return _filled(a.flat[0], np.float32(v), np.int32(n), total=n + pad)
        return jax.device_put(a if pad == 0 else np.concatenate(
            [a, np.full((pad,) + a.shape[1:], v, a.dtype)]))
    rays = (put(on, origins, 0.0), put(dn, directions, 1.0), put(t0n, tmin, 1.0),
            put(t1n, tmax, 0.0))
    # one compiled pass over the padded batch finds whether anything is wrong (1.3 ms on
    # 1M rays, against 73 ms for the NumPy checks); only then do they name it
    if int(_ray_code(*rays, n)):
        _check_rays(on, dn, t0n, t1n)
    if bool(grid.overflowed):
        raise ValueError(f"grid overflowed its reference capacity ({int(grid.num_refs)} > "
                         f"{grid.capacity}); rebuild it with jaxcgt.build_grid")
    return (*rays, None, n)


@jax.jit
def _guarded(grid, o, d, t0, t1):
    """The rays, every one an empty-interval dummy when their `result_code` fails (so a bad
    batch costs nothing and returns misses), and the code: one compiled pass (its dozen
    operations run one by one on concrete rays: `_prepare` took 19-23 ms a million rays
    against 13-20)."""
    code = result_code(grid, o, d, t0, t1)
    ok = code == 0
    return (jnp.where(ok, o, 0.0), jnp.where(ok, d, 1.0), jnp.where(ok, t0, 1.0),
            jnp.where(ok, t1, 0.0), code)


@functools.partial(jax.jit, static_argnames=("total",))
def _filled(value, fill, n, total):
    """``(total,)`` float32: ``value`` for the first ``n`` entries, ``fill`` after them."""
    return jnp.where(jnp.arange(total) < n, value, fill).astype(jnp.float32)


@jax.jit
def _ray_code(o, d, t0, t1, n):
    """`result_code` of the first ``n`` rays of a padded batch."""
    return any_code(jnp.where(jnp.arange(o.shape[0]) < n, ray_codes(o, d, t0, t1), 0))


def _check_rays(on, dn, t0n, t1n):
    """Raise a ValueError naming what is wrong with the rays (NumPy, on the host)."""
    if not np.all(np.isfinite(on)):
        raise ValueError("origins contain NaN or inf")
    if not np.all(np.isfinite(dn)):
        raise ValueError("directions contain NaN or inf")
    if np.any(np.all(dn == 0, axis=1)):
        raise ValueError(f"directions contain {int(np.sum(np.all(dn == 0, axis=1)))} "
                         "zero-length vectors")
    tiny = (np.max(np.abs(dn), axis=1) < np.finfo(np.float32).tiny) & np.any(dn != 0, axis=1)
    if np.any(tiny):
        raise ValueError(f"{int(tiny.sum())} directions are shorter than 1.2e-38 (denormal: "
                         "XLA flushes them to zero); scale them up")
    if np.any(np.abs(on) > COORD_MAX):
        raise ValueError(f"origins have coordinates beyond +-{COORD_MAX:.0e}, where the "
                         "float32 intersection test overflows; move the scene nearer 0")
    if np.any(np.isnan(t0n)) or np.any(np.isnan(t1n)):
        raise ValueError("tmin/tmax contain NaN")
    if np.any(t0n > t1n):
        raise ValueError(f"tmin > tmax for {int(np.sum(t0n > t1n))} rays")
    raise ValueError("jaxcgt: the rays failed a check")        # not reached


def _trim(tree, n: int, per: int = 1):
    """The first ``n`` rays' rows of padded per-ray arrays (``per = 1``) or per-packet ones
    (``per`` rays each); on the host, so no program depends on ``n``."""
    k = -(-n // per)
    return jax.tree.map(lambda a: a[:k] if traced(a)
                        else jax.device_put(np.asarray(a)[:k].copy()), tree)


def _check_devices(code, errors, devices):
    many = devices == "all" or (not isinstance(devices, (str, type(None))) and devices > 1)
    if code is not None and errors == "raise" and many:
        raise ValueError("devices > 1 inside jit/vmap/grad needs errors='return': a check "
                         "that raises on one device would leave the others waiting")


def _t_range(code, bad_t):
    """Fold the post-trace ``t`` range check into the code (host: raise now)."""
    if code is None:
        if bool(bad_t):
            raise ValueError(f"jaxcgt: {ResultCode.T_RANGE.message}")
        return None
    return code | jnp.where(bad_t, ResultCode.T_RANGE, 0).astype(code.dtype)


@jax.jit
def _missed(hits, bad):
    """``hits``, all misses where ``bad`` (one compiled pass)."""
    return Hits(t=jnp.where(bad, jnp.inf, hits.t), prim=jnp.where(bad, -1, hits.prim),
                u=jnp.where(bad, 0.0, hits.u), v=jnp.where(bad, 0.0, hits.v))


def _finish(code, errors, *out):
    """Attach the result code: raise when the computation runs, or return it."""
    if code is not None and errors == "raise":
        out = raise_in_jit(code, out)
    if errors == "return":
        out = out + (code,)
    return out[0] if len(out) == 1 else out


def direction_exponent(d):
    """int32 ``k`` per ray with ``max|d * 2**k|`` in ``[1, 2)`` (`numerics.scale_rays`).

    Multiplying a direction by a power of two is exact, and every traversal is equivariant
    under it (``t`` scales by the inverse), so the search runs on directions of about unit
    length whatever the caller's magnitude (1e-30 or 1e30 would otherwise overflow or
    flush inside the test) and ``t`` is scaled back. Found with integer arithmetic on the
    bits, which no denormal flushing touches; directions whose largest component is
    denormal get ``k = 0`` (they are refused, see `errors.tiny_directions`). Computed once
    (`numerics.fence`): XLA:CPU would otherwise recompute it in every pass over the rays
    that reads it."""
    bits = lax.bitcast_convert_type(d, jnp.int32) & 0x7FFFFFFF
    e = jnp.max(bits, axis=-1) >> 23                      # biased exponent of max |d_c|
    return fence(jnp.where(e > 0, 127 - e, 0))


def trace(grid, o, d, t0, t1, config: TraceConfig, any_hit: bool = False,
          stats: bool = False, record: bool = True):
    """The discrete search behind `intersect` and `occluded` (and a frame's rays), on
    checked rays: ``(hits, stats or None, bad_t)``. Without ``record`` (and always for
    ``any_hit``) the hits carry only which triangle each ray hit and the traversal's
    ``t``, not the winner's record (`record.raw_hits`: a frame recomputes its surface
    from ``prim``; the record cost 30 ms per 512K rays). Always in 32 bits: under
    ``jax_enable_x64`` (e.g. a float64 gradient check) the traversals are still traced
    with 32-bit defaults, so their loop carries keep one dtype; hits come back as
    float32 / int32.

    Directions are scaled to about unit length (`direction_exponent`) and ``t`` is
    scaled back, inside each device's program, where the traversal reads a packet's or a
    lane's rays (no scaled copy of the batch); a hit whose ``t`` then leaves float32's
    normal range is flagged in the returned ``bad_t`` (``ResultCode.T_RANGE``) instead of
    coming back as inf or 0."""
    f32 = lambda x: jnp.asarray(x).astype(jnp.float32)          # noqa: E731
    record = record and not any_hit
    with jax.enable_x64(False):
        rays = tuple(f32(x) for x in (o, d, t0, t1))
        if config.method == "brute":
            (hits, bad), st = _brute_fn(grid, *rays, any_hit=any_hit, record=record), None
        elif config.method == "dda":
            hits, bad, iters = shard_rays(_dda_fn, (grid, jnp.bool_(any_hit)), rays, 1,
                                          config.devices, config.tiles, record=record)
            st = {"iterations": iters} if stats else None
        else:
            hits, bad, st = shard_rays(_cgt_fn, (grid, jnp.bool_(any_hit)), rays,
                                       config.packet_size ** 2, config.devices, config.tiles,
                                       cfg=config.traversal(False, stats), record=record)
            if stats:
                st = {name: st[:, i] for i, name in enumerate(STAT_NAMES)}
    return hits, st, jnp.any(bad)


def _scaled(search, o, d, t0, t1):
    """``search(o, d, t0, t1, k)`` on directions scaled by ``2 ** k`` to about unit length
    (`direction_exponent`; the search scales the rays where it reads them,
    `numerics.scale_rays`), its ``t`` back in the caller's units: ``(hits, bad_t, rest)``."""
    k = lax.stop_gradient(direction_exponent(d))
    hits, rest = search(o, d, t0, t1, k)
    a, b = pow2(k)
    t = hits.t * a * b
    under = (t < jnp.finfo(jnp.float32).tiny) & (hits.t > 0)
    bad_t = hits.hit & ((t == jnp.inf) | under)
    return dataclasses.replace(hits, t=jnp.where(hits.hit, t, jnp.inf)), bad_t, rest


@functools.partial(jax.jit, static_argnames=("any_hit", "record"))
def _brute_fn(grid, o, d, t0, t1, any_hit, record):
    search = lambda *r: (trace_brute(grid, *scale_rays(*r), any_hit=any_hit,  # noqa: E731
                                     record=record), None)
    return _scaled(search, o, d, t0, t1)[:2]


# the DDA's and CGT's programs take ``(grid, any_hit)``: the flag traced, so a full frame's
# primary rays (first hits, no record) and its shadow rays (any hit) run one compiled
# traversal, not two (a traversal compiles in 4-45 s)

@functools.partial(jax.jit, static_argnames=("record",))
def _dda_fn(searched, o, d, t0, t1, record):
    grid, any_hit = searched
    return _scaled(lambda *r: trace_dda(grid, *r[:4], any_hit=any_hit, record=record,
                                        scale=r[4]), o, d, t0, t1)


@functools.partial(jax.jit, static_argnames=("cfg", "record"))
def _cgt_fn(searched, o, d, t0, t1, cfg, record):
    grid, any_hit = searched
    hits, bad_t, st = _scaled(lambda *r: trace_cgt(grid, *r[:4], cfg, record, scale=r[4],
                                                   any_hit=any_hit), o, d, t0, t1)
    R = cfg.packet_size ** 2
    per_packet = jnp.pad(bad_t, (0, -bad_t.shape[0] % R)).reshape(-1, R).any(axis=1)
    return hits, per_packet, st


def run_query(grid, origins, directions, tmin, tmax, errors, config, any_hit, stats=False,
              surface=False, record=True):
    """Shared by `intersect`, `occluded` and a bare mesh's `render`: checks, the traversal
    on non-differentiated inputs, the winners re-intersected where derivatives (or the
    surface) are wanted, the padding trimmed. Returns ``(hits, stats, code)``; without
    ``record`` (and no derivatives or surface wanted) the hits are `record.raw_hits`."""
    origins, directions, single = _rays_in(origins, directions)
    o, d, t0, t1, code, n = _prepare(grid, origins, directions, tmin, tmax, errors)
    _check_devices(code, errors, config.devices)
    if config.devices is None and traced(grid, o, d, t0, t1):
        config = dataclasses.replace(config, devices=1)   # inside a caller's trace
    sg = lax.stop_gradient
    search_grid = dataclasses.replace(jax.tree.map(sg, grid), vertices=None, faces=None)
    refine = not any_hit and (surface or traced(grid, o, d))
    hits, st, bad_t = trace(search_grid, sg(o), sg(d), sg(t0), sg(t1), config,
                            any_hit=any_hit, stats=stats, record=record or refine)
    code = _t_range(code, bad_t)
    if code is not None:                   # a failed batch is all misses
        hits = _missed(hits, bad_t)
    if refine:
        hits = _refine(grid, o, d, hits, surface, config.devices)
    if o.shape[0] != n:                                      # padded on the host
        hits = _trim(hits, n)
        if st is not None:
            st = _trim(st, n, 1 if config.method == "dda" else config.packet_size ** 2)
    if single:
        hits = jax.tree.map(lambda a: a[0], hits)
    return hits, st, code


def _refine(grid, o, d, hits, surface, devices):
    """`record.differentiable_hits` of the traversal's winners. Concrete rays go through
    a chunk of rows at a time on the devices the query used (`devices.by_pixel`, as a
    frame's pixel pass), chunks without a hit at a fraction of the cost. As one
    whole-array program it went to memory and back, on one device: `intersect` of 1M
    Marbles camera rays with ``surface`` took 236-251 ms, now 74-75 (the traversal alone
    40-49), with the same values bit for bit. Rays under a caller's trace (the
    differentiated path) stay whole arrays."""
    chunk, mesh = row_plan(o.shape[0], (grid, o, d), devices, min_rows=CHUNKED_ROWS)
    grid = grid if mesh is None else on_mesh(grid, mesh)
    return _refine_fn(grid, o, d, hits.t, hits.prim, hits.u, hits.v, surface, chunk, mesh)


@functools.partial(jax.jit, static_argnames=("surface", "chunk", "mesh"))
def _refine_fn(grid, o, d, t, prim, u, v, surface, chunk, mesh):
    normals = None
    if surface and chunk is not None and grid.faces is not None and grid.vertices is not None:
        normals = vertex_normals(grid.vertices, grid.faces)      # once, not per chunk

    def rows(grid, normals, o, d, t, prim, u, v):
        return differentiable_hits(grid, o, d, Hits(t=t, prim=prim, u=u, v=v), surface,
                                   normals)
    return by_pixel(rows, chunk, mesh, (grid, normals), (o, d, t, prim, u, v), miss=3)


def intersect(grid: Grid, origins, directions, *, tmin=0.0, tmax=float("inf"),
              surface: bool = False, stats: bool = False, errors: str = "raise",
              config: TraceConfig | None = None, method: str | None = None,
              packet_size: int | None = None, devices: int | str | None = None,
              tiles: str | None = None, mailbox: bool | None = None,
              cull: bool | None = None):
    """Closest hits of rays against the grid's triangles.

    Args:
      grid: from `jaxcgt.build_grid`.
      origins, directions: ``(N, 3)`` float rays, or one ``(3,)`` ray (then every output
        is a scalar); directions need not be unit length (``t`` is in units of the given
        direction). Any ``N``: a concrete batch is padded to one of a few sizes
        (`ray_bucket`), so batches of other lengths reuse what was compiled.
      tmin, tmax: scalars or ``(N,)``: only hits with ``tmin <= t <= tmax`` count.
      surface: also compute the hit ``point``, ``geometric_normal`` and interpolated
        ``normal`` (see `Hits`).
      stats: also return traversal counters (CGT: per packet, see `jaxcgt.STAT_NAMES`;
        DDA: loop iterations per ray).
      errors: ``"raise"`` (default): bad values raise a ValueError naming the problem (on
        the host for concrete inputs; under an outer jit when the computation runs);
        ``"return"``: return a `ResultCode` int as the last output instead (then a failed
        batch is all misses).
      config: a `jaxcgt.TraceConfig` (default ``TraceConfig()``); the options below, when
        given, replace its fields:
      method: ``"cgt"`` (coherent grid traversal, packets of ``packet_size**2`` consecutive
        rays), ``"dda"`` (single-ray 3D-DDA) or ``"brute"`` (every ray vs every triangle).
      packet_size: 4, 8 or 16 (CGT only).
      devices: where to shard whole packets: None (default) is every device JAX has for
        concrete rays (every process's after `jax.distributed.initialize`: then a
        collective call) and one device inside a caller's jit/vmap/grad; ``"all"`` is
        every device there too; an int is that many local devices (1: no sharding). The
        hits do not depend on it. Under a trace, more than one needs ``errors="return"``.
      tiles: how packets are dealt to devices: ``"interleaved"`` (a Kronecker order, so
        every device gets an even sample of the screen; see `jaxcgt.tile_order`),
        ``"strided"`` (round-robin) or ``"contiguous"`` (one block each). It never
        changes a hit.
      mailbox, cull: switch CGT's mailboxing / frustum culling (they never change hits);
        the other `jaxcgt.CGTConfig` knobs are set through ``config.cgt``.
    Returns:
      `Hits` with ``t (N,)`` (inf on a miss), ``prim (N,) int32`` (-1), ``u, v (N,)`` (and
      the surface when asked); ``(Hits, dict)`` when ``stats``; the code appended when
      ``errors="return"``.

    Differentiable in both modes (``jax.grad``, ``jax.jacfwd``, under ``jit`` and ``vmap``)
    with respect to origins, directions and the grid's vertices (a grid built inside the
    differentiated function): the traversal finds the winners without derivatives, and
    each winner is re-intersected with plain arithmetic (`record.differentiable_hits`);
    ``t``, ``u``, ``v`` and the surface keep the traversal's values. Which triangle is hit
    is piecewise constant and has no derivative.
    """
    relieve_memory_maps()
    config = resolve(TraceConfig, config, method=method, packet_size=packet_size,
                     devices=devices, tiles=tiles, mailbox=mailbox, cull=cull)
    if traced(grid, origins, directions, tmin, tmax):
        return _intersect_program(grid, origins, directions, tmin, tmax, errors, config,
                                  stats, surface)
    return _intersect(grid, origins, directions, tmin, tmax, errors, config, stats, surface)


def _intersect(grid, origins, directions, tmin, tmax, errors, config, stats, surface):
    """`intersect` once its options are resolved."""
    hits, st, code = run_query(grid, origins, directions, tmin, tmax, errors, config,
                               False, stats, surface)
    return _finish(code, errors, *((hits, st) if stats else (hits,)))


#: `intersect` of traced inputs (``jax.grad``, ``jvp``, ``vmap`` without ``jax.jit``) as
#: one program: run as the traversal's and the refine's programs with the glue between
#: them op by op (its derivatives too), ``jax.grad`` of 16K Marbles camera rays'
#: distances and normals took 17-19 ms, now 11 (262K rays: 72-94 ms either way)
_intersect_program = jax.jit(_intersect, static_argnames=("errors", "config", "stats",
                                                          "surface"))


def occluded(grid: Grid, origins, directions, *, tmin=0.0, tmax=float("inf"),
             errors: str = "raise", config: TraceConfig | None = None,
             method: str | None = None, packet_size: int | None = None,
             devices: int | str | None = None, tiles: str | None = None,
             mailbox: bool | None = None, cull: bool | None = None):
    """``(N,) bool`` (a scalar for one ``(3,)`` ray): True where a ray hits any triangle
    with ``tmin <= t <= tmax``.

    Same traversal as `intersect`, with any-hit termination (for shadow rays: a segment
    between a surface point and a light, ``t`` in ``[0, 1]``). The other arguments as in
    `intersect`; it has no derivative (and stops none).
    """
    relieve_memory_maps()
    config = resolve(TraceConfig, config, method=method, packet_size=packet_size,
                     devices=devices, tiles=tiles, mailbox=mailbox, cull=cull)
    hits, _, code = run_query(grid, origins, directions, tmin, tmax, errors, config, True)
    if code is None and not traced(hits.prim):     # on the host: no program per N
        return jax.device_put(np.asarray(hits.prim) >= 0)
    return _finish(code, errors, hits.prim >= 0)
