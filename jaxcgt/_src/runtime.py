"""Process set-up, by explicit calls: XLA host devices and the persistent compilation cache.

Importing jaxcgt changes no global state. A program (the CLI, the farm's workers, the
benchmark, a notebook's first cell) calls these once, before its first JAX computation:

- `configure_host_devices`: one XLA CPU device per core. On this project's 2-core machines
  one device per core, each running its own traversal loop on its share of the packets, was
  measured 1.6-2.6x faster than XLA's own threads (BENCHMARKS.md).
- `configure_compilation_cache`: JAX's persistent compilation cache in the user's cache
  directory, so a second run of the same program loads its executables instead of compiling
  them again (a CGT query: 26 s to first hit, then 5 s).
- `configure_fast_compile` (optional): XLA:CPU's older emitters, which compile a frame's
  programs in about two thirds of the time and run them 15-30% slower: for a process that
  compiles more than it runs, such as the test suite.

One thing is automatic, from jaxcgt's first call on: `relieve_memory_maps` keeps a long
session from crashing in XLA compilation once it has loaded too many executables.
"""

from __future__ import annotations

import math
import os
import warnings

import jax
import numpy as np

__all__ = ["configure_host_devices", "configure_compilation_cache", "configure_fast_compile",
           "FAST_COMPILE_FLAG", "DEVICE_COUNT_ENV",
           "usable_cores", "cgroup_cpu_quota", "cache_dir", "cache_environment",
           "relieve_memory_maps", "memory_maps", "max_map_count"]

#: the environment variable JAX reads its CPU device count from (children inherit it)
DEVICE_COUNT_ENV = "JAX_NUM_CPU_DEVICES"


def usable_cores() -> int:
    """The cores this process can keep busy: its CPU affinity, capped by the CPU quota of
    its cgroup (a container's ``--cpus``, a Kubernetes CPU limit), at least 1.

    `os.cpu_count` counts the host's cores: in a container limited to 2 CPUs on a 64-core
    host it would ask for 64 XLA devices, each with its own traversal loop, on 2 CPUs'
    worth of time."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):            # no affinity on this platform
        n = os.cpu_count() or 1
    quota = cgroup_cpu_quota()
    if quota is not None:
        n = min(n, math.ceil(quota))
    return max(1, n)


def cgroup_cpu_quota(root: str = "/sys/fs/cgroup", proc: str = "/proc/self/cgroup"):
    """The tightest CPU quota, in CPUs, of this process's cgroup and its ancestors (cgroup
    v2 ``cpu.max``, or v1 ``cpu.cfs_quota_us / cpu.cfs_period_us``); None where there is
    none or it cannot be read (not Linux, no cgroup file system)."""
    try:
        with open(proc) as f:
            entries = [line.strip().split(":", 2) for line in f]
    except OSError:
        return None
    quotas = []
    for entry in entries:
        if len(entry) != 3:
            continue
        _, controllers, path = entry
        if controllers == "":                    # v2: one hierarchy
            bases, read = [root], _cpu_max
        elif "cpu" in controllers.split(","):    # v1: the cpu controller's own mount
            bases, read = [os.path.join(root, controllers), os.path.join(root, "cpu")], _cfs
        else:
            continue
        parts = [p for p in path.split("/") if p]
        for base in bases:
            # the cgroup and each ancestor (in a cgroup namespace the path is "/")
            for k in range(len(parts), -1, -1):
                q = read(os.path.join(base, *parts[:k]))
                if q is not None:
                    quotas.append(q)
    return min(quotas) if quotas else None


def _read(path: str):
    try:
        with open(path) as f:
            return f.read().split()
    except OSError:
        return None


def _cpu_max(folder: str):
    """A v2 ``cpu.max`` (``"max 100000"`` or ``"<quota> <period>"``) in CPUs, or None."""
    words = _read(os.path.join(folder, "cpu.max"))
    if not words or words[0] == "max":
        return None
    return _ratio(words[0], words[1] if len(words) > 1 else "100000")


def _cfs(folder: str):
    """A v1 CFS quota in CPUs (a quota of -1: none), or None."""
    quota = _read(os.path.join(folder, "cpu.cfs_quota_us"))
    period = _read(os.path.join(folder, "cpu.cfs_period_us"))
    if not quota or not period:
        return None
    return _ratio(quota[0], period[0])


def _ratio(quota: str, period: str):
    try:
        q, p = int(quota), int(period)
    except ValueError:
        return None
    return q / p if q > 0 and p > 0 else None


def configure_host_devices(count: int | None = None) -> int | None:
    """Ask XLA for ``count`` CPU devices: one per core by default (`usable_cores`; or
    ``$JAXCGT_HOST_DEVICES``; ``0`` there opts out, and so does a count already given in
    ``$JAX_NUM_CPU_DEVICES`` or ``XLA_FLAGS``). Returns the count asked for, or None when
    left to the environment.

    Call it once, right after ``import jaxcgt`` and before any JAX computation: JAX fixes
    its devices when its backend starts. Called later with a different count it raises
    RuntimeError (a notebook: restart the kernel and make it the first cell, or set
    ``JAX_NUM_CPU_DEVICES`` before starting Jupyter). It only changes the CPU platform.
    """
    if count is None:
        want = os.environ.get("JAXCGT_HOST_DEVICES", "")
        if (want == "0" or os.environ.get(DEVICE_COUNT_ENV)
                or "--xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")):
            return None
        count = int(want) if want.isdigit() else usable_cores()
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a positive int, got {count!r}")
    count = int(count)
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        have = len(jax.devices("cpu"))
        if have != count:
            raise RuntimeError(
                f"jaxcgt.configure_host_devices({count}): JAX has already started with "
                f"{have} CPU device(s). Call it right after importing jaxcgt, before any JAX "
                "computation (in a notebook: restart the kernel and make it the first cell), "
                f"or set {DEVICE_COUNT_ENV}={count} in the environment") from None
    return count


#: the XLA flag `configure_fast_compile` adds: XLA:CPU's per-op LLVM emitters instead of its
#: fusion emitters
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"


def configure_fast_compile() -> bool:
    """Make XLA:CPU compile with its older emitters, for a process that compiles more than
    it runs (a test suite, a notebook trying many scenes). Returns True when the flag is set.

    Measured on Marbles, the first build, traversal and 512x512 frame compiled in 25-28 s
    instead of 39-40 s. The programs then ran 15-30% slower: build 8-9 -> 10-11 ms,
    traversal 25-28 -> 32-34 ms, frame 102-104 -> 116-134 ms. Their floats differ in the
    last bits: 311 of 106K hit distances, by at most 4 ulps. No other flag of XLA:CPU
    that was tried shortened its compiles (BENCHMARKS.md).

    Like `configure_host_devices`, call it before any JAX computation. It sets the flag in
    ``XLA_FLAGS``, which XLA reads when its backend starts and child processes inherit.
    Called later it raises RuntimeError, unless the flag is already set.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if FAST_COMPILE_FLAG in flags.split():
        return True
    from jax._src import xla_bridge
    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "jaxcgt.configure_fast_compile(): JAX has already started its backend, so XLA "
            "has read its flags. Call it right after importing jaxcgt, before any JAX "
            "computation (in a notebook: restart the kernel and make it the first cell), "
            f"or put {FAST_COMPILE_FLAG} in XLA_FLAGS")
    os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAG}".strip()
    return True


