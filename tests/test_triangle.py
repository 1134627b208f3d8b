"""The watertight ray/triangle test."""

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

import jaxcgt
from conftest import shared_scene
from reference import pair_test


def test_single_hit_matches_analytic():
    tri = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    t, u, v = jaxcgt.intersect_triangles(jnp.array([0.25, 0.5, 2.0]), jnp.array([0, 0, -1.0]), tri)
    np.testing.assert_allclose([t, u, v], [2.0, 0.25, 0.5], rtol=1e-6)


def test_miss_is_inf_and_respects_interval():
    tri = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    o, d = jnp.array([0.25, 0.25, 2.0]), jnp.array([0, 0, -1.0])
    assert jnp.isinf(jaxcgt.intersect_triangles(jnp.array([2.0, 2.0, 2.0]), d, tri)[0])
    assert jnp.isinf(jaxcgt.intersect_triangles(o, d, tri, tmax=1.9)[0])
    assert jnp.isinf(jaxcgt.intersect_triangles(o, d, tri, tmin=2.1)[0])
    assert jaxcgt.intersect_triangles(o, d, tri, tmin=2.0, tmax=2.0)[0] == 2.0


def test_is_one_program_per_shape_and_differentiable():
    """Compiled: one program for a new shape (op by op it compiled one per operation), none
    for a second batch of the same shapes (and other intervals), and ``t`` has the
    derivative of a plane's distance."""
    from conftest import count_compiles
    tri = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    d = jnp.array([[0, 0, -1.0]] * 7)
    with count_compiles() as n:
        jaxcgt.intersect_triangles(jnp.array([[0.25, 0.25, 2.0]] * 7), d, tri)
    assert n[0] == 1
    with count_compiles() as n:
        t, _, _ = jaxcgt.intersect_triangles(jnp.array([[0.5, 0.25, 3.0]] * 7), d, tri, 0.5,
                                             9.0)
    assert n[0] == 0 and np.all(np.asarray(t) == 3.0)
    dt = jax.grad(lambda z: jaxcgt.intersect_triangles(jnp.array([0.2, 0.2, z]), d[0],
                                                       tri)[0])
    np.testing.assert_allclose(dt(2.0), 1.0, rtol=1e-6)


def test_degenerate_triangle_never_hit():
    tri = jnp.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])      # collinear
    t, _, _ = jaxcgt.intersect_triangles(jnp.array([0.5, 0.0, 1.0]), jnp.array([0, 0, -1.0]), tri)
    assert jnp.isinf(t)


#: found by an outside-style fuzz: a 7e-5 speck 0.5 above a floor, and a ray from 3,000 units
#: away that passes 0.63 units from the speck. Relative to the origin its vertices round onto
#: two float32 points, in a line with the ray's axis to 1e-4, and the edge functions were
#: rounding residues of one sign: the speck was hit, 2,600 ulps of the origin from the ray
SPECK = [[7.2762411e-04, 1.3521314e-04, 5.0042659e-01],
         [7.2985160e-04, 6.3915344e-05, 5.0044364e-01],
         [7.1851292e-04, 8.1050639e-05, 5.0043851e-01]]
SPECK_RAY = ([1450.9777, -2267.3816, 1547.7578], [-1449.645, 2266.4656, -1546.4197])


def test_a_triangle_below_float32_resolution_is_not_hit_by_rays_far_from_it():
    o, d = (np.array(x, np.float32) for x in SPECK_RAY)
    speck = np.array(SPECK, np.float32)
    _, bmin = pair_test(speck[None].astype(np.float64), o[None], d[None])
    assert bmin[0] < -1e4                              # far outside, in its own sizes
    assert jnp.isinf(jaxcgt.intersect_triangles(o, d, speck)[0])
    floor = np.array([[-1e3, -1e3, 0.0], [1e3, -1e3, 0.0], [0.0, 1e3, 0.0]], np.float32)
    tris = np.stack([floor, speck])
    grid = jaxcgt.build_grid(tris.reshape(-1, 3), np.arange(6).reshape(2, 3), levels=1)
    for method in ("brute", "dda", "cgt"):
        hits = jaxcgt.intersect(grid, o[None], d[None], method=method)
        assert int(hits.prim[0]) == 0, method           # the floor behind it


