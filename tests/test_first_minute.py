"""A user's first minute (issue 20): batches of any length without recompiling, one ray,
meshes as trimesh has them, hit points and normals, gradients through `intersect` in both
modes (issue 21), and bad names caught before any compilation."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcgt
from conftest import assert_hits_match, count_compiles
from reference import reference_intersect
from scenes_gen import make_rays, make_scene


@pytest.fixture(scope="module")
def sphere():
    tm = trimesh.creation.icosphere(subdivisions=2)
    return tm, jaxcgt.build_grid(tm)


def _rays(n, seed=0):
    rng = np.random.default_rng(seed)
    o = (rng.normal(size=(n, 3)) * 3).astype(np.float32)
    d = (-o + rng.normal(size=(n, 3)) * 0.4).astype(np.float32)
    return o, d


@pytest.mark.parametrize("method", ["cgt", "dda", "brute"])
def test_batches_of_other_lengths_reuse_compiled_code(sphere, method):
    tm, grid = sphere
    jaxcgt.intersect(grid, *_rays(1000), method=method)
    jaxcgt.occluded(grid, *_rays(1000), method=method)
    with count_compiles() as compiles:
        for n in (1001, 1017, 1024):                  # one bucket: 1024
            o, d = _rays(n, seed=n)
            hits = jaxcgt.intersect(grid, o, d, method=method)
            blocked = jaxcgt.occluded(grid, o, d, method=method)
            assert hits.t.shape == (n,) and blocked.shape == (n,)
            assert_hits_match(hits, tm.triangles, o, d, label=f"{method}/{n}")
            np.testing.assert_array_equal(np.asarray(blocked), np.asarray(hits.prim) >= 0)
    assert compiles[0] == 0


def test_ray_buckets_are_few_and_tight():
    sizes = {jaxcgt.ray_bucket(n) for n in range(1, 100_000, 7)}
    assert len(sizes) <= 2 * 10 + 1                   # two per octave above 256
    for n in (1, 255, 256, 257, 4097, 100_003, 1 << 20):
        b = jaxcgt.ray_bucket(n)
        assert n <= b <= max(256, 1.5 * n)
    assert jaxcgt.ray_bucket(1 << 20) == 1 << 20      # camera batches are not padded


def test_stats_of_a_padded_batch_cover_its_own_packets(sphere):
    _, grid = sphere
    o, d = _rays(300)
    _, st = jaxcgt.intersect(grid, o, d, packet_size=8, stats=True)
    assert all(v.shape == (5,) for v in st.values())           # ceil(300 / 64)
    _, st = jaxcgt.intersect(grid, o, d, method="dda", stats=True)
    assert st["iterations"].shape == (300,)


def test_a_single_ray_gives_scalars(sphere):
    _, grid = sphere
    o, d = _rays(8)
    batch = jaxcgt.intersect(grid, o, d, surface=True)
    one = jaxcgt.intersect(grid, o[3], d[3], surface=True)
    assert one.t.shape == () and one.prim.shape == () and one.point.shape == (3,)
    for f in ("t", "prim", "u", "v", "point", "normal", "geometric_normal"):
        np.testing.assert_array_equal(np.asarray(getattr(one, f)),
                                      np.asarray(getattr(batch, f))[3])
    assert jaxcgt.occluded(grid, o[3], d[3]).shape == ()


def test_trimesh_meshes_and_scenes_are_taken_as_they_are(sphere):
    tm, grid = sphere
    mesh = jaxcgt.Mesh(tm)
    np.testing.assert_array_equal(np.asarray(mesh.faces), tm.faces)
    np.testing.assert_array_equal(np.asarray(grid.tris),
                                  np.asarray(jaxcgt.build_grid(mesh).tris))
    cam = jaxcgt.default_camera(tm)
    a = jaxcgt.render(tm, cam, 24, 24)
    b = jaxcgt.render(mesh, cam, 24, 24)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    box = trimesh.creation.box()
    box.apply_translation((3.0, 0.0, 0.0))
    scene = trimesh.Scene([tm, box])
    assert jaxcgt.Mesh(scene).num_triangles == len(tm.faces) + len(box.faces)
    assert jaxcgt.make_scene([(tm, jaxcgt.Material())])[0].faces.shape == tm.faces.shape
    with pytest.raises(TypeError, match="faces are missing"):
        jaxcgt.Mesh(np.zeros((3, 3), np.float32))


def _vertex_normals64(v, f):
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, f[:, k], fn)
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


@pytest.mark.parametrize("kind", ["icosphere", "room"])
def test_hit_points_and_normals_match_the_reference(kind):
    if kind == "icosphere":                         # shared vertices: smooth normals
        tm = trimesh.creation.icosphere(subdivisions=3)
        v, f = np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int32)
        (o, d), t0, t1 = _rays(512, seed=2), 0.0, np.inf
    else:
        v, f = make_scene(5, kind, 200)
        o, d, t0, t1 = make_rays(5, "incoherent", v, f, n=512)
    grid = jaxcgt.build_grid(v, f)
    hits = jaxcgt.intersect(grid, o, d, tmin=t0, tmax=t1, surface=True)
    assert_hits_match(hits, v[f], o, d, t0, t1, label=kind)
    out = hits.numpy()
    hit = out["hit"]
    assert hit.any() and set(out) >= {"point", "normal", "geometric_normal", "hit"}
    v64, o64, d64 = (np.asarray(x, np.float64) for x in (v, o, d))
    p = out["prim"][hit]
    tri = v64[f[p]]
    rt, _ = reference_intersect(v64[f], o64, d64, t0, t1)
    np.testing.assert_allclose(out["point"][hit], o64[hit] + rt[hit, None] * d64[hit],
                               atol=1e-4 * (np.abs(v64).max() + np.abs(o64).max()))
    ng = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ng /= np.linalg.norm(ng, axis=1, keepdims=True)
    np.testing.assert_allclose(out["geometric_normal"][hit], ng, atol=2e-4)
    vn = _vertex_normals64(v64, np.asarray(f))[f[p]]
    w = np.stack([1 - out["u"][hit] - out["v"][hit], out["u"][hit], out["v"][hit]], axis=1)
    raw = np.einsum("nk,nkc->nc", w, vn)
    ok = np.linalg.norm(raw, axis=1) > 1e-3
    np.testing.assert_allclose(out["normal"][hit][ok],
                               (raw / np.linalg.norm(raw, axis=1, keepdims=True))[ok],
                               atol=2e-3)
    for name in ("point", "normal", "geometric_normal"):
        assert np.all(out[name][~hit] == 0)


def test_a_large_batch_gets_the_surface_small_batches_get(sphere):
    """From `devices.CHUNKED_ROWS` rays on, the surface is computed a chunk of rows at a time
    on every device, chunks without a hit at a fraction of the cost; it is the surface of
    the same rays queried in small batches (whole arrays), on any number of devices, and
    a second batch in the same bucket compiles nothing."""
    _, grid = sphere
    n = 70_000                                        # padded to 98,304: 24 chunks
    o, d = _rays(n, seed=5)
    o[:20_000] *= 4 / np.linalg.norm(o[:20_000], axis=1, keepdims=True)
    d[:20_000] = o[:20_000]                           # away: the first chunks all miss
    big = jaxcgt.intersect(grid, o, d, surface=True).numpy()
    small = [jaxcgt.intersect(grid, o[i:i + 17_500], d[i:i + 17_500], surface=True).numpy()
             for i in range(0, n, 17_500)]
    hit = big["hit"]
    assert 0 < hit[20_000:].mean() < 1 and not hit[:20_000].any()
    for name, a in big.items():
        b = np.concatenate([s[name] for s in small])
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
    for name in ("point", "normal", "geometric_normal"):
        assert np.all(big[name][~hit] == 0) and np.all(np.isfinite(big[name]))
    one = jaxcgt.intersect(grid, o, d, surface=True, devices=1).numpy()
    for name, a in big.items():
        np.testing.assert_array_equal(a, one[name], err_msg=name)
    with count_compiles() as compiles:
        jaxcgt.intersect(grid, *_rays(90_000, seed=6), surface=True)
    assert compiles[0] == 0


def _per_ray(h):
    """A value per ray from every differentiable output (0 at a miss)."""
    t = jnp.where(h.hit, h.t, 0.0)
    return (t + h.u - h.v + h.point.sum(-1) + (h.normal ** 2 * jnp.arange(3.0)).sum(-1)
            + h.geometric_normal[:, 0])


def test_intersect_reverse_mode_equals_forward_mode_and_finite_differences(sphere):
    """With respect to origins, directions and vertex positions (a grid built inside the
    differentiated function, without `resolution`: the eager grad knows the values).
    Finite differences are compared ray by ray where the step keeps the hit triangle."""
    tm, _ = sphere
    V = jnp.asarray(tm.vertices, jnp.float32)
    F = jnp.asarray(tm.faces, jnp.int32)
    o, d = (jnp.asarray(x) for x in _rays(100, seed=3))
    rng = np.random.default_rng(1)
    query = {
        "origins": (lambda x: jaxcgt.intersect(jaxcgt.build_grid(V, F), x, d, surface=True), o),
        "directions": (lambda x: jaxcgt.intersect(jaxcgt.build_grid(V, F), o, x,
                                                  surface=True), d),
        "vertices": (lambda x: jaxcgt.intersect(jaxcgt.build_grid(x, F), o, d,
                                                surface=True), V),
    }
    for name, (q, x) in query.items():
        f = lambda x: _per_ray(q(x))                    # noqa: E731
        e = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
        h = 1e-3
        hp, hm = q(x + h * e), q(x - h * e)
        keep = np.asarray((hp.prim == hm.prim) & hp.hit & (q(x).prim == hp.prim))
        assert keep.sum() > 20, name
        fwd = np.asarray(jax.jvp(f, (x,), (e,))[1])
        _, pull = jax.vjp(f, x)
        rev = float(jnp.sum(pull(jnp.asarray(keep, jnp.float32))[0] * e))
        np.testing.assert_allclose(rev, fwd[keep].sum(), rtol=1e-4, atol=1e-4, err_msg=name)
        fd = np.asarray((_per_ray(hp) - _per_ray(hm)) / (2 * h))
        np.testing.assert_allclose(fwd[keep], fd[keep], rtol=2e-2, atol=2e-2, err_msg=name)


def test_intersect_of_traced_rays_is_one_program(sphere, monkeypatch):
    """Under ``jax.grad`` without ``jax.jit`` a query runs as one compiled program
    (`query._intersect_program`), with a user's ``jax.jit``'s derivatives, and a second
    call compiles nothing."""
    from jaxcgt._src import query
    _, grid = sphere
    calls = []
    program = query._intersect_program
    monkeypatch.setattr(query, "_intersect_program",
                        lambda *a, **k: (calls.append(1), program(*a, **k))[1])
    o, d = (jnp.asarray(x) for x in _rays(300, seed=7))
    f = jax.grad(lambda o: jnp.sum(_per_ray(jaxcgt.intersect(grid, o, d, surface=True))))
    g = f(o)
    assert calls == [1] and np.any(np.asarray(g) != 0)
    jaxcgt.intersect(grid, o, d)                                  # concrete: not traced
    assert calls == [1]
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.jit(f)(o)), rtol=1e-5,
                               atol=1e-5)
    moved = np.asarray(o) + 0.01
    with count_compiles() as compiles:
        f(moved)
    assert compiles[0] == 0


def test_intersect_gradients_under_jit_and_vmap(sphere):
    tm, grid = sphere
    F = jnp.asarray(tm.faces, jnp.int32)
    V = jnp.asarray(tm.vertices, jnp.float32)
    buckets = jaxcgt.grid_buckets(grid)
    o, d = (jnp.asarray(x) for x in _rays(64, seed=4))
    f = lambda v: jaxcgt.intersect(jaxcgt.build_grid(v, F, **buckets), o, d).t.sum()  # noqa: E731
    g_jit = jax.jit(jax.grad(f))(V)
    np.testing.assert_allclose(np.asarray(g_jit), np.asarray(jax.grad(f)(V)), atol=1e-5)
    per_ray = jax.vmap(jax.grad(lambda o1, d1: jaxcgt.intersect(grid, o1, d1).t))(o, d)
    h = jaxcgt.intersect(grid, o, d)
    # d t / d o = -n / (n . d) for the hit plane: its component along d is -1 / |d|^2 * d.d
    hit = np.asarray(h.hit)
    along = np.sum(np.asarray(per_ray) * np.asarray(d), axis=1)
    np.testing.assert_allclose(along[hit], -1.0, atol=1e-4)
    assert np.all(np.asarray(per_ray)[~hit] == 0)


def test_all_miss_and_degenerate_face_zero_give_zero_gradients(sphere):
    tm, _ = sphere
    V = jnp.asarray(tm.vertices, jnp.float32)
    F = np.asarray(tm.faces, np.int32).copy()
    F[0] = (F[0, 0], F[0, 0], F[0, 1])                        # face 0: degenerate
    o, d = _rays(64)
    away = (jnp.asarray(o) + 50.0, -jnp.asarray(d))           # every ray misses
    for rays in (away, (jnp.asarray(o), jnp.asarray(d))):
        def f(v, rays=rays):
            h = jaxcgt.intersect(jaxcgt.build_grid(v, F), *rays, surface=True)
            keep = jnp.where(h.hit, 0.0, 1.0)[:, None]         # only what misses
            return (keep * (h.point + h.normal + h.geometric_normal)).sum() + \
                jnp.where(h.hit, 0.0, h.u + h.v).sum()
        g = jax.grad(f)(V)
        assert bool(jnp.all(g == 0))


def test_build_grid_under_jit_still_names_what_it_needs(sphere):
    tm, _ = sphere
    with pytest.raises(ValueError, match="under jit or vmap"):
        jax.jit(lambda v: jaxcgt.build_grid(v, tm.faces).tris)(jnp.asarray(tm.vertices))


def test_linear_images_keep_their_values(tmp_path):
    img = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32) * 4
    jaxcgt.save_image(tmp_path / "a.npy", img)
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), img)
    jaxcgt.save_image(tmp_path / "a.hdr", img)
    data = (tmp_path / "a.hdr").read_bytes()
    header, pixels = data.split(b"-Y 5 +X 7\n")
    assert header.startswith(b"#?RADIANCE")
    rgbe = np.frombuffer(pixels, np.uint8).reshape(5, 7, 4).astype(np.float64)
    back = (rgbe[..., :3] + 0.5) / 256 * np.exp2(rgbe[..., 3:] - 128)
    np.testing.assert_allclose(back, img, rtol=1e-2, atol=1e-2)
    with pytest.raises(ValueError, match="cannot write images as '.xyz'"):
        jaxcgt.save_image(tmp_path / "a.xyz", img)
    img[2, 3, 1] = np.nan
    for ext in ("npy", "hdr"):
        with pytest.raises(ValueError, match="1 NaN pixels"):
            jaxcgt.save_image(tmp_path / f"b.{ext}", img)


@pytest.mark.parametrize("argv, reason", [
    (["render", "marbles", "-o", "x.xyz"], "cannot write images"),
    (["render", "marbls"], "did you mean 'marbles'"),
    (["animate", "marbles", "-o", "x.png"], "must end in .gif or .mp4"),
    (["farm", "marbles", "--frames-dir", "fd", "-o", "x.avi"], "must end in .gif or .mp4"),
    (["farm", "marbls", "--frames-dir", "fd"], "did you mean 'marbles'"),
])
def test_cli_refuses_bad_names_before_compiling(argv, reason, tmp_path, monkeypatch, capsys):
    from jaxcgt.cli import main

    monkeypatch.chdir(tmp_path)
    with count_compiles() as compiles, pytest.raises(SystemExit) as err:
        main(argv)
    assert reason in str(err.value) and str(err.value).startswith("jaxcgt: ")
    assert compiles[0] == 0 and not list(tmp_path.iterdir())


def test_bench_refuses_unknown_scenes_with_a_suggestion(capsys):
    from jaxcgt.cli import main

    with count_compiles() as compiles, pytest.raises(SystemExit):
        main(["bench", "--scenes", "marbls"])
    assert "did you mean 'marbles'" in capsys.readouterr().err and compiles[0] == 0


def test_help_shows_defaults(capsys):
    from jaxcgt.cli import main

    with pytest.raises(SystemExit):
        main(["render", "--help"])
    out = capsys.readouterr().out
    assert "(default: 512)" in out and "(default: cgt)" in out


def test_default_cameras_frame_what_is_there():
    tm = trimesh.creation.box(extents=(8.0, 0.5, 0.5))          # long and thin
    cam = jaxcgt.default_camera(tm)
    right, up, fwd = (np.asarray(x) for x in cam.basis())
    rel = np.asarray(tm.vertices) - np.asarray(cam.eye)
    z = rel @ fwd
    half = np.tan(np.deg2rad(float(cam.fov)) / 2)
    ndc = np.abs(np.stack([rel @ right, rel @ up], 1) / (z[:, None] * half))
    assert ndc.max() <= 1.0 and ndc.max() > 0.6            # inside, and not lost in the middle
    # an animation's camera: as near as it can be with every vertex in view
    lo, hi = tm.bounds
    for points in (None, np.asarray(tm.vertices)):
        cam = jaxcgt.view_camera(lo, hi, direction=(0.1, 0.2, 1.0), points=points)
        right, up, fwd = (np.asarray(x) for x in cam.basis())
        rel = np.asarray(tm.vertices) - np.asarray(cam.eye)
        ndc = np.abs(np.stack([rel @ right, rel @ up], 1) / ((rel @ fwd)[:, None] * half))
        assert 0.9 < ndc.max() <= 1.0


def test_default_light_of_an_interior_sees_what_the_camera_sees():
    room = trimesh.creation.box(extents=(10.0, 4.0, 8.0))
    room.invert()                                           # a closed room, faces inward
    cam = jaxcgt.Camera(eye=np.array([1.0, 0.5, 2.0], np.float32),
                        target=np.array([-3.0, 0.0, -3.0], np.float32), fov=60.0)
    img = np.asarray(jaxcgt.render(room, cam, 32, 32, mode="full"))
    ambient_only = jaxcgt.render(room, cam, 32, 32, mode="full",
                                 lights=jaxcgt.point_lights([0.0, 50.0, 0.0], 0.0))
    assert np.mean(img) > 2 * np.mean(np.asarray(ambient_only))
    lights = jaxcgt.headlight(cam, 14.0, bounds=(room.bounds[0], room.bounds[1]))
    np.testing.assert_allclose(np.asarray(lights.position)[0], np.asarray(cam.eye))


_CACHED_RUN = """
import jax, numpy as np, jaxcgt
hits = []
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(1) if event == "/jax/compilation_cache/cache_hits" else None)
print("cache", jaxcgt.configure_compilation_cache())
v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
grid = jaxcgt.build_grid(v, np.array([[0, 1, 2]], np.int32))
h = jaxcgt.intersect(grid, np.array([[0.2, 0.2, 1.0]], np.float32),
                     np.array([[0.0, 0.0, -1.0]], np.float32), method="dda")
