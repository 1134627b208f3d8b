"""Animated glTF: channels, hierarchy, skins and morph targets evaluated in JAX.

The shared characters are checked against their ``.npz`` bakes (made from the same ``.glb``
files by an independent NumPy baker); the interpolation modes, the node hierarchy, skinning
and morphing against closed forms on small files the tests write (`gltf_gen`).
"""

import dataclasses
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import jaxcgt
import jaxcgt.cli
from conftest import count_compiles, shared_scene
from gltf_gen import TRIANGLE, Gltf, apply, matrix_of, rotation_z

EPS32 = float(np.finfo(np.float32).eps)


def _vertices(path, t, clip=None, loop=False):
    return np.asarray(jaxcgt.read_gltf(path).motion(clip, loop=loop)(t), np.float64)


# ---- the shared characters against their bakes ----------------------------------------

BAKES = {"fox": ("gltf_fox", "Fox.glb", "Fox_anim2_Run_30fps.npz", "Run", 30.0),
         "brainstem": ("gltf_brainstem", "BrainStem_nodraco.glb",
                       "BrainStem_24fps_first48.npz", 0, 24.0),
         "horse_morph": ("gltf_threejs_horse_morph", "Horse.glb", "Horse_gallop_30fps.npz",
                         None, 30.0)}


@pytest.mark.parametrize("name", sorted(BAKES))
def test_shared_characters_agree_with_their_bakes_to_float32_rounding(name):
    folder, glb, npz, clip, fps = BAKES[name]
    file = jaxcgt.read_gltf(shared_scene(folder, glb))
    with np.load(shared_scene(folder, npz)) as z:
        bake = {k: z[k] for k in ("vertices", "faces", "rest_vertices", "times")}
    offsets = np.cumsum([0] + [len(p[0].vertices) for p in file.parts])[:-1]
    faces = np.concatenate([np.asarray(p[0].faces) + o for p, o in zip(file.parts, offsets)])
    np.testing.assert_array_equal(faces, bake["faces"])
    tol = 8 * EPS32 * float(np.abs(bake["vertices"]).max())      # a few float32 roundings
    rest = np.concatenate([np.asarray(p[0].vertices) for p in file.parts])
    np.testing.assert_allclose(rest, bake["rest_vertices"], rtol=0, atol=tol)
    motion = file.motion(clip, loop=False)
    assert motion.clip.name == (clip if isinstance(clip, str) else list(file.clips)[clip or 0])
    for k in range(len(bake["times"])):
        np.testing.assert_allclose(np.asarray(motion(k / fps)), bake["vertices"][k], rtol=0,
                                   atol=tol, err_msg=f"{name} frame {k}")


def test_the_fox_keeps_its_texture_and_uvs_as_load_scene_reads_them():
    path = shared_scene("gltf_fox", "Fox.glb")
    (mesh, material, uv, color), = jaxcgt.read_gltf(path).parts
    assert color is None
    scene, v = jaxcgt.load_scene(path)
    np.testing.assert_array_equal(uv, np.asarray(scene.uvs))
    tex = np.asarray(scene.materials.texture[0])
    ours = jaxcgt.make_scene([(mesh, material, uv)])[0].materials.texture[0]
    np.testing.assert_array_equal(np.asarray(ours), tex)
    anim = jaxcgt.load_animation(path, clip="Run")
    assert anim.name == "Fox Run" and anim.scene.materials.texture.shape[1:3] == (1024, 1024)