#: programs that compile faster than this are not worth a file (JAX's default is 1 s, which
#: leaves out most of a frame's small stages)
CACHE_MIN_COMPILE_S = 0.1

#: the cache's size bound (least recently used entries go first). A bound also makes JAX
#: lock the folder around each read and write, so processes compiling the same program at
#: once (the farm's workers, the processes of one distributed frame) never read a
#: half-written entry
CACHE_MAX_BYTES = 4 << 30


def cache_dir() -> str | None:
    """Where `configure_compilation_cache` puts executables by default:
    ``$JAXCGT_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxcgt/xla`` (``~/.cache/jaxcgt/xla``);
    None when ``$JAXCGT_CACHE_DIR`` is ``0`` or ``off`` (the opt-out)."""
    env = os.environ.get("JAXCGT_CACHE_DIR", "")
    if env.lower() in ("0", "off", "none"):
        return None
    if env:
        return os.path.abspath(os.path.expanduser(env))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxcgt", "xla")


def configure_compilation_cache(path: str | None = None) -> str | None:
    """Keep compiled XLA executables on disk in ``path`` (default: `cache_dir`), so that
    repeated runs and fresh processes skip compilation. Returns the folder, or None when
    opted out (``JAXCGT_CACHE_DIR=0``), when the folder cannot be made, or when one was
    already set (by JAX's own ``JAX_COMPILATION_CACHE_DIR`` or an earlier call). Entries
    are keyed by the program, the devices and the XLA flags, so a stale entry is never
    used; delete the folder to reclaim space (it is kept under 4 GiB, least recently used
    first). Call it before the first compilation."""
    if jax.config.jax_compilation_cache_dir:
        return None
    path = os.path.abspath(os.path.expanduser(path)) if path else cache_dir()
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:                  # a read-only home: run without the cache
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return path


