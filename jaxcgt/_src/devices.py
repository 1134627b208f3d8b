"""Use every device: rays (whole packets, i.e. screen tiles) are sharded over devices.

On this project's 2-core CPU machines XLA's own threading slows a vmapped while-loop tracer,
while one host device per core, each running its own loop on its share of the packets, was
measured 1.6-2.6x faster (BENCHMARKS.md). JAX starts with one CPU device, so a program asks
for more with `runtime.configure_host_devices` before its first JAX computation (the CLI, the
farm's workers and the benchmark do; importing jaxcgt changes nothing). Results do not depend on
the number of devices: every packet is traced the same way wherever it runs.

Tiles are interleaved over devices (``tiles="interleaved"``, see `tile_order`) because
neighbouring tiles cost alike: a contiguous split hands one device the sky and another the
geometry (BENCHMARKS.md measures the imbalance of each assignment). The grid is
replicated. After `jax.distributed.initialize` the default mesh is every device of every
process: each process then must make the same call with the same arguments (JAX's
multi-controller model), and each gets the whole result.

The per-pixel stages of a frame (surface records, shading) run over the same devices in
fixed-size row chunks (`pixel_plan`, `by_pixel`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .config import TILES, check_devices, one_of, traced

__all__ = ["shard_rays", "device_mesh", "device_loads", "tile_order", "reorder_packets",
           "pixel_plan", "by_pixel", "TILES"]

@functools.lru_cache(maxsize=None)
def _local_mesh(ndev):
    return Mesh(np.array(jax.local_devices()[:ndev]), ("rays",))


def device_mesh(devices=None, traced: bool = False) -> Mesh | None:
    """The 1-D ``("rays",)`` mesh a query shards over, or None for one device.

    ``devices``: None (default) for every device JAX has (all processes' after
    `jax.distributed.initialize`; one device inside a caller's trace), ``"all"`` for the
    same outside a trace too, or an int: the first ``devices`` local devices.
    """
    check_devices(devices)
    if devices is None and traced:
        return None
    if devices is None or devices == "all":
        if jax.process_count() > 1 and not traced:     # traced values are process-local
            return Mesh(np.array(jax.devices()), ("rays",))
        ndev = len(jax.local_devices())
    else:
        ndev = min(int(devices), len(jax.local_devices()))
    return _local_mesh(ndev) if ndev > 1 else None


def tile_order(num_packets: int, num_devices: int, tiles: str = "interleaved") -> np.ndarray:
    """Packet indices in shard order: device ``k`` gets ``order[k * per:(k + 1) * per]``
    with ``per = ceil(num_packets / num_devices)`` (indices ``>= num_packets`` are padding).

    ``"interleaved"`` sorts packets by ``frac(i * phi)`` (a Kronecker sequence), so every
    device gets an even sample of every part of the screen at any device count (and walks
    its sample in screen order, for cache locality between consecutive packets);
    ``"strided"`` deals them round-robin (packet ``i`` to device ``i mod D``), which aliases
    with the image when ``D`` divides the tiles per row; ``"contiguous"`` gives each device
    one block.
    """
    one_of("tiles", tiles, TILES)
    per = -(-num_packets // num_devices)
    i = np.arange(per * num_devices)
    if tiles == "contiguous":
        return i
    if tiles == "strided":
        return i.reshape(per, num_devices).T.ravel()
    order = np.argsort((i * _PHI) % 1.0, kind="stable").reshape(num_devices, per)
    return np.sort(order, axis=1).ravel()     # each device walks its tiles in screen order


_PHI = (np.sqrt(5.0) - 1.0) / 2.0


def device_loads(costs, num_devices: int, tiles: str = "interleaved") -> np.ndarray:
    """Per-device sums of per-packet ``costs`` under a tile assignment (the load
    imbalance is ``loads.max() / loads.mean()``)."""
    c = np.asarray(costs, np.float64).ravel()
    order = tile_order(c.size, num_devices, tiles)
    c = np.concatenate([c, np.zeros(order.size - c.size)])
    return c[order].reshape(num_devices, -1).sum(axis=1)


def shard_rays(fn, grid, rays, multiple: int, devices=None, tiles: str = "interleaved",
               **static):
    """Run ``fn(grid, *rays, **static)`` with the ray arrays split over devices.

    ``rays`` are ``(N, ...)`` arrays; each device gets whole packets of ``multiple`` rays,
    dealt by ``tiles`` (see `TILES`). Padding rays have an empty interval
    (``tmin > tmax``) and are trimmed. ``fn`` (a module-level function; ``static`` are
    hashable keyword arguments) returns a pytree of per-ray ``(N, ...)`` arrays or
    per-packet ``(ceil(N / multiple), ...)`` arrays.

    Results come back split over the devices in ray order (when their rows divide
    evenly), not copied to each: what a user computes from them then runs on each
    device's rows once. Copied (XLA's choice after the packets' regrouping), every op of
    a notebook's `surface`, `shade` and `shadow_rays` on 1M Marbles hits ran on both
    devices, the whole batch each: 109-118, 69-78 and 8-12 ms against 53-58, 35-39 and
    4-5 split.

    Inside a caller's trace (jit, vmap, grad) the default is one device: a multi-device
    program inside someone else's computation would make its devices wait on each other,
    and a failing result-code check on one of them would leave the others waiting forever.
    Pass ``devices`` explicitly to shard there anyway.
    """
    one_of("tiles", tiles, TILES)
    inner = traced(grid, rays)
    mesh = device_mesh(devices, inner)
    n = rays[0].shape[0]
    if mesh is None or n < mesh.size * multiple:
        return fn(grid, *rays, **static)
    static = tuple(sorted(static.items()))
    if jax.process_count() == 1 or inner:
        grid, rays = on_mesh((grid, tuple(rays)), mesh)
        if not inner:
            rays = _one_placement(rays, mesh)
        return _sharded(fn, static, mesh, multiple, tiles, False, grid, *rays)
    # multi-process: every process holds the same grid and rays; make them global
    # (replicated) arrays, and bring the replicated result back as local arrays
    rep = NamedSharding(mesh, PartitionSpec())
    glob = lambda x: jax.make_array_from_callback(                 # noqa: E731
        np.shape(x), rep, functools.partial(_index, np.asarray(x)))
    grid, rays = jax.tree.map(glob, (grid, tuple(rays)))
    out = _sharded(fn, static, mesh, multiple, tiles, True, grid, *rays)
    return jax.tree.map(lambda a: a.addressable_data(0), out)


def on_mesh(tree, mesh):
    """``tree`` with each array committed to other devices than ``mesh``'s (a grid built
    from vertices put on one device, say) copied to all of them: a program over ``mesh``
    refuses such an argument ("incompatible devices"), where an uncommitted one is copied
    for it. Uncommitted arrays, arrays already on ``mesh``'s devices and tracers are kept."""
    devices = set(mesh.devices.flat)
    replicated = NamedSharding(mesh, PartitionSpec())

    def put(a):
        if (isinstance(a, jax.Array) and not isinstance(a, jax.core.Tracer)
                and a.committed and a.sharding.device_set != devices):
            return jax.device_put(a, replicated)
        return a
    return jax.tree.map(put, tree)