@pytest.mark.parametrize("external", [False, True])
def test_textures_and_uvs_come_from_the_buffer_or_files_beside_it(tmp_path, external):
    g = Gltf()
    rgb = np.random.default_rng(0).integers(0, 256, (4, 8, 3)).astype(np.uint8)
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.25]], np.float32)
    mesh = g.mesh(TRIANGLE, [0, 1, 2], material=0)
    g.doc["meshes"][mesh]["primitives"][0]["attributes"]["TEXCOORD_0"] = g.accessor(uv)
    tex = g.texture(rgb, uri="skin%20texture.png" if external else None)
    g.doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": tex},
                                                    "baseColorFactor": [0.5, 1.0, 1.0, 1.0]}}]
    g.node(root=True, mesh=mesh)
    path = g.save(tmp_path / "textured.gltf", external_buffer="data.bin" if external else None)
    (_, material, got_uv, _), = jaxcgt.read_gltf(path).parts
    np.testing.assert_array_equal(material.texture, rgb)
    assert material.diffuse == (0.5, 1.0, 1.0)
    np.testing.assert_array_equal(got_uv, np.c_[uv[:, 0], 1 - uv[:, 1]])   # v up, as OBJ


def test_texture_transforms_move_the_uvs(tmp_path):
    g = Gltf()
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.5]], np.float32)
    mesh = g.mesh(TRIANGLE, [0, 1, 2], material=0)
    prim = g.doc["meshes"][mesh]["primitives"][0]
    prim["attributes"]["TEXCOORD_0"] = g.accessor(np.zeros((3, 2)))      # not this set:
    prim["attributes"]["TEXCOORD_1"] = g.accessor(uv)                    # the transform's
    move = {"offset": [0.5, 0.25], "rotation": 0.3, "scale": [2.0, 3.0], "texCoord": 1}
    g.doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {
        "index": g.texture(np.zeros((2, 2, 3), np.uint8)),
        "extensions": {"KHR_texture_transform": move}}}}]
    g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = ["KHR_texture_transform"]
    g.node(root=True, mesh=mesh)
    (_, _, got, _), = jaxcgt.read_gltf(g.save(tmp_path / "moved.gltf")).parts
    c, s = np.cos(0.3), np.sin(0.3)                  # the extension's own matrices
    T = np.array([[1, 0, 0.5], [0, 1, 0.25], [0, 0, 1]])
    R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    S = np.diag([2.0, 3.0, 1.0])
    want = (T @ R @ S @ np.c_[uv, np.ones(3)].T).T[:, :2]
    np.testing.assert_allclose(got, np.c_[want[:, 0], 1 - want[:, 1]], atol=1e-6)


def test_the_file_camera_moves_with_its_node(tmp_path):
    g = Gltf()
    centred = TRIANGLE - TRIANGLE.mean(0)
    g.node(root=True, mesh=g.mesh(centred, [0, 1, 2]))
    g.doc["cameras"] = [{"type": "perspective",
                         "perspective": {"yfov": 0.8, "znear": 0.01, "aspectRatio": 1.0}}]
    eye = g.node(camera=0, translation=[0.0, 0.0, 5.0])
    pivot = g.node(root=True, children=[eye])
    turn = [0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)]          # 90 degrees about +y
    g.animation([(pivot, "rotation", [0.0, 1.0], [[0, 0, 0, 1], turn], "LINEAR")])
    path = g.save(tmp_path / "camera.gltf")
    assert jaxcgt.read_gltf(path).cameras == ((eye, pytest.approx(np.degrees(0.8))),)
    anim = jaxcgt.load_animation(path, loop=False)
    for t, want_eye, want_dir in [(0.0, [0, 0, 5], [0, 0, -1]), (1.0, [5, 0, 0], [-1, 0, 0])]:
        cam = anim.frame(t).camera
        np.testing.assert_allclose(np.asarray(cam.eye), want_eye, atol=1e-5)
        d = np.asarray(cam.target - cam.eye)
        np.testing.assert_allclose(d / np.linalg.norm(d), want_dir, atol=1e-6)
        np.testing.assert_allclose(np.asarray(cam.up), [0, 1, 0], atol=1e-6)
        assert float(cam.fov) == pytest.approx(np.degrees(0.8))
    b = jaxcgt.render_buffers(anim.scene, anim.frame(0.0), 16, 16)
    assert bool(np.asarray(b["hit"])[8, 8])                    # it sees the triangle
    with count_compiles() as compiles:
        anim.frame(0.3), anim.frame(0.7)
    assert compiles[0] == 0


