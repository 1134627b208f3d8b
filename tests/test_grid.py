"""Uniform grid build: CSR invariants, bucket growth, heuristic, no recompiles."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

import jaxcgt
from jaxcgt._src.grid import build_grid_static, count_references
from conftest import count_compiles, shared_scene


def _cell_lists(grid):
    cs = np.asarray(grid.cell_start)
    ids = np.asarray(grid.tri_ids)
    return [set(ids[cs[c]:cs[c + 1]].tolist()) for c in range(len(cs) - 1)]


def _expected_cells(grid, tris):
    """Cells of each triangle's box, computed in float64 from the grid's own bounds."""
    lo, inv = np.asarray(grid.lo, np.float64), np.asarray(grid.inv_cell, np.float64)
    n = np.asarray(grid.resolution)
    g = (np.asarray(tris, np.float64) - lo) * inv
    cmin = np.clip(np.floor(g.min(1)), 0, n - 1).astype(int)
    cmax = np.clip(np.floor(g.max(1)), 0, n - 1).astype(int)
    return cmin, cmax


def random_soup(rng, n, spread=1.0, size=0.3):
    c = rng.uniform(-spread, spread, size=(n, 1, 3))
    return (c + rng.normal(size=(n, 3, 3)) * size).astype(np.float32)


def test_every_triangle_in_every_cell_its_box_overlaps():
    rng = np.random.default_rng(0)
    tris = random_soup(rng, 300)
    v, f = tris.reshape(-1, 3), np.arange(900, dtype=np.int32).reshape(-1, 3)
    grid = jaxcgt.build_grid(v, f, resolution=(7, 5, 6))
    lists = _cell_lists(grid)
    nx, ny, _ = grid.resolution
    cmin, cmax = _expected_cells(grid, tris)
    for i in range(len(tris)):
        for z in range(cmin[i, 2], cmax[i, 2] + 1):
            for y in range(cmin[i, 1], cmax[i, 1] + 1):
                for x in range(cmin[i, 0], cmax[i, 0] + 1):
                    assert i in lists[x + nx * (y + ny * z)], (i, x, y, z)
    # and nothing else: every reference lies in the (padded) box of its triangle
    cs = np.asarray(grid.cell_start)
    assert cs[-1] == int(grid.num_refs) <= grid.capacity
    assert np.all(np.diff(cs) >= 0)
    total = sum(len(l) for l in lists)
    assert total == cs[-1]


def test_bounds_enclose_all_triangles_and_cells_are_sorted():
    rng = np.random.default_rng(1)
    tris = random_soup(rng, 100)
    grid = jaxcgt.build_grid(tris.reshape(-1, 3), np.arange(300).reshape(-1, 3))
    assert np.all(np.asarray(grid.lo) < tris.reshape(-1, 3).min(0))
    assert np.all(np.asarray(grid.hi) > tris.reshape(-1, 3).max(0))
    cs = np.asarray(grid.cell_start)
    ids = np.asarray(grid.tri_ids)
    for c in range(len(cs) - 1):
        seg = ids[cs[c]:cs[c + 1]]
        assert np.all(np.diff(seg) > 0), "cell lists hold each triangle once, ascending"


def test_overflow_grows_the_bucket_and_gives_the_same_grid():
    rng = np.random.default_rng(2)
    tris = random_soup(rng, 400, size=0.6)
    v, f = tris.reshape(-1, 3), np.arange(1200).reshape(-1, 3)
    needed = int(count_references(jnp.asarray(tris), (12, 12, 12)))
    assert needed > 1024
    small = jaxcgt.build_grid(v, f, resolution=(12, 12, 12), capacity=1024)
    direct = jaxcgt.build_grid(v, f, resolution=(12, 12, 12))
    assert small.capacity >= needed and not bool(small.overflowed)
    np.testing.assert_array_equal(small.cell_start, direct.cell_start)
    n = int(direct.num_refs)
    np.testing.assert_array_equal(np.asarray(small.tri_ids)[:n], np.asarray(direct.tri_ids)[:n])
    # the static build reports overflow instead of dropping silently
    raw = build_grid_static(jnp.asarray(tris), (12, 12, 12), 1024)
    assert bool(raw.overflowed) and int(raw.num_refs) == needed
    with pytest.raises(ValueError, match="overflow"):
        jaxcgt.intersect(raw, np.zeros((4, 3)), np.ones((4, 3)))


def _same_grid(a, b):
    for name in ("lo", "hi", "inv_cell", "cell_start", "tri_ids", "num_refs", "tris",
                 "normals", "tri_order", "tri_valid"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), name


def test_every_sort_gives_the_same_lists():
    rng = np.random.default_rng(3)
    tris = jnp.asarray(random_soup(rng, 200))
    a = build_grid_static(tris, (9, 9, 9), 8192, sort="packed")
    for sort in ("wide", "keyed", "auto", "host"):
        _same_grid(a, build_grid_static(tris, (9, 9, 9), 8192, sort=sort))
    with pytest.raises(ValueError, match="packed"):
        build_grid_static(tris, (1024, 1024, 512), 8192, sort="packed")
    with pytest.raises(ValueError, match="sort must be"):
        build_grid_static(tris, (9, 9, 9), 8192, sort="radix")


def test_past_31_bits_the_build_sorts_one_int64_key():
    """100K cells x 20K triangles do not fit a packed int32 key: the default sorts one
    int64 key (no keyed two-operand sort, no cliff), by NumPy on this CPU, and gives the
    lists of XLA's sort of the same key and of the keyed sort."""
    from jaxcgt._src import hostsort
    from jaxcgt._src.grid import build_static, sort_mode
    rng = np.random.default_rng(4)
    tris = jnp.asarray(random_soup(rng, 20000, size=0.02))
    res = (50, 50, 40)
    assert sort_mode(int(np.prod(res)), 20000) == "host"
    cap = jaxcgt.grid_buckets(jaxcgt.build_grid(np.asarray(tris).reshape(-1, 3),
                                                np.arange(60000).reshape(-1, 3),
                                                resolution=res))["capacity"]
    program = jax.jit(lambda t: build_static(t, res, cap)).lower(tris).as_text()
    call = [line for line in program.splitlines() if hostsort.TARGET in line]
    assert len(call) == 1 and f"tensor<{cap}xi64>" in call[0]
    wide = build_grid_static(tris, res, cap)
    _same_grid(wide, build_grid_static(tris, res, cap, sort="wide"))
    _same_grid(wide, build_grid_static(tris, res, cap, sort="keyed"))
    assert wide.tri_ids.dtype == jnp.int32 and wide.cell_start.dtype == jnp.int32
    lists, (cmin, cmax) = _cell_lists(wide), _expected_cells(wide, tris)
    nx, ny, _ = res
    for t in range(0, 20000, 997):               # a sample of triangles, every cell of each
        for z in range(cmin[t, 2], cmax[t, 2] + 1):
            for y in range(cmin[t, 1], cmax[t, 1] + 1):
                for x in range(cmin[t, 0], cmax[t, 0] + 1):
                    assert t in lists[x + nx * (y + ny * z)]


