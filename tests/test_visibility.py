"""Visibility gradients: the image's derivative includes the motion of its edges.

The rendered image is point-sampled, so its finite differences over steps of a few pixels
measure how the edges sweep over pixel centres; that is what the edge term must match (the
image as an area average per pixel). Every check compares ``jax.grad`` (and ``jax.jvp``)
of an image loss with the slope of a least-squares line through the loss at nine
parameter values spanning about +-4 pixels of motion (central differences smoothed over
steps of 1 to 4 pixels), and shows that the same loss without the edges' term
(``silhouettes=False``) misses it.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcgt
from jaxcgt._src.scenes import quad
from jaxcgt._src.visibility import edge_table
from conftest import shared_scene

W = H = 128
RTOL = 0.05


def _derivatives(loss, step):
    """``(grad, jvp, without_edges, fd)`` of scalar ``loss(c, silhouettes)`` at 0; ``step``
    moves the image's edges by about one pixel."""
    g = float(jax.grad(lambda c: loss(c, True))(0.0))
    jv = float(jax.jvp(lambda c: loss(c, True), (0.0,), (1.0,))[1])
    g0 = float(jax.grad(lambda c: loss(c, False))(0.0))
    cs = np.linspace(-4.0, 4.0, 9) * step
    fd = np.polyfit(cs, [float(loss(c, True)) for c in cs], 1)[0]
    return g, jv, g0, fd


def _check(loss, step, rtol=RTOL):
    g, jv, g0, fd = _derivatives(loss, step)
    assert abs(fd) > 1e-4
    np.testing.assert_allclose(g, fd, rtol=rtol)
    np.testing.assert_allclose(jv, g, rtol=1e-4)
    assert abs(g0 - fd) > 2 * rtol * abs(fd), (g0, fd)   # the edges' term is needed
    return g, fd


def _camera(eye=(0.3, 0.2, -4.0)):
    return jaxcgt.Camera(eye=list(eye), target=[0.0, 0.0, 0.0], fov=40.0)


def _pixel(camera, distance=4.0):
    """World length of one pixel at ``distance`` (for steps of a few pixels)."""
    return 2 * distance * np.tan(np.deg2rad(float(camera.fov)) / 2) / H


def _render(scene, verts, camera, mode, lights, silhouettes, key="rgb"):
    frame = jaxcgt.Frame(vertices=verts, camera=camera, lights=lights)
    if key == "rgb":
        return jaxcgt.render(scene, frame, W, H, mode=mode, silhouettes=silhouettes)
    return jaxcgt.render_buffers(scene, frame, W, H, mode=mode,
                                 silhouettes=silhouettes)[key]


LIGHTS = jaxcgt.point_lights([2.0, 3.0, -4.0], 20.0)


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    return jaxcgt.make_scene([((np.asarray(m.vertices, np.float32), np.asarray(m.faces)),
                               jaxcgt.Material(diffuse=(0.9, 0.5, 0.3)))])


def _half_plane(textured):
    """A large quad whose one (slanted) edge crosses the middle of the view."""
    v, f, uv = quad([1.0, -6.0, 0.0], [-12.0, 0.0, 0.0], [-2.0, 12.0, 0.0], uv_repeat=3.0)
    tex = None
    if textured:
        yy, xx = np.mgrid[0:8, 0:8]
        tex = np.stack([0.5 + 0.4 * np.sin(xx), 0.5 + 0.4 * np.cos(yy),
                        np.full((8, 8), 0.5)], -1).astype(np.float32)
    return jaxcgt.make_scene([((v, f), jaxcgt.Material(diffuse=(0.9, 0.9, 0.6), texture=tex),
                               uv)], background=(0.1, 0.2, 0.4))


@pytest.mark.parametrize("mode,textured", [("raycast", False), ("full", False),
                                           ("full", True)])
