"""Rays from anywhere, in any direction, of any length: every method still gives the float64
reference's hits (issue 14).

CGT tests every ray in its own shear frame (its dominant axis, as the DDA and brute force
do) and hands incoherent packets to the DDA, so random rays in a large room, far-away
origins and extreme direction lengths agree with the reference like camera rays do."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

import jaxcgt
from conftest import assert_hits_match, shared_scene
from reference import pair_test, reference_intersect
from scenes_gen import make_rays, make_scene

RES = (5, 7, 6)
CAP = 16384


def _room(seed, rays, n_tris=64):
    v, f = make_scene(seed, "room", n_tris)
    o, d, t0, t1 = make_rays(seed, rays, v, f)
    return v, f, o, d, t0, t1


@given(seed=st.integers(0, 2 ** 20), rays=st.sampled_from(["incoherent", "magnitudes"]),
       P=st.sampled_from([4, 8, 16]), method=st.sampled_from(["cgt", "dda", "brute"]))
def test_room_rays_from_anywhere_match_reference(seed, rays, P, method):
    v, f, o, d, t0, t1 = _room(seed, rays)
    grid = jaxcgt.build_grid(v, f, resolution=RES, capacity=CAP)
    hits = jaxcgt.intersect(grid, o, d, method=method, packet_size=P, tmin=t0, tmax=t1)
    assert_hits_match(hits, v[f], o, d, t0, t1, label=f"{method}{P}/room/{rays}")


@pytest.mark.parametrize("P", [4, 8, 16])
def test_dense_room_incoherent_rays(P):
    """A 3000-triangle room (a third of it slivers) at its own resolution, 4096 rays."""
    v, f = make_scene(3, "room", 3000)
    o, d, _, _ = make_rays(3, "incoherent", v, f, n=4096)
    grid = jaxcgt.build_grid(v, f)
    ref = reference_intersect(v[f], o, d)
    hits, st_ = jaxcgt.intersect(grid, o, d, packet_size=P, stats=True)
    assert_hits_match(hits, v[f], o, d, ref=ref, label=f"cgt{P}/dense room")
    # random rays make no coherent packet: they go to the DDA rather than a useless frustum
    assert int(np.sum(st_["fallback_rays"])) > 0.5 * len(o)
    # occluded() agrees (a false hit would make it True where nothing is in the way)
    occ = np.asarray(jaxcgt.occluded(grid, o, d, packet_size=P))
    assert np.array_equal(occ, np.asarray(hits.hit))


@pytest.mark.parametrize("name, file", [("utah_teapot", "teapot.obj")])
def test_real_mesh_at_room_scale_incoherent(name, file):
    """A real mesh moved to coordinates in the 1000s, rays from in and around it."""
    mesh = jaxcgt.load_mesh(shared_scene(name, file))
    v = np.asarray(mesh.vertices, np.float64)
    v = ((v - v.min(0)) * (1500.0 / np.ptp(v, axis=0).max()) + [870.0, -60.0, 800.0])
    v = v.astype(np.float32)
    f = np.asarray(mesh.faces)
    grid = jaxcgt.build_grid(v, f)
    o, d, _, _ = make_rays(7, "incoherent", v, f, n=2048)
    ref = reference_intersect(v[f], o, d)
    for P in (4, 8, 16):
        assert_hits_match(jaxcgt.intersect(grid, o, d, packet_size=P), v[f], o, d, ref=ref,
                          label=f"cgt{P}/{name}")
    assert_hits_match(jaxcgt.intersect(grid, o, d, method="dda"), v[f], o, d, ref=ref,
                      label=f"dda/{name}")


def test_coherent_packets_stay_packets():
    """Routing by coherence must not send camera rays to the DDA."""
    v, f = make_scene(0, "soup", 256)
    grid = jaxcgt.build_grid(v, f)
    from conftest import camera_rays
    o, d = camera_rays(v.min(0), v.max(0), 64, P=8)
    _, st_ = jaxcgt.intersect(grid, o, d, packet_size=8, stats=True)
    assert int(np.sum(st_["fallback_rays"])) < 0.05 * len(o)


# ---- t on slivers: the plane's t, not the edge functions' ---------------------------------

def test_t_on_a_sliver_is_accurate():
    """A 10.8-long, 0.0186-wide sliver (like the atrium's triangle 9992) hit from 0.007
    away: t must match float64 to ~float32 rounding of the inputs, not to 7e-3."""
    rng = np.random.default_rng(0)
    n = 512
    a = np.array([7.99, 5.83, 2.43]) + rng.normal(size=(n, 3)) * 3.0
    e = rng.normal(size=(n, 3))
    e *= 10.83 / np.linalg.norm(e, axis=1, keepdims=True)
    side = np.cross(e, rng.normal(size=(n, 3)))
    side *= 0.0186 / np.linalg.norm(side, axis=1, keepdims=True)
    tris = np.stack([a, a + e, a + 0.5 * e + side], 1).astype(np.float32)
    t64 = tris.astype(np.float64)
    nrm = np.cross(t64[:, 1] - t64[:, 0], t64[:, 2] - t64[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    w = rng.dirichlet([4, 4, 4], n)
    p = np.einsum("nk,nkc->nc", w, t64)
    cos = rng.uniform(0.05, 1.0, (n, 1))                         # oblique to head-on
    u = np.cross(nrm, rng.normal(size=(n, 3)))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    d = cos * nrm + np.sqrt(1 - cos ** 2) * u
    o = (p - 0.0072 * d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    d = d.astype(np.float32)
    rt, bmin = pair_test(tris, o, d)                    # ray i against triangle i
    t, _, _ = jaxcgt.intersect_triangles(o, d, tris)
    hit = (bmin > 1e-3) & np.isfinite(np.asarray(t))
    assert hit.mean() > 0.9
    # the bound README promises: a few eps * max|v_i - o| / (|d| cos)
    reach = np.max(np.linalg.norm(t64 - o[:, None].astype(np.float64), axis=-1), axis=1)
    bound = 8 * np.finfo(np.float32).eps * reach / (np.linalg.norm(d, axis=1) * cos[:, 0])
    err = np.abs(np.asarray(t, np.float64) - rt)
    assert np.all(err[hit] <= bound[hit]), np.max(err[hit] / bound[hit])
    # and every traversal reports the same accurate t
    rt, _ = reference_intersect(tris, o, d)
    v = tris.reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    grid = jaxcgt.build_grid(v, f)
    for method in ("cgt", "dda", "brute"):
        h = jaxcgt.intersect(grid, o, d, method=method)
        ok = np.asarray(h.prim) == np.arange(n)
        assert ok.mean() > 0.9
        err = np.abs(np.asarray(h.t, np.float64) - rt)
        assert np.all(err[ok] <= bound[ok]), (method, np.max(err[ok] / bound[ok]))
