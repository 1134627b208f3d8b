"""Gradients through the renderer: finite differences, analytic cases, finiteness, jit/vmap.

Derivatives are compared with central differences in float64 at the pixels where the
function is smooth for the step taken: the same triangle is hit and the same lights are
visible in the base render and in both perturbed ones, with ``silhouettes=False`` (each
pixel's derivative at fixed visibility; the edges' term is checked in test_visibility.py).
"""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcgt
from conftest import shared_scene

W = H = 24


def _buffers(scene, vertices, eye, camera, light_pos, light_int, diffuse, grid=None):
    mats = dataclasses.replace(scene.materials, diffuse=diffuse)
    sc = dataclasses.replace(scene, materials=mats)
    cam = dataclasses.replace(camera, eye=eye)
    frame = jaxcgt.Frame(vertices=vertices, camera=cam,
                         lights=jaxcgt.Lights(position=light_pos, intensity=light_int))
    # each pixel's own derivative at fixed visibility (edges: test_visibility.py)
    return jaxcgt.render_buffers(sc, frame, W, H, mode="full", grid=grid, silhouettes=False)


def _params(scene, frame):
    f64 = lambda x: jnp.asarray(x, jnp.float64)                # noqa: E731
    return [f64(frame.vertices), f64(frame.camera.eye), f64(frame.lights.position),
            f64(frame.lights.intensity), f64(scene.materials.diffuse)]


def _check_against_fd(scene, frame, which, outputs=("depth", "position", "rgb"), h=1e-5,
                      seed=0, min_pixels=40):
    """Directional derivative of every pixel of ``outputs`` w.r.t. parameter ``which``
    (0 vertices, 1 eye, 2 light position, 3 intensity, 4 albedo): JVP and VJP vs FD."""
    # float64 parameters meet the scene's float32 arrays: promotion is the point here
    with jax.enable_x64(True), jax.numpy_dtype_promotion("standard"):
        params = _params(scene, frame)
        rng = np.random.default_rng(seed)
        direction = jnp.asarray(rng.normal(size=params[which].shape))
        cam = frame.camera

        def f(x):
            p = list(params)
            p[which] = x
            return _buffers(scene, p[0], p[1], cam, *p[2:])
        base = f(params[which])
        plus = f(params[which] + h * direction)
        minus = f(params[which] - h * direction)
        _, tangent = jax.jvp(f, (params[which],), (direction,))
        same = (np.asarray(base["prim"]) == np.asarray(plus["prim"])) & \
               (np.asarray(base["prim"]) == np.asarray(minus["prim"])) & np.asarray(base["hit"])
        for key in ("occluded",):
            same &= np.all(np.asarray(base[key]) == np.asarray(plus[key]), -1)
            same &= np.all(np.asarray(base[key]) == np.asarray(minus[key]), -1)
        assert same.sum() >= min_pixels
        for key in outputs:
            fd = (np.asarray(plus[key])[same] - np.asarray(minus[key])[same]) / (2 * h)
            jv = np.asarray(tangent[key])[same]
            scale = np.abs(fd).max() + 1e-12
            np.testing.assert_allclose(jv, fd, rtol=1e-4, atol=1e-4 * scale,
                                       err_msg=f"{key} w.r.t. parameter {which}")
        # reverse mode agrees with forward mode on a weighted sum over the smooth pixels
        w = jnp.asarray(rng.normal(size=base["rgb"].shape)) * jnp.asarray(same)[..., None]
        g = jax.grad(lambda x: jnp.sum(w * f(x)["rgb"]))(params[which])
        np.testing.assert_allclose(float(jnp.sum(g * direction)),
                                   float(jnp.sum(w * tangent["rgb"])), rtol=1e-6, atol=1e-9)
        return same


@pytest.fixture(scope="module")
def marbles():
    anim = jaxcgt.builtin_animation("marbles")
    return anim.scene, anim.frame(0.3)


@pytest.mark.parametrize("which", [0, 1, 2, 3, 4])
def test_builtin_scene_gradients_match_finite_differences(marbles, which):
    scene, frame = marbles
    outputs = ("depth", "position", "rgb") if which < 2 else ("rgb",)
    _check_against_fd(scene, frame, which, outputs)