def test_a_translating_half_plane(mode, textured):
    scene, v0 = _half_plane(textured)
    cam = jaxcgt.Camera(eye=[0.0, 0.0, -4.0], target=[0.0, 0.0, 0.0], fov=40.0)
    lights = jaxcgt.point_lights([0.0, 0.0, -3.0], 10.0)
    move = jnp.array([1.0, 0.0, 0.0])

    def loss(c, silhouettes):
        return jnp.mean(_render(scene, v0 + move * c, cam, mode, lights, silhouettes))
    g, fd = _check(loss, _pixel(cam))
    if not textured:
        assert abs(float(jax.grad(lambda c: loss(c, False))(0.0))) < 0.05 * abs(fd)


@pytest.mark.parametrize("mode", ["raycast", "full"])
def test_a_translating_sphere(sphere, mode):
    scene, v0 = sphere
    cam = _camera()
    move = jnp.array([1.0, 0.3, 0.0])

    def loss(c, silhouettes):
        return jnp.mean(_render(scene, v0 + move * c, cam, mode, LIGHTS, silhouettes))
    _check(loss, _pixel(cam))


@pytest.mark.parametrize("key", ["rgb", "alpha"])
def test_a_scaling_sphere(sphere, key):
    scene, v0 = sphere
    cam = _camera()

    def loss(c, silhouettes):
        return jnp.mean(_render(scene, v0 * (1.0 + c), cam, "full", LIGHTS, silhouettes, key))
    _check(loss, _pixel(cam))


def test_a_moving_camera(sphere):
    """Derivatives w.r.t. the camera: the eye and its target slide sideways together."""
    scene, v0 = sphere
    cam = _camera()
    side = jnp.array([1.0, 0.0, 0.2])

    def loss(c, silhouettes):
        moved = dataclasses.replace(cam, eye=cam.eye + side * c, target=cam.target + side * c)
        return jnp.mean(_render(scene, v0, moved, "full", LIGHTS, silhouettes))
    _check(loss, _pixel(cam))


@pytest.mark.parametrize("mode,key", [("raycast", "rgb"), ("full", "alpha")])
def test_a_rotating_shared_mesh(mode, key):
    """Keenan Crane's Spot turning about its vertical axis: flat-shaded colour (every
    visible edge a crease) and coverage. (Smooth-shaded colour is left out: there a few
    pixels that graze the surface have point-sampled derivatives 50x the mean, which a
    step of a pixel averages away; see the README.)"""
    mesh = jaxcgt.load_mesh(shared_scene("keenan_spot", "spot_triangulated.obj"))
    anim = jaxcgt.compose([(mesh, jaxcgt.Material(specular=(0.2, 0.2, 0.2)), None)])
    scene, frame = anim.scene, anim.frame(0.0)
    v0 = frame.vertices
    centre = jnp.mean(v0, axis=0)

    def loss(c, silhouettes):
        cs, sn = jnp.cos(c), jnp.sin(c)
        rot = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) * cs + \
            jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]) * sn + \
            jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]) * (1.0 - cs)
        v = (v0 - centre) @ rot.T + centre
        return jnp.mean(_render(scene, v, frame.camera, mode, frame.lights, silhouettes, key))
    _check(loss, 0.01)


def test_an_occluded_edge_adds_nothing(sphere):
    """A sphere behind an opaque wall: its edges are hidden, so moving it changes nothing."""
    sv, sf = np.asarray(sphere[1]), np.asarray(sphere[0].faces)
    v, f, _ = quad([-5.0, -5.0, -2.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0])
    scene, verts = jaxcgt.make_scene([((sv, sf), jaxcgt.Material()), ((v, f), jaxcgt.Material())])
    move = jnp.zeros_like(verts).at[:sv.shape[0]].set(jnp.array([1.0, 0.3, 0.0]))
    cam = _camera()

    hidden = float(jax.grad(lambda c: jnp.mean(_render(
        scene, verts + move * c, cam, "full", LIGHTS, True)))(0.0))
    seen = float(jax.grad(lambda c: jnp.mean(_render(
        sphere[0], sphere[1] + move[:sv.shape[0]] * c, cam, "full", LIGHTS, True)))(0.0))
    assert abs(hidden) < 1e-3 * abs(seen)