def test_vertex_colours_multiply_the_albedo(tmp_path):
    g = Gltf()
    mesh = g.mesh(TRIANGLE, [0, 1, 2])
    rgba = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 128]], np.uint8)
    g.doc["meshes"][mesh]["primitives"][0]["attributes"]["COLOR_0"] = g.accessor(
        rgba, np.uint8, normalized=True)
    g.node(root=True, mesh=mesh)
    path = g.save(tmp_path / "colours.glb")
    (_, _, _, color), = jaxcgt.read_gltf(path).parts
    np.testing.assert_array_equal(color, np.eye(3, dtype=np.float32))       # alpha dropped
    anim = jaxcgt.load_animation(path, material=jaxcgt.Material(specular=(0.0, 0.0, 0.0)))
    np.testing.assert_array_equal(np.asarray(anim.scene.colors), np.eye(3))
    # a ray at the triangle's centroid sees the mean of the three colours
    cam = jaxcgt.Camera(eye=[1 / 3, 1 / 3, 2.0], target=[1 / 3, 1 / 3, 0.0], fov=1.0)
    frame = jaxcgt.Frame(vertices=anim.frame(0.0).vertices, camera=cam,
                         lights=jaxcgt.point_lights([[1 / 3, 1 / 3, 1.0]], 1.0))
    plain = dataclasses.replace(anim.scene, colors=None)
    rgb = np.asarray(jaxcgt.render(anim.scene, frame, 8, 8, shadows=False))[4, 4]
    white = np.asarray(jaxcgt.render(plain, frame, 8, 8, shadows=False))[4, 4]
    np.testing.assert_allclose(rgb / white, [1 / 3, 1 / 3, 1 / 3], rtol=0.05)


def test_make_scene_checks_vertex_colours():
    tri = ((TRIANGLE.astype(np.float32), np.array([[0, 1, 2]], np.int32)), jaxcgt.Material())
    with pytest.raises(ValueError, match=r"part 0: colors must have shape \(3, 3\)"):
        jaxcgt.make_scene([tri + (None, np.ones((2, 3)))])
    with pytest.raises(ValueError, match="finite and non-negative"):
        jaxcgt.make_scene([tri + (None, -np.ones((3, 3)))])
    scene, _ = jaxcgt.make_scene([tri + (None, np.full((3, 3), 0.5)), tri])
    np.testing.assert_array_equal(np.asarray(scene.colors), [[0.5] * 3] * 3 + [[1.0] * 3] * 3)
    assert jaxcgt.make_scene([tri])[0].colors is None      # nothing gathered for them


# ---- interpolation modes, on written files ------------------------------------------

def _one_triangle_per_channel(tmp_path, channels, suffix=".gltf"):
    """A file with one triangle node per channel ``(path, times, values, interp)``."""
    g = Gltf()
    mesh = g.mesh(TRIANGLE, [0, 1, 2])
    nodes = [g.node(root=True, mesh=mesh) for _ in channels]
    g.animation([(n,) + tuple(c) for n, c in zip(nodes, channels)], name="clip")
    return g.save(tmp_path / f"channels{suffix}")


