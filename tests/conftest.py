"""Shared test helpers: scenes on disk, ray generators and the hit comparator."""

from __future__ import annotations

import contextlib
import os

import numpy as np
import pytest
from hypothesis import settings

import jax
import jaxcgt
from jaxcgt._src import runtime
from jaxcgt._src.runtime import max_map_count, memory_maps

jaxcgt.configure_fast_compile()        # the suite compiles more than it runs: see
                                        # test_the_default_compiler_gives_the_suites_hits
jaxcgt.configure_host_devices()        # one XLA device per core, as the CLI does
jaxcgt.configure_compilation_cache()    # as the CLI does: modules and subprocesses share it

from reference import reference_intersect  # noqa: E402

# the library mixes no dtypes implicitly: any int/float or float32/float64 promotion in it
# is an error under strict promotion (tests opt out where they build float64 references)
jax.config.update("jax_numpy_dtype_promotion", "strict")

settings.register_profile("ci", max_examples=12, deadline=None, derandomize=True,
                          print_blob=True)
settings.register_profile("long", max_examples=400, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

try:
    SHARED = jaxcgt.shared_root()           # the library's one resolver ($JAXCGT_SHARED, ...)
except FileNotFoundError:
    SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "scenes")

#: the event `jax.monitoring` reports whenever a program is lowered for compilation: once per
#: new executable, whether XLA then compiles it or loads it from the persistent cache
LOWERING_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"


@contextlib.contextmanager
def count_compiles():
    """``with count_compiles() as n: ...``: ``n[0]`` programs were compiled (or loaded
    from the persistent compilation cache) inside.

    Counts every new executable in the process (sharded programs included, which a jitted
    function's own ``_cache_size`` does not see)."""
    count = [0]
    with _on_lowering(lambda name: count.__setitem__(0, count[0] + 1)):
        yield count


@contextlib.contextmanager
def compiled_programs():
    """``with compiled_programs() as names: ...``: the names of the programs lowered inside
    (as `count_compiles` counts them: ``jit(_sharded)`` for a traversal over the devices)."""
    names = []
    with _on_lowering(lambda name: names.append(str(name))):
        yield names


@contextlib.contextmanager
def _on_lowering(record):
    """``record(program name)`` for each program lowered inside."""
    def listener(event, duration, fun_name=None, **kw):
        if event == LOWERING_EVENT:
            record(fun_name)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def shared_scene(*parts):
    path = os.path.join(SHARED, *parts)
    if not os.path.exists(path):
        pytest.skip(f"shared scene not available: {path}")
    return path


