"""Sharding packets (screen tiles) over devices never changes a result, and balances work."""

import os
import subprocess
import sys

import numpy as np
import jax
import pytest
from hypothesis import given, settings, strategies as st

import jaxcgt
from conftest import assert_hits_match, assert_same_hits
from jaxcgt._src import render
from jaxcgt._src.runtime import FAST_COMPILE_FLAG
from jaxcgt._src.devices import TILES, device_loads, device_mesh, tile_order


def test_two_host_devices_are_configured():
    # conftest asks for one CPU device per core (jaxcgt.configure_host_devices)
    if jaxcgt.usable_cores() < 2 or os.environ.get("JAXCGT_HOST_DEVICES") == "0":
        pytest.skip("single core")
    assert jax.local_device_count() >= 2


def _python(code, **env):
    e = {k: v for k, v in os.environ.items()
         if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "JAXCGT_HOST_DEVICES")}
    e.update(env)
    return subprocess.run([sys.executable, "-c", code], env=e, capture_output=True,
                          text=True, timeout=120)


def test_importing_jaxcgt_changes_no_global_state():
    r = _python("import os, jax, jaxcgt; print(os.environ.get('XLA_FLAGS', ''), "
                "jax.local_device_count())")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["1"]


def test_host_devices_are_an_explicit_call_and_late_calls_say_so():
    r = _python("import jax, jaxcgt; n = jaxcgt.configure_host_devices(3); "
                "print(n, jax.local_device_count()); jaxcgt.configure_host_devices(3)\n"
                "try:\n    jaxcgt.configure_host_devices(2)\n"
                "except RuntimeError as e:\n    print(e)")
    assert r.returncode == 0, r.stderr
    first, late = r.stdout.splitlines()
    assert first == "3 3"                          # a repeated call with the same count is fine
    assert "already started with 3 CPU device(s)" in late and "before any JAX" in late
    r = _python("import jax, jaxcgt; print(jaxcgt.configure_host_devices(), "
                "jax.local_device_count())", JAXCGT_HOST_DEVICES="0")
    assert r.stdout.split() == ["None", "1"]        # the opt-out
    r = _python("import jax, jaxcgt; print(jaxcgt.configure_host_devices(), "
                "jax.local_device_count())", JAX_NUM_CPU_DEVICES="2")
    assert r.stdout.split() == ["None", "2"]        # a count in the environment wins


def test_fast_compile_is_an_explicit_early_call_and_late_calls_say_so():
    r = _python("import os, jax, jaxcgt; print(jaxcgt.configure_fast_compile(), "
                "os.environ['XLA_FLAGS'], jaxcgt.configure_fast_compile())\n"
                "jax.numpy.ones(1)\nos.environ['XLA_FLAGS'] = ''\n"
                "try:\n    jaxcgt.configure_fast_compile()\n"
                "except RuntimeError as e:\n    print(e)")
    assert r.returncode == 0, r.stderr
    first, late = r.stdout.splitlines()
    assert first.split() == ["True", FAST_COMPILE_FLAG, "True"]   # set once, then kept
    assert "already started its backend" in late and "before any JAX" in late


#: a frame and its primary rays' hits, computed by a process with XLA's default flags
_DEFAULT_COMPILER_RUN = """
import sys, numpy as np, jax, jaxcgt
jaxcgt.configure_host_devices()
jaxcgt.configure_compilation_cache()
anim = jaxcgt.builtin_animation("hand")
frame = anim.frame(0.3)
grid = jaxcgt.build_grid(frame.vertices, anim.scene.faces)
o, d = frame.camera.rays(64, 48, 8)
out = {"img": np.asarray(jaxcgt.render_frame(anim.scene, frame, 64, 48))}
for method in ("cgt", "dda"):
    h = jaxcgt.intersect(grid, o, d, method=method)
    out[method + "_t"], out[method + "_prim"] = np.asarray(h.t), np.asarray(h.prim)
np.savez(sys.argv[1], **out)
"""


