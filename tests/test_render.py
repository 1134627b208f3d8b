"""Camera, tile order, first render, image output and the command line."""

import dataclasses
import subprocess
import sys

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from PIL import Image

import jaxcgt
from conftest import compiled_programs, count_compiles
from jaxcgt._src import devices as devs


def test_tile_order_roundtrip():
    for w, h, P in [(16, 8, 4), (13, 7, 8), (33, 17, 16)]:
        cam = jaxcgt.Camera(eye=[0, 0, 3.0], target=[0, 0, 0.0])
        o, d = cam.rays(w, h, P)
        hp, wp = -(-h // P) * P, -(-w // P) * P
        assert o.shape == (hp * wp, 3)
        idx = jnp.arange(hp * wp, dtype=jnp.float32)
        img = np.asarray(jaxcgt.untile(idx, w, h, P))
        assert img.shape == (h, w)
        # the first packet is the top-left P x P tile, row-major inside
        assert img[0, 0] == 0 and img[0, 1] == 1 and img[1, 0] == P
        if w > P:
            assert img[0, P] == P * P                    # the second tile starts a packet
        assert len(np.unique(img)) == w * h


def test_primary_rays_are_unit_and_centred():
    cam = jaxcgt.Camera(eye=[1.0, 2, 3], target=[1.0, 2, 0], fov=60.0)
    o, d = cam.rays(64, 64, 8)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(d), axis=1), 1.0, rtol=1e-5)
    img = np.asarray(jaxcgt.untile(d, 64, 64, 8))
    c = 0.5 * (img[31, 31] + img[32, 32])
    np.testing.assert_allclose(c / np.linalg.norm(c), [0, 0, -1], atol=1e-2)
    # vertical field of view: the top row's centre ray makes fov/2 with the axis
    top = 0.5 * (img[0, 31] + img[0, 32])
    ang = np.degrees(np.arccos(-top[2] / np.linalg.norm(top)))
    assert abs(ang - 30 * (63 / 64)) < 1.0


def test_render_sphere_shape_and_content(tmp_path):
    v, f = jaxcgt.icosphere(3)
    mesh = jaxcgt.Mesh(vertices=v, faces=f)
    cam = jaxcgt.Camera(eye=[0, 0, 4.0], target=[0, 0, 0.0], fov=40.0)
    img = np.asarray(jaxcgt.render(mesh, cam, 40, 30))
    assert img.shape == (30, 40, 3) and img.dtype == np.float32
    assert np.all(np.isfinite(img))
    centre, corner = img[15, 20], img[0, 0]
    assert centre.mean() > 0.7 > corner.mean()              # head-on sphere is bright
    path = tmp_path / "s.png"
    jaxcgt.save_image(path, img)
    with Image.open(path) as im:
        assert im.size == (40, 30)


def test_camera_rays_are_the_rays_a_frame_traces():
    """`Camera.rays` is one compiled program per image size, the one a frame runs: a
    user's rays are the frame's bit for bit (made op by op they differed in the last bit
    of some directions), and a second call compiles nothing."""
    from jaxcgt._src.render import _primary, _primary_split
    from jax.sharding import NamedSharding, PartitionSpec
    mesh = jaxcgt.builtin_scene("marbles")
    cam = jaxcgt.default_camera(mesh)
    # frames over several devices make their rays split over them
    devmesh = devs.device_mesh("all")
    for W, H, P in ((48, 40, 8), (37, 29, 4), (64, 48, 16)):
        o, d = cam.rays(W, H, P)
        made = [_primary(cam, W, H, P)]
        if devmesh is not None and len(o) % devmesh.size == 0:
            split = _primary_split(NamedSharding(devmesh, PartitionSpec("rays")))
            made.append(split(cam, W, H, P))
        for po, pd in made:
            np.testing.assert_array_equal(np.asarray(o), np.asarray(po))
            np.testing.assert_array_equal(np.asarray(d), np.asarray(pd))
        with count_compiles() as n:
            cam.rays(W, H, P)
        assert n[0] == 0