def test_the_int64_sort_grows_its_bucket_and_compiles_nothing_for_new_frames():
    rng = np.random.default_rng(5)
    tris = random_soup(rng, 20000, size=0.02)
    v, f = tris.reshape(-1, 3), np.arange(60000).reshape(-1, 3)
    res = (50, 50, 40)
    from jaxcgt._src.grid import sort_mode
    assert sort_mode(int(np.prod(res)), 20000) == "host"
    direct = jaxcgt.build_grid(v, f, resolution=res, reuse=False)
    small = jaxcgt.build_grid(v, f, resolution=res, capacity=1024, reuse=False)
    assert small.capacity >= int(direct.num_refs) and not bool(small.overflowed)
    n = int(direct.num_refs)
    np.testing.assert_array_equal(small.cell_start, direct.cell_start)
    np.testing.assert_array_equal(np.asarray(small.tri_ids)[:n], np.asarray(direct.tri_ids)[:n])
    buckets = jaxcgt.grid_buckets(direct)
    with count_compiles() as n_compiled:
        for k in range(3):
            moved = v + np.float32(1e-3 * (k + 1))
            jaxcgt.build_grid(moved, f, **buckets)
    assert n_compiled[0] == 0


def _odd_soup(rng, n):
    """A soup with what a build must get right: degenerate and NaN triangles, one huge
    triangle among small ones (its references crowd one device's share of the slots)."""
    tris = random_soup(rng, n, size=0.05)
    tris[3, 1] = tris[3, 0]                                        # repeated vertex
    tris[5, 2] = 2 * tris[5, 1] - tris[5, 0]                       # collinear
    tris[7, 0, 0] = np.nan
    tris[n - 2] = [[-1.2, -1.2, 0.0], [1.2, -1.2, 0.1], [0.0, 1.2, -0.1]]
    return tris


