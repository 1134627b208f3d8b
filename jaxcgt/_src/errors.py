"""Result codes: failures detected inside jit travel back as bit flags, raised outside.

Concrete inputs are checked on the host before anything is traced (`query`, `render`), with
messages that name the argument. Inside an outer `jax.jit` / `jax.vmap` the values are not
known when the function is traced, so the same checks run on device and produce a
`ResultCode`; by default (``errors="raise"``) a failing code raises when the computation
runs (surfacing as a `JaxRuntimeError` that carries the message below), and with
``errors="return"`` the code is returned next to the result for batching users to inspect
with `check` or `describe`. A failed query never returns a silently wrong picture: its hits
are all misses (``prim = -1``).
"""

from __future__ import annotations

import enum
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["ResultCode", "check", "describe", "result_code", "ray_codes", "any_code",
           "ERRORS", "raise_in_jit",
           "did_you_mean",
           "MemoryBudgetError", "memory_budget", "COORD_MAX", "tiny_directions"]

ERRORS = ("raise", "return")

#: largest |coordinate| of a vertex or ray origin: the intersection test multiplies two
#: coordinate differences, which must stay inside float32's range (3.4e38)
COORD_MAX = 1e18


class ResultCode(enum.IntFlag):
    """Bit flags of a query's result code (0: success); ``.message`` says what failed."""

    OK = 0
    GRID_OVERFLOW = 1           # the grid needed more references than its bucket holds
    NONFINITE_RAYS = 2          # NaN / inf in origins or directions
    ZERO_DIRECTION = 4          # a direction of length zero
    BAD_INTERVAL = 8            # tmin > tmax, or NaN in them
    NONFINITE_VERTICES = 16     # NaN / inf in a frame's vertices
    COORD_RANGE = 32            # a vertex or origin coordinate beyond +-COORD_MAX
    TINY_DIRECTION = 64         # a direction whose largest component is denormal
    T_RANGE = 128               # a hit's t does not fit float32 in the caller's units
    BAD_FRAME = 256             # bad camera or lights (NaN / inf, no view, negative intensity)

    @property
    def message(self) -> str:
        return _MESSAGES.get(int(self), "ok" if int(self) == 0 else describe(int(self)))


_MESSAGES = {
    ResultCode.GRID_OVERFLOW: "the grid overflowed its reference capacity (rebuild it with "
                              "jaxcgt.build_grid, which grows the bucket)",
    ResultCode.NONFINITE_RAYS: "origins or directions contain NaN or inf",
    ResultCode.ZERO_DIRECTION: "directions contain zero-length vectors",
    ResultCode.BAD_INTERVAL: "tmin > tmax (or NaN) for some rays",
    ResultCode.NONFINITE_VERTICES: "vertices contain NaN or inf",
    ResultCode.COORD_RANGE: f"coordinates beyond +-{COORD_MAX:.0e} (the intersection test's "
                            "float32 products would overflow; move the scene nearer the "
                            "origin or rescale it)",
    ResultCode.TINY_DIRECTION: "directions shorter than 1.2e-38 (denormal: XLA flushes them "
                               "to zero; scale them up)",
    ResultCode.BAD_FRAME: "the camera or lights contain NaN or inf, a light intensity is "
                          "negative, or the camera has no view (eye at its target, up along "
                          "the view, fov outside (0, 180))",
    ResultCode.T_RANGE: "a hit's t overflows or underflows float32 in the units of its "
                        "direction (scale the directions towards unit length)",
}


def describe(code) -> str:
    """Human-readable list of the failures in ``code`` ("ok" for 0)."""
    c = int(np.bitwise_or.reduce(np.asarray(code, np.int64).ravel())) if np.size(code) else 0
    if c == 0:
        return "ok"
    return "; ".join(msg for bit, msg in _MESSAGES.items() if c & bit)


def check(code) -> None:
    """Raise `ValueError` if (any element of) ``code`` is not `ResultCode.OK`."""
    if np.any(np.asarray(code) != 0):
        raise ValueError(f"jaxcgt: {describe(code)}")


def tiny_directions(directions):
    """``(N,) bool``: directions whose largest component is denormal (not zero), found with
    integer arithmetic because XLA:CPU flushes denormal floats to zero (per coordinate, so
    that it fuses into `ray_codes`' one pass)."""
    bits = [lax.bitcast_convert_type(jnp.asarray(directions[..., k], jnp.float32), jnp.int32)
            & 0x7FFFFFFF for k in range(3)]
    mag = functools.reduce(jnp.maximum, bits)
    return (mag > 0) & (mag < 0x00800000)