@pytest.mark.parametrize("which", [0, 1, 2])
def test_shared_mesh_gradients_match_finite_differences(which):
    mesh = jaxcgt.load_mesh(shared_scene("keenan_spot", "spot_triangulated.obj"))
    anim = jaxcgt.compose([(mesh, jaxcgt.Material(specular=(0.3, 0.3, 0.3)), None)])
    _check_against_fd(anim.scene, anim.frame(0.0), which)


def test_depth_of_a_plane_moves_one_to_one_with_it():
    v, f, _ = jaxcgt._src.scenes.quad([-3, -3, 0], [6, 0, 0], [0, 6, 0])
    scene, verts = jaxcgt.make_scene([((v, f), jaxcgt.Material())])
    cam = jaxcgt.Camera(eye=[0.0, 0.0, -5.0], target=[0.0, 0.0, 0.0], fov=40.0)
    lights = jaxcgt.point_lights([0.0, 0.0, -3.0])

    def depth(c):
        shifted = verts + jnp.array([0.0, 0.0, 1.0]) * c
        frame = jaxcgt.Frame(vertices=shifted, camera=cam, lights=lights)
        return jaxcgt.render_buffers(scene, frame, W, H, mode="raycast")["depth"]
    d = depth(0.7)
    hit = np.isfinite(np.asarray(d))
    assert hit.all()
    np.testing.assert_allclose(np.asarray(d), 5.7, rtol=1e-6)
    dd = np.asarray(jax.jacfwd(depth)(0.7))
    np.testing.assert_allclose(dd, 1.0, rtol=1e-6)
    g = jax.grad(lambda c: depth(c)[5, 7])(0.7)
    np.testing.assert_allclose(float(g), 1.0, rtol=1e-6)


@pytest.mark.parametrize("name", sorted(jaxcgt.BUILTIN_ANIMATIONS))
def test_gradients_are_finite_on_every_builtin_scene(name):
    anim = jaxcgt.builtin_animation(name)
    frame = anim.frame(0.5)
    scene = anim.scene

    def loss(v, eye, lp, li, kd, tex):
        mats = dataclasses.replace(scene.materials, diffuse=kd, texture=tex)
        fr = jaxcgt.Frame(vertices=v, camera=dataclasses.replace(frame.camera, eye=eye),
                          lights=jaxcgt.Lights(position=lp, intensity=li))
        img = jaxcgt.render(dataclasses.replace(scene, materials=mats), fr, W, H,
                            mode="full")     # the fixture's size: Marbles reuses its programs
        return jnp.sum(img ** 2)
    args = (frame.vertices, frame.camera.eye, frame.lights.position, frame.lights.intensity,
            scene.materials.diffuse, scene.materials.texture)
    grads = jax.grad(loss, argnums=tuple(range(6)))(*args)
    textured = bool(np.any(np.asarray(scene.materials.texture_size) > 0))
    for g, what in zip(grads, ("vertices", "eye", "light position", "intensity", "albedo",
                               "texels")):
        assert np.all(np.isfinite(np.asarray(g))), what
        if what != "texels" or textured:
            assert np.any(np.asarray(g) != 0), what


def test_render_composes_with_jit_vmap_and_grad(marbles):
    scene, frame = marbles
    grid = jaxcgt.build_grid(frame.vertices, scene.faces)

    @jax.jit
    def img(v, eye):
        fr = dataclasses.replace(frame, vertices=v,
                                 camera=dataclasses.replace(frame.camera, eye=eye))
        return jaxcgt.render(scene, fr, 16, 16, mode="full", grid=grid)
    eyes = frame.camera.eye + jnp.array([[0.0, 0.0, 0.0], [0.05, -0.03, 0.02]])
    batch = jax.vmap(img, in_axes=(None, 0))(frame.vertices, eyes)
    for k in range(2):
        # the same pixels; the batched program is compiled apart and rounds its shading
        # in another order (measured under the suite's compiler: 1.9e-6 relative, 1 pixel)
        np.testing.assert_allclose(np.asarray(batch[k]),
                                   np.asarray(img(frame.vertices, eyes[k])),
                                   rtol=1e-5, atol=1e-6)
    g = jax.jit(jax.grad(lambda v: jnp.sum(img(v, frame.camera.eye))))(frame.vertices)
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
    vs = jnp.stack([frame.vertices, frame.vertices * 1.001])
    gb = jax.vmap(jax.grad(lambda v: jnp.sum(img(v, frame.camera.eye))))(vs)
    # float32 sums fused differently under vmap: equal up to rounding, in norm
    err = np.linalg.norm(np.asarray(gb[0]) - np.asarray(g))
    assert err <= 1e-3 * np.linalg.norm(np.asarray(g))