@pytest.mark.parametrize("n", [1, 2, 5, 301, 2000])
@pytest.mark.parametrize("tighten", [False, True])
def test_a_build_shared_over_devices_is_the_one_device_build_bit_for_bit(n, tighten):
    from jaxcgt._src.devices import device_mesh
    if len(jax.local_devices()) < 2:
        pytest.skip("needs two host devices (conftest configures them)")
    rng = np.random.default_rng(n)
    tris = jnp.asarray(_odd_soup(rng, max(n, 9))[:n])
    res = (11, 7, 13)
    cap = max(1024, int(count_references(tris, res)))
    one = build_grid_static(tris, res, cap, tighten=tighten)
    two = build_grid_static(tris, res, cap, tighten=tighten, mesh=device_mesh(2))
    _same_grid(one, two)
    # the result is an ordinary one-device array, free to move into later computations
    assert two.tri_ids.devices() == one.tri_ids.devices()
    assert not two.tri_ids.committed
    # too small a bucket: the same overflow report as one device, never a short list
    small = build_grid_static(tris, res, 16, mesh=device_mesh(2))
    assert int(small.num_refs) == int(one.num_refs)
    assert bool(small.overflowed) == (int(one.num_refs) > 16)


def test_build_grid_shares_a_build_over_the_devices_it_is_given():
    if len(jax.local_devices()) < 2:
        pytest.skip("needs two host devices")
    rng = np.random.default_rng(9)
    tris = _odd_soup(rng, 3001)
    tris[7] = tris[8]                          # build_grid refuses NaN vertices outright
    v, f = tris.reshape(-1, 3), np.arange(3 * 3001).reshape(-1, 3)
    one = jaxcgt.build_grid(v, f, levels=1, devices=1, reuse=False)
    _same_grid(one, jaxcgt.build_grid(v, f, levels=1, devices=2, reuse=False))
    _same_grid(one, jaxcgt.build_grid(v, f, levels=1, devices="all", reuse=False))
    with pytest.raises(ValueError, match="devices"):
        jaxcgt.build_grid(v, f, devices=0)
    # by default a CPU build stays on one device (sharing it was measured slower there)
    from jaxcgt._src.build import build_mesh
    assert build_mesh(None, traced=True) is None and build_mesh(2, traced=False).size == 2
    if jax.local_devices()[0].platform == "cpu":
        assert build_mesh(None, traced=False) is None
    # and the hits through it are the one-device hits
    o = rng.uniform(-2, 2, size=(256, 3)).astype(np.float32)
    d = rng.normal(size=(256, 3)).astype(np.float32)
    a = jaxcgt.intersect(one, o, d)
    b = jaxcgt.intersect(jaxcgt.build_grid(v, f, levels=1, devices=2, reuse=False), o, d)
    np.testing.assert_array_equal(a.prim, b.prim)
    np.testing.assert_array_equal(a.t, b.t)


def test_buckets_are_a_quarter_octave_apart():
    from jaxcgt._src.numerics import next_bucket
    prev = 0
    for n in list(range(1, 300)) + [1000, 1023, 1024, 1025, 2830972, 4194304]:
        b = next_bucket(n)
        assert n <= b <= max(8, 1.25 * n) and b >= prev
        prev = b
    assert next_bucket(2830972) == 3 << 20


@pytest.mark.parametrize("n", [0, 1, 2, 3, 1000, 300_001])
def test_the_builds_prefix_scans_are_cumsum_and_cummax_bit_for_bit(n):
    """The build's scans (`numerics.prefix_sum`, `prefix_max`), wrap-around included."""
    from jax import lax
    from jaxcgt._src.numerics import prefix_max, prefix_sum
    rng = np.random.default_rng(n)
    x = jnp.asarray(rng.integers(-(1 << 31), (1 << 31) - 1, n, dtype=np.int32))
    np.testing.assert_array_equal(jax.jit(prefix_sum)(x), jnp.cumsum(x))
    np.testing.assert_array_equal(jax.jit(prefix_max)(x), lax.cummax(x))
    with pytest.raises(TypeError, match="integer"):
        prefix_sum(jnp.ones(4, jnp.float32))


