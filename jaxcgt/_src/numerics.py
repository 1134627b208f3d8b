"""Safe arithmetic shared by every stage, so no stage invents its own epsilon."""

import functools

import jax
import jax.numpy as jnp

EPS = 1e-12


def safe_div(a, b, eps=EPS):
    """``a / b`` with ``b`` pushed away from zero (sign kept); finite gradients."""
    b_safe = jnp.where(jnp.abs(b) < eps, jnp.where(b < 0, -eps, eps), b)
    return a / b_safe


def sum_last(x, keepdims=False):
    """Sum over the last axis; a short one (3-vectors) by explicit adds: XLA:CPU runs a
    reduction over a minor axis of 3 through a generic kernel several times slower than
    the same adds fused into their producers (Hand's shadow rays on one device: 117 -> 50
    ms)."""
    if x.shape[-1] > 4:
        return jnp.sum(x, axis=-1, keepdims=keepdims)
    out = functools.reduce(jnp.add, [x[..., k] for k in range(x.shape[-1])])
    return out[..., None] if keepdims else out


def divmod_exact(a, b):
    """``(a // b, a % b)`` (floor division, as `jnp.floor_divide` and `jnp.mod`) for int32
    ``a`` and ``b >= 1``, exact for every int32, without an integer division: XLA:CPU runs
    those lane by lane (a 33-lane window's ``%`` and ``//`` were 3-4 ms of a 160 ms
    traversal, a texture's four wraps 12 of a 160 ms pixel pass). A float quotient of an
    int32 is off by at most a few hundred, a second one of the remainder by at most 1, and
    two selects finish (int32 products wrap, the remainders do not)."""
    a = jnp.asarray(a, jnp.int32)
    b = jnp.asarray(b, jnp.int32)
    bf = b.astype(jnp.float32)
    q = jnp.zeros_like(a + b)
    r = a + jnp.zeros_like(q)
    for _ in range(2):
        k = jnp.floor(r.astype(jnp.float32) / bf).astype(jnp.int32)
        q, r = q + k, r - k * b
    low, high = r < 0, r >= b
    q = jnp.where(low, q - 1, jnp.where(high, q + 1, q))
    return q, jnp.where(low, r + b, jnp.where(high, r - b, r))


def max_last(x):
    """Maximum over a short last axis by explicit maxima (see `sum_last`)."""
    if x.shape[-1] > 4:
        return jnp.max(x, axis=-1)
    return functools.reduce(jnp.maximum, [x[..., k] for k in range(x.shape[-1])])


def prefix_sum(x):
    """Inclusive prefix sum of a 1-D integer array, bit for bit `jnp.cumsum` (integer adds
    are associative, wrap-around included). As `lax.associative_scan` (shifted slices and
    adds): XLA:CPU runs `cumsum` as a tree of windowed reductions, 1.8-2.6x slower on a
    build's 1-4M entries (BENCHMARKS.md, 2026-12-22). Inside the traversal's step, on
    tens of lanes, shifted adds did not pay (measured 2026-12-21): it keeps `cumsum`."""
    return _scan(jnp.add, x)


def prefix_max(x):
    """Inclusive running maximum of a 1-D integer array, bit for bit `lax.cummax`, 3-4x
    faster on XLA:CPU at a build's sizes (see `prefix_sum`)."""
    return _scan(jnp.maximum, x)


def _scan(op, x):
    if x.ndim != 1 or not jnp.issubdtype(x.dtype, jnp.integer):
        raise TypeError(f"a 1-D integer array expected, got {x.dtype}{list(x.shape)}")
    return x if x.shape[0] <= 1 else jax.lax.associative_scan(op, x)


def safe_norm(x, axis=-1, keepdims=False, eps=EPS):
    """Euclidean norm whose gradient is finite at zero."""
    if axis in (-1, x.ndim - 1):
        sq = sum_last(x * x, keepdims=keepdims)
    else:
        sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    return jnp.sqrt(jnp.maximum(sq, eps * eps))


def safe_normalize(x, axis=-1, eps=EPS):
    """``x / |x|``; the zero vector maps to zero with a finite gradient."""
    return x / safe_norm(x, axis=axis, keepdims=True, eps=eps)


def next_pow2(n: int) -> int:
    n = max(int(n), 1)
    return 1 << (n - 1).bit_length()


def next_bucket(n: int) -> int:
    """Smallest ``m * 2**k >= n`` with ``4 <= m <= 8``: buckets a quarter octave apart, at
    most 25% over ``n`` (a power of two wastes up to 100%, and a build sorts its whole
    bucket), still few enough that a growing count compiles few shapes."""
    n = max(int(n), 1)
    k = n.bit_length() - 3
    if k <= 0:
        return n
    return -(-n >> k) << k


def fence(tree, key=None):
    """``tree`` unchanged, its arrays computed once here (in value and derivatives).

    XLA:CPU fuses a long elementwise chain into each of its consumers and recomputes it in
    every one of them: a frame's shading in the same pass as its surface record ran 140
    against 69 ms fenced (Marbles, 1024x1024). `jax.lax.optimization_barrier` does not stop
    it on the CPU (XLA drops the barrier before fusing); the operands of a conditional are
    always materialised. Its predicate, from ``key`` (any array; default the first of
    ``tree``), is true for every value but not a constant XLA can fold (the two branches
    must differ, or XLA merges them). Under `vmap` ``key`` must not be batched (say an
    array closed over), or the conditional becomes a select and fences nothing."""
    leaves = jax.tree.leaves(tree)
    key = leaves[0] if key is None and leaves else key
    if key is None or not jnp.size(key):
        return tree
    first = jnp.ravel(key)[0].astype(jnp.float32)
    always = (jax.lax.bitcast_convert_type(first, jnp.int32) | 1) != 0
    return jax.lax.cond(always, lambda x: x, lambda x: jax.tree.map(jnp.zeros_like, x), tree)


def zeros_of(fn, *args):
    """Zeros shaped as ``fn(*args)``'s result, without ``fn``'s code in the program (a
    loop's carry before its first trip fills it: one copy of that code, not two)."""
    return jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(fn, *args))


def pow2(k):
    """``(a, b)``, normal floats with ``a * b == 2.0 ** k`` exactly, for int32 ``k`` in
    [-252, 254] (one float covers only [-126, 127]). ``k >> 1`` is ``floor(k / 2)`` in
    two's complement; jnp's ``k // 2`` costs about 20 operations for the signs."""
    k1 = k >> 1
    f = lambda e: jax.lax.bitcast_convert_type((e + 127) << 23, jnp.float32)   # noqa: E731
    return f(k1), f(k - k1)


def scale_rays(o, d, tmin, tmax, k=None):
    """The rays with directions times ``2 ** k`` and intervals divided by it, per ray
    (``k`` int32, the rays' shape less the last axis of ``d``; None: unchanged). Exact, and
    every traversal is equivariant under it (``t`` divides by ``2 ** k``): the search runs
    on directions of about unit length (`query.direction_exponent`). Applied where a
    traversal reads a packet's or a lane's rays, so no scaled copy of a whole batch is
    kept (on one device, 1M rays: 40 MB of temporaries, which glibc maps afresh on every
    run)."""
    if k is None:
        return o, d, tmin, tmax
    ia, ib = pow2(-k)
    return o, scale_directions(d, k), tmin * ia * ib, tmax * ia * ib


def scale_directions(d, k=None):
    """``d (..., 3)`` times ``2 ** k (...)``, exactly (`scale_rays`' directions)."""
    if k is None:
        return d
    a, b = pow2(k)
    return d * a[..., None] * b[..., None]
