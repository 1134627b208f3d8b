"""Bad input gives a clear ValueError that names the problem; degenerate input is fine."""

import dataclasses

import jax
import jax.numpy as jnp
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


@pytest.mark.parametrize("field, value, match", [
    ("o", np.nan, "origins contain NaN"), ("d", np.inf, "directions contain NaN"),
    ("d0", 0.0, "zero-length"), ("d0", 1e-40, "denormal"), ("o", 2e18, "beyond"),
    ("t0", 6.0, "tmin > tmax"), ("t1", np.nan, "NaN")])
def test_bad_rays_raise_when_they_come_as_jax_arrays_of_a_whole_bucket(grid, field, value,
                                                                       match):
    """A batch of JAX arrays that needs no padding goes to the traversal without a copy
    through NumPy: its one-pass check must still find one bad ray among thousands."""
    from jaxcgt._src.query import ray_bucket
    n = ray_bucket(3000)
    rng = np.random.default_rng(7)
    o = np.concatenate([rng.uniform(0, 1, (n, 2)), np.ones((n, 1))], 1).astype(np.float32)
    d = np.tile(np.float32([0, 0, -1]), (n, 1))
    t0, t1 = np.zeros(n, np.float32), np.full(n, 5.0, np.float32)
    k = int(rng.integers(n))
    if field == "d0":
        d[k] = value
    else:
        {"o": o, "d": d, "t0": t0, "t1": t1}[field][k, ...] = value
    args = [jnp.asarray(a) for a in (o, d, t0, t1)]
    assert not args[0].committed
    with pytest.raises(ValueError, match=match):
        jaxcgt.intersect(grid, args[0], args[1], tmin=args[2], tmax=args[3])
    # the good rays alone, as JAX arrays (used as they are) or NumPy's, hit the same
    d[k], o[k], t0[k], t1[k] = (0, 0, -1), (0.5, 0.5, 1), 0, 5
    a = jaxcgt.intersect(grid, jnp.asarray(o), jnp.asarray(d), tmin=jnp.asarray(t0),
                         tmax=jnp.asarray(t1))
    b = jaxcgt.intersect(grid, o, d, tmin=t0, tmax=t1)
    np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(b.prim))
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))
    assert np.all(np.asarray(a.prim) >= 0)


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


# ---- issue 14: files, sizes, magnitudes and values that used to be accepted or crash --------

def _write(path, data):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("name, data, match", [
    ("junk.obj", bytes(range(256)) * 8, "junk.obj: no triangle geometry"),
    ("junk.stl", bytes(range(255, -1, -1)) * 8, "junk.stl: "),
    ("junk.glb", b"glTF" + bytes(200), "junk.glb: cannot read as GLB"),
    ("junk.ply", b"not a ply at all", "junk.ply: cannot read as PLY"),
    ("zero.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "line 4: OBJ face index 0"),
    ("empty.obj", b"# nothing\n", "empty.obj: "),
])
def test_bad_mesh_files_raise_naming_the_file(tmp_path, name, data, match):
    path = _write(tmp_path / name, data)
    with pytest.raises(ValueError, match=match):
        jaxcgt.load_mesh(path)
    with pytest.raises(ValueError, match=match):
        jaxcgt.load_scene(path)
    with pytest.raises(ValueError, match=match):
        jaxcgt.load_animation(path)


def test_a_directory_is_not_a_mesh(tmp_path):
    for load in (jaxcgt.load_mesh, jaxcgt.load_scene, jaxcgt.load_animation):
        with pytest.raises(ValueError, match="is a directory"):
            load(tmp_path)


@pytest.mark.parametrize("arrays, match", [
    (dict(faces=np.zeros((0, 3), np.int32), vertices=np.zeros((0, 4, 3), np.float32)),
     "no frames"),
    (dict(faces=np.array([[0, 1, 2.5]]), vertices=np.zeros((2, 3, 3), np.float32)),
     "non-integer"),
    (dict(faces=np.array([[0, 1, 2]]), vertices=np.zeros((2, 3, 3), np.float32),
          times=np.array([0.0, 0.0])), "increasing"),
    (dict(faces=np.array([[0, 1, 2]])), "needs 'vertices'"),
])
def test_bad_bakes_raise_naming_the_file(tmp_path, arrays, match):
    path = tmp_path / "bake.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=f"bake.npz: .*{match}"):
        jaxcgt.load_animation(path)
    with pytest.raises(ValueError, match="not a readable .npz"):
        jaxcgt.load_animation(_write(tmp_path / "junk.npz", b"PK\x03\x04" + bytes(100)))


def test_float_faces_with_integer_values_still_load(tmp_path):
    path = tmp_path / "bake.npz"
    np.savez(path, faces=np.array([[0.0, 1.0, 2.0]]),
             vertices=np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]] * 2, np.float32))
    assert jaxcgt.load_animation(path).scene.num_triangles == 1