def test_step_linear_and_cubic_spline_channels(tmp_path):
    times = [0.0, 1.0, 3.0]
    keys = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 4.0, 0.0]])
    # cubic: per key (in-tangent, value, out-tangent)
    a, b = np.array([0.5, -1.0, 0.0]), np.array([1.5, 0.25, 2.0])
    cubic = np.stack([np.stack([a * k, keys[k], b * (k + 1)]) for k in range(3)])
    path = _one_triangle_per_channel(tmp_path, [
        ("translation", times, keys, "STEP"), ("translation", times, keys, "LINEAR"),
        ("translation", times, cubic.reshape(-1, 3), "CUBICSPLINE")])

    def hermite(k, u, dt):
        p0, m0 = keys[k], dt * cubic[k, 2]
        p1, m1 = keys[k + 1], dt * cubic[k + 1, 0]
        return ((2 * u**3 - 3 * u**2 + 1) * p0 + (u**3 - 2 * u**2 + u) * m0
                + (-2 * u**3 + 3 * u**2) * p1 + (u**3 - u**2) * m1)
    for t, k, u, dt in [(0.25, 0, 0.25, 1.0), (1.0, 1, 0.0, 2.0), (2.5, 1, 0.75, 2.0)]:
        v = _vertices(path, t).reshape(3, 3, 3)               # node, corner, xyz
        np.testing.assert_allclose(v[0] - TRIANGLE, keys[k] + 0 * v[0], atol=1e-6)   # STEP
        np.testing.assert_allclose(v[1] - TRIANGLE, keys[k] + u * (keys[k + 1] - keys[k])
                                   + 0 * v[1], atol=1e-5)
        np.testing.assert_allclose(v[2] - TRIANGLE, hermite(k, u, dt) + 0 * v[2], atol=1e-5)
    # outside the keys: clamped (or, looping, wrapped into them)
    for t, k in [(-1.0, 0), (7.0, 2)]:
        v = _vertices(path, t).reshape(3, 3, 3)
        np.testing.assert_allclose(v - TRIANGLE, np.broadcast_to(keys[k], v.shape), atol=1e-6)
    np.testing.assert_allclose(_vertices(path, 3.25, loop=True), _vertices(path, 0.25),
                               atol=1e-6)


def test_rotations_slerp_along_the_shorter_arc(tmp_path):
    q0, q1 = rotation_z(0.0), rotation_z(np.pi / 2)
    path = _one_triangle_per_channel(tmp_path, [
        ("rotation", [0.0, 1.0], [q0, q1], "LINEAR"),
        ("rotation", [0.0, 1.0], [q0, -q1], "LINEAR"),         # the same rotation, negated
        ("rotation", [0.0, 1.0], [q0, q1], "STEP")], suffix=".glb")
    v = _vertices(path, 0.25).reshape(3, 3, 3)
    want = apply(matrix_of(angle_z=np.pi / 8), TRIANGLE)        # a quarter of 90 degrees
    np.testing.assert_allclose(v[0], want, atol=1e-6)           # (nlerp would be 0.4 deg off)
    np.testing.assert_allclose(v[1], want, atol=1e-6)
    np.testing.assert_allclose(v[2], TRIANGLE, atol=1e-6)


def test_the_node_hierarchy_composes_parent_first(tmp_path):
    g = Gltf()
    mesh = g.mesh(TRIANGLE, [0, 1, 2])
    parent_m = matrix_of(t=(1.0, 2.0, 3.0), angle_z=0.3, s=(2.0, 2.0, 2.0))
    child = g.node(translation=[0.0, 1.0, 0.0], rotation=rotation_z(0.5).tolist(),
                   scale=[1.0, 3.0, 1.0])
    leaf = g.node(mesh=mesh, translation=[0.5, 0.0, -1.0], children=[])
    g.doc["nodes"][child]["children"] = [leaf]
    g.node(root=True, matrix=parent_m.T.reshape(-1).tolist(), children=[child])
    g.animation([(leaf, "rotation", [0.0, 2.0], [rotation_z(0.0), rotation_z(1.0)],
                  "LINEAR")])
    path = g.save(tmp_path / "tree.gltf")
    for t, angle in [(0.0, 0.0), (1.0, 0.5)]:
        chain = (parent_m @ matrix_of((0, 1, 0), 0.5, (1, 3, 1))
                 @ matrix_of((0.5, 0, -1), angle))
        np.testing.assert_allclose(_vertices(path, t), apply(chain, TRIANGLE), atol=2e-6)