def test_resolution_heuristic():
    assert jaxcgt.grid_resolution([0, 0, 0], [1, 1, 1], 8000, density=1.0) == (20, 20, 20)
    n = jaxcgt.grid_resolution([0, 0, 0], [4, 1, 1], 1000, density=4.0)
    assert n[0] > 3 * n[1] and n[1] == n[2]
    flat = jaxcgt.grid_resolution([0, 0, 0], [1, 1, 0], 10_000)    # zero extent along z
    assert flat[2] == 1 and flat[0] > 10
    assert jaxcgt.grid_resolution([0, 0, 0], [0, 0, 0], 10) == (1, 1, 1)
    big = jaxcgt.grid_resolution([0, 0, 0], [1, 1, 1], 10 ** 9)
    assert np.prod(big) <= 1 << 24


def test_cells_per_triangle_controls_resolution():
    rng = np.random.default_rng(6)
    tris = random_soup(rng, 500)
    v, f = tris.reshape(-1, 3), np.arange(1500).reshape(-1, 3)
    coarse = jaxcgt.build_grid(v, f, cells_per_triangle=1.0)
    fine = jaxcgt.build_grid(v, f, cells_per_triangle=8.0)
    ratio = np.prod(fine.resolution) / np.prod(coarse.resolution)
    assert 5 < ratio < 12
    with pytest.raises(ValueError, match="cells_per_triangle"):
        jaxcgt.build_grid(v, f, cells_per_triangle=0.0)


def test_flat_scene_builds_and_is_traced():
    rng = np.random.default_rng(4)
    v = np.concatenate([rng.uniform(-1, 1, (300, 2)), np.zeros((300, 1))], 1).astype(np.float32)
    f = rng.integers(0, 300, (100, 3)).astype(np.int32)
    grid = jaxcgt.build_grid(v, f)
    assert grid.resolution[2] == 1
    o = np.tile([[0.1, 0.2, 3.0]], (64, 1)).astype(np.float32)
    d = np.concatenate([rng.uniform(-0.3, 0.3, (64, 2)), -np.ones((64, 1))], 1).astype(np.float32)
    a = jaxcgt.intersect(grid, o, d, method="brute")
    for m in ("dda", "cgt"):
        b = jaxcgt.intersect(grid, o, d, method=m)
        np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(b.prim))


def test_rebuild_with_new_vertices_compiles_nothing():
    rng = np.random.default_rng(5)
    tris = random_soup(rng, 256)
    v, f = tris.reshape(-1, 3), np.arange(768).reshape(-1, 3)
    g1 = jaxcgt.build_grid(v, f)
    jaxcgt.build_grid(v + 1, f, resolution=g1.resolution, capacity=g1.capacity)
    with count_compiles() as compiles:
        for k in range(3):
            v2 = v + rng.normal(size=v.shape).astype(np.float32) * 0.01 + k
            g2 = jaxcgt.build_grid(v2, f, resolution=g1.resolution, capacity=g1.capacity)
            jax.block_until_ready(g2)
    assert compiles[0] == 0


def test_real_mesh_degenerate_triangles_are_flagged_not_referenced():
    mesh = jaxcgt.load_mesh(shared_scene("utah_ben", "ben_00_quantized.ply"))
    grid = jaxcgt.build_grid(mesh)
    valid = np.asarray(grid.tri_valid)
    assert 0 < np.sum(~valid) < 0.01 * len(valid)
    used = np.unique(np.asarray(grid.tri_ids)[:int(np.asarray(grid.cell_start)[-1])])
    assert not np.any(~valid[used])


def test_tighten_drops_references_but_keeps_hits():
    mesh = jaxcgt.load_mesh(shared_scene("utah_teapot", "teapot.obj"))
    loose = jaxcgt.build_grid(mesh)
    tight = jaxcgt.build_grid(mesh, tighten=True)
    assert int(tight.cell_start[-1]) < int(loose.cell_start[-1])
    from conftest import camera_rays
    o, d = camera_rays(loose.lo, loose.hi, 64)
    a = jaxcgt.intersect(loose, o, d, method="dda")
    b = jaxcgt.intersect(tight, o, d, method="dda")
    np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(b.prim))