def camera_rays(lo, hi, n_side, P=8, seed=0, offset=(0.3, 0.4, 1.2), spread=0.45):
    """Primary rays of a pinhole camera looking at the box centre, in P x P tile order."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c = (lo + hi) / 2
    r = np.linalg.norm(hi - lo)
    eye = c + np.asarray(offset) * r
    fwd = (c - eye) / np.linalg.norm(c - eye)
    right = np.cross(fwd, [0, 1, 0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    ys, xs = np.mgrid[0:n_side, 0:n_side]
    order = np.lexsort(((xs % P).ravel(), (ys % P).ravel(), (xs // P).ravel(), (ys // P).ravel()))
    sx = (xs.ravel()[order] + 0.5) / n_side * 2 - 1
    sy = 1 - (ys.ravel()[order] + 0.5) / n_side * 2
    d = fwd + spread * (sx[:, None] * right + sy[:, None] * up)
    o = np.broadcast_to(eye, d.shape)
    return o.astype(np.float32), d.astype(np.float32)


def assert_hits_match(hits, tris, o, d, tmin=0.0, tmax=np.inf, ref=None, scale=None,
                      bary_tol=1e-3, max_ties=None, label=""):
    """Same ``prim`` as the float64 reference except for ties, ``t`` to float32 rounding.

    A disagreement is a tie only when both answers are (near-)exact: the other triangle is
    hit within ``bary_tol`` of its border at the same ``t``, or the ray grazes an edge."""
    tris = np.asarray(tris, np.float64)
    o = np.asarray(o, np.float64)
    d = np.asarray(d, np.float64)
    n = len(o)
    if ref is None:
        ref = reference_intersect(tris, o, d, tmin, tmax)
    rt, rp = ref
    prim = np.asarray(hits.prim).astype(np.int64)
    t = np.asarray(hits.t, np.float64)
    if scale is None:
        pts = tris.reshape(-1, 3)
        scale = float(np.max(np.abs(pts))) + float(np.max(np.abs(o)))
    tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    dn = np.linalg.norm(d, axis=1)
    tol = 2e-5 * scale / dn + 1e-5 * np.abs(np.where(np.isfinite(rt), rt, 0))
    assert np.all((prim >= 0) == np.isfinite(t)), f"{label}: t finite iff prim >= 0"
    same = prim == rp
    both = same & (prim >= 0)
    # t's rounding error grows as 1 / |cos| of the angle between the ray and the plane
    tri_b = tris[np.where(both, prim, 0)]
    nrm = np.cross(tri_b[:, 1] - tri_b[:, 0], tri_b[:, 2] - tri_b[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(np.sum(nrm * d, 1)) / (np.linalg.norm(nrm, axis=1) * dn)
        tol_t = tol / np.clip(np.nan_to_num(cos), 1e-3, 1.0)
        bad_t = both & ~(np.abs(np.where(both, t - rt, 0.0)) <= tol_t)
    assert not bad_t.any(), (f"{label}: t differs on {bad_t.sum()} rays, e.g. ours "
                             f"{t[bad_t][:3]} vs ref {rt[bad_t][:3]}")
    diff = np.nonzero(~same)[0]
    bad = []
    with np.errstate(invalid="ignore", divide="ignore"):
        bad = [i for i in diff if not _explained(i, prim, rp, t, rt, tris, o, d, tol, tmin,
                                                  tmax, bary_tol)]
    assert not bad, (f"{label}: {len(bad)} of {n} rays disagree with the reference, e.g. ray "
                     f"{bad[0]}: ours prim {prim[bad[0]]} t {t[bad[0]]}, ref prim {rp[bad[0]]} "
                     f"t {rt[bad[0]]}")
    if max_ties is not None:
        assert len(diff) <= max_ties, f"{label}: {len(diff)} ties (> {max_ties})"
    return len(diff)


def _on_triangle(tri, p, tol_d, bary_tol):
    """Is ``p`` on ``tri`` up to rounding? Returns ``(on, near_border)``."""
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    nrm = np.cross(e1, e2)
    nn = np.linalg.norm(nrm)
    if nn == 0:
        return False, True
    q = p - tri[0]
    if abs(np.dot(q, nrm)) / nn > tol_d:
        return False, False
    b1 = np.dot(np.cross(q, e2), nrm) / nn ** 2
    b2 = np.dot(np.cross(e1, q), nrm) / nn ** 2
    bmin = min(b1, b2, 1 - b1 - b2)
    return bmin > -bary_tol, bmin < bary_tol


def _grazes(tri, d, cos_tol=1e-4):
    nrm = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    den = np.linalg.norm(nrm) * np.linalg.norm(d)
    return den == 0 or abs(np.dot(nrm, d)) / den < cos_tol


def _explained(i, prim, rp, t, rt, tris, o, d, tol, tmin, tmax, bary_tol):
    """A disagreement between our hit and the reference's is a tie when it is decided by
    rounding: both hits at the same t, a hit on a triangle border, or a ray lying in (near
    parallel to) the triangle's plane, or a hit at the ends of the ray interval."""
    at_ends = lambda tt: abs(tt - tmax[i]) <= tol[i] or abs(tt - tmin[i]) <= tol[i]
    tol_d = tol[i] * np.linalg.norm(d[i])
    if rp[i] >= 0:
        ref_border = _on_triangle(tris[rp[i]], o[i] + rt[i] * d[i], tol_d, bary_tol)[1]
        ref_soft = ref_border or _grazes(tris[rp[i]], d[i]) or at_ends(rt[i])
    if prim[i] < 0:
        return ref_soft
    on, border = _on_triangle(tris[prim[i]], o[i] + t[i] * d[i], 10 * tol_d, bary_tol)
    if not on:
        return False                               # our hit point is not on our triangle
    soft = border or _grazes(tris[prim[i]], d[i]) or at_ends(t[i])
    if rp[i] < 0:
        return soft
    if abs(t[i] - rt[i]) <= 10 * tol[i]:
        return True                                # same distance: an exact tie
    return soft if t[i] < rt[i] else ref_soft      # the border case decided by rounding