@pytest.mark.parametrize("joint_type, weight_type", [(np.uint8, np.float32),
                                                     (np.uint16, np.uint8),
                                                     (np.uint8, np.uint16)])
def test_skinning_blends_joint_matrices_by_normalised_weights(tmp_path, joint_type,
                                                              weight_type):
    g = Gltf()
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.5]])
    joints = np.array([[0, 1, 0, 0]] * 4, joint_type)
    weights = np.array([[1.0, 0.0, 0, 0], [0.25, 0.75, 0, 0], [1 / 3, 2 / 3, 0, 0],
                        [0.0, 0.0, 0, 0]])                                  # one weightless
    if weight_type == np.float32:
        weights[1:3] *= 2                                                   # unnormalised
    else:                            # normalised integers, as exporters quantise them
        weights = np.round(weights * np.iinfo(weight_type).max)
    mesh = g.mesh(pts, [0, 1, 2, 1, 3, 2])
    prim = g.doc["meshes"][mesh]["primitives"][0]
    prim["attributes"]["JOINTS_0"] = g.accessor(joints, joint_type)
    prim["attributes"]["WEIGHTS_0"] = g.accessor(weights, weight_type,
                                                 normalized=weight_type != np.float32)
    j1 = g.node(translation=[0.0, 1.0, 0.0])
    j0 = g.node(root=True, translation=[2.0, 0.0, 0.0], children=[j1])
    bind = [matrix_of((2.0, 0.0, 0.0)), matrix_of((2.0, 1.0, 0.0), 0.2)]
    ibm = np.stack([np.linalg.inv(m) for m in bind])
    g.doc["skins"] = [{"joints": [j0, j1], "inverseBindMatrices": g.accessor(ibm, mat4=True)}]
    g.node(root=True, mesh=mesh, skin=0, translation=[9.0, 9.0, 9.0])   # ignored (the spec)
    g.animation([(j1, "rotation", [0.0, 1.0], [rotation_z(0.0), rotation_z(1.2)], "LINEAR")])
    path = g.save(tmp_path / "skin.glb")
    for t in (0.0, 0.5):
        world = [matrix_of((2.0, 0.0, 0.0)),
                 matrix_of((2.0, 0.0, 0.0)) @ matrix_of((0.0, 1.0, 0.0), 1.2 * t)]
        jm = [w @ i for w, i in zip(world, ibm)]
        w = weights[:, :2] / np.maximum(weights[:, :2].sum(1, keepdims=True), 1e-30)
        want = np.stack([apply(w[v, 0] * jm[0] + w[v, 1] * jm[1], pts[v:v + 1])[0]
                         for v in range(3)]
                        + [apply(matrix_of((9.0, 9.0, 9.0)), pts[3:])[0]])   # its node
        np.testing.assert_allclose(_vertices(path, t), want, atol=3e-6, err_msg=f"t={t}")


def test_morph_targets_blend_by_weights_sparse_targets_too(tmp_path):
    g = Gltf()
    d0 = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0]])
    mesh = g.mesh(TRIANGLE, [0, 1, 2])
    prim = g.doc["meshes"][mesh]["primitives"][0]
    prim["targets"] = [{"POSITION": g.accessor(d0)},
                       {"POSITION": g.sparse_accessor(3, [2], [[0.0, 5.0, 0.0]])}]
    g.doc["meshes"][mesh]["weights"] = [0.5, 0.5]
    g.node(root=True, mesh=mesh, weights=[0.25, 0.0])     # the node's own weights win
    moving = g.node(root=True, mesh=mesh, translation=[3.0, 0.0, 0.0])
    g.animation([(moving, "weights", [0.0, 1.0], np.array([[0.0, 1.0], [1.0, 0.0]]),
                  "LINEAR")])
    path = g.save(tmp_path / "morph.gltf")
    d1 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    for t in (0.0, 0.25, 1.0):
        v = _vertices(path, t).reshape(2, 3, 3)
        np.testing.assert_allclose(v[0], TRIANGLE + 0.25 * d0, atol=1e-6)
        np.testing.assert_allclose(v[1], TRIANGLE + [3.0, 0, 0] + t * d0 + (1 - t) * d1,
                                   atol=1e-6)