@pytest.mark.parametrize("argv, match", [
    (["render", "{junk}"], "junk.stl: "),
    (["render", "{dir}"], "is a directory"),
    (["render", "marbles", "--width", "100000", "--height", "100000"], "memory budget"),
])
def test_cli_reports_bad_input_in_one_line(tmp_path, argv, match):
    from jaxcgt.cli import main
    junk = _write(tmp_path / "junk.stl", bytes(range(256)) * 4)
    argv = [a.format(junk=junk, dir=tmp_path) for a in argv] + ["-o", str(tmp_path / "o.png")]
    with pytest.raises(SystemExit, match=f"^jaxcgt: .*{match}"):
        main(argv)


def test_sizes_are_checked_before_allocating(grid):
    cam = jaxcgt.default_camera(jaxcgt.Mesh(V, F))
    with pytest.raises(jaxcgt.MemoryBudgetError, match="100000x100000"):
        jaxcgt.render(grid, cam, 100000, 100000)
    with pytest.raises(TypeError, match="width must be an int"):
        jaxcgt.render(grid, cam, 2.5, 8)
    with pytest.raises(TypeError, match="height must be an int"):
        jaxcgt.render(grid, cam, 8, 8.0)
    big = jax.ShapeDtypeStruct((1 << 36, 3), np.float32)          # 2^36 rays: never made
    with pytest.raises(jaxcgt.MemoryBudgetError, match="rays need"):
        jax.eval_shape(lambda o: jaxcgt.intersect(grid, o, o, errors="return"), big)


def test_nan_images_and_negative_lights_raise(tmp_path):
    img = np.zeros((4, 4, 3), np.float32)
    img[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="1 NaN pixels"):
        jaxcgt.save_image(tmp_path / "x.png", img)
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(ValueError, match="non-negative"):
        jaxcgt.point_lights([0.0, 2.0, 0.0], -1.0)
    scene, v = jaxcgt.make_scene([(jaxcgt.Mesh(V, F), jaxcgt.Material())])
    cam = jaxcgt.Camera(eye=(0.5, 0.5, 2.0), target=(0.5, 0.5, 0.0), fov=40.0)
    lights = jaxcgt.Lights(position=jnp.ones((1, 3)), intensity=-jnp.ones((1, 3)))
    with pytest.raises(ValueError, match="non-negative"):
        jaxcgt.render_frame(scene, jaxcgt.Frame(v, cam, lights), 8, 8)
    g = jaxcgt.build_grid(v, scene.faces)
    img, code = jax.jit(lambda f: jaxcgt.render_frame(scene, f, 8, 8, grid=g,
                                                      errors="return"))(
        jaxcgt.Frame(v, cam, lights))
    assert int(code) & jaxcgt.ResultCode.BAD_FRAME and np.isnan(np.asarray(img)).all()


def _two_material_scene():
    """A scene of two quads, one material each, and a frame that sees both."""
    red, green = jaxcgt.Material(diffuse=(1, 0, 0)), jaxcgt.Material(diffuse=(0, 1, 0))
    scene, v = jaxcgt.make_scene([(jaxcgt.Mesh(V, F), red), (jaxcgt.Mesh(V + 2, F), green)])
    frame = jaxcgt.Frame(v, jaxcgt.Camera(eye=(1.5, 1.5, 6.0), target=(1.5, 1.5, 0.0)),
                         jaxcgt.point_lights([1.5, 1.5, 4.0]))
    return scene, frame