def _one_placement(rays, mesh):
    """``rays`` placed alike on ``mesh``: split over its devices where one of them is (a
    frame's rays, made in the traversal's device order) and all divide evenly, else each
    on every device. A program is compiled for its inputs' placements: as made, a frame's
    primary rays (split, their intervals not) and its shadow rays (all split, or all on
    every device) would compile the same traversal twice."""
    split = NamedSharding(mesh, PartitionSpec("rays"))

    def on(a, sharding):
        return isinstance(a, jax.Array) and a.sharding.is_equivalent_to(sharding, a.ndim)
    even = all(a.shape[0] % mesh.size == 0 for a in rays)
    want = split if even and any(on(a, split) for a in rays) else NamedSharding(
        mesh, PartitionSpec())
    return tuple(a if on(a, want) else jax.device_put(a, want) for a in rays)


def _index(a, idx):
    return a[idx]


def reorder_packets(a, multiple, order):
    """Rows of ``a`` regrouped as whole packets taken in ``order``."""
    rest = a.shape[1:]
    return a.reshape((-1, multiple) + rest)[order].reshape(a.shape)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5))
def _sharded(fn, static, mesh, multiple, tiles, replicate, grid, *rays):
    ndev = mesh.size
    n = rays[0].shape[0]
    per = -(-n // (ndev * multiple)) * multiple
    total = per * ndev
    npk, per_pk = -(-n // multiple), per // multiple
    fills = (0.0, 1.0, 1.0, 0.0)             # origins, directions, tmin, tmax: empty interval
    padded = [jnp.concatenate([r, jnp.full((total - n,) + r.shape[1:], f, r.dtype)])
              for r, f in zip(rays, fills)]
    order = tile_order(npk, ndev, tiles)
    inverse = np.argsort(order)
    if tiles != "contiguous":
        padded = [reorder_packets(r, multiple, order) for r in padded]
    spec = PartitionSpec("rays")
    body = functools.partial(fn, **dict(static))
    out = jax.shard_map(body, mesh=mesh,
                        in_specs=(PartitionSpec(),) + (spec,) * len(rays), out_specs=spec,
                        check_vma=False)(grid, *padded)

    def trim(a):
        per_ray = a.shape[0] == total
        if a.shape[0] not in (total, ndev * per_pk):
            return a
        if tiles != "contiguous":
            a = reorder_packets(a, multiple if per_ray else 1, inverse)
        a = a[:n] if per_ray else a[:npk]
        if replicate:
            a = jax.lax.with_sharding_constraint(a, NamedSharding(mesh, PartitionSpec()))
        elif a.shape[0] % ndev == 0:   # split, not copied to every device (`shard_rays`)
            a = jax.lax.with_sharding_constraint(a, NamedSharding(mesh, spec))
        return a
    return jax.tree.map(trim, out)


#: rows per chunk of the per-pixel stages (at most; a power of two dividing the ray count)
PIXEL_CHUNK = 4096


def pixel_plan(n: int, mesh, multiple: int = 1):
    """``(chunk, mesh)`` for the per-pixel stages of ``n`` rays over the device ``mesh``,
    ``chunk`` a multiple of ``multiple`` (a power of two: a frame's rays per packet).

    Surface and shading run as a loop over chunks of ``chunk`` rows, the same compiled
    chunk on any number of devices: XLA compiles a whole-array stage differently for
    different row counts (measured: 1-ulp differences between 1 and 2 devices), a fixed
    chunk keeps the image bit-identical. The chunks are split over ``mesh`` when they
    divide evenly (else the stage runs on one device); ``(None, None)`` when no chunk
    divides ``n`` (whole-array stages)."""
    chunk = max(PIXEL_CHUNK, multiple)
    while chunk > max(8, multiple) and (n % chunk or n // chunk < 16):
        chunk //= 2
    if n % chunk or chunk % multiple:
        return None, None
    ok = mesh is not None and (n // chunk) % mesh.size == 0
    return chunk, (mesh if ok else None)


#: rows from which a user's own call (`intersect`'s surface, `jaxcgt.surface`, `shade`)
#: runs a chunk at a time (fewer: one whole-array program)
CHUNKED_ROWS = 65536


def row_plan(n: int, trees, devices=None, multiple: int = 1, min_rows: int = 1):
    """`pixel_plan` of a stage on ``n`` rows over the ``devices`` (as in `device_mesh`),
    or ``(None, None)`` (whole arrays on one device) when ``trees`` (any pytree) hold a
    tracer or ``n < min_rows``. With several processes every process runs all the rows,
    chunked, on one device."""
    if n < min_rows or traced(trees):
        return None, None
    return pixel_plan(n, device_mesh(devices) if jax.process_count() == 1 else None,
                      multiple)


#: rows a chunk without a hit is computed on (`by_pixel`'s ``miss``): a multiple of every
#: packet's ray count, since a frame's shadow rays are made a packet at a time
MISS_ROWS = 256


def _rows(fn, chunk, *arrays, miss=None):
    """``fn`` over consecutive ``chunk``-row slices of per-pixel arrays (a `lax.map`).

    ``miss``: the index in ``arrays`` of a hit's triangle id (-1: no hit); a chunk whose
    rows all missed is then computed on its first `MISS_ROWS` rows and tiled, behind a
    conditional. Only for an ``fn`` whose rows at a miss do not depend on the row."""
    n = jax.tree.leaves(arrays)[0].shape[0]
    split = jax.tree.map(lambda a: a.reshape((n // chunk, chunk) + a.shape[1:]), arrays)
    m = MISS_ROWS

    def misses(xs):
        out = fn(*(x[:m] for x in xs))
        return jax.tree.map(lambda a: jnp.broadcast_to(
            a[None], (chunk // m,) + a.shape).reshape((chunk,) + a.shape[1:]), out)

    def step(xs):
        if miss is None or chunk <= m or chunk % m:
            return fn(*xs)
        return jax.lax.cond(jnp.any(xs[miss] >= 0), lambda r: fn(*r), misses, xs)
    out = jax.lax.map(step, split)
    return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), out)


def by_pixel(fn, chunk, mesh, replicated, pixels, miss=None):
    """``fn(*replicated, *pixels)`` chunk by chunk, on each device's rows of ``pixels``
    (inside a jitted stage; ``chunk`` and ``mesh`` from `pixel_plan`; ``chunk`` None: on
    the whole arrays at once). ``miss``: the index in ``pixels`` of the hits' triangle
    ids, when ``fn``'s rows at a miss are constants: chunks of a frame's background then
    cost a fraction of a chunk (see `_rows`)."""
    if chunk is None:
        return fn(*replicated, *pixels)

    def run(*args):
        rep, pix = args[:len(replicated)], args[len(replicated):]
        return _rows(lambda *xs: fn(*rep, *xs), chunk, *pix, miss=miss)
    if mesh is None:
        return run(*replicated, *pixels)
    P = PartitionSpec
    return jax.shard_map(run, mesh=mesh, in_specs=(P(),) * len(replicated) + (P("rays"),)
                         * len(pixels), out_specs=P("rays"), check_vma=False)(
                             *replicated, *pixels)
