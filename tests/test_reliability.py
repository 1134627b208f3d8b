"""Reliability: result codes under jit, extreme geometry, memory budget, 1M triangles,
determinism of full frames, fuzzed scenes and cameras, degenerate real data."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st

import jaxcgt
from conftest import assert_hits_match, shared_scene
from reference import pair_test
from scenes_gen import make_rays, make_scene

RES = (5, 7, 6)
CAP = 16384


# ---- result codes -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def small():
    v, f = make_scene(0, "soup")
    grid = jaxcgt.build_grid(v, f, resolution=RES, capacity=CAP)
    o, d, _, _ = make_rays(0, "outside", v, f)
    return grid, o, d


@pytest.mark.parametrize("bad, flag", [("nan", jaxcgt.ResultCode.NONFINITE_RAYS),
                                        ("zero", jaxcgt.ResultCode.ZERO_DIRECTION),
                                        ("interval", jaxcgt.ResultCode.BAD_INTERVAL)])
def test_result_codes_come_back_from_jit(small, bad, flag):
    grid, o, d = small
    o, d = o.copy(), d.copy()
    tmax = np.full(len(o), np.inf, np.float32)
    if bad == "nan":
        o[3, 1] = np.nan
    elif bad == "zero":
        d[5] = 0.0
    else:
        tmax[7] = -1.0
    f = jax.jit(lambda o, d, t1: jaxcgt.intersect(grid, o, d, tmax=t1, errors="return"))
    hits, code = f(o, d, tmax)
    assert int(code) & flag and jaxcgt.describe(code) != "ok"
    assert np.all(np.asarray(hits.prim) == -1)             # a failed batch is all misses
    with pytest.raises(ValueError, match="jaxcgt: "):
        jaxcgt.check(code)
    # concrete inputs with errors="return" give the same code, without raising
    _, code2 = jaxcgt.intersect(grid, o, d, tmax=tmax, errors="return")
    assert int(code2) == int(code)
    # the default raises, inside jit too, with the problem named
    g = jax.jit(lambda o, d, t1: jaxcgt.intersect(grid, o, d, tmax=t1).t)
    with pytest.raises(Exception, match="NaN|zero-length|tmin > tmax"):
        jax.block_until_ready(g(o, d, tmax))


def test_good_batches_return_ok(small):
    grid, o, d = small
    hits, code = jax.jit(lambda o, d: jaxcgt.occluded(grid, o, d, errors="return"))(o, d)
    assert int(code) == jaxcgt.ResultCode.OK and jaxcgt.describe(code) == "ok"
    jaxcgt.check(code)


def test_overflow_inside_jit_is_reported_not_dropped(small):
    grid, o, d = small
    tris = np.asarray(make_scene(0, "soup")[0]).reshape(-1, 3, 3)

    @jax.jit
    def f(tris, o, d):
        g = jaxcgt.build_grid_static(tris, RES, 16)       # too small a bucket
        return jaxcgt.intersect(g, o, d, errors="return")
    hits, code = f(tris, o, d)
    assert int(code) & jaxcgt.ResultCode.GRID_OVERFLOW
    assert np.all(np.asarray(hits.prim) == -1)


def test_render_reports_nan_vertices_inside_jit():
    anim = jaxcgt.builtin_animation("toys")
    frame = anim.frame(0.0)
    grid = jaxcgt.build_grid(frame.vertices, anim.scene.faces)
    bad = frame.vertices.at[10].set(jnp.nan)

    @jax.jit
    def f(v):
        fr = jaxcgt.Frame(vertices=v, camera=frame.camera, lights=frame.lights)
        return jaxcgt.render_frame(anim.scene, fr, 16, 16, grid=grid, errors="return")
    img, code = f(bad)
    assert int(code) & jaxcgt.ResultCode.NONFINITE_VERTICES
    assert np.all(np.isnan(np.asarray(img)))               # never a plausible picture
    img, code = f(frame.vertices)
    assert int(code) == 0 and np.all(np.isfinite(np.asarray(img)))
    with pytest.raises(ValueError, match="vertices contain NaN"):
        jaxcgt.render(anim.scene, jaxcgt.Frame(vertices=bad, camera=frame.camera,
                                               lights=frame.lights), 16, 16)


@pytest.mark.parametrize("kwargs, match", [
    (dict(eye=[0.0, 0.0, 0.0]), "coincide"), (dict(fov=0.0), "fov"),
    (dict(eye=[np.nan, 0.0, 1.0]), "NaN"), (dict(up=[0.0, 0.0, 1.0]), "parallel")])
def test_bad_cameras_raise(kwargs, match):
    v, f = jaxcgt.icosphere(1)
    cam = dict(eye=[0.0, 0.0, 3.0], target=[0.0, 0.0, 0.0])
    cam.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jaxcgt.render(jaxcgt.Mesh(vertices=v, faces=f), jaxcgt.Camera(**cam), 8, 8)


def test_bad_modes_and_sizes_raise():
    anim = jaxcgt.builtin_animation("toys")
    with pytest.raises(ValueError, match="mode"):
        jaxcgt.render(anim.scene, anim.frame(0.0), 8, 8, mode="fancy")
    with pytest.raises(ValueError, match="positive"):
        jaxcgt.render(anim.scene, anim.frame(0.0), 0, 8)
    with pytest.raises(ValueError, match="packet_size"):
        jaxcgt.render(anim.scene, anim.frame(0.0), 8, 8, packet_size=5)
    with pytest.raises(ValueError, match="vertices must have shape"):
        jaxcgt.render(anim.scene, jaxcgt.Frame(vertices=np.zeros((3, 3), np.float32),
                                               camera=anim.frame(0.0).camera,
                                               lights=anim.frame(0.0).lights), 8, 8)


# ---- extreme geometry -------------------------------------------------------------------

EXTREME = ["coplanar", "stadium", "far", "tiny", "spanning", "coincident", "slivers"]


@pytest.mark.parametrize("scene", EXTREME)
@pytest.mark.parametrize("rays", ["outside", "inside", "surface", "axis"])
def test_extreme_scenes_match_the_reference(scene, rays):
    v, f = make_scene(11, scene)
    o, d, t0, t1 = make_rays(11, rays, v, f)
    grid = jaxcgt.build_grid(v, f, resolution=RES, capacity=CAP)
    for method, P in (("cgt", 8), ("dda", 8)):
        hits = jaxcgt.intersect(grid, o, d, method=method, packet_size=P, tmin=t0, tmax=t1)
        assert_hits_match(hits, v[f], o, d, t0, t1, label=f"{method}/{scene}/{rays}")


def test_camera_inside_a_closed_mesh_hits_everywhere():
    v, f = jaxcgt.icosphere(3, radius=2.0, center=(0.3, -0.2, 0.1))
    grid = jaxcgt.build_grid(v, f)
    cam = jaxcgt.Camera(eye=[0.5, 0.0, 0.4], target=[0.0, 0.3, -1.0], fov=100.0)
    o, d = cam.rays(64, 64)
    for method in ("cgt", "dda"):
        hits = jaxcgt.intersect(grid, o, d, method=method)
        assert np.all(np.asarray(hits.hit)), method                    # watertight
        assert_hits_match(hits, v[f], o, d, label=f"inside/{method}")


# ---- capacity and memory ----------------------------------------------------------------

def test_memory_budget_refuses_before_allocating(monkeypatch):
    v, f = jaxcgt.icosphere(3)
    with pytest.raises(jaxcgt.MemoryBudgetError, match="GiB, over the memory budget"):
        jaxcgt.build_grid(v, f, memory_budget=10_000)
    monkeypatch.setenv("JAXCGT_MEMORY_BUDGET", "10K")
    with pytest.raises(MemoryError, match="JAXCGT_MEMORY_BUDGET"):
        jaxcgt.build_grid(v, f)
    monkeypatch.setenv("JAXCGT_MEMORY_BUDGET", "1G")
    assert jaxcgt.build_grid(v, f).num_triangles == len(f)


BUDDHA_SCRIPT = textwrap.dedent("""
    import resource, sys, time
    import numpy as np
    import jaxcgt
    mesh = jaxcgt.load_mesh(sys.argv[1])
    anim = jaxcgt.compose([(mesh, jaxcgt.Material(), None)])
    t = time.perf_counter()
    img = np.asarray(jaxcgt.render(anim.scene, anim.frame(0.0), 128, 128, mode="full"))
    assert img.shape == (128, 128, 3) and np.all(np.isfinite(img)), "NaN in the image"
    assert img.std() > 0.01, "blank image"
    print("triangles", mesh.num_triangles, "seconds", round(time.perf_counter() - t, 1))
    print("maxrss_kib", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
""")


def test_million_triangle_mesh_renders_within_8_gib():
    path = shared_scene("stanford_happy_buddha", "happy_buddha_quantized.ply")
    # warnings are errors there too (as in the suite): the quantised mesh's degenerate
    # triangles must not raise NumPy or JAX warnings on the way
    r = subprocess.run([sys.executable, "-W", "error", "-W", "ignore::DeprecationWarning", "-c",
                        BUDDHA_SCRIPT, path], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rss = int(r.stdout.split("maxrss_kib")[1].split()[0]) * 1024
    assert rss <= 8 * 2 ** 30, f"peak RSS {rss / 2 ** 30:.2f} GiB"


# ---- determinism ------------------------------------------------------------------------

def test_full_frames_are_bit_identical_run_to_run():
    anim = jaxcgt.builtin_animation("marbles")
    frame = anim.frame(0.7)
    a = np.asarray(jaxcgt.render(anim.scene, frame, 32, 32, mode="full"))
    b = np.asarray(jaxcgt.render(anim.scene, anim.frame(0.7), 32, 32, mode="full"))
    assert a.tobytes() == b.tobytes()


# ---- fuzzing: random scenes, cameras, ray batches ---------------------------------------

@given(seed=st.integers(0, 2 ** 20), scene=st.sampled_from(EXTREME + ["soup", "degenerate"]),
       inside=st.booleans(), P=st.sampled_from([4, 8]))
def test_fuzz_cameras_cgt_equals_dda_equals_brute(seed, scene, inside, P):
    v, f = make_scene(seed, scene)
    grid = jaxcgt.build_grid(v, f, resolution=RES, capacity=CAP)
    rng = np.random.default_rng(seed)
    lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    eye = rng.uniform(lo, hi) if inside else c + rng.normal(size=3) * r
    target = c + rng.normal(size=3) * 0.2 * r
    if np.linalg.norm(target - eye) < 1e-3 * r:
        target = eye + r
    cam = jaxcgt.Camera(eye=eye.astype(np.float32), target=target.astype(np.float32),
                        up=rng.normal(size=3).astype(np.float32),
                        fov=np.float32(rng.uniform(10, 120)))
    o, d = (np.asarray(a) for a in cam.rays(16, 16, P))
    hits = {m: jaxcgt.intersect(grid, o, d, method=m, packet_size=P)
            for m in ("cgt", "dda", "brute")}
    for m, h in hits.items():
        assert_hits_match(h, v[f], o, d, label=f"{m}/{scene}/inside={inside}")


@given(seed=st.integers(0, 2 ** 20), sub=st.sampled_from([2, 3]))
def test_fuzz_watertight_perturbed_closed_mesh(seed, sub):
    rng = np.random.default_rng(seed)
    v, f = jaxcgt.icosphere(sub)
    v = (v * rng.uniform(0.7, 1.3, (len(v), 1)) * rng.uniform(1e-3, 1e3)
         + rng.normal(size=3) * rng.choice([0.0, 10.0, 1e4])).astype(np.float32)
    grid = jaxcgt.build_grid(v, f)
    inner = v.mean(0)
    o = (inner + rng.normal(size=(512, 3)) * 0.05 * np.abs(v - inner).min()).astype(np.float32)
    d = rng.normal(size=(512, 3)).astype(np.float32)
    d[rng.random((512, 3)) < 0.1] = 0.0
    d[np.all(d == 0, 1), 0] = 1.0
    for method in ("cgt", "dda"):
        hit = np.asarray(jaxcgt.intersect(grid, o, d, method=method).hit)
        assert hit.all(), f"{method}: {np.sum(~hit)} rays escaped a closed mesh"


@given(seed=st.integers(0, 2 ** 20), scene=st.sampled_from(["soup", "far", "tiny", "coplanar"]))
def test_fuzz_shadow_rays_never_hit_their_own_triangle(seed, scene):
    v, f = make_scene(seed, scene)
    sc, verts = jaxcgt.make_scene([((v, f), jaxcgt.Material())])
    grid = jaxcgt.build_grid(verts, sc.faces, resolution=RES, capacity=CAP)
    rng = np.random.default_rng(seed)
    lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    cam = jaxcgt.Camera(eye=(c + rng.normal(size=3) * r).astype(np.float32),
                        target=c.astype(np.float32), up=np.float32([0.3, 1, 0.2]))
    lights = jaxcgt.point_lights(c + rng.normal(size=(2, 3)) * r)
    o, d = cam.rays(16, 16, 8)
    hits = jaxcgt.intersect(grid, o, d)
    surf = jaxcgt.surface(sc, verts, o, d, hits.prim)
    so, sd, _, _, act = jaxcgt.shadow_rays(surf, lights, float(np.max(hi - lo)))
    act = np.asarray(act).reshape(-1)
    own = np.tile(np.asarray(hits.prim), 2)[act]
    t64, bmin = pair_test(v[f][own], np.asarray(so)[act], np.asarray(sd)[act])
    assert not np.any((bmin > 1e-6) & (t64 >= 0) & (t64 <= 1))


# ---- degenerate triangles in real data --------------------------------------------------

def test_quantised_ben_renders_without_nan_or_warnings():
    mesh = jaxcgt.load_mesh(shared_scene("utah_ben", "ben_00_quantized.ply"))
    anim = jaxcgt.compose([(mesh, jaxcgt.Material(specular=(0.2, 0.2, 0.2)), None)])
    img = np.asarray(jaxcgt.render(anim.scene, anim.frame(0.0), 48, 48, mode="full"))
    assert np.all(np.isfinite(img)) and img.std() > 0.01
    grads = jax.grad(lambda v: jnp.sum(jaxcgt.render(
        anim.scene, jaxcgt.Frame(vertices=v, camera=anim.camera, lights=anim.lights),
        24, 24, mode="full")))(anim.frame(0.0).vertices)
    assert np.all(np.isfinite(np.asarray(grads)))