@pytest.mark.parametrize("P, size", [(8, (48, 40)), (4, (37, 29)), (16, (64, 64))])
def test_eye_light_image_is_its_formula_on_any_number_of_devices(P, size):
    """``render(mesh_or_grid, camera)``: 0.8 grey times ``0.15 + 0.85 |cos|`` of the hit
    triangle's normal with the view ray, the background at a miss; the same bits on one
    device as over all of them (the image is shaded on each device's rows in fixed
    chunks), and made by one program."""
    mesh = jaxcgt.builtin_scene("marbles")
    cam = jaxcgt.default_camera(mesh)
    grid = jaxcgt.build_grid(mesh)
    W, H = size
    img = np.asarray(jaxcgt.render(grid, cam, W, H, packet_size=P))
    one = np.asarray(jaxcgt.render(grid, cam, W, H, packet_size=P, devices=1))
    np.testing.assert_array_equal(img, one)
    o, d = cam.rays(W, H, P)
    prim = np.asarray(jaxcgt.untile(jaxcgt.intersect(grid, o, d, packet_size=P).prim, W, H, P))
    dirs = np.asarray(jaxcgt.untile(d, W, H, P), np.float64)
    tri = np.asarray(grid.tris, np.float64)[np.maximum(prim, 0)]
    n = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    norms = np.linalg.norm(n, axis=-1) * np.linalg.norm(dirs, axis=-1)
    cos = np.abs(np.sum(n * dirs, -1)) / norms
    want = np.where((prim >= 0)[..., None], 0.8 * (0.15 + 0.85 * cos)[..., None],
                    np.array([0.1, 0.1, 0.12]))
    assert (prim >= 0).any() and (prim < 0).any()
    np.testing.assert_allclose(img, want, atol=2e-6)
    with count_compiles() as n_compiled:
        jaxcgt.render(grid, cam, W, H, packet_size=P)
    assert n_compiled[0] == 0


def test_methods_render_identically():
    mesh = jaxcgt.builtin_scene("marbles")
    cam = jaxcgt.default_camera(mesh)
    imgs = [np.asarray(jaxcgt.render(mesh, cam, 32, 32, method=m)) for m in ("cgt", "dda")]
    np.testing.assert_allclose(imgs[0], imgs[1], atol=1e-5)