def test_a_frame_differentiated_without_jit_runs_as_one_program(marbles, monkeypatch):
    """``jax.grad`` / ``jvp`` of a render with its grid given, called without ``jax.jit``,
    run the frame as one compiled program (`render._frame_program`, `_buffers_program`;
    op by op between the stages it took 8x longer at 128x128), with the derivatives of
    the stages run one by one (a grid built in the call), and a second call compiles
    nothing. (A user's ``jax.jit`` of the same: `test_render_composes_with_jit_vmap_and_grad`.)"""
    from conftest import count_compiles
    from jaxcgt._src import render
    scene, frame = marbles
    grid = jaxcgt.build_grid(frame.vertices, scene.faces)
    calls = []
    for name in ("_frame_program", "_buffers_program"):
        program = getattr(render, name)
        monkeypatch.setattr(render, name, lambda *a, _p=program, _n=name, **k: (
            calls.append(_n), _p(*a, **k))[1])

    def loss(v, light, grid):
        fr = dataclasses.replace(frame, vertices=v, lights=dataclasses.replace(
            frame.lights, position=light))
        return jnp.sum(jaxcgt.render(scene, fr, 16, 16, grid=grid, silhouettes=False) ** 2)
    args = (frame.vertices, frame.lights.position)
    g = jax.grad(loss, argnums=(0, 1))(*args, grid)
    assert calls == ["_frame_program"]
    jaxcgt.render(scene, frame, 16, 16, grid=grid)                 # concrete: the stages
    assert calls == ["_frame_program"]
    staged = jax.grad(loss, argnums=(0, 1))(*args, None)          # grid built: the stages
    assert np.any(np.asarray(g[0]) != 0) and np.any(np.asarray(g[1]) != 0)
    for a, b in zip(g, staged):       # float32 sums fused differently: equal in norm
        a, b = np.asarray(a), np.asarray(b)
        assert np.linalg.norm(a - b) <= 1e-4 * np.linalg.norm(b)
    moved = np.asarray(frame.vertices) * 1.001
    with count_compiles() as compiles:
        jax.grad(loss, argnums=(0, 1))(moved, args[1], grid)
    assert compiles[0] == 0

    def rgb(light, grid):
        fr = dataclasses.replace(frame, lights=dataclasses.replace(frame.lights,
                                                                  position=light))
        return jaxcgt.render_buffers(scene, fr, 16, 16, grid=grid, silhouettes=False)["rgb"]
    tangent = jnp.ones_like(args[1])
    one = jax.jvp(lambda x: rgb(x, grid), (args[1],), (tangent,))[1]
    assert calls[-1] == "_buffers_program"
    two = jax.jvp(lambda x: rgb(x, None), (args[1],), (tangent,))[1]
    np.testing.assert_allclose(np.asarray(one), np.asarray(two), rtol=1e-4, atol=1e-6)


#: an eager ``jax.grad`` through a Marbles frame with its grid given; prints whether its
#: frame programs came from the persistent compilation cache (argv: width, height)
_EAGER_GRAD_RUN = """
import dataclasses, sys, jax, jax.numpy as jnp, jaxcgt
jaxcgt.configure_host_devices()
w, h = int(sys.argv[1]), int(sys.argv[2])
anim = jaxcgt.builtin_animation("marbles")
scene, frame = anim.scene, anim.frame(0.3)
grid = jaxcgt.build_grid(frame.vertices, scene.faces)

def loss(v):
    fr = dataclasses.replace(frame, vertices=v)
    return jnp.sum(jaxcgt.render(scene, fr, w, h, grid=grid, silhouettes=False))

loaded, saved = [], [False]

def listener(event, duration, **kw):
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        saved[0] = True
    elif event == "/jax/core/compile/backend_compile_duration":
        loaded.append((kw.get("fun_name"), saved[0]))
        saved[0] = False

jax.monitoring.register_event_duration_secs_listener(listener)
jax.grad(loss)(frame.vertices)
print([hit for name, hit in loaded if name == "jit(_frame)"])
"""