def test_the_default_compiler_gives_the_suites_hits(tmp_path):
    """The suite runs with `jaxcgt.configure_fast_compile` (conftest: XLA:CPU's older
    emitters, its compiles about a third shorter), where users run XLA's defaults. Both
    give the reference's hits (their floats may differ in the last bits), and the same
    frame up to a few pixels a shadow or an edge decides differently."""
    assert FAST_COMPILE_FLAG in os.environ.get("XLA_FLAGS", "").split()
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    path = tmp_path / "default.npz"
    r = subprocess.run([sys.executable, "-c", _DEFAULT_COMPILER_RUN, str(path)], env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    theirs = np.load(path)
    anim = jaxcgt.builtin_animation("hand")
    frame = anim.frame(0.3)
    grid = jaxcgt.build_grid(frame.vertices, anim.scene.faces)
    o, d = frame.camera.rays(64, 48, 8)
    tris = np.asarray(frame.vertices)[np.asarray(anim.scene.faces)]
    for method in ("cgt", "dda"):
        ours = jaxcgt.intersect(grid, o, d, method=method)
        default = jaxcgt.Hits(t=theirs[method + "_t"], prim=theirs[method + "_prim"],
                              u=ours.u, v=ours.v)
        assert np.asarray(ours.hit).mean() > 0.1
        assert_hits_match(ours, tris, o, d, label=f"{method}, the suite's compiler")
        assert_hits_match(default, tris, o, d, label=f"{method}, XLA's defaults")
        assert_same_hits(ours, default, tris, o, d, label=method)
    img = np.asarray(jaxcgt.render_frame(anim.scene, frame, 64, 48))
    err = np.abs(img - theirs["img"]).max(axis=-1)
    assert np.mean(err > 1e-4) < 0.005 and err.mean() < 1e-3


def _cgroups(tmp_path, proc, files):
    """A fake ``/proc/self/cgroup`` (lines ``proc``) and cgroup tree (``{path: text}``)."""
    root = tmp_path / "cgroup"
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    (tmp_path / "self").write_text("".join(line + "\n" for line in proc))
    return dict(root=str(root), proc=str(tmp_path / "self"))


def test_a_cgroup_cpu_quota_is_read_from_the_cgroup_and_its_ancestors(tmp_path):
    from jaxcgt._src.runtime import cgroup_cpu_quota
    # v2: the tightest of the process's cgroup and its ancestors; "max" is no limit
    at = _cgroups(tmp_path / "v2", ["0::/user/app"],
                  {"user/cpu.max": "150000 100000", "user/app/cpu.max": "max 100000"})
    assert cgroup_cpu_quota(**at) == 1.5
    # in a cgroup namespace (a container) the process's path is "/": the root's file
    at = _cgroups(tmp_path / "ns", ["0::/"], {"cpu.max": "200000 100000"})
    assert cgroup_cpu_quota(**at) == 2.0
    # v1: the cpu controller's mount; a quota of -1 is no limit
    at = _cgroups(tmp_path / "v1", ["5:memory:/d", "4:cpu,cpuacct:/d"],
                  {"cpu,cpuacct/d/cpu.cfs_quota_us": "300000",
                   "cpu,cpuacct/d/cpu.cfs_period_us": "100000"})
    assert cgroup_cpu_quota(**at) == 3.0
    at = _cgroups(tmp_path / "none", ["4:cpu,cpuacct:/d", "0::/"],
                  {"cpu,cpuacct/d/cpu.cfs_quota_us": "-1",
                   "cpu,cpuacct/d/cpu.cfs_period_us": "100000", "cpu.max": "max 100000"})
    assert cgroup_cpu_quota(**at) is None
    # nothing to read (not Linux, no cgroup file system): no quota
    assert cgroup_cpu_quota(root=str(tmp_path / "no"), proc=str(tmp_path / "no")) is None


def test_usable_cores_are_the_affinity_capped_by_the_quota(monkeypatch):
    from jaxcgt._src import runtime
    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: set(range(64)))
    monkeypatch.setattr(runtime, "cgroup_cpu_quota", lambda: 1.5)
    assert jaxcgt.usable_cores() == 2          # a container's --cpus=1.5 on 64 cores
    monkeypatch.setattr(runtime, "cgroup_cpu_quota", lambda: None)
    assert jaxcgt.usable_cores() == 64
    monkeypatch.setattr(runtime, "cgroup_cpu_quota", lambda: 0.2)
    assert jaxcgt.usable_cores() == 1
    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: {3})
    monkeypatch.setattr(runtime, "cgroup_cpu_quota", lambda: 8.0)
    assert jaxcgt.usable_cores() == 1          # pinned to one core


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity here")
def test_host_devices_follow_the_cores_the_process_may_use():
    """Started on one core (``taskset``, a container's cpuset), a process asks for one XLA
    device, not one per core of the host."""
    r = _python("import os, jax, jaxcgt; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
                "print(jaxcgt.usable_cores(), jaxcgt.configure_host_devices(), "
                "jax.local_device_count())")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["1", "1", "1"]