def test_cli_renders_builtin_scene(tmp_path):
    out = tmp_path / "m.png"
    r = subprocess.run([sys.executable, "-m", "jaxcgt.cli", "render", "marbles", "-o", str(out),
                        "--width", "48", "--height", "32"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with Image.open(out) as im:
        assert im.size == (48, 32)
    assert "marbles" in r.stdout


def test_cli_rejects_unknown_scene(tmp_path):
    r = subprocess.run([sys.executable, "-m", "jaxcgt.cli", "render", "nope", "-o",
                        str(tmp_path / "x.png")], capture_output=True, text=True)
    assert r.returncode != 0 and "neither a built-in scene" in r.stderr


def test_an_image_is_the_one_its_buffers_give():
    """`render_frame` makes a raycast image straight from its hits (one pass, no stored
    surface record) and a full frame without the buffers' extras; both are bit for bit
    the ``rgb`` buffer of `render_buffers`, on one device and on two."""
    anim = jaxcgt.builtin_animation("marbles")
    frame = anim.frame(0.4)
    for mode in ("raycast", "full"):
        for devices in (1, 2):
            img = jaxcgt.render_frame(anim.scene, frame, 64, 48, mode=mode, devices=devices)
            buf = jaxcgt.render_buffers(anim.scene, frame, 64, 48, mode=mode, devices=devices)
            assert np.asarray(buf["hit"]).any() and not np.asarray(buf["hit"]).all()
            np.testing.assert_array_equal(np.asarray(img), np.asarray(buf["rgb"]),
                                          f"{mode}, {devices} device(s)")


def test_a_full_frame_traces_the_shadow_rays_of_its_surface_record():
    """The shadow rays a full frame makes in its pixel pass (chunk by chunk, tile-major,
    their origins and intervals after it) are `shadow_rays` of its surface record: traced
    light by light with `occluded`, they give the frame's ``occluded`` buffer (two
    lights, one device and two)."""
    anim = jaxcgt.builtin_animation("hand")
    frame = anim.frame(0.3)
    w, h = 96, 64
    assert frame.lights.count == 2
    grid = jaxcgt.build_grid(frame.vertices, anim.scene.faces)
    for devices in (1, 2):
        buf = jaxcgt.render_buffers(anim.scene, frame, w, h, mode="full", devices=devices,
                                    grid=grid)
        flat = {k: jnp.asarray(buf[k]).reshape((w * h,) + buf[k].shape[2:])
                for k in ("position", "geometric", "hit")}
        zeros = jnp.zeros(w * h)
        surf = jaxcgt.Surface(hit=flat["hit"], prim=zeros, t=zeros, b1=zeros, b2=zeros,
                              position=flat["position"], geometric=flat["geometric"],
                              shading=flat["geometric"], uv=flat["position"][:, :2],
                              material=zeros)
        so, sd, t0, t1, active = jaxcgt.shadow_rays(surf, frame.lights,
                                                     jnp.max(grid.hi - grid.lo))
        on = np.asarray(active).reshape(-1)               # the others: an empty interval
        occ = np.zeros(on.shape, bool)
        occ[on] = np.asarray(jaxcgt.occluded(grid, so[on], sd[on], tmin=t0[on], tmax=t1[on]))
        got = np.asarray(buf["occluded"]).reshape(w * h, 2).T.reshape(-1)
        assert occ.any() and not occ[on].all()
        np.testing.assert_array_equal(got, occ, f"{devices} device(s)")


def test_a_full_frame_traces_primary_and_shadow_rays_with_one_compiled_traversal():
    """A frame's primary rays (first hits) and its one light's shadow rays (any hit) are
    as many rays through the same grid: the any-hit flag is traced and the rays are
    placed alike on the devices, so they run one compiled traversal (CGT and DDA, one
    device and two, rays split over the devices as made or not); CGT and the DDA find
    the same shadows."""
    anim = jaxcgt.builtin_animation("marbles")
    frame = anim.frame(0.2)
    one = jaxcgt.point_lights(frame.lights.position[:1], frame.lights.intensity[:1])
    frame = dataclasses.replace(frame, lights=one)
    grid = jaxcgt.build_grid(frame.vertices, anim.scene.faces)
    shadows = {}
    # sizes no other test renders: 72 x 40 is traced as one batch, 80 x 48 in rows made
    # split over the devices (`render._dealing`)
    for method, devices, size in [("cgt", 1, (72, 40)), ("cgt", 2, (72, 40)),
                                  ("dda", 1, (72, 40)), ("dda", 2, (72, 40)),
                                  ("cgt", 2, (80, 48))]:
        with compiled_programs() as names:
            buf = jaxcgt.render_buffers(anim.scene, frame, *size, mode="full",
                                        devices=devices, grid=grid, method=method)
        traversals = [n for n in names if n in ("jit(_sharded)", "jit(_cgt_fn)",
                                                "jit(_dda_fn)")]
        assert len(traversals) == 1, (method, devices, size, names)
        shadows[method, devices, size] = occ = np.asarray(buf["occluded"])
        assert occ.any() and not occ.all()
    for key in [k for k in shadows if k[2] == (72, 40)]:
        np.testing.assert_array_equal(shadows[key], shadows["cgt", 1, (72, 40)], str(key))


def test_chunks_without_a_hit_give_the_buffers_the_whole_stage_gives(monkeypatch):
    """A frame's pixel chunks without a hit (its background) are computed on a few rows and
    tiled (`by_pixel`'s ``miss``, since a miss's values do not depend on its pixel): every
    buffer, raycast and full, is bit for bit what the stage run on every row gives."""
    anim = jaxcgt.builtin_animation("hand")
    frame = anim.frame(0.3)
    w, h, P = 256, 128, 8
    chunk, _ = devs.pixel_plan(w * h, None, P * P)
    assert chunk > devs.MISS_ROWS
    o, d = frame.camera.rays(w, h, P)
    grid = jaxcgt.build_grid(frame.vertices, anim.scene.faces)
    hits = np.asarray(jaxcgt.intersect(grid, o, d, packet_size=P).prim >= 0)
    per_chunk = hits.reshape(-1, chunk).any(axis=1)
    assert per_chunk.any() and not per_chunk.all()       # both branches of the conditional
    assert not hits.reshape(-1, chunk)[per_chunk].all()  # misses in chunks with a hit too

    def buffers():
        return [jaxcgt.render_buffers(anim.scene, frame, w, h, mode=mode, packet_size=P,
                                      devices=1, grid=grid) for mode in ("raycast", "full")]
    skipped = buffers()
    jax.clear_caches()
    monkeypatch.setattr(devs, "MISS_ROWS", w * h)      # every chunk through the stage
    whole = buffers()
    jax.clear_caches()
    assert np.asarray(whole[1]["occluded"]).any()
    for a, b in zip(skipped, whole):
        for key in b:
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), key)