def test_an_eager_gradient_of_a_frame_is_kept_by_the_persistent_cache(marbles):
    """The frame program of an eager ``jax.grad`` checks its result code on the host, not
    through a host callback inside it, whose address in the program kept the persistent
    compilation cache from finding it in any other process (it compiled afresh in every
    one). A second process loads it. Bad values still raise, with the check's message."""
    from jaxcgt._src.runtime import cache_environment
    env = cache_environment()
    if not env:
        pytest.skip("no persistent compilation cache (JAXCGT_CACHE_DIR=0)")
    scene, frame = marbles
    grid = jaxcgt.build_grid(frame.vertices, scene.faces)

    def loss(v):
        fr = dataclasses.replace(frame, vertices=v)
        return jnp.sum(jaxcgt.render(scene, fr, W, H, grid=grid, silhouettes=False))
    run = [sys.executable, "-c", _EAGER_GRAD_RUN, str(W), str(H)]
    first = subprocess.run(run, env={**os.environ, **env}, capture_output=True, text=True,
                           timeout=900)
    assert first.returncode == 0, first.stderr
    second = subprocess.run(run, env={**os.environ, **env}, capture_output=True, text=True,
                            timeout=900)
    assert second.returncode == 0, second.stderr
    # a flag per frame program: its forward pass and, under jax.grad, its transpose
    loaded = second.stdout.strip().splitlines()[-1]
    assert loaded in ("[True]", "[True, True]"), (first.stdout, loaded)
    bad = frame.vertices.at[5, 1].set(jnp.nan)
    with pytest.raises(ValueError, match="NaN or inf"):
        jax.grad(loss)(bad)


def test_a_grid_built_inside_jit_from_static_buckets_renders_as_a_given_one(marbles):
    """Inside ``jax.jit`` a render may build its grid itself from static buckets
    (``grid_kwargs``, as `render_frame` documents): the image and its derivative are
    those of the same grid given."""
    scene, frame = marbles
    grid = jaxcgt.build_grid(frame.vertices, scene.faces)
    buckets = jaxcgt.grid_buckets(grid)

    def loss(v, **kw):
        img = jaxcgt.render(scene, dataclasses.replace(frame, vertices=v), 16, 16,
                            mode="full", silhouettes=False, **kw)
        return jnp.sum(img ** 2), img
    given = jax.jit(jax.value_and_grad(lambda v: loss(v, grid=grid), has_aux=True))
    built = jax.jit(jax.value_and_grad(lambda v: loss(v, grid_kwargs=buckets), has_aux=True))
    (_, a), ga = given(frame.vertices)
    (_, b), gb = built(frame.vertices)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.any(np.asarray(ga) != 0)
    np.testing.assert_allclose(np.asarray(gb), np.asarray(ga), rtol=1e-5, atol=1e-7)


def test_reverse_mode_memory_stays_near_the_forward_pass():
    """A 256x256 full frame of a shared mesh: the gradient's working memory is the forward
    pass's plus per-pixel shading residuals, not the traversal loop's history (the traversal
    is outside the differentiated path; XLA's own buffer assignment is measured)."""
    mesh = jaxcgt.load_mesh(shared_scene("keenan_spot", "spot_triangulated.obj"))
    anim = jaxcgt.compose([(mesh, jaxcgt.Material(), None)])
    frame, scene = anim.frame(0.0), anim.scene
    grid = jaxcgt.build_grid(frame.vertices, scene.faces)

    def loss(v, lp):
        fr = jaxcgt.Frame(vertices=v, camera=frame.camera,
                          lights=jaxcgt.Lights(position=lp, intensity=frame.lights.intensity))
        return jnp.sum(jaxcgt.render(scene, fr, 256, 256, mode="full", grid=grid))
    args = (frame.vertices, frame.lights.position)
    fwd = jax.jit(loss).lower(*args).compile().memory_analysis().temp_size_in_bytes
    bwd = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(*args).compile()
    temp = bwd.memory_analysis().temp_size_in_bytes
    pixels = 256 * 256
    assert temp <= 4 * fwd and temp <= 1000 * pixels, (fwd, temp)
    g = bwd(*args)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


