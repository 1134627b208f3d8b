"""The two-level grid: its build keeps every reference, every traversal over it gives the
float64 reference's hits (random scenes and rays, clustered "teapot in a stadium" scenes,
real meshes, rays from inside closed meshes), ``levels="auto"`` picks it where triangles
cluster, and everything that takes a grid takes it.

Hypothesis examples share one static top resolution and bucket sizes, so they reuse one
compiled build and tracer per method."""

import dataclasses

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import jaxcgt
from conftest import (assert_hits_match, assert_same_hits, camera_rays, count_compiles,
                      shared_scene)
from reference import reference_intersect
from scenes_gen import RAY_KINDS, SCENE_KINDS, clustered_scene, make_rays, make_scene
from jaxcgt._src.twolevel import build_two_level_static

TOP = (2, 3, 2)
BUCKETS = dict(levels=2, resolution=TOP, capacity=1 << 15, leaf_capacity=1 << 13,
               top_capacity=1 << 12)
CASES = dict(seed=st.integers(0, 2 ** 20), scene=st.sampled_from(SCENE_KINDS),
             rays=st.sampled_from(RAY_KINDS))


def _case(seed, scene, rays):
    v, f = make_scene(seed, scene)
    o, d, t0, t1 = make_rays(seed, rays, v, f)
    grid = jaxcgt.build_grid(v, f, **BUCKETS)
    assert grid.levels == 2
    return grid, v[f], o, d, t0, t1