assert int(h.prim[0]) == 0
print("hits", len(hits))
"""


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["JAXCGT_CACHE_DIR"] = str(tmp_path / "xla")
    runs = [subprocess.run([sys.executable, "-c", _CACHED_RUN], env=env, capture_output=True,
                           text=True, timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    first, second = (int(r.stdout.split("hits")[-1]) for r in runs)
    assert f"cache {tmp_path / 'xla'}" in runs[0].stdout
    assert first == 0 and second > 0
    assert any((tmp_path / "xla").iterdir())


def _pretend_the_map_limit_is_reached(monkeypatch):
    """`relieve_memory_maps` watching, with a ``vm.max_map_count`` that the next
    compilation passes."""
    from jaxcgt._src import runtime
    if not runtime.memory_maps() or not runtime.max_map_count():
        pytest.skip("no /proc/self/maps or vm.max_map_count here")
    if os.environ.get("JAXCGT_MAP_GUARD", "") in ("0", "off"):
        pytest.skip("the guard is turned off here")
    runtime.relieve_memory_maps()                       # watching from its first call on
    monkeypatch.setitem(runtime._maps, "since_n", runtime.COUNT_EVERY_N)   # count at the next
    monkeypatch.setitem(runtime._maps, "floor", 0)
    monkeypatch.setitem(runtime._maps, "full", False)
    monkeypatch.setitem(runtime._maps, "limit", int(runtime.memory_maps() / runtime.MAP_SHARE) - 1)
    fresh = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)
    jax.block_until_ready(fresh(jnp.ones(13)))          # a compilation past the limit
    assert runtime._maps["full"]
    return fresh


def test_a_long_session_clears_jax_caches_before_memory_mappings_run_out(sphere, monkeypatch):
    # Every loaded XLA:CPU executable holds memory mappings (a traversal about 1,400); past
    # vm.max_map_count the next compilation aborts the process. The next call clears first.
    tm, grid = sphere
    o, d = _rays(300)
    before = jaxcgt.intersect(grid, o, d)
    fresh = _pretend_the_map_limit_is_reached(monkeypatch)
    assert fresh._cache_size() == 1
    with pytest.warns(RuntimeWarning, match="cleared JAX.s caches"):
        after = jaxcgt.intersect(grid, o, d)
    assert fresh._cache_size() == 0                     # JAX's caches were cleared
    np.testing.assert_array_equal(np.asarray(after.prim), np.asarray(before.prim))
    np.testing.assert_array_equal(np.asarray(after.t), np.asarray(before.t))


def test_memory_mappings_are_never_relieved_inside_a_trace(sphere, monkeypatch):
    import warnings
    from jaxcgt._src import runtime
    tm, grid = sphere
    o, d = _rays(64)
    fresh = _pretend_the_map_limit_is_reached(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        t = jax.jit(lambda o, d: jaxcgt.intersect(grid, o, d).t)(o, d)
    assert np.isfinite(np.asarray(t)).any()
    assert runtime._maps["full"] and fresh._cache_size() == 1     # left for the next call