def test_inverse_problem_recovers_light_and_translation():
    from jaxcgt.examples.inverse import solve
    history, found, true = solve(steps=100, size=32, verbose=False)
    assert history[0] / history[-1] >= 100
    np.testing.assert_allclose(np.asarray(found["light"]), np.asarray(true["light"]), atol=0.15)
    np.testing.assert_allclose(np.asarray(found["shift"]), np.asarray(true["shift"]), atol=0.15)


@pytest.mark.parametrize("view", ["away", "half"])
@pytest.mark.parametrize("degenerate_face_0", [False, True])
def test_buffers_at_misses_are_zero_with_zero_gradient(view, degenerate_face_0):
    """Every buffer is 0 at a pixel that hits nothing (t and depth inf) and passes no
    gradient to the scene from there at fixed visibility (issue 21): a loss over all
    pixels of a frame that misses everything has gradient 0, whatever face 0 is, with the
    edges' term too."""
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    if degenerate_face_0:
        f = np.concatenate([[[0, 0, 1]], f]).astype(np.int32)
    scene, verts = jaxcgt.make_scene([((v, f), jaxcgt.Material())])
    target = (0.0, 0.0, 5.0) if view == "away" else (1.2, 0.0, 0.0)
    cam = jaxcgt.Camera(eye=np.array([0.0, 0.0, 3.0], np.float32),
                        target=np.array(target, np.float32), fov=50.0)
    lights = jaxcgt.point_lights([0.0, 0.5, 3.0], 4.0)
    keys = ("position", "normal", "geometric", "uv", "rgb")

    def loss(vv, key, only_hits, silhouettes=False):
        b = jaxcgt.render_buffers(scene, jaxcgt.Frame(vertices=vv, camera=cam, lights=lights),
                                  16, 16, mode="full", silhouettes=silhouettes)
        x = jnp.where(b["hit"][..., None], b[key], 0.0) if only_hits else b[key]
        return jnp.sum(x), b

    _, b = loss(verts, "rgb", False)
    miss = ~np.asarray(b["hit"])
    assert miss.all() if view == "away" else 0 < miss.sum() < miss.size
    for key in keys[:-1]:
        assert np.all(np.asarray(b[key])[miss] == 0), key
    for key in keys:
        every_pixel = jax.grad(lambda vv: loss(vv, key, False)[0])(verts)
        hits_only = jax.grad(lambda vv: loss(vv, key, True)[0])(verts)
        assert bool(jnp.all(jnp.isfinite(every_pixel))), key
        np.testing.assert_array_equal(np.asarray(every_pixel), np.asarray(hits_only), key)
        if view == "away":
            assert bool(jnp.all(every_pixel == 0)), key
    if view == "away":              # no edge on the screen either: nothing moves the image
        for key in ("rgb", "alpha"):
            g = jax.grad(lambda vv: loss(vv, key, False, True)[0])(verts)
            assert bool(jnp.all(g == 0)), key


def test_a_fence_changes_no_value_and_no_derivative():
    """`numerics.fence` (what keeps XLA from recomputing a chain in every consumer) is the
    identity in value, in both derivative modes, under vmap, and for NaN, inf and -0; its
    conditional survives compilation (else it fences nothing)."""
    from jaxcgt._src.numerics import fence
    x = jnp.asarray([np.nan, np.inf, -0.0, 1.5, -3.0], jnp.float32)
    tree = (x, jnp.arange(5), x > 0)
    for got, want in zip(jax.jit(fence)(tree), tree):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert np.signbit(np.asarray(jax.jit(fence)(x))[2])
    f = lambda a: jnp.sum(jnp.sin(fence(a * a)))                 # noqa: E731
    a = jnp.linspace(-1.0, 2.0, 7)
    want = 2 * a * jnp.cos(a * a)
    np.testing.assert_allclose(jax.grad(f)(a), want, rtol=1e-6)
    np.testing.assert_allclose(jax.jvp(f, (a,), (jnp.ones_like(a),))[1], jnp.sum(want),
                               rtol=1e-6)
    key = jnp.zeros(3)
    np.testing.assert_allclose(jax.vmap(lambda r: fence(r * 2.0, key))(a[:, None] + key),
                               2.0 * (a[:, None] + key))
    np.testing.assert_allclose(jax.vmap(jax.grad(lambda r: fence(r * r, key)))(a), 2 * a)
    assert "conditional" in jax.jit(fence).lower(x).compile().as_text()