@pytest.mark.parametrize("method, levels", [("cgt", 1), ("dda", 1), ("cgt", 2), ("dda", 2)])
def test_sharded_equals_single_device_bit_for_bit(method, levels):
    name = "marbles" if levels == 1 else "cluster"
    mesh = jaxcgt.builtin_scene(name)
    grid = jaxcgt.build_grid(mesh, levels=levels)
    o, d = jaxcgt.scene_camera(name, mesh).rays(72, 40, 8)
    one = jaxcgt.intersect(grid, o, d, method=method, devices=1)
    for tiles in TILES:
        many = jaxcgt.intersect(grid, o, d, method=method, tiles=tiles)
        for a, b in zip((one.t, one.prim, one.u, one.v), (many.t, many.prim, many.u, many.v)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    occ1 = jaxcgt.occluded(grid, o, d, method=method, devices=1, tmax=5.0)
    occ = jaxcgt.occluded(grid, o, d, method=method, tmax=5.0)
    np.testing.assert_array_equal(np.asarray(occ1), np.asarray(occ))


def test_hits_come_back_split_over_the_devices_in_ray_order():
    """Not copied to every device: what a user computes from them then runs on each
    device's rows once (copied, a notebook's `surface` of 1M hits took twice as long)."""
    if jax.local_device_count() < 2:
        pytest.skip("one device")
    anim = jaxcgt.builtin_animation("marbles")
    scene, frame = anim.scene, anim.frame(0.5)
    grid = jaxcgt.build_grid(frame.vertices, scene.faces)
    o, d = frame.camera.rays(64, 64, 8)                     # 4,096 rays: a bucket, no padding
    hits = jaxcgt.intersect(grid, o, d)
    for a in (hits.t, hits.prim, hits.u, hits.v):
        assert a.sharding.spec == jax.sharding.PartitionSpec("rays")
        assert len(a.sharding.device_set) == jax.local_device_count()
    surf = jaxcgt.surface(scene, frame.vertices, o, d, hits.prim)
    assert len(surf.position.sharding.device_set) == jax.local_device_count()
    here = jaxcgt.surface(scene, frame.vertices, o, d, np.asarray(hits.prim))
    assert np.asarray(surf.hit).any()
    for a, b in zip(jax.tree.leaves(surf), jax.tree.leaves(here)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_per_packet_stats_follow_their_packets():
    anim = jaxcgt.builtin_animation("hand")
    frame = anim.frame(0.0)
    grid = jaxcgt.build_grid(frame.vertices, anim.scene.faces)
    o, d = frame.camera.rays(56, 40, 8)                      # 35 packets: padding on 2 devices
    _, one = jaxcgt.intersect(grid, o, d, stats=True, devices=1)
    _, many = jaxcgt.intersect(grid, o, d, stats=True, tiles="interleaved")
    for name in jaxcgt.STAT_NAMES:
        np.testing.assert_array_equal(np.asarray(one[name]), np.asarray(many[name]))


def test_full_frame_on_two_devices_equals_one_device_bit_for_bit():
    anim = jaxcgt.builtin_animation("toys")
    frame = anim.frame(0.5)
    one = jaxcgt.render_frame(anim.scene, frame, 48, 40, devices=1)
    two = jaxcgt.render_frame(anim.scene, frame, 48, 40, devices=2, tiles="interleaved")
    np.testing.assert_array_equal(np.asarray(one), np.asarray(two))


def test_a_frame_made_in_device_order_gives_every_buffer_back_in_tile_order():
    """On several devices a frame's rays are made in the order the traversals deal their
    packets (no regrouping of rays across devices, `render._dealing`); every buffer still
    comes back in tile order, bit for bit as on one device (Hand's two lights: each
    light's occlusion too)."""
    anim = jaxcgt.builtin_animation("hand")
    frame = anim.frame(0.3)
    assert frame.lights.count == 2
    # the path under test: this frame is dealt on the suite's two host devices
    assert render._dealing(64 * 48, 64, device_mesh("all"), "interleaved") is not None
    one = jaxcgt.render_buffers(anim.scene, frame, 64, 48, devices=1)
    two = jaxcgt.render_buffers(anim.scene, frame, 64, 48, devices=2)
    assert np.asarray(two["occluded"]).any() and np.asarray(two["hit"]).any()
    for key in one:
        np.testing.assert_array_equal(np.asarray(one[key]), np.asarray(two[key]), key)


def test_arrays_committed_to_one_device_trace_and_render_as_uncommitted_ones():
    """Vertices, a frame or a scene put on one device (`jax.device_put(x, device)`, or a
    jitted function's output on such inputs) still trace over all devices, with the same
    results: a program over several devices used to refuse them ("incompatible
    devices")."""
    if jax.local_device_count() < 2:
        pytest.skip("one device")
    one = jax.local_devices()[1]
    anim = jaxcgt.builtin_animation("toys")
    scene, frame = anim.scene, anim.frame(0.5)
    v = np.asarray(frame.vertices)
    put = jax.device_put(v, one)
    o, d = frame.camera.rays(48, 40, 8)
    for method in ("cgt", "dda"):
        want = jaxcgt.intersect(jaxcgt.build_grid(v, scene.faces), o, d, method=method)
        got = jaxcgt.intersect(jaxcgt.build_grid(put, scene.faces), o, d, method=method)
        np.testing.assert_array_equal(np.asarray(want.prim), np.asarray(got.prim))
        np.testing.assert_array_equal(np.asarray(want.t), np.asarray(got.t))
    # 48x40: 30 packets, the pixel pass split over two devices; 40x40: 25, on one
    for w, h in ((48, 40), (40, 40)):
        want = np.asarray(jaxcgt.render_frame(scene, frame, w, h))
        for sc, fr in ((scene, jax.device_put(frame, one)),
                       (jax.device_put(scene, one), jax.device_put(frame, one))):
            np.testing.assert_array_equal(np.asarray(jaxcgt.render_frame(sc, fr, w, h)), want)
            np.testing.assert_array_equal(
                np.asarray(jaxcgt.render_buffers(sc, fr, w, h)["rgb"]), want)
    np.testing.assert_array_equal(
        np.asarray(jaxcgt.render(jaxcgt.Mesh(put, scene.faces), frame.camera, 48, 40)),
        np.asarray(jaxcgt.render(jaxcgt.Mesh(v, scene.faces), frame.camera, 48, 40)))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3000), st.integers(1, 70), st.sampled_from(TILES))
