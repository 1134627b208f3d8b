"""Static configuration: what a query or a frame is asked to do, checked once, passed whole.

Three frozen (hashable) dataclasses, validated when they are made:

- `CGTConfig`: the packet traversal's own knobs (fetch and test widths, window, mailbox...).
- `TraceConfig`: how rays are traced: ``method``, ``packet_size``, ``devices``, ``tiles`` and
  a `CGTConfig`.
- `RenderConfig`: a `TraceConfig` plus what a frame adds: ``mode`` and ``shadows``.

Entry points take ``config=`` and the common options as keywords; `resolve` merges them, so
``intersect(grid, o, d, method="dda")`` and ``intersect(grid, o, d,
config=TraceConfig(method="dda"))`` mean the same. The allowed values live here only (the
CLI's choices are these tuples).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

__all__ = ["CGTConfig", "TraceConfig", "RenderConfig", "resolve", "METHODS", "PACKET_SIZES",
           "TILES", "MODES"]

#: traversal methods: coherent grid traversal, single-ray 3D-DDA, every ray x every triangle
METHODS = ("cgt", "dda", "brute")
#: packet side P (packets are P x P rays, in the camera's tile order)
PACKET_SIZES = (4, 8, 16)
#: tile-to-device assignments (see `jaxcgt.tile_order`)
TILES = ("interleaved", "strided", "contiguous")
#: frame modes: primary rays with eye-light shading, or shading + textures + shadows
MODES = ("raycast", "full")


def traced(*trees) -> bool:
    """Whether any leaf of ``trees`` is a tracer (under an outer jit, grad or vmap), so
    its values are unknown here: checks and static choices then move to the device."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))


def one_of(name, value, allowed):
    """Raise ValueError unless ``value`` is one of ``allowed``."""
    if value not in allowed or isinstance(value, bool):
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


def _positive_int(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def _flag(name, value):
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")


def check_devices(devices):
    """None (every device), ``"all"`` or a positive int."""
    if devices is None or devices == "all":
        return
    if (isinstance(devices, bool) or not isinstance(devices, (int, np.integer))
            or devices < 1):
        raise ValueError(f"devices must be None, 'all' or a positive int, got {devices!r}")


@dataclasses.dataclass(frozen=True)
class CGTConfig:
    """The packet traversal's knobs (a jit static argument). ``packet_size`` and
    ``stats`` are set by the query from its `TraceConfig` and call; ``any_hit`` is what
    `cgt.trace_cgt` stops at unless its call passes the flag (a query passes it traced:
    one program for first hits and shadow rays); the rest tune speed and never change a
    hit."""

    packet_size: int = 8      # P: packets are P x P rays
    fetch: int = 48           # references fetched per iteration
    test: int = 12            # triangles tested against the packet per iteration
    window: int = 32          # cell runs (segments) visible to one fetch
    lookahead: int = 16       # slices visible to one fetch
    top_window: int = 8       # two-level grids: top cells one scan looks at
    top_lookahead: int = 8    # two-level grids: slices one scan looks at
    mailbox_size: int = 64    # per-packet mailbox: a table of tested ids (a power of 2)
    mailbox: bool = True
    cull: bool = True
    any_hit: bool = False
    stats: bool = False
    batch: int | None = None  # packet slots (persistent) or packets per vmapped while-loop
    dda_batch: int = 256      # lanes of the fallback DDA (rays in flight at once)
    persistent: bool = True   # refill a finished packet's slot with the next packet
    refill: int | None = None  # most slots refilled per iteration (persistent)
    drain: int | None = None  # slots that finish the last walks once none is queued
    # None: by the cores each XLA device has to itself (`cgt.slot_widths`)
    two_pass: bool = True     # walk a packet a second time for its second (axis, sign) bin
    split: bool = True        # or for its second half, where one frustum spans a wide gap

    def __post_init__(self):
        one_of("packet_size", self.packet_size, PACKET_SIZES)
        for name in ("fetch", "test", "window", "lookahead", "top_window", "top_lookahead",
                     "mailbox_size", "dda_batch"):
            _positive_int(name, getattr(self, name))
        for name in ("batch", "refill", "drain"):
            if getattr(self, name) is not None:
                _positive_int(name, getattr(self, name))
        for name in ("mailbox", "cull", "any_hit", "stats", "persistent", "two_pass",
                     "split"):
            _flag(name, getattr(self, name))
        if self.mailbox_size & (self.mailbox_size - 1):
            raise ValueError(f"mailbox_size must be a power of 2, got {self.mailbox_size}")


@dataclasses.dataclass(frozen=True)
class TraceConfig:
    """How rays are traced. ``devices``: None (every device for concrete rays, one inside
    a caller's trace), ``"all"`` or a positive int; ``tiles``: how packets are dealt to
    devices (`TILES`). Neither changes a hit."""

    method: str = "cgt"
    packet_size: int = 8
    devices: int | str | None = None
    tiles: str = "interleaved"
    cgt: CGTConfig = CGTConfig()

    def __post_init__(self):
        one_of("method", self.method, METHODS)
        one_of("packet_size", self.packet_size, PACKET_SIZES)
        one_of("tiles", self.tiles, TILES)
        check_devices(self.devices)
        if not isinstance(self.cgt, CGTConfig):
            raise TypeError(f"cgt must be a jaxcgt.CGTConfig, got {type(self.cgt)}")

    def traversal(self, any_hit: bool = False, stats: bool = False) -> CGTConfig:
        """The `CGTConfig` a query runs: this config's packets, the call's hit kind."""
        return dataclasses.replace(self.cgt, packet_size=self.packet_size,
                                   any_hit=bool(any_hit), stats=bool(stats))


@dataclasses.dataclass(frozen=True)
class RenderConfig(TraceConfig):
    """How a frame is rendered: a `TraceConfig` plus ``mode`` (`MODES`), ``shadows``
    (trace shadow rays in ``"full"`` mode; False: every light visible), ``silhouettes``
    (derivatives of the image include the motion of its edges, see `jaxcgt.visibility`;
    the image itself never changes) and ``edge_samples`` (samples along those edges per
    differentiated frame; None: `jaxcgt.visibility.default_samples`)."""

    mode: str = "full"
    shadows: bool = True
    silhouettes: bool = True
    edge_samples: int | None = None

    def __post_init__(self):
        super().__post_init__()
        one_of("mode", self.mode, MODES)
        _flag("shadows", self.shadows)
        _flag("silhouettes", self.silhouettes)
        if self.edge_samples is not None:
            _positive_int("edge_samples", self.edge_samples)


_CGT_OPTIONS = frozenset(f.name for f in dataclasses.fields(CGTConfig)) - {
    "packet_size", "any_hit", "stats"}


def resolve(cls, config=None, **options):
    """``config`` (default ``cls()``) with the options that are not None replaced; names
    of `CGTConfig` fields (``mailbox``, ``cull``, ``fetch``, ...) go to its ``cgt``."""
    if config is None:
        config = cls()
    elif not isinstance(config, cls):
        raise TypeError(f"config must be a jaxcgt.{cls.__name__}, got {type(config)}")
    given = {k: v for k, v in options.items() if v is not None}
    own = {f.name for f in dataclasses.fields(cls)}
    unknown = set(given) - own - _CGT_OPTIONS
    if unknown:
        raise TypeError(f"unknown option(s) {sorted(unknown)} for {cls.__name__}")
    cgt = {k: given.pop(k) for k in list(given) if k in _CGT_OPTIONS and k not in own}
    if cgt:
        given["cgt"] = dataclasses.replace(config.cgt, **cgt)
    return dataclasses.replace(config, **given) if given else config