def assert_same_hits(a, b, tris, o, d, label=""):
    """Two fast methods agree: same prim, or a tie at the same t (float32 rounding)."""
    pa, pb = np.asarray(a.prim), np.asarray(b.prim)
    ta, tb = np.asarray(a.t, np.float64), np.asarray(b.t, np.float64)
    diff = np.nonzero(pa != pb)[0]
    if len(diff):
        # every disagreement must be a near tie confirmed by the reference
        sub = diff[:2000]
        tris64 = np.asarray(tris, np.float64)
        rt, rp = reference_intersect(tris64, np.asarray(o)[sub], np.asarray(d)[sub])
        for h in (a, b):
            sh = jax.tree.map(lambda x: np.asarray(x)[sub], h)
            assert_hits_match(sh, tris64, np.asarray(o)[sub], np.asarray(d)[sub],
                              ref=(rt, rp), label=label)
    both = (pa == pb) & (pa >= 0)
    np.testing.assert_allclose(ta[both], tb[both], rtol=1e-5, atol=1e-6, err_msg=label)
    return len(diff)


#: test modules, the longest first (a warm full run's times per module plus a cold run's
#: compile seconds per module; guessed for notebooks, readme and scaleout, which compile in
#: child processes the cold run did not log). pytest-xdist hands a worker its next module when its
#: current one is almost done, in collection order (pyproject.toml: --no-loadscope-reorder);
#: by its default order, the most tests first, the notebooks, the README's blocks and the
#: scale-out tests came among the last, and a run ended with one worker idle (a warm run
#: took 1.044x half its summed test time; in this order 1.004x). Modules not listed go
#: first, where a long new one costs least.
LONGEST_FIRST = (
    "differentiable", "visibility", "twolevel", "devices", "cgt", "first_minute", "notebooks",
    "reliability", "animation", "scaleout", "traversal", "gltf", "validation", "grid",
    "readme", "render", "shading", "incoherent", "bench", "triangle", "hostsort", "config",
    "determinism", "mesh", "layout")


def pytest_collection_modifyitems(config, items):
    rank = {f"test_{name}.py": i + 1 for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, 0))    # stable: a module's own order


@pytest.fixture(autouse=True, scope="module")
def _fresh_compile_caches():
    """Each test module starts with empty JAX caches: a long session otherwise keeps every
    executable of every earlier module loaded (hundreds of traversal variants)."""
    jax.clear_caches()
    yield
    jax.clear_caches()


MAX_MAPS = max_map_count()
runtime.MAP_SHARE = 0.7                 # see `_memory_map_guard`


@pytest.fixture(autouse=True)
def _memory_map_guard():
    """Why long sessions crashed inside XLA compilation: every loaded XLA:CPU executable
    holds about 19 memory mappings (measured: 300 small jitted functions took 425 -> 5959
    maps, 527 after `jax.clear_caches`), and Linux refuses mmap past ``vm.max_map_count``
    (65530 by default), which LLVM's JIT answers with an abort. Within a module, clear the
    caches whenever a third of the limit is in use after a test: one test added up to 22.5K
    (measured in a full run, whose peak was 38.8K), so one that started just under half
    would have ended near 55K. jaxcgt's own guard (`runtime.relieve_memory_maps`) waits
    here until 70%: it clears in the middle of a test, which a test that counts its
    compilations would not survive."""
    yield
    if MAX_MAPS and memory_maps() > MAX_MAPS // 3:
        jax.clear_caches()