@pytest.mark.parametrize("normalized", [False, True])
def test_quantized_positions_are_read_as_the_extension_says(tmp_path, normalized):
    g = Gltf()
    q = np.array([[0, 0, 0], [100, 0, 0], [0, 32767, 0]], np.int16)
    mesh = g.mesh(TRIANGLE, [0, 1, 2])
    g.doc["meshes"][mesh]["primitives"][0]["attributes"]["POSITION"] = g.accessor(
        q, np.int16, normalized=normalized)
    g.node(root=True, mesh=mesh, scale=[0.5, 0.5, 0.5])            # dequantised by its node
    g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = ["KHR_mesh_quantization"]
    want = 0.5 * q / (32767.0 if normalized else 1.0)
    np.testing.assert_allclose(_vertices(g.save(tmp_path / "q.glb"), 0.0), want, rtol=1e-6)


def test_strips_and_fans_become_triangles(tmp_path):
    g = Gltf()
    quad = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    strip = g.mesh(quad, [0, 1, 2, 3], mode=5)
    fan = g.mesh(quad, [0, 1, 3, 2], mode=6)
    lines = g.mesh(quad, [0, 1, 1, 2], mode=1)                    # no surface: left out
    for m in (strip, fan, lines):
        g.node(root=True, mesh=m)
    file = jaxcgt.read_gltf(g.save(tmp_path / "modes.gltf"))
    assert len(file.parts) == 2
    # the spec: strip triangle i is (v_i, v_{i+1+i%2}, v_{i+2-i%2}); fan i is (v_0, v_i+1, v_i+2)
    for (mesh, *_), want in zip(file.parts, ([[0, 1, 2], [1, 3, 2]], [[0, 1, 3], [0, 3, 2]])):
        np.testing.assert_array_equal(np.asarray(mesh.faces), want)
        n = np.cross(*(np.asarray(mesh.triangles)[:, 1:] - np.asarray(mesh.triangles)[:, :1])
                     .transpose(1, 0, 2))
        assert np.all(n[:, 2] > 0)                                  # one winding


def test_clips_are_chosen_by_name_or_index(tmp_path):
    g = Gltf()
    n = g.node(root=True, mesh=g.mesh(TRIANGLE, [0, 1, 2]))
    g.animation([(n, "translation", [0.0, 1.0], [[0, 0, 0], [1, 0, 0]], "LINEAR")], "right")
    g.animation([(n, "translation", [0.0, 2.0], [[0, 0, 0], [0, 1, 0]], "LINEAR")], "up")
    path = g.save(tmp_path / "clips.glb")
    np.testing.assert_allclose(_vertices(path, 1.0, "up")[0], [0, 0.5, 0], atol=1e-6)
    np.testing.assert_allclose(_vertices(path, 1.0, 1)[0], [0, 0.5, 0], atol=1e-6)
    np.testing.assert_allclose(_vertices(path, 0.5)[0], [0.5, 0, 0], atol=1e-6)
    anim = jaxcgt.load_animation(path, clip="up")
    assert anim.duration == 2.0 and anim.name == "clips up"
    with pytest.raises(ValueError, match="no animation named 'rihgt'.*did you mean 'right'"):
        jaxcgt.load_animation(path, clip="rihgt")
    with pytest.raises(ValueError, match="clip 2 out of range"):
        jaxcgt.load_animation(path, clip=2)
    with pytest.raises(ValueError, match="chooses an animation of a .glb"):
        jaxcgt.animation_by_name("marbles", clip="up")


def _broken(tmp_path, name, change):
    g = Gltf()
    g.node(root=True, mesh=g.mesh(TRIANGLE, [0, 1, 2]))
    change(g)
    return g.save(tmp_path / name)


