"""Bad input gives a clear ValueError that names the problem; degenerate input is fine."""

import numpy as np
import pytest

import jaxcgt

V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
F = np.array([[0, 1, 2], [1, 3, 2]], np.int32)


@pytest.fixture(scope="module")
def grid():
    return jaxcgt.build_grid(V, F)


@pytest.mark.parametrize("verts, faces, match", [
    (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), "empty"),
    (V, np.zeros((0, 3), np.int32), "empty"),
    (np.where(np.arange(12).reshape(4, 3) == 4, np.nan, V), F, "NaN"),
    (np.where(np.arange(12).reshape(4, 3) == 4, np.inf, V), F, "NaN or inf"),
    (V, F + 3, "out of range"),
    (V, -F - 1, "out of range"),
    (V[:, :2], F, r"shape \(V, 3\)"),
    (V, F[:, :2], r"shape \(F, 3\)"),
    (V.astype(np.int32), F, "floating point"),
    (V, F.astype(np.float32), "integer"),
])
def test_bad_meshes_raise(verts, faces, match):
    with pytest.raises(ValueError, match=match):
        jaxcgt.Mesh(vertices=verts, faces=faces)
    with pytest.raises(ValueError, match=match):
        jaxcgt.build_grid(verts, faces)


def test_degenerate_triangles_accepted_never_hit():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 0, 3], [0, 1, 3]], np.int32)
    grid = jaxcgt.build_grid(v, f)
    assert list(np.asarray(grid.tri_valid)) == [False, False, True]
    o = np.array([[0.5, 0.0, 1.0], [0.2, 0.2, 1.0]], np.float32)
    d = np.array([[0, 0, -1.0], [0, 0, -1.0]], np.float32)
    for m in jaxcgt.METHODS:
        h = jaxcgt.intersect(grid, o, d, method=m)
        assert np.all(np.asarray(h.prim) == 2), m


def test_all_degenerate_mesh_builds_and_misses():
    v = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]], np.float32)
    grid = jaxcgt.build_grid(v, np.array([[0, 1, 2]], np.int32))
    h = jaxcgt.intersect(grid, np.zeros((4, 3), np.float32) - 1, np.ones((4, 3), np.float32))
    assert not np.any(np.asarray(h.hit))
    assert np.all(np.isinf(np.asarray(h.t))) and np.all(np.asarray(h.prim) == -1)


@pytest.mark.parametrize("o, d, kw, match", [
    (np.full((2, 3), np.nan), np.ones((2, 3)), {}, "origins contain NaN"),
    (np.zeros((2, 3)), np.full((2, 3), np.inf), {}, "directions contain NaN"),
    (np.zeros((2, 3)), np.zeros((2, 3)), {}, "zero-length"),
    (np.zeros((2, 2)), np.ones((2, 2)), {}, r"shape \(N, 3\)"),
    (np.zeros((2, 3)), np.ones((3, 3)), {}, "differ in shape"),
    (np.zeros((2, 3), np.int32), np.ones((2, 3)), {}, "floating point"),
    (np.zeros((2, 3)), np.ones((2, 3)), dict(tmin=2.0, tmax=1.0), "tmin > tmax"),
    (np.zeros((2, 3)), np.ones((2, 3)), dict(tmin=np.nan), "NaN"),
    (np.zeros((2, 3)), np.ones((2, 3)), dict(packet_size=5), "packet_size"),
    (np.zeros((2, 3)), np.ones((2, 3)), dict(method="bvh"), "method"),
])
def test_bad_rays_raise(grid, o, d, kw, match):
    with pytest.raises(ValueError, match=match):
        jaxcgt.intersect(grid, o, d, **kw)
    with pytest.raises(ValueError, match=match):
        jaxcgt.occluded(grid, o, d, **kw)


def test_not_a_grid_raises():
    with pytest.raises(TypeError, match="Grid"):
        jaxcgt.intersect(jaxcgt.Mesh(vertices=V, faces=F), np.zeros((1, 3)), np.ones((1, 3)))


def test_zero_image_size_raises():
    cam = jaxcgt.Camera(eye=[0, 0, 3.0], target=[0, 0, 0.0])
    with pytest.raises(ValueError, match="image size"):
        cam.rays(0, 10)


def test_missing_file_and_unknown_scene():
    with pytest.raises(FileNotFoundError):
        jaxcgt.load_mesh("/nonexistent/mesh.obj")
    with pytest.raises(ValueError, match="unknown built-in scene"):
        jaxcgt.builtin_scene("nope")
