"""Every traversal gives the float64 reference's hits: brute force, 3D-DDA and CGT.

Shapes are fixed (64 triangles, 256 rays, one resolution and capacity) so hypothesis
examples reuse one compiled tracer per method."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

import jaxcgt
from conftest import assert_hits_match, assert_same_hits, camera_rays, shared_scene
from reference import reference_intersect
from scenes_gen import RAY_KINDS, SCENE_KINDS, make_rays, make_scene

RES = (5, 7, 6)
CAP = 16384
CASES = dict(seed=st.integers(0, 2 ** 20), scene=st.sampled_from(SCENE_KINDS),
             rays=st.sampled_from(RAY_KINDS))


def _case(seed, scene, rays):
    v, f = make_scene(seed, scene)
    o, d, t0, t1 = make_rays(seed, rays, v, f)
    grid = jaxcgt.build_grid(v, f, resolution=RES, capacity=CAP)
    return grid, v[f], o, d, t0, t1


@pytest.mark.parametrize("method", ["brute", "dda"])
@given(**CASES)
def test_single_ray_methods_match_reference(method, seed, scene, rays):
    grid, tris, o, d, t0, t1 = _case(seed, scene, rays)
    hits = jaxcgt.intersect(grid, o, d, method=method, tmin=t0, tmax=t1)
    assert_hits_match(hits, tris, o, d, t0, t1, label=f"{method}/{scene}/{rays}")


@pytest.mark.parametrize("P", [4, 8, 16])
@given(**CASES)
def test_cgt_matches_reference(P, seed, scene, rays):
    grid, tris, o, d, t0, t1 = _case(seed, scene, rays)
    hits = jaxcgt.intersect(grid, o, d, method="cgt", packet_size=P, tmin=t0, tmax=t1)
    assert_hits_match(hits, tris, o, d, t0, t1, label=f"cgt{P}/{scene}/{rays}")


@given(seed=st.integers(0, 2 ** 20), scene=st.sampled_from(SCENE_KINDS),
       rays=st.sampled_from(RAY_KINDS), method=st.sampled_from(["brute", "dda", "cgt"]))
def test_occluded_agrees_with_closest_hit(seed, scene, rays, method):
    grid, tris, o, d, t0, t1 = _case(seed, scene, rays)
    occ = np.asarray(jaxcgt.occluded(grid, o, d, method=method, tmin=t0, tmax=t1))
    # the same traversal and test, so the same rounding: any-hit == closest-hit exactly
    hit = np.asarray(jaxcgt.intersect(grid, o, d, method=method, tmin=t0, tmax=t1).hit)
    assert np.array_equal(occ, hit)


MESHES = [("utah_teapot", "teapot.obj"), ("blender_suzanne", "suzanne.obj"),
          ("utah_hand", "hand_00.obj"), ("utah_toasters", "Toasters004.obj")]


@pytest.fixture(scope="module", params=MESHES, ids=[m[0] for m in MESHES])
def real_mesh(request):
    mesh = jaxcgt.load_mesh(shared_scene(*request.param))
    return mesh, jaxcgt.build_grid(mesh)


def test_real_meshes_primary_rays(real_mesh):
    mesh, grid = real_mesh
    tris = np.asarray(mesh.triangles)
    o, d = camera_rays(grid.lo, grid.hi, 96, P=8)
    ref_idx = np.random.default_rng(0).choice(len(o), 600, replace=False)
    ref = reference_intersect(tris, o[ref_idx], d[ref_idx])
    dda = jaxcgt.intersect(grid, o, d, method="dda")
    assert np.mean(np.asarray(dda.hit)) > 0.05
    sub = lambda h: type(h)(*(np.asarray(x)[ref_idx] for x in (h.t, h.prim, h.u, h.v)))
    assert_hits_match(sub(dda), tris, o[ref_idx], d[ref_idx], ref=ref, label="dda")
    for P in (4, 8, 16):
        cgt = jaxcgt.intersect(grid, o, d, method="cgt", packet_size=P)
        assert_hits_match(sub(cgt), tris, o[ref_idx], d[ref_idx], ref=ref, label=f"cgt{P}")
        assert_same_hits(cgt, dda, tris, o, d, label=f"cgt{P} vs dda")


def test_real_meshes_shadow_rays(real_mesh):
    mesh, grid = real_mesh
    tris = np.asarray(mesh.triangles)
    o, d = camera_rays(grid.lo, grid.hi, 64, P=8)
    h = jaxcgt.intersect(grid, o, d, method="dda")
    t = np.asarray(h.t)
    hit = np.isfinite(t)
    p = (o + np.where(hit, t, 0)[:, None] * d)
    c = (np.asarray(grid.lo) + np.asarray(grid.hi)) / 2
    light = c + np.array([0.5, 1.2, 0.8]) * np.linalg.norm(np.asarray(grid.hi) - np.asarray(grid.lo))
    sd = (light - p).astype(np.float32)
    so = p.astype(np.float32)
    tmin, tmax = 1e-4, 1.0 - 1e-4
    ref_idx = np.nonzero(hit)[0][::7][:500]
    dda_s = jaxcgt.intersect(grid, so, sd, method="dda", tmin=tmin, tmax=tmax)
    for P in (4, 8, 16):
        cgt_s = jaxcgt.intersect(grid, so, sd, method="cgt", packet_size=P, tmin=tmin, tmax=tmax)
        assert_same_hits(cgt_s, dda_s, tris, so, sd, label=f"shadow cgt{P}")
        occ = np.asarray(jaxcgt.occluded(grid, so, sd, method="cgt", packet_size=P,
                                         tmin=tmin, tmax=tmax))
        assert np.array_equal(occ, np.asarray(dda_s.hit))
    ref = reference_intersect(tris, so[ref_idx], sd[ref_idx], tmin, tmax)
    sub = type(dda_s)(*(np.asarray(x)[ref_idx] for x in (dda_s.t, dda_s.prim, dda_s.u, dda_s.v)))
    assert_hits_match(sub, tris, so[ref_idx], sd[ref_idx], tmin, tmax, ref=ref, label="shadow")