def test_tile_order_deals_every_packet_once_in_equal_shares(npk, ndev, tiles):
    order = tile_order(npk, ndev, tiles)
    per = -(-npk // ndev)
    assert sorted(order.tolist()) == list(range(per * ndev))
    if tiles == "interleaved":           # a device walks its own tiles in screen order
        assert np.all(np.diff(order.reshape(ndev, per), axis=1) > 0)


@pytest.mark.parametrize("ndev", [2, 16, 64])
def test_interleaved_tiles_balance_a_screen_with_a_busy_region(ndev):
    # 128 x 128 tiles (a 1024^2 frame of 8x8 packets); the bottom-left region costs 20x
    rows, cols = np.mgrid[:128, :128]
    cost = np.where((rows > 80) & (cols < 50), 20.0, 1.0) + (cols % 7 == 0)
    imbalance = {t: (lambda x: x.max() / x.mean())(device_loads(cost, ndev, t))
                 for t in TILES}
    assert imbalance["interleaved"] < 1.1
    assert imbalance["contiguous"] > 1.3
    assert imbalance["interleaved"] <= imbalance["strided"] + 1e-9


@pytest.mark.parametrize("bad", [0, -1, True, "two", 1.5])
def test_bad_device_counts_and_tile_assignments_are_refused(bad):
    mesh = jaxcgt.builtin_scene("icosphere")
    grid = jaxcgt.build_grid(mesh)
    o, d = jaxcgt.default_camera(mesh).rays(16, 16, 8)
    with pytest.raises(ValueError, match="devices"):
        jaxcgt.intersect(grid, o, d, devices=bad)
    with pytest.raises(ValueError, match="tiles"):
        jaxcgt.intersect(grid, o, d, tiles="diagonal", method="brute")