def _leaf_lists(grid):
    """``{(top cell, leaf xyz): set of triangles}`` of a concrete two-level grid."""
    cs, ids = np.asarray(grid.cell_start), np.asarray(grid.tri_ids)
    m, base = np.asarray(grid.sub_res), np.asarray(grid.sub_base)
    out = {}
    for c in np.nonzero(m[:, 0])[0]:
        mx, my, mz = m[c]
        for k in range(mx * my * mz):
            leaf = base[c] + k
            out[(c, (k % mx, k // mx % my, k // (mx * my)))] = set(ids[cs[leaf]:cs[leaf + 1]])
    return out


def test_build_references_every_leaf_a_triangle_box_overlaps():
    v, f = clustered_scene(0, n_objects=6)
    grid = jaxcgt.build_grid(v, f, levels=2)
    tris = np.asarray(v[f], np.float64)
    lo, inv = np.asarray(grid.lo, np.float64), np.asarray(grid.inv_cell, np.float64)
    nx, ny, _ = grid.resolution
    lists = _leaf_lists(grid)
    assert int(grid.cell_start[-1]) == int(grid.num_refs) <= grid.capacity
    assert not bool(grid.overflowed)
    m = np.asarray(grid.sub_res)
    assert m.max() > 4 * m.min()                         # fine leaves only where they pay
    rng = np.random.default_rng(0)
    for i in rng.choice(len(tris), 60, replace=False):
        g = (tris[i] - lo) * inv
        for c3 in {tuple(np.clip(np.floor(p), 0, np.array(grid.resolution) - 1).astype(int))
                   for p in g}:                          # top cells of the vertices
            c = c3[0] + nx * (c3[1] + ny * c3[2])
            for p in g:
                if tuple(np.clip(np.floor(p), 0, np.array(grid.resolution) - 1)) != c3:
                    continue
                s = np.clip(np.floor((p - c3) * m[c]), 0, m[c] - 1).astype(int)
                assert i in lists[(c, tuple(s))], f"triangle {i} missing from its leaf"


def test_buckets_grow_instead_of_dropping():
    v, f = clustered_scene(1, n_objects=4)
    full = jaxcgt.build_grid(v, f, levels=2)
    small = jaxcgt.build_grid(v, f, levels=2, resolution=full.resolution, capacity=16,
                              leaf_capacity=16, top_capacity=16)
    assert not bool(small.overflowed)
    np.testing.assert_array_equal(np.asarray(small.sub_res), np.asarray(full.sub_res))
    n = int(full.num_refs)
    assert int(small.num_refs) == n
    np.testing.assert_array_equal(np.asarray(small.tri_ids)[:n], np.asarray(full.tri_ids)[:n])
    over = build_two_level_static(np.asarray(v[f], np.float32), full.resolution, 1024, 1024, 1024)
    assert bool(over.overflowed)
    o, d = camera_rays(full.lo, full.hi, 16)
    with pytest.raises(ValueError, match="overflowed"):
        jaxcgt.intersect(over, o, d)


def test_levels_are_checked_and_auto_adapts():
    v, f = clustered_scene(2, n_objects=12)
    with pytest.raises(ValueError, match="levels"):
        jaxcgt.build_grid(v, f, levels=3)
    assert jaxcgt.build_grid(v, f).levels == 2              # a cluster in a large space
    marbles = jaxcgt.builtin_scene("marbles")
    assert jaxcgt.build_grid(marbles).levels == 1           # triangles spread evenly
    assert jaxcgt.build_grid(v, f, resolution=(8, 8, 8)).levels == 1   # static: uniform


@pytest.mark.parametrize("method", ["dda", "cgt"])
@given(**CASES)
@settings(max_examples=40)
def test_traversals_over_two_levels_match_reference(method, seed, scene, rays):
    grid, tris, o, d, t0, t1 = _case(seed, scene, rays)
    hits = jaxcgt.intersect(grid, o, d, method=method, tmin=t0, tmax=t1)
    assert_hits_match(hits, tris, o, d, t0, t1, label=f"{method}2/{scene}/{rays}")
    occ = np.asarray(jaxcgt.occluded(grid, o, d, method=method, tmin=t0, tmax=t1))
    assert np.array_equal(occ, np.asarray(hits.hit))


@pytest.mark.parametrize("seed, n_objects, spread, floor",
                         [(0, 8, 1.0, 200.0), (1, 40, 3.0, 200.0), (2, 3, 0.3, 20.0)])
def test_clustered_scenes_match_reference(seed, n_objects, spread, floor):
    v, f = clustered_scene(seed, n_objects=n_objects, spread=spread, floor=floor)
    grid = jaxcgt.build_grid(v, f, levels=2)
    tris = np.asarray(v[f])
    lo, hi = -spread * np.ones(3), spread * np.ones(3)
    o, d = camera_rays(lo, hi, 64, P=8, offset=(0.4, 0.3, 1.0))
    idx = np.random.default_rng(seed).choice(len(o), 500, replace=False)
    ref = reference_intersect(tris, o[idx], d[idx])
    sub = lambda h: type(h)(*(np.asarray(x)[idx] for x in (h.t, h.prim, h.u, h.v)))  # noqa
    dda = jaxcgt.intersect(grid, o, d, method="dda")
    assert_hits_match(sub(dda), tris, o[idx], d[idx], ref=ref, label="dda2")
    for P in (4, 8, 16):
        cgt = jaxcgt.intersect(grid, o, d, method="cgt", packet_size=P)
        assert_hits_match(sub(cgt), tris, o[idx], d[idx], ref=ref, label=f"cgt{P}")
        assert_same_hits(cgt, dda, tris, o, d, label=f"cgt{P} vs dda2")
    # incoherent rays from anywhere, as many as the camera's (the same compiled traversals)
    rng = np.random.default_rng(seed + 7)
    o2 = rng.uniform(-50, 50, (len(o), 3)).astype(np.float32)
    d2 = (rng.uniform(-spread, spread, (len(o), 3)) - o2).astype(np.float32)
    ref2 = reference_intersect(tris, o2[idx], d2[idx])
    for method in ("cgt", "dda"):
        h = jaxcgt.intersect(grid, o2, d2, method=method)
        assert_hits_match(sub(h), tris, o2[idx], d2[idx], ref=ref2,
                          label=f"{method}2 incoherent")


def test_the_top_scan_width_never_changes_a_hit():
    """How many top cells and slices one scan looks at (``top_window``, ``top_lookahead``)
    trades iterations for work per iteration; the hits and the cells walked are the same."""
    v, f = clustered_scene(1, n_objects=40, spread=3.0, floor=200.0)
    grid = jaxcgt.build_grid(v, f, levels=2)
    o, d = camera_rays(-3 * np.ones(3), 3 * np.ones(3), 64, P=8, offset=(0.4, 0.3, 1.0))
    runs = [jaxcgt.intersect(grid, o, d, stats=True, config=jaxcgt.TraceConfig(
        cgt=jaxcgt.CGTConfig(top_window=w, top_lookahead=k))) for w, k in
        ((1, 1), (8, 8), (32, 16))]
    for hits, counts in runs[1:]:
        assert_same_hits(hits, runs[0][0], np.asarray(v[f]), o, d, label="top scan")
        for name in ("cells", "refs", "tested"):
            np.testing.assert_array_equal(np.asarray(counts[name]),
                                          np.asarray(runs[0][1][name]))
    iters = [int(np.sum(np.asarray(counts["iterations"]))) for _, counts in runs]
    assert iters[0] > iters[1] >= iters[2]


@pytest.mark.parametrize("name", [("utah_teapot", "teapot.obj"), ("utah_hand", "hand_00.obj")])
def test_real_meshes_over_two_levels(name):
    mesh = jaxcgt.load_mesh(shared_scene(*name))
    grid = jaxcgt.build_grid(mesh, levels=2)
    tris = np.asarray(mesh.triangles)
    o, d = camera_rays(grid.lo, grid.hi, 64, P=8)
    idx = np.random.default_rng(0).choice(len(o), 400, replace=False)
    ref = reference_intersect(tris, o[idx], d[idx])
    sub = lambda h: type(h)(*(np.asarray(x)[idx] for x in (h.t, h.prim, h.u, h.v)))  # noqa
    for method in ("dda", "cgt"):
        h = jaxcgt.intersect(grid, o, d, method=method)
        assert np.mean(np.asarray(h.hit)) > 0.05
        assert_hits_match(sub(h), tris, o[idx], d[idx], ref=ref, label=method)


def test_watertight_from_inside_closed_meshes():
    v, f = jaxcgt.icosphere(3, radius=1.0)
    far_v = np.concatenate([v, v * 0.05 + 30.0])         # a second, tiny sphere far away
    far_f = np.concatenate([f, f + len(v)])
    grid = jaxcgt.build_grid(far_v, far_f, levels=2)
    rng = np.random.default_rng(3)
    n = 4096
    for centre, r in ((0.0, 0.5), (30.0, 0.02)):
        o = (centre + rng.uniform(-r, r, (n, 3))).astype(np.float32)
        d = rng.normal(size=(n, 3)).astype(np.float32)
        for method in ("dda", "cgt"):
            hits = jaxcgt.intersect(grid, o, d, method=method)
            assert np.all(np.asarray(hits.hit)), f"{method}: a ray escaped a closed mesh"


def test_animation_frames_reuse_compiled_code():
    anim = jaxcgt.builtin_animation("marbles")
    r = jaxcgt.AnimationRenderer(anim, 32, 32, levels=2, mode="raycast")
    assert r.buckets["levels"] == 2
    r.render(0.0)
    with count_compiles() as compiles:
        for t in (0.3, 0.6):
            r.render(t)
    assert compiles[0] == 0


def _clustered_frame(seed):
    v, f = clustered_scene(seed, n_objects=6)
    scene, verts = jaxcgt.make_scene([((v, f), jaxcgt.Material())])
    cam = jaxcgt.default_camera(jaxcgt.Mesh(v, f))
    frame = jaxcgt.Frame(vertices=verts, camera=cam, lights=jaxcgt.headlight(cam, 4.0))
    return scene, frame, v, f


def test_render_is_the_same_picture_with_either_structure():
    scene, frame, v, f = _clustered_frame(4)
    one, two = (jaxcgt.render_frame(scene, frame, 48, 48, mode="full",
                                    grid=jaxcgt.build_grid(v, f, levels=k)) for k in (1, 2))
    same = np.all(np.asarray(one) == np.asarray(two), axis=-1)
    assert np.mean(same) > 0.995                          # all but exact ties


def test_gradients_do_not_depend_on_the_structure():
    """The traversal only picks the triangle; gradients come from re-intersecting it, so
    they equal the uniform grid's, which test_differentiable checks against differences."""
    scene, frame, v, f = _clustered_frame(5)

    def grads(grid):
        def loss(verts, eye):
            cam = dataclasses.replace(frame.camera, eye=eye)
            fr = jaxcgt.Frame(vertices=verts, camera=cam, lights=frame.lights)
            return jaxcgt.render_frame(scene, fr, 24, 24, grid=grid, mode="full").mean()
        return jax.grad(loss, argnums=(0, 1))(frame.vertices, frame.camera.eye)

    g1, g2 = (grads(jaxcgt.build_grid(v, f, levels=k)) for k in (1, 2))
    for a, b in zip(g1, g2):
        assert np.all(np.isfinite(np.asarray(b))) and np.abs(np.asarray(b)).sum() > 0
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