def ray_codes(origins, directions, tmin, tmax):
    """``(N,) int32``: each ray's `ResultCode` bits, elementwise per coordinate (one pass
    over the rays, fused; as a dozen reductions over ``(N, 3)`` the checks took 6-8 ms a
    million rays)."""
    o = [origins[..., k] for k in range(3)]
    d = [directions[..., k] for k in range(3)]
    finite = functools.reduce(jnp.logical_and, [jnp.isfinite(x) for x in o + d])
    tiny = tiny_directions(directions)
    zero = functools.reduce(jnp.logical_and, [x == 0 for x in d]) & ~tiny
    far = functools.reduce(jnp.logical_or, [jnp.abs(x) > COORD_MAX for x in o])
    interval = jnp.isnan(tmin) | jnp.isnan(tmax) | (tmin > tmax)
    flags = [(~finite, ResultCode.NONFINITE_RAYS), (zero, ResultCode.ZERO_DIRECTION),
             (tiny, ResultCode.TINY_DIRECTION), (far, ResultCode.COORD_RANGE),
             (interval, ResultCode.BAD_INTERVAL)]
    return functools.reduce(jnp.bitwise_or, [jnp.where(c, jnp.int32(b), jnp.int32(0))
                                            for c, b in flags])


def any_code(codes):
    """``() int32``: the bitwise or of ``codes``."""
    return lax.reduce(codes, jnp.int32(0), lax.bitwise_or, tuple(range(codes.ndim)))


def result_code(grid=None, origins=None, directions=None, tmin=None, tmax=None,
                vertices=None):
    """``() int32`` code of the given arrays, computed with jax.numpy (works under jit)."""
    code = jnp.int32(0)

    def flag(cond, bit):
        return jnp.where(cond, jnp.int32(bit), jnp.int32(0))
    if grid is not None:
        code |= flag(grid.overflowed, ResultCode.GRID_OVERFLOW)
    if origins is not None:
        n = origins.shape[:-1]
        t0 = jnp.broadcast_to(0.0 if tmin is None else tmin, n)
        t1 = jnp.broadcast_to(jnp.inf if tmax is None else tmax, n)
        code |= any_code(ray_codes(origins, directions, t0, t1))
    if vertices is not None:
        code |= flag(~jnp.all(jnp.isfinite(vertices)), ResultCode.NONFINITE_VERTICES)
        code |= flag(jnp.any(jnp.abs(vertices) > COORD_MAX), ResultCode.COORD_RANGE)
    return code


def _raise_callback(code):
    check(code)
    return np.zeros(np.shape(code), np.int32)


def did_you_mean(name: str, choices) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices`` (or ``""``)."""
    import difflib

    close = difflib.get_close_matches(str(name), list(choices), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def raise_in_jit(code, outputs):
    """Make a traced ``code`` raise when the computation runs; returns ``outputs`` made to
    depend on the check, so that it cannot be optimised away.

    A `jax.pure_callback` (not a `jax.debug.callback`: an error raised there also poisons
    the runtime's effect tokens and resurfaces at exit) returns zeros or raises; the
    outputs are selected through it.
    """
    ok = jax.pure_callback(_raise_callback, jax.ShapeDtypeStruct(jnp.shape(code), jnp.int32),
                           code, vmap_method="expand_dims") == 0

    def tie(a):
        fill = jnp.nan if jnp.issubdtype(a.dtype, jnp.floating) else (
            False if a.dtype == jnp.bool_ else -1)
        return jnp.where(ok, a, jnp.asarray(fill, a.dtype))
    return jax.tree.map(tie, outputs)


class MemoryBudgetError(MemoryError):
    """A build would need more memory than the configured budget (raised before
    allocating anything)."""


def _parse_bytes(text: str) -> int:
    t = text.strip().upper().rstrip("B")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}.get(t[-1:], 1)
    return int(float(t[:-1] if mult > 1 else t) * mult)


def memory_budget(budget=None) -> int:
    """Bytes a single build may use: ``budget`` (int or "8G"), else ``$JAXCGT_MEMORY_BUDGET``,
    else three quarters of physical memory."""
    if budget is None:
        budget = os.environ.get("JAXCGT_MEMORY_BUDGET")
    if budget is None:
        try:
            return int(0.75 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
        except (ValueError, OSError, AttributeError):
            return 1 << 34
    return _parse_bytes(budget) if isinstance(budget, str) else int(budget)