_R = dataclasses.replace


@pytest.mark.parametrize("change, match", [
    (lambda s: _R(s, face_material=s.face_material + 2), r"face_material must index the 2 "),
    (lambda s: _R(s, face_material=s.face_material - 1), r"got values -1 \.\. 0"),
    (lambda s: _R(s, face_material=s.face_material[:3]), r"face_material must have shape"),
    (lambda s: _R(s, uvs=s.uvs.at[5, 1].set(jnp.nan)), "uvs contains NaN"),
    (lambda s: _R(s, uvs=s.uvs[:, :1]), r"uvs must have shape \(8, 2\)"),
    (lambda s: _R(s, materials=_R(s.materials, texture_size=s.materials.texture_size + 2)),
     "texture_size must lie within"),
    (lambda s: _R(s, materials=_R(s.materials, diffuse=s.materials.diffuse.at[1, 0].set(
        jnp.inf))), "diffuse contains NaN or inf"),
    (lambda s: _R(s, faces=s.faces.astype(jnp.float32)), "faces must be integers"),
    (lambda s: _R(s, faces=s.faces.at[2, 1].set(8)), r"scene.faces indices out of range \[0, 8\)"),
    (lambda s: _R(s, faces=s.faces.at[0, 0].set(-1)), r"scene.faces indices .* min -1, max 7"),
    (lambda s: _R(s, faces=s.faces[:, :2]), r"faces must have shape \(F, 3\)"),
    (lambda s: _R(s, faces=s.faces[:0], face_material=s.face_material[:0]), "with F > 0"),
])
def test_a_scene_whose_tables_disagree_raises_instead_of_rendering(change, match):
    """A `Scene` made by hand or changed with `dataclasses.replace` is checked like one
    from `make_scene`: indices are clamped on the device, so it would render a wrong
    picture. The unchanged scene renders."""
    scene, frame = _two_material_scene()
    assert np.isfinite(np.asarray(jaxcgt.render_frame(scene, frame, 8, 8))).all()
    with pytest.raises(ValueError, match=match):
        jaxcgt.render_frame(change(scene), frame, 8, 8)


def test_a_scene_whose_materials_are_not_a_table_raises():
    scene, frame = _two_material_scene()
    with pytest.raises(TypeError, match="must be jaxcgt.Materials"):
        jaxcgt.render_frame(_R(scene, materials=V), frame, 8, 8)


def test_a_scene_with_traced_materials_still_has_its_material_ids_checked():
    scene, frame = _two_material_scene()
    bad = _R(scene, face_material=scene.face_material + 2)

    def loss(kd):
        sc = _R(bad, materials=_R(bad.materials, diffuse=kd))
        return jnp.sum(jaxcgt.render_frame(sc, frame, 8, 8))
    with pytest.raises(ValueError, match="face_material must index"):
        jax.grad(loss)(scene.materials.diffuse)


# ---- extreme magnitudes: handled, or a clear error; never a silent miss ----------------------

QUAD_Z5 = (np.array([[-1, -1, 5], [1, -1, 5], [-1, 1, 5], [1, 1, 5]], np.float32), F)


@pytest.mark.parametrize("method", ["cgt", "dda", "brute"])
@pytest.mark.parametrize("length", [1e-30, 1e-12, 1.0, 1e20, 1e30, 3e38])
def test_direction_length_never_changes_the_hits(method, length):
    g = jaxcgt.build_grid(*QUAD_Z5)
    rng = np.random.default_rng(0)
    o = np.zeros((64, 3), np.float32)
    d = np.concatenate([rng.uniform(-0.15, 0.15, (64, 2)), np.ones((64, 1))], 1)
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    unit = jaxcgt.intersect(g, o, d, method=method)
    assert np.all(np.asarray(unit.hit))
    h = jaxcgt.intersect(g, o, (d * np.float32(length)).astype(np.float32), method=method)
    np.testing.assert_array_equal(np.asarray(h.prim), np.asarray(unit.prim))
    np.testing.assert_allclose(np.asarray(h.t, np.float64) * length,
                               np.asarray(unit.t, np.float64), rtol=1e-6)
    assert np.all(np.asarray(jaxcgt.occluded(g, o, d * np.float32(length), method=method)))