def cache_environment() -> dict:
    """The environment variables that give a child process this process's compilation
    cache (empty when there is none)."""
    path = jax.config.jax_compilation_cache_dir
    if not path:
        return {}
    return {"JAX_COMPILATION_CACHE_DIR": path,
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": str(CACHE_MIN_COMPILE_S),
            "JAX_COMPILATION_CACHE_MAX_SIZE": str(CACHE_MAX_BYTES)}


#: the event JAX records after every executable it compiles or loads from the persistent cache
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"

#: share of ``vm.max_map_count`` in use past which `relieve_memory_maps` clears JAX's caches
MAP_SHARE = 0.5

#: count the mappings once this much compile time, or this many compilations, went by
#: since the last count (reading ``/proc/self/maps`` takes 10-70 ms at 5-30K mappings; a
#: traversal compiles in seconds and adds ~1,400, a small program in milliseconds and ~19)
COUNT_EVERY_S, COUNT_EVERY_N = 0.5, 100

_maps = {"watching": False, "limit": 0, "full": False, "floor": 0, "since_s": 0.0,
         "since_n": 0}


def memory_maps() -> int:
    """This process's memory mappings (lines of ``/proc/self/maps``; 0 where there is none)."""
    try:
        with open("/proc/self/maps", "rb") as fh:
            return sum(1 for _ in fh)
    except OSError:
        return 0


def max_map_count() -> int:
    """Linux's ``vm.max_map_count`` (0 where it cannot be read)."""
    try:
        with open("/proc/sys/vm/max_map_count") as fh:
            return int(fh.read())
    except (OSError, ValueError):
        return 0


def _after_compile(event: str, duration: float, **_) -> None:
    if event != _COMPILE_EVENT or _maps["full"]:
        return
    _maps["since_s"] += duration
    _maps["since_n"] += 1
    if _maps["since_s"] >= COUNT_EVERY_S or _maps["since_n"] >= COUNT_EVERY_N:
        _maps["since_s"], _maps["since_n"] = 0.0, 0
        _maps["full"] = memory_maps() > max(MAP_SHARE * _maps["limit"], _maps["floor"])


def _outside_traces() -> bool:
    try:
        from jax._src.core import trace_state_clean
    except ImportError:                        # never clear where it cannot be told
        return False
    return trace_state_clean()


def relieve_memory_maps() -> bool:
    """Clear JAX's compiled-program caches once this process's memory mappings pass
    `MAP_SHARE` of ``vm.max_map_count``, before they run out; True when it cleared them.

    Every loaded XLA:CPU executable maps three pages a kernel: a CGT traversal about 1,400
    mappings, a full frame's programs about 4,400. Linux refuses ``mmap`` past
    ``vm.max_map_count`` (65,530 by default), and LLVM's JIT then fails inside a compile and
    the process dies, about 45 traversal programs into a session. jaxcgt's
    entry points call this outside any trace; it registers one JAX monitoring listener on
    its first call, counts the mappings after compilations (`COUNT_EVERY_S`), and clears
    (with a warning) at the next call. Programs used again are compiled again, or loaded from the
    persistent cache. ``$JAXCGT_MAP_GUARD=0`` turns it off."""
    if not _maps["watching"]:
        _maps["watching"] = True
        _maps["limit"] = max_map_count()
        if (not _maps["limit"] or not memory_maps()
                or os.environ.get("JAXCGT_MAP_GUARD", "") in ("0", "off")):
            return False
        jax.monitoring.register_event_duration_secs_listener(_after_compile)
    if not _maps["full"] or not _outside_traces():
        return False
    _maps["full"] = False
    before = memory_maps()
    if before <= max(MAP_SHARE * _maps["limit"], _maps["floor"]):
        return False                           # cleared since (`jax.clear_caches` elsewhere)
    jax.clear_caches()
    after = memory_maps()
    # executables that something else still holds stay mapped: clear again only after the
    # mappings have grown by another quarter of the limit
    _maps["floor"] = after + _maps["limit"] // 4
    warnings.warn(f"jaxcgt cleared JAX's caches: {before} memory mappings of a limit of "
                  f"{_maps['limit']} (vm.max_map_count) were in use, mostly by loaded XLA "
                  f"executables ({after} now), and a compilation past the limit aborts the "
                  "process. Programs used again compile again (JAXCGT_MAP_GUARD=0 turns this "
                  "off).", RuntimeWarning, stacklevel=3)
    return True
