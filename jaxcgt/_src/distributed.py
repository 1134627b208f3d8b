"""Many processes, one frame: multi-controller JAX (`jax.distributed`) over CPU host devices.

Every process runs the same program on the same inputs (JAX's multi-controller model): each
builds the same grid (the build is deterministic), the traversals shard their packets over
the devices of all processes (see `devices`), and every process receives the whole result.
On CPUs the cross-process collectives go through Gloo over TCP, so the same code runs over
loopback on one machine (as the tests do) and over a cluster network.

    jaxcgt.distributed.initialize("10.0.0.1:1234", num_processes=2, process_id=rank)
    img = jaxcgt.render_frame(scene, frame, 1024, 1024)     # a collective call
    if jaxcgt.distributed.is_leader():
        jaxcgt.save_image("frame.png", img)
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .runtime import configure_host_devices

__all__ = ["initialize", "shutdown", "is_leader", "process_count"]


def initialize(coordinator_address: str, num_processes: int, process_id: int, *,
               local_devices: int | None = None, timeout_s: int = 300) -> None:
    """Join a group of ``num_processes`` processes coordinated at ``host:port``.

    Call it before anything runs on JAX. ``local_devices`` sets this process's XLA CPU device
    count (default: one per core, or ``$JAXCGT_HOST_DEVICES``); it cannot be set afterwards,
    since `initialize` ends with one collective over every device (`_handshake`), which
    starts JAX's backend.
    """
    if not 0 <= int(process_id) < int(num_processes):
        raise ValueError(f"process_id must be in [0, {num_processes}), got {process_id}")
    if local_devices is not None and not configure_host_devices(int(local_devices)):
        raise RuntimeError("local_devices must be set before JAX's backend starts: call "
                           "jaxcgt.distributed.initialize first")
    try:                                      # CPU collectives across processes
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, KeyError, ValueError):
        pass
    jax.distributed.initialize(coordinator_address=coordinator_address,
                               num_processes=int(num_processes), process_id=int(process_id),
                               initialization_timeout=int(timeout_s))
    _handshake()


def _handshake() -> None:
    """One collective over every device, while the processes are in step.

    They have just met at ``initialize``'s barrier. XLA:CPU makes the Gloo communicator of a
    set of devices at its first collective and waits only 30 s there for the other processes;
    a process that compiled the frame's programs more slowly than its peer would fail it.
    Once made, the communicator is cached and a collective waits as long as its peers take.
    """
    mesh = Mesh(np.array(jax.devices()), ("d",))
    spec = NamedSharding(mesh, PartitionSpec("d"))
    ones = jax.make_array_from_callback((jax.device_count(),), spec,
                                        lambda index: np.ones(1, np.int32))
    total = jax.jit(jax.shard_map(lambda x: jax.lax.psum(x, "d"), mesh=mesh,
                                  in_specs=PartitionSpec("d"), out_specs=PartitionSpec()))(ones)
    if int(total.addressable_data(0)[0]) != jax.device_count():
        raise RuntimeError("jaxcgt.distributed: the processes' first collective came out wrong")


def shutdown() -> None:
    """Leave the group (each process, at the end)."""
    jax.distributed.shutdown()


def is_leader() -> bool:
    """True on process 0 (the one that should write files)."""
    return jax.process_index() == 0


def process_count() -> int:
    return jax.process_count()