@pytest.mark.parametrize("change, match", [
    (lambda g: g.doc.update(extensionsRequired=["KHR_draco_mesh_compression"]),
     "KHR_draco_mesh_compression .*Draco-compressed"),
    (lambda g: g.doc["nodes"][0].update(children=[0]), "more than one parent"),
    (lambda g: g.doc["meshes"][0]["primitives"][0].update(indices=7), "accessor 7"),
    (lambda g: g.doc["accessors"][1].update(count=9), "runs past its buffer view"),
    (lambda g: g.doc["meshes"][0]["primitives"][0].update(mode=0), "no triangle geometry"),
    (lambda g: g.animation([(0, "translation", [0.0, 1.0], [[0, 0, 0], [np.nan, 0, 0]],
                             "LINEAR")]), "channel 0 has NaN or inf"),
    (lambda g: g.doc["nodes"][0].update(matrix=np.eye(4).ravel().tolist(),
                                        translation=[0, 0, 0], mesh=0) or
     g.animation([(0, "rotation", [0.0, 1.0], [[0, 0, 0, 1]] * 2, "LINEAR")]), None),
])
def test_bad_gltf_files_raise_naming_the_file(tmp_path, change, match):
    path = _broken(tmp_path, "bad.gltf", change)
    if match is None:                 # an identity matrix is no matrix: animating is fine
        jaxcgt.read_gltf(path)
        return
    with pytest.raises(ValueError, match=f"bad.gltf: .*{match}"):
        jaxcgt.load_animation(path)


def test_an_animated_matrix_node_is_refused(tmp_path):
    def change(g):
        g.doc["nodes"][0]["matrix"] = matrix_of((1, 2, 3)).T.ravel().tolist()
        g.animation([(0, "rotation", [0.0, 1.0], [[0, 0, 0, 1]] * 2, "LINEAR")])
    with pytest.raises(ValueError, match="only TRS nodes"):
        jaxcgt.read_gltf(_broken(tmp_path, "m.glb", change))
    with pytest.raises(ValueError, match="cannot read as GLB"):
        jaxcgt.read_gltf(_write(tmp_path / "junk.glb", b"glTF" + bytes(64)))


def _write(path, data):
    path.write_bytes(data)
    return str(path)


# ---- frames, gradients, the command line --------------------------------------------

def test_frames_after_the_first_compile_nothing():
    anim = jaxcgt.load_animation(shared_scene("gltf_fox", "Fox.glb"), clip="Walk")
    r = jaxcgt.AnimationRenderer(anim, 32, 32, mode="full")
    r.render(0.0)                          # its motion: compiled once (vertices_at)
    anim.vertices(0.0), anim.vertices.pose(0.0)   # the motion's own programs, called directly
    with count_compiles() as compiles:
        for t in (0.1, 0.37, 5.0):                               # 5.0 wraps round
            img, timing = r.render(t)
            assert timing.motion > 0 and np.all(np.isfinite(np.asarray(img)))
        anim.vertices(0.61)
        anim.vertices.pose(0.2)
    assert compiles[0] == 0


