"""Mesh I/O and containers: formats, flattening, triangulation, topology kept apart."""

import gzip

import numpy as np
import trimesh

import jaxcgt
from conftest import shared_scene


def _quad_scene():
    """Two separate quads (a scene of two geometries) -> 4 triangles once triangulated."""
    a = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],
                        faces=[[0, 1, 2], [0, 2, 3]], process=False)
    b = a.copy()
    b.apply_translation([0, 0, 2])
    return trimesh.Scene([a, b])


def test_formats_roundtrip(tmp_path):
    scene = _quad_scene()
    for ext in ("obj", "ply", "stl", "glb"):
        path = tmp_path / f"s.{ext}"
        scene.export(path)
        mesh = jaxcgt.load_mesh(path)
        assert mesh.faces.shape == (4, 3), ext
        assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int32
        assert np.isclose(float(np.asarray(mesh.vertices)[:, 2].max()), 2.0)


def test_quads_are_triangulated_and_gzip_read(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"
    (tmp_path / "q.obj").write_text(text)
    assert jaxcgt.load_mesh(tmp_path / "q.obj").faces.shape == (2, 3)
    with gzip.open(tmp_path / "q.obj.gz", "wt") as fh:
        fh.write(text)
    assert jaxcgt.load_mesh(tmp_path / "q.obj.gz").faces.shape == (2, 3)


def test_lenient_obj_reader_for_face_outline_records():
    mesh = jaxcgt.load_mesh(shared_scene("utah_hand", "hand_00.obj"))
    assert mesh.num_triangles > 15_000
    assert int(np.asarray(mesh.faces).max()) < mesh.vertices.shape[0]


def test_shared_gz_pose_and_glb_load():
    a = jaxcgt.load_mesh(shared_scene("sumner_horse_poses", "horse-01.obj.gz"))
    b = jaxcgt.load_mesh(shared_scene("sumner_horse_poses", "horse-02.obj.gz"))
    np.testing.assert_array_equal(np.asarray(a.faces), np.asarray(b.faces))   # same topology
    fox = jaxcgt.load_mesh(shared_scene("gltf_fox", "Fox.glb"))
    assert fox.num_triangles == 576


def test_with_vertices_keeps_topology():
    v, f = jaxcgt.icosphere(1)
    m = jaxcgt.Mesh(vertices=v, faces=f)
    m2 = m.with_vertices(v * 2)
    assert m2.faces is m.faces
    np.testing.assert_allclose(np.asarray(m2.triangles), 2 * np.asarray(m.triangles))