@pytest.mark.parametrize("persistent", [True, False])
@pytest.mark.parametrize("length", [1e-30, 1e30])
def test_direction_length_never_changes_incoherent_hits(length, persistent):
    """Rays in every direction: packets, their second walks and the DDA fallback all see the
    rays scaled where they read them (and in one pass first without persistent slots)."""
    config = jaxcgt.TraceConfig(cgt=jaxcgt.CGTConfig(persistent=persistent))
    v, f = jaxcgt.icosphere(2)
    g = jaxcgt.build_grid(v, f)
    rng = np.random.default_rng(1)
    o = rng.uniform(-0.5, 0.5, (4096, 3)).astype(np.float32)
    d = rng.normal(size=(4096, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    unit, st = jaxcgt.intersect(g, o, d, stats=True, config=config)
    assert int(np.sum(np.asarray(st["fallback_rays"]))) > 0
    h = jaxcgt.intersect(g, o, (d * np.float32(length)).astype(np.float32), config=config)
    np.testing.assert_array_equal(np.asarray(h.prim), np.asarray(unit.prim))
    np.testing.assert_allclose(np.asarray(h.t, np.float64) * length,
                               np.asarray(unit.t, np.float64), rtol=1e-6)


def test_denormal_directions_and_unrepresentable_t_are_errors():
    g = jaxcgt.build_grid(*QUAD_Z5)
    o = np.zeros((4, 3), np.float32)
    tiny = np.array([[0, 0, 1e-40]] * 4, np.float32)            # XLA flushes it to zero
    with pytest.raises(ValueError, match="denormal"):
        jaxcgt.intersect(g, o, tiny)
    _, code = jax.jit(lambda o, d: jaxcgt.intersect(g, o, d, errors="return"))(o, tiny)
    assert int(code) == jaxcgt.ResultCode.TINY_DIRECTION
    far = np.array([[0, 0, 1e-37]] * 4, np.float32)              # t = 5e37: fits float32
    assert np.allclose(np.asarray(jaxcgt.intersect(g, o, far).t), 5e37, rtol=1e-6)
    over = np.array([[0, 0, 1e-38 * 1.2]] * 4, np.float32)       # t = 4e38: does not
    with pytest.raises(ValueError, match="t overflows"):
        jaxcgt.intersect(g, o, over)
    h, code = jax.jit(lambda o, d: jaxcgt.intersect(g, o, d, errors="return"))(o, over)
    assert int(code) & jaxcgt.ResultCode.T_RANGE and np.all(np.asarray(h.prim) == -1)


def test_coordinates_beyond_1e18_are_errors(grid):
    huge = np.array([[0, 0, 0], [1e38, 0, 0], [0, 1e38, 0]], np.float32)
    with pytest.raises(ValueError, match="beyond"):
        jaxcgt.build_grid(huge, np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="beyond"):
        jaxcgt.intersect(grid, np.array([[0, 0, 2e18]], np.float32),
                         np.array([[0, 0, -1]], np.float32))
    _, code = jax.jit(lambda o, d: jaxcgt.intersect(grid, o, d, errors="return"))(
        np.array([[0, 0, 2e18]], np.float32), np.array([[0, 0, -1]], np.float32))
    assert int(code) & jaxcgt.ResultCode.COORD_RANGE
    # 1e17 is still fine: a far-away scene hit from far away
    far = (V * 1e15 + 1e17).astype(np.float32)
    g = jaxcgt.build_grid(far, F)
    h = jaxcgt.intersect(g, np.array([[1.005e17, 1.005e17, 2e17]], np.float32),
                         np.array([[0, 0, -1]], np.float32))
    assert int(h.prim[0]) >= 0 and np.isclose(float(h.t[0]), 1e17, rtol=1e-5)
    with pytest.raises(ValueError, match="spans only"):
        jaxcgt.build_grid(V * np.float32(1e-17), F)           # products would underflow