def _fd_check(scene, frame_of, x0, direction, h, min_pixels=30):
    """JVP and VJP of the rendered image w.r.t. ``x0`` against float64 central differences
    at the pixels that hit the same triangle with the same lights in all three renders."""
    with jax.enable_x64(True), jax.numpy_dtype_promotion("standard"):
        def f(x):
            return jaxcgt.render_buffers(scene, frame_of(x), 24, 24, mode="full",
                                         silhouettes=False)
        base, plus, minus = f(x0), f(x0 + h * direction), f(x0 - h * direction)
        _, tangent = jax.jvp(f, (x0,), (direction,))
        same = np.asarray(base["hit"]).copy()
        for other in (plus, minus):
            same &= np.asarray(base["prim"]) == np.asarray(other["prim"])
            same &= np.all(np.asarray(base["occluded"]) == np.asarray(other["occluded"]), -1)
        assert same.sum() >= min_pixels
        fd = (np.asarray(plus["rgb"])[same] - np.asarray(minus["rgb"])[same]) / (2 * h)
        jv = np.asarray(tangent["rgb"])[same]
        assert np.abs(fd).max() > 1e-3                            # the pose moves the image
        np.testing.assert_allclose(jv, fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())
        w = jnp.asarray(np.random.default_rng(0).normal(size=base["rgb"].shape)) * \
            jnp.asarray(same)[..., None]
        g = jax.grad(lambda x: jnp.sum(w * f(x)["rgb"]))(x0)
        np.testing.assert_allclose(float(jnp.sum(g * direction)),
                                   float(jnp.sum(w * tangent["rgb"])), rtol=1e-6, atol=1e-9)


def test_image_gradients_with_respect_to_joint_rotations_match_finite_differences():
    anim = jaxcgt.load_animation(shared_scene("gltf_fox", "Fox.glb"), clip="Run")
    motion, frame = anim.vertices, anim.frame(0.3)
    joints = [motion.node("b_Neck_04"), motion.node("b_Spine02_03"), motion.node("b_Tail01_012")]
    with jax.enable_x64(True):
        pose = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), motion.pose(0.3))

        def frame_of(rotvec):
            q = jaxcgt.quaternion_multiply(jaxcgt.axis_angle_quaternion(rotvec),
                                           pose.rotation[jnp.asarray(joints)])
            v = motion.skin(pose.replace(rotation=pose.rotation.at[jnp.asarray(joints)].set(q)))
            return jaxcgt.Frame(vertices=v, camera=frame.camera, lights=frame.lights)
        direction = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3)))
        _fd_check(anim.scene, frame_of, jnp.zeros((3, 3)), direction, h=1e-6)


def test_image_gradients_with_respect_to_morph_weights_match_finite_differences():
    anim = jaxcgt.load_animation(shared_scene("gltf_threejs_horse_morph", "Horse.glb"))
    motion, frame = anim.vertices, anim.frame(0.4)
    with jax.enable_x64(True):
        pose = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), motion.pose(0.4))

        def frame_of(weights):
            v = motion.skin(pose.replace(weights=weights))
            return jaxcgt.Frame(vertices=v, camera=frame.camera, lights=frame.lights)
        direction = jnp.asarray(np.random.default_rng(2).normal(size=pose.weights.shape))
        _fd_check(anim.scene, frame_of, pose.weights, direction, h=1e-6)


def test_a_pose_perturbation_is_recovered_from_a_target_depth_image():
    from jaxcgt.examples import pose as example

    history, found, true = example.solve(steps=100, size=48, verbose=False)
    assert history[-1] < 1e-3 * history[0]
    np.testing.assert_allclose(found, true, atol=0.01)              # radians


def test_the_cli_renders_and_animates_a_glb(tmp_path):
    path = shared_scene("gltf_fox", "Fox.glb")
    out = tmp_path / "fox.gif"
    r = subprocess.run([sys.executable, "-m", "jaxcgt.cli", "animate", path, "--clip", "Run",
                        "-o", str(out), "--frames", "2", "--width", "32", "--height", "24",
                        "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with Image.open(out) as im:
        assert im.size == (32, 24) and im.n_frames == 2
    assert "Fox Run" in r.stdout and "motion ms" in r.stdout
    png = tmp_path / "fox.png"
    assert jaxcgt.cli.main(["render", path, "--clip", "2", "--time", "0.5", "-o", str(png),
                            "--width", "32", "--height", "24"]) == 0
    with Image.open(png) as im:
        assert im.size == (32, 24)
    with pytest.raises(SystemExit, match="no animation named 'Rnu'.*did you mean 'Run'"):
        jaxcgt.cli.main(["render", path, "--clip", "Rnu", "-o", str(png)])