def test_the_forward_image_is_unchanged(sphere):
    scene, v0 = sphere
    frame = jaxcgt.Frame(vertices=v0, camera=_camera(), lights=LIGHTS)
    on, off = (jaxcgt.render_buffers(scene, frame, W, H, silhouettes=s) for s in (True, False))
    for key in ("rgb", "alpha"):
        np.testing.assert_array_equal(np.asarray(on[key]), np.asarray(off[key]))
    np.testing.assert_array_equal(np.asarray(on["alpha"]), np.asarray(on["hit"], np.float32))


def test_reverse_mode_equals_forward_mode_under_jit_and_vmap(sphere):
    scene, v0 = sphere
    cam = _camera()
    grid = jaxcgt.build_grid(v0, scene.faces)
    rng = np.random.default_rng(0)
    direction = jnp.asarray(rng.normal(size=v0.shape), jnp.float32)
    weights = jnp.asarray(rng.normal(size=(H, W, 3)), jnp.float32)

    @jax.jit
    def loss(v):
        frame = jaxcgt.Frame(vertices=v, camera=cam, lights=LIGHTS)
        return jnp.sum(weights * jaxcgt.render(scene, frame, W, H, grid=grid))
    g = jax.grad(loss)(v0)
    jv = jax.jvp(loss, (v0,), (direction,))[1]
    np.testing.assert_allclose(float(jnp.sum(g * direction)), float(jv), rtol=1e-4)
    gb = jax.vmap(jax.grad(loss))(jnp.stack([v0, v0]))
    np.testing.assert_allclose(np.asarray(gb[1]), np.asarray(g), rtol=1e-4, atol=1e-6)


def test_edge_table_welds_seams_and_finds_boundaries():
    m = trimesh.creation.icosphere(subdivisions=1)
    v, f = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)
    mate, degenerate = edge_table(jnp.asarray(v), jnp.asarray(f))
    mate = np.asarray(mate)
    assert np.all(mate >= 0) and np.all(mate[mate] == np.arange(mate.size))
    assert not np.any(np.asarray(degenerate))
    # every face on its own vertices (a seam everywhere): the same edges, welded
    split_v = v[f.reshape(-1)]
    split_f = np.arange(split_v.shape[0], dtype=np.int32).reshape(-1, 3)
    np.testing.assert_array_equal(np.asarray(edge_table(split_v, split_f)[0]), mate)
    # an open quad: four boundary edges, one shared diagonal
    qv, qf, _ = quad([0, 0, 0], [1, 0, 0], [0, 1, 0])
    qm = np.asarray(edge_table(jnp.asarray(qv), jnp.asarray(qf))[0])
    assert (qm < 0).sum() == 4 and (qm >= 0).sum() == 2


def test_options_are_checked():
    with pytest.raises(ValueError, match="edge_samples"):
        jaxcgt.RenderConfig(edge_samples=0)
    with pytest.raises(TypeError, match="silhouettes"):
        jaxcgt.RenderConfig(silhouettes=1)


def test_shape_from_silhouette_needs_the_edges():
    """The runnable example: offset and scale from a coverage image. Coverage has no
    derivative at fixed visibility, so without the edges the fit never moves."""
    from jaxcgt.examples.silhouette import solve
    still, _, _ = solve(steps=5, size=48, silhouettes=False, verbose=False)
    assert still[-1] == still[0]
    history, found, true = solve(steps=100, size=48, verbose=False)
    assert history[0] >= 100 * history[-1]
    np.testing.assert_allclose(np.asarray(found["shift"]), np.asarray(true["shift"]), atol=0.02)
    np.testing.assert_allclose(float(found["log_scale"]), float(true["log_scale"]), atol=0.02)
