"""Use every core: rays (whole packets) are sharded over the local devices.

On this project's 2-core CPU machines XLA's own threading slows a vmapped while-loop tracer,
while one host device per core, each running its own loop on its share of the packets, was
measured 2.6x faster (BENCHMARKS.md). `jaxcgt` therefore asks XLA for one CPU device per core
when it is imported before JAX's backend starts (opt out with ``JAXCGT_HOST_DEVICES=0``, or set
``--xla_force_host_platform_device_count`` yourself). Results do not depend on the number of
devices: every packet is traced the same way wherever it runs.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

__all__ = ["configure_host_devices", "shard_rays"]


def configure_host_devices() -> None:
    """Request one XLA CPU device per core, if the backend has not started yet."""
    want = os.environ.get("JAXCGT_HOST_DEVICES", "")
    if want == "0":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    try:
        from jax._src import xla_bridge
        if xla_bridge.backends_are_initialized():
            return
    except Exception:      # private API moved: leave XLA as it is
        return
    n = int(want) if want.isdigit() else (os.cpu_count() or 1)
    if n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


@functools.lru_cache(maxsize=None)
def _mesh(ndev):
    return Mesh(np.array(jax.local_devices()[:ndev]), ("rays",))


def shard_rays(fn, grid, rays, multiple: int, devices: int | None = None, **static):
    """Run ``fn(grid, *rays, **static)`` with the ray arrays split over local devices.

    ``rays`` are ``(N, ...)`` arrays; each shard gets a multiple of ``multiple`` rays (whole
    packets). Padding rays have an empty interval (``tmin > tmax``) and are trimmed. ``fn``
    (a module-level function; ``static`` are hashable keyword arguments) returns a pytree
    of per-ray ``(N, ...)`` arrays or per-packet ``(ceil(N / multiple), ...)`` arrays.

    Inside a caller's trace (jit, vmap, grad) the default is one device: a multi-device
    program inside someone else's computation would make its devices wait on each other,
    and a failing result-code check on one of them would leave the others waiting forever.
    Pass ``devices`` explicitly to shard there anyway.
    """
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((grid, rays)))
    if devices is None and traced:
        devices = 1
    ndev = len(jax.local_devices()) if devices is None else int(devices)
    ndev = max(1, min(ndev, len(jax.local_devices())))
    n = rays[0].shape[0]
    if ndev == 1 or n < ndev * multiple:
        return fn(grid, *rays, **static)
    return _sharded(fn, tuple(sorted(static.items())), ndev, multiple, grid, *rays)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _sharded(fn, static, ndev, multiple, grid, *rays):
    n = rays[0].shape[0]
    per = -(-n // (ndev * multiple)) * multiple
    total = per * ndev
    fills = (0.0, 1.0, 1.0, 0.0)             # origins, directions, tmin, tmax: empty interval
    padded = [jnp.concatenate([r, jnp.full((total - n,) + r.shape[1:], f, r.dtype)])
              for r, f in zip(rays, fills)]
    spec = PartitionSpec("rays")
    body = functools.partial(fn, **dict(static))
    out = jax.shard_map(body, mesh=_mesh(ndev),
                        in_specs=(PartitionSpec(),) + (spec,) * len(rays), out_specs=spec,
                        check_vma=False)(grid, *padded)
    npk, per_pk = -(-n // multiple), per // multiple

    def trim(a):
        if a.shape[0] == total:
            return a[:n]
        # per-packet rows: shard k holds packets [k * per_pk, (k + 1) * per_pk)
        return a[:npk] if a.shape[0] == ndev * per_pk else a
    return jax.tree.map(trim, out)
