"""Animation sources, per-frame rebuilds without recompiles, and video output."""

import dataclasses
import subprocess
import sys

import jax
import jax.numpy as jnp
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


def _rodrigues64(axis, angle):
    """float64 NumPy rotations about unit ``axis (n, 3)`` by ``angle (n,)``: the reference."""
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    K = np.zeros((len(axis), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - np.transpose(K, (0, 2, 1))
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def test_rigid_motion_in_jax_matches_the_float64_formula_and_runs_compiled():
    rng = np.random.default_rng(3)
    rest = rng.normal(size=(300, 3)) * 2.0
    labels = rng.integers(0, 7, 300)
    axes, rates, vel = rng.normal(size=(7, 3)), rng.uniform(-3, 3, 7), rng.normal(size=(7, 3))
    pose = lambda t: (jaxcgt._src.animation.rotation(axes, rates * t), vel * t)  # noqa: E731
    motion = jaxcgt.RigidMotion(rest=rest, labels=labels, pose=pose)
    anim = jaxcgt.compose([(jaxcgt.Mesh(vertices=rest, faces=np.array([[0, 1, 2]])), None,
                            motion)])
    assert anim.motion_on_device
    piv = np.stack([rest[labels == k].mean(0) for k in range(7)])
    for t in (0.0, 0.37, 2.5):
        R = _rodrigues64(axes, rates * t)[labels]
        want = np.einsum("vij,vj->vi", R, rest - piv[labels]) + piv[labels] + (vel * t)[labels]
        np.testing.assert_allclose(np.asarray(anim.vertices_at(t)), want, rtol=0,
                                   atol=2e-6 * np.abs(want).max())


@pytest.mark.parametrize("name", ["marbles", "toys", "hand"])
def test_built_in_motion_is_traced_once_and_runs_compiled_every_frame(name):
    anim = jaxcgt.builtin_animation(name)
    traced, real = [], anim.vertices

    def vertices(t):
        traced.append(isinstance(t, jax.core.Tracer))
        return real(t)
    anim.vertices = vertices
    r = jaxcgt.AnimationRenderer(anim, 16, 16, mode="raycast")
    r.submit(0.0, host_checks=True).result()
    with count_compiles() as n:
        for t in (0.3, 0.6, 0.9):
            v = anim.frame(t).vertices
            r.submit(t).result()
    assert traced == [True] and n[0] == 0         # Python ran the motion once: to trace it
    np.testing.assert_allclose(np.asarray(v), np.asarray(real(0.9)), rtol=0, atol=1e-5)


def test_an_animation_that_ran_its_motion_still_pickles_for_the_farm():
    cloudpickle = pytest.importorskip("cloudpickle")
    anim = jaxcgt.builtin_animation("hand")
    want = np.asarray(anim.vertices_at(0.4))               # compiled, kept on the animation
    copy = cloudpickle.loads(cloudpickle.dumps(anim))      # how the farm sends it to workers
    assert copy._compiled == (None, None)                  # the compiled motion stays here
    np.testing.assert_array_equal(np.asarray(copy.vertices_at(0.4)), want)


def test_a_numpy_motion_still_plays_on_the_host():
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    wobble = lambda t: base + np.float32(np.sin(float(t)))          # noqa: E731 -- NumPy
    anim = jaxcgt.compose([(jaxcgt.Mesh(vertices=base, faces=np.array([[0, 1, 2]])), None,
                            wobble)])
    assert not anim.motion_on_device
    np.testing.assert_allclose(np.asarray(anim.frame(0.7).vertices), wobble(0.7))
    img, timing = jaxcgt.AnimationRenderer(anim, 16, 16, mode="raycast").submit(0.7).result()
    assert np.all(np.isfinite(img)) and timing.refs > 0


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


def test_submitted_frames_read_nothing_back_until_their_image():
    anim = jaxcgt.builtin_animation("marbles")
    r = jaxcgt.AnimationRenderer(anim, 32, 24, mode="full")
    times = anim.times(5)
    r.submit(times[0], host_checks=True).result()     # animate's frame 1: compiles it all
    for t in times[1:]:
        with count_compiles() as n:
            with jax.transfer_guard_device_to_host("disallow"):
                p = r.submit(t)                       # renders, reads nothing back
            img, timing = p.result()                  # the one transfer
        assert n[0] == 0
        np.testing.assert_array_equal(img, np.asarray(r.render(t)[0]))   # the same picture
        assert timing.submitted and timing.refs > 0


def test_a_submitted_frame_that_outgrew_its_bucket_is_rendered_again():
    anim = jaxcgt.builtin_animation("marbles")
    r = jaxcgt.AnimationRenderer(anim, 32, 24, mode="full")
    want = np.asarray(r.render(0.5)[0])
    r.buckets["capacity"] = 1024               # far below the frame's references
    img, timing = r.submit(0.5).result()
    np.testing.assert_array_equal(img, want)   # never the truncated grid's picture
    assert not timing.submitted and r.capacity >= timing.refs > 1024


def test_a_submitted_frame_with_bad_values_raises_on_its_result():
    anim = jaxcgt.builtin_animation("marbles")
    r = jaxcgt.AnimationRenderer(anim, 16, 16, mode="full")
    r.render(0.0)
    good = anim.vertices
    anim.vertices = lambda t: good(t).at[3, 1].set(jnp.nan)
    with pytest.raises(ValueError, match="NaN"):
        r.submit(0.2).result()
    anim.vertices = lambda t: good(t).at[0, 0].set(3e18)
    with pytest.raises(ValueError, match="beyond"):
        r.submit(0.2, encode=True).result()
    anim.vertices = good
    cam = anim.frame(0.0).camera
    for bad in (dataclasses.replace(cam, target=cam.eye),           # no view direction
                dataclasses.replace(cam, up=cam.target - cam.eye),  # up along the view
                dataclasses.replace(cam, fov=180.0)):
        anim.camera = bad
        with pytest.raises(ValueError, match="no view"):
            r.submit(0.2).result()


def test_animate_writes_png_frames_and_timings(tmp_path):
    anim = jaxcgt.builtin_animation("toys")
    stats = jaxcgt.animate(anim, tmp_path / "toys.gif", frames=2, width=24, height=16,
                           frames_dir=tmp_path / "frames", progress=False)
    assert len(stats) == 2 and all(s.total >= s.build + s.primary for s in stats)
    assert all(s.shadows > 0 for s in stats)
    assert all(s.submitted and s.refs > 0 for s in stats)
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


def _toys_frames(times):
    anim = jaxcgt.builtin_animation("toys")
    return anim, [anim.frame(t) for t in times]


def test_a_plain_build_and_intersect_loop_compiles_nothing_after_the_first_frames():
    from jaxcgt._src.build import _RECENT, default_resolution

    _RECENT.clear()                         # whatever earlier tests in this process built
    anim, frames = _toys_frames([0.0, 0.3, 0.6, 0.9, 1.2, 1.5])
    faces = anim.scene.faces
    heuristic = {default_resolution(np.asarray(f.vertices)[np.asarray(faces)])
                 for f in frames}
    assert len(heuristic) > 1               # the heuristic alone would compile again
    o, d = frames[0].camera.rays(32, 32, packet_size=8)

    def step(frame):
        grid = jaxcgt.build_grid(frame.vertices, faces)
        return grid, jaxcgt.intersect(grid, o, d, packet_size=8)
    # the first frames: frame 2 needs 17% more references than frame 1, 8% over frame 1's
    # bucket (a quarter octave over its count), and grows it once
    step(frames[0])
    step(frames[1])
    with count_compiles() as compiles:
        results = [step(frame) for frame in frames[2:]]
    assert compiles[0] == 0
    for grid, hits in results:                        # and the hits are still exact
        ref = jaxcgt.intersect(grid, o, d, method="brute")
        np.testing.assert_array_equal(np.asarray(hits.prim), np.asarray(ref.prim))
        np.testing.assert_array_equal(np.asarray(hits.t), np.asarray(ref.t))


def test_render_in_a_loop_compiles_nothing_after_the_first_frames():
    anim, frames = _toys_frames([0.0, 0.3, 0.6, 0.9])
    jaxcgt.render(anim.scene, frames[0], 24, 24)
    with count_compiles() as compiles:
        images = [jaxcgt.render(anim.scene, f, 24, 24) for f in frames[1:]]
    assert compiles[0] == 0
    # the same pictures as grids sized afresh for each frame
    for f, img in zip(frames[1:], images):
        grid = jaxcgt.build_grid(f.vertices, anim.scene.faces, reuse=False)
        np.testing.assert_array_equal(np.asarray(img),
                                      np.asarray(jaxcgt.render(anim.scene, f, 24, 24,
                                                               grid=grid)))


def test_a_mesh_that_drifts_far_gets_a_structure_of_its_own():
    from jaxcgt._src.build import REUSE_BAND

    mesh = jaxcgt.builtin_scene("icosphere")
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    a = jaxcgt.build_grid(v, f)
    near = v * np.array([1.15, 1.0, 1.0], np.float32)        # within the band, but its own
    assert jaxcgt.build_grid(near, f, reuse=False).resolution != a.resolution   # heuristic
    assert jaxcgt.build_grid(near, f).resolution == a.resolution                # is not taken
    stretched = v * np.array([4.0 * REUSE_BAND, 1.0, 1.0], np.float32)
    b = jaxcgt.build_grid(stretched, f)
    assert b.resolution == jaxcgt.build_grid(stretched, f, reuse=False).resolution
    assert b.resolution != a.resolution


def test_srgb_bytes_are_the_srgb_formula_in_float64():
    from jaxcgt._src.image import to_uint8

    rng = np.random.default_rng(0)
    img = np.concatenate([rng.uniform(-0.5, 1.5, (64, 64, 3)),
                          rng.uniform(0.0, 0.01, (64, 64, 3))]).astype(np.float32)
    a = np.clip(img.astype(np.float64), 0.0, 1.0)
    want = np.where(a <= 0.0031308, 12.92 * a, 1.055 * a ** (1 / 2.4) - 0.055) * 255 + 0.5
    np.testing.assert_array_equal(to_uint8(img), np.floor(want))
    edges = to_uint8(np.array([[[0.0, 1.0, 2.0], [-1.0, 0.0031308, 0.5]],
                               [[0.1, -0.0, np.inf], [-np.inf, 1e-45, 0.999]]], np.float32))
    np.testing.assert_array_equal(edges, [[[0, 255, 255], [0, 10, 188]],
                                          [[89, 0, 255], [0, 0, 255]]])
    with pytest.raises(ValueError, match="1 NaN pixels"):
        to_uint8(np.array([[[0.5, np.nan, 0.5]]], np.float32))
    np.testing.assert_array_equal(to_uint8(jnp.asarray(img)), to_uint8(img))   # on device


def test_srgb_bytes_are_exact_on_both_sides_of_every_step():
    """The table lookup is a step function: right on both sides of each of the 255 steps
    (and monotonic), it is right for every float32 in [0, 1]."""
    from jaxcgt._src.image import _srgb_byte64, _srgb_thresholds, srgb_bytes

    steps = _srgb_thresholds()
    assert np.all(np.diff(steps) > 0) and steps.shape == (255,)
    near = [steps]
    for direction in (-1.0, 2.0):
        a = steps
        for _ in range(3):
            a = np.nextafter(a, np.float32(direction))
            near.append(a)
    a = np.concatenate(near + [np.random.default_rng(1).random(100_000, np.float32),
                               np.float32([0.0, 1.0])])
    got = np.asarray(jax.jit(lambda x: srgb_bytes(x[:, None])[0])(a))[:, 0]
    np.testing.assert_array_equal(got, _srgb_byte64(a))
    out, count = srgb_bytes(jnp.array([[np.nan, 0.5, 1.0], [0.5, 0.5, 0.5]]))
    np.testing.assert_array_equal(out, [[0, 188, 255], [188] * 3])     # NaN encodes as 0
    assert int(count) == 1
    np.testing.assert_array_equal(_srgb_byte64(steps), np.arange(1, 256))
    np.testing.assert_array_equal(_srgb_byte64(np.nextafter(steps, np.float32(-1))),
                                  np.arange(0, 255))


def test_frames_are_written_as_rendered_and_a_failed_run_writes_no_video(tmp_path,
                                                                         monkeypatch):
    from jaxcgt._src.image import to_uint8

    anim = jaxcgt.builtin_animation("marbles")
    jaxcgt.animate(anim, tmp_path / "m.gif", frames=3, width=24, height=16, mode="raycast",
                   frames_dir=tmp_path / "f", progress=False)
    r = jaxcgt.AnimationRenderer(anim, 24, 16, mode="raycast")
    for k, t in enumerate(anim.times(3)):                  # PNG frames are lossless
        with Image.open(tmp_path / "f" / f"frame_{k:04d}.png") as im:
            np.testing.assert_array_equal(np.asarray(im), to_uint8(r.render(t)[0]))
    with Image.open(tmp_path / "m.gif") as im:
        assert im.n_frames == 3 and im.size == (24, 16)
    real = jaxcgt.AnimationRenderer.submit         # frames 2..N are submitted

    def fails_on_the_third(self, t, **kw):
        if t > anim.times(3)[1]:
            raise KeyboardInterrupt
        return real(self, t, **kw)
    monkeypatch.setattr(jaxcgt.AnimationRenderer, "submit", fails_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        jaxcgt.animate(anim, tmp_path / "n.gif", frames=3, width=24, height=16,
                       mode="raycast", frames_dir=tmp_path / "g", progress=False)
    assert not (tmp_path / "n.gif").exists()               # never a truncated video
    assert not (tmp_path / "n.gif.part").exists()
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == ["frame_0000.png",
                                                                  "frame_0001.png"]


def _gradient(channel, n=48):
    img = np.zeros((n, n, 3), np.uint8)
    img[..., channel] = (np.arange(n)[None] * 255 // (n - 1)).astype(np.uint8)
    img[..., 2] = 40
    return img


def test_gif_frames_are_encoded_as_they_come_on_one_palette_and_loop(tmp_path):
    from jaxcgt._src.image import FrameWriter

    red, green = _gradient(0), _gradient(1)
    shifted = np.roll(red, 5, axis=1)                      # the first frame's colours
    frames = [red, shifted, green, red]
    with FrameWriter(tmp_path / "v.gif", fps=24.0) as w:
        for k, f in enumerate(frames):
            w.add(k, f)
    assert not (tmp_path / "v.gif.part").exists()
    with Image.open(tmp_path / "v.gif") as im:
        assert im.n_frames == 4 and im.size == (48, 48) and im.info["loop"] == 0
        durations = []
        for k, want in enumerate(frames):
            im.seek(k)
            durations.append(im.info["duration"])
            err = np.abs(np.asarray(im.convert("RGB"), np.int16) - want)
            if k in (1, 3):  # mapped to the first frame's palette (Pillow's mapping: close)
                assert err.mean() < 1.0 and err.max() <= 8
            else:           # 48 colours: exact in a palette of their own (the green frame
                assert err.max() == 0                   # has no colour of the first one)
    assert sum(durations) == pytest.approx(4 * 1000 / 24, abs=10)   # whole centiseconds


def test_a_gif_left_unfinished_leaves_no_file(tmp_path):
    from jaxcgt._src.image import FrameWriter

    w = FrameWriter(tmp_path / "v.gif", fps=10.0)
    w.add(0, _gradient(0))
    w.close(finish=False)
    assert list(tmp_path.iterdir()) == []


def test_a_failed_frame_write_is_raised():
    from jaxcgt._src.image import FrameWriter

    writer = FrameWriter(frames_dir=None, video=None)
    writer.frames_dir = "/proc/no-such-dir"                 # cannot be written
    writer.add(0, np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(OSError):
        writer.close()
