"""Animation sources, per-frame rebuilds without recompiles, and video output."""

import subprocess
import sys

import jax
import numpy as np
import pytest
from PIL import Image

import jaxcgt
from conftest import count_compiles, shared_scene


def test_keyframes_are_exact_at_their_times_and_linear_between():
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(5, 7, 3)).astype(np.float32) * 100
    times = np.array([0.0, 0.1, 0.25, 0.7, 1.0], np.float32)
    kf = jaxcgt.Keyframes(times, keys, loop=False)
    for t, k in zip(times, keys):
        np.testing.assert_array_equal(np.asarray(kf(t)), k)
    mid = np.asarray(kf(0.5 * (times[2] + times[3])))
    np.testing.assert_allclose(mid, 0.5 * (keys[2] + keys[3]), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(kf(-1.0)), keys[0])       # clamped
    np.testing.assert_array_equal(np.asarray(kf(5.0)), keys[-1])
    loop = jaxcgt.Keyframes(times, keys, loop=True)
    np.testing.assert_array_equal(np.asarray(loop(times[-1])), keys[-1])
    np.testing.assert_allclose(np.asarray(loop(1.0 + 0.1)), keys[1], atol=1e-4)


def test_keyframes_reject_bad_input():
    with pytest.raises(ValueError, match="strictly increasing"):
        jaxcgt.Keyframes([0.0, 0.0], np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        jaxcgt.Keyframes([0.0, 1.0], np.full((2, 3, 3), np.nan))
    with pytest.raises(ValueError, match="keys"):
        jaxcgt.Keyframes([0.0, 1.0], np.zeros((3, 3, 3)))


def test_npz_bake_plays_its_keyframes():
    path = shared_scene("gltf_threejs_horse_morph", "Horse_gallop_30fps.npz")
    z = np.load(path)
    anim = jaxcgt.load_animation(path)
    assert anim.scene.num_triangles == len(z["faces"])
    t = z["times"] - z["times"][0]
    for k in (0, 7, len(t) - 1):
        np.testing.assert_array_equal(np.asarray(anim.frame(t[k]).vertices), z["vertices"][k])


def test_rigid_motion_keeps_every_object_rigid():
    mesh = jaxcgt.load_mesh(shared_scene("utah_toasters", "Toasters004.obj"))
    anim = jaxcgt.flying_objects(mesh)
    labels = jaxcgt._src.animation.connected_components(np.asarray(mesh.faces),
                                                        len(mesh.vertices))
    assert labels.max() + 1 >= 50                       # toasters, heads, jaws: objects
    a, b = (np.asarray(anim.frame(t).vertices, np.float64) for t in (0.0, 1.3))
    assert np.abs(a - b).max() > 1.0                    # things move
    for obj in range(0, labels.max() + 1, 9):
        idx = np.flatnonzero(labels == obj)[:40]
        da = np.linalg.norm(a[idx, None] - a[None, idx], axis=-1)
        db = np.linalg.norm(b[idx, None] - b[None, idx], axis=-1)
        np.testing.assert_allclose(da, db, atol=1e-3 * (1 + da.max()))


@pytest.mark.parametrize("name", sorted(jaxcgt.BUILTIN_ANIMATIONS))
def test_builtin_animations_keep_topology_and_move(name):
    anim = jaxcgt.builtin_animation(name)
    f0, f1 = anim.frame(0.0), anim.frame(0.5)
    assert f0.vertices.shape == f1.vertices.shape == (anim.scene.num_vertices, 3)
    assert float(np.abs(np.asarray(f0.vertices) - np.asarray(f1.vertices)).max()) > 1e-2
    assert np.all(np.isfinite(np.asarray(f1.vertices)))
    lo = {"marbles": 8000, "toys": 9000, "hand": 12000}[name]
    assert lo <= anim.scene.num_triangles <= 2 * lo


def _count_compiles(fn):
    with count_compiles() as n:
        fn()
    return n[0]


def test_frames_after_the_first_compile_nothing():
    anim = jaxcgt.builtin_animation("marbles")
    r = jaxcgt.AnimationRenderer(anim, 32, 32, mode="full")
    img0, t0 = r.render(0.0)
    refs = []

    def frames():
        for t in (0.4, 0.8, 1.6):
            img, timing = r.render(t)
            jax.block_until_ready(img)
            refs.append(timing.refs)
    assert _count_compiles(frames) == 0
    assert len(set(refs + [t0.refs])) > 1                # reference counts differ per frame
    assert all(n <= r.capacity for n in refs)


def test_animate_writes_png_frames_and_timings(tmp_path):
    anim = jaxcgt.builtin_animation("toys")
    stats = jaxcgt.animate(anim, tmp_path / "toys.gif", frames=2, width=24, height=16,
                           frames_dir=tmp_path / "frames", progress=False)
    assert len(stats) == 2 and all(s.total >= s.build + s.primary for s in stats)
    assert all(s.shadows > 0 for s in stats)
    pngs = sorted(p.name for p in (tmp_path / "frames").iterdir())
    assert pngs == ["frame_0000.png", "frame_0001.png"]
    with Image.open(tmp_path / "toys.gif") as im:
        assert im.size == (24, 16) and im.n_frames == 2
    with pytest.raises(ValueError, match=".gif or .mp4"):
        jaxcgt.animate(anim, tmp_path / "x.avi", frames=1, width=8, height=8, progress=False)


def test_cli_animates_a_shared_mesh_sequence_to_gif(tmp_path):
    path = shared_scene("gltf_fox", "Fox_anim2_Run_30fps.npz")
    out = tmp_path / "fox.gif"
    r = subprocess.run([sys.executable, "-m", "jaxcgt.cli", "animate", path, "-o", str(out),
                        "--frames", "3", "--width", "40", "--height", "24", "--mode", "full",
                        "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with Image.open(out) as im:
        assert im.size == (40, 24) and im.n_frames == 3
    assert "ms/frame" in r.stdout and "shadows" in r.stdout


def test_static_data_is_checked_once_and_each_frame_once(monkeypatch):
    from jaxcgt._src import mesh as mesh_mod, render as render_mod

    anim = jaxcgt.builtin_animation("marbles")
    r = jaxcgt.AnimationRenderer(anim, 16, 16, mode="raycast")
    calls = {"faces": 0, "vertices": 0}

    def counting(key, real):
        def f(*args, **kw):
            calls[key] += 1
            return real(*args, **kw)
        return f
    monkeypatch.setattr(mesh_mod, "check_faces", counting("faces", mesh_mod.check_faces))
    monkeypatch.setattr(render_mod, "check_vertices",
                        counting("vertices", render_mod.check_vertices))
    for t in (0.0, 0.1, 0.2):
        r.render(t)
    assert calls == {"faces": 0, "vertices": 3}    # the scene's faces were checked when made