def test_agrees_with_float64_reference_on_random_pairs():
    rng = np.random.default_rng(0)
    n = 20000
    tris = rng.normal(size=(n, 3, 3)).astype(np.float32)
    o = rng.normal(size=(n, 3)).astype(np.float32) * 3
    d = rng.normal(size=(n, 3)).astype(np.float32)
    t, u, v = jaxcgt.intersect_triangles(o, d, tris, tmin=-np.inf)
    rt, rb = pair_test(tris, o, d)
    hit_ref = rb >= 0
    clear = np.abs(rb) > 1e-4                       # away from edges both must agree
    t = np.asarray(t)
    assert np.array_equal(np.isfinite(t)[clear], hit_ref[clear])
    h = np.isfinite(t) & hit_ref
    np.testing.assert_allclose(t[h], rt[h], rtol=2e-4, atol=1e-4)
    # barycentrics of original vertices 1 and 2
    tris64 = tris.astype(np.float64)
    p = o + t[:, None] * d
    rec = (1 - u - v)[:, None] * tris64[:, 0] + u[:, None] * tris64[:, 1] + v[:, None] * tris64[:, 2]
    np.testing.assert_allclose(rec[h], p[h], atol=2e-3)


def _watertight_rays(verts, faces, origins, rng, n_random):
    """Rays from interior points aimed exactly at vertices, edge points and random points."""
    tris = verts[faces]
    targets = [verts, 0.5 * (tris[:, 0] + tris[:, 1]), 0.5 * (tris[:, 1] + tris[:, 2]),
               tris[:, 0] + 0.3 * (tris[:, 2] - tris[:, 0])]
    w = rng.dirichlet([1, 1, 1], size=n_random)
    targets.append(np.einsum("nk,nkc->nc", w, tris[rng.integers(0, len(tris), n_random)]))
    targets = np.concatenate(targets).astype(np.float32)
    o = origins[rng.integers(0, len(origins), len(targets))].astype(np.float32)
    return o, (targets - o).astype(np.float32)


def test_watertight_icosphere_100k_rays_all_hit():
    v, f = jaxcgt.icosphere(3)
    rng = np.random.default_rng(1)
    origins = rng.normal(size=(8, 3)) * 0.2
    o, d = _watertight_rays(v, f, origins, rng, 100_000)
    assert len(o) >= 100_000
    grid = jaxcgt.build_grid(v, f)
    for method in ("brute", "dda", "cgt"):
        hits = jaxcgt.intersect(grid, o, d, method=method)
        missed = int(np.sum(np.asarray(hits.prim) < 0))
        assert missed == 0, f"{method}: {missed} of {len(o)} rays escaped the closed sphere"


def _inside_by_parity(tris, point):
    """Float64 point-in-mesh: odd number of crossings along a random ray."""
    d = np.array([0.5377, 0.3179, -0.7809])
    t, b = pair_test(tris, np.broadcast_to(point, (len(tris), 3)), np.broadcast_to(d, (len(tris), 3)))
    return int(np.sum((b > 0) & (t > 0))) % 2 == 1


def test_watertight_real_closed_mesh():
    mesh = trimesh.load(shared_scene("cyberware_horse", "horse.ply"), force="mesh")
    assert mesh.is_watertight
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int32)
    rng = np.random.default_rng(2)
    cand = v.mean(0) + rng.normal(size=(12, 3)) * 0.05 * np.ptp(v, axis=0)
    inside = cand[[_inside_by_parity(v[f], c) for c in cand]][:8]
    assert len(inside) >= 2
    sub = rng.choice(len(f), 15_000, replace=False)           # edges/vertices of a subset
    o, d = _watertight_rays(v, f[sub], inside, rng, 40_000)
    assert len(o) >= 100_000
    grid = jaxcgt.build_grid(v, f)
    for method in ("dda", "cgt"):
        hits = jaxcgt.intersect(grid, o, d, method=method)
        missed = int(np.sum(np.asarray(hits.prim) < 0))
        assert missed == 0, f"{method}: {missed} of {len(o)} rays escaped the closed mesh"
