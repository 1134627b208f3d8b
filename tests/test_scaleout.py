"""Scale-out: one frame over many processes, an animation over many farm workers (loopback)."""

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from PIL import Image

import jaxcgt
from jaxcgt._src.devices import pixel_plan
from jaxcgt._src.farm import JOURNAL, farm, frame_path, local_cluster
from jaxcgt._src.image import to_uint8
from jaxcgt._src.runtime import FAST_COMPILE_FLAG
from conftest import shared_scene


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    """This process's environment without its device count: a child asks for its own. It
    keeps the suite's compiler flag (`configure_fast_compile`): the children's images are
    compared bit for bit with this process's."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "JAXCGT_HOST_DEVICES")}
    if FAST_COMPILE_FLAG in os.environ.get("XLA_FLAGS", "").split():
        env["XLA_FLAGS"] = FAST_COMPILE_FLAG
    return env


def _reap(procs):
    for p in procs:
        p.kill()
        p.wait()                                # none outlives its test


_LATE_PEER = """
import sys, time
import numpy as np
import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import jaxcgt

port, rank = sys.argv[1], int(sys.argv[2])
jaxcgt.distributed.initialize(f"127.0.0.1:{port}", 2, rank, local_devices=1)
mesh = Mesh(np.array(jax.devices()), ("d",))    # both backends up (they start together)
if rank == 1:
    time.sleep(40)                # past the 30 s XLA:CPU waits while it makes a communicator
x = jax.make_array_from_callback((2,), NamedSharding(mesh, P("d")),
                                 lambda i: np.full(1, rank + 1.0, np.float32))
total = jax.jit(jax.shard_map(lambda v: jax.lax.psum(v, "d"), mesh=mesh, in_specs=P("d"),
                              out_specs=P()))(x)
print("sum", float(total.addressable_data(0)[0]))
jaxcgt.distributed.shutdown()
"""


def test_a_process_that_reaches_its_first_collective_late_is_waited_for():
    # One process compiling a frame's programs 30 s longer than its peer (a loaded machine)
    # used to fail the peer's first collective and leave it hung until the shutdown timeout.
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-c", _LATE_PEER, str(port), str(i)], env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    try:
        logs = [p.communicate(timeout=150)[0] for p in procs]
    finally:
        _reap(procs)
    assert [p.returncode for p in procs] == [0, 0], logs
    assert all("sum 3.0" in log for log in logs), logs


def test_two_processes_render_one_frame_together(tmp_path):
    port = _free_port()
    cmd = [sys.executable, "-m", "jaxcgt.cli", "render", "toys", "--width", "64", "--height",
           "48", "--devices", "1", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    procs = [subprocess.Popen(cmd + ["--process-id", str(i), "-o", str(tmp_path / f"{i}.npy")],
                              env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for i in range(2)]
    try:
        logs = [p.communicate(timeout=240)[0] for p in procs]
    finally:                                  # a failed peer would leave the other waiting
        _reap(procs)
    assert [p.returncode for p in procs] == [0, 0], logs
    assert "2 devices in 2 processes" in logs[0]
    assert not (tmp_path / "1.npy").exists()                  # only the leader writes
    together = np.load(tmp_path / "0.npy")
    anim = jaxcgt.builtin_animation("toys")
    alone, _ = jaxcgt.AnimationRenderer(anim, 64, 48, devices=1).render(0.0)
    np.testing.assert_array_equal(together, np.asarray(alone))


@pytest.mark.parametrize("ndev, width, height", [
    (3, 56, 40),     # 35 packets: padded; 35 shading chunks: not divisible, one device shades
    (4, 64, 48),     # 48 packets; 24 shading chunks, 6 per device
])
def test_odd_and_even_forced_host_device_counts_give_the_same_image(tmp_path, ndev, width,
                                                                     height):
    out = tmp_path / "img.npy"
    run = subprocess.run([sys.executable, "-m", "jaxcgt.cli", "render", "toys", "--width",
                          str(width), "--height", str(height), "--devices", str(ndev), "-o",
                          str(out)], env=_env(), capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"on {ndev} device(s)" in run.stdout
    chunk, _ = pixel_plan(width * height, None)
    assert ((width * height // chunk) % ndev == 0) == (ndev == 4)
    anim = jaxcgt.builtin_animation("toys")
    alone, _ = jaxcgt.AnimationRenderer(anim, width, height, devices=1).render(0.0)
    np.testing.assert_array_equal(np.load(out), np.asarray(alone))


def test_cli_devices_flag_never_changes_the_image(tmp_path):
    from jaxcgt.cli import main

    for n in (1, 2):
        main(["render", "toys", "--width", "40", "--height", "32", "--mode", "raycast",
              "--devices", str(n), "-o", str(tmp_path / f"{n}.npy")])
    np.testing.assert_array_equal(np.load(tmp_path / "1.npy"), np.load(tmp_path / "2.npy"))
    for n in (1, 2):
        main(["animate", "toys", "--width", "24", "--height", "16", "--mode", "raycast",
              "--frames", "2", "--quiet", "--devices", str(n), "--frames-dir",
              str(tmp_path / f"a{n}"), "-o", str(tmp_path / f"a{n}.gif")])
    for k in range(2):
        one, two = (np.asarray(Image.open(tmp_path / f"a{n}" / f"frame_{k:04d}.png"))
                    for n in (1, 2))
        np.testing.assert_array_equal(one, two)


def _journal(d):
    with open(os.path.join(d, JOURNAL)) as f:
        return [int(line.split()[0]) for line in f]


def test_farm_survives_a_killed_worker_writes_each_frame_once_and_resumes(tmp_path):
    anim = jaxcgt.builtin_animation("marbles")
    vertices = anim.vertices
    frames_dir, gate = tmp_path / "frames", tmp_path / "gate"
    gate.mkdir()
    hold = gate / "hold"

    def held_vertices(t):
        # host motion (float(t) cannot be traced, so this runs on every frame, not once):
        # once a frame is on disk (a worker has compiled), a frame's motion waits while
        # ``hold`` exists and leaves its worker's pid: the test kills a worker mid-frame
        t = float(t)
        if hold.exists() and any(frames_dir.glob("frame_*.png")):
            (gate / f"inside.{os.getpid()}").touch()
            deadline = time.time() + 120
            while hold.exists() and time.time() < deadline:
                time.sleep(0.01)
        return vertices(t)
    slow = dataclasses.replace(anim, vertices=held_vertices)
    frames, size = 10, dict(width=48, height=40, mode="raycast")
    cluster = local_cluster(2)
    from distributed import Client
    client = Client(cluster)
    try:
        pids = client.run(os.getpid)
        out = []
        hold.touch()
        run = threading.Thread(target=lambda: out.append(
            farm(slow, frames_dir, frames=frames, scheduler=client, progress=False, **size)))
        run.start()
        deadline = time.time() + 180
        inside = []
        while not inside and time.time() < deadline:
            inside = [int(p.name.split(".")[1]) for p in gate.glob("inside.*")]
            time.sleep(0.01)
        busy = [w for w, pid in pids.items() if pid in inside]
        assert busy, "no worker was held in a frame after the first one"
        # mid-frame, the held worker and every other that holds the scene (Dask's memory
        # manager may leave one copy, on either): the farm must get it back, not lose it
        holders = {w for key, ws in client.who_has().items()
                   if not key.startswith("jaxcgt-frame") for w in ws}
        for w in [busy[0]] + sorted(holders - {busy[0]}):
            os.kill(pids[w], signal.SIGKILL)
        hold.unlink()
        run.join(timeout=300)
        assert not run.is_alive() and out, "the farm did not finish"
        report = out[0]
        # this run rendered every frame: the killed worker's too, if it had written it
        assert report.rendered == list(range(frames)) and report.skipped == []
        # every frame is on disk, written exactly once, and equals a one-process render
        names = sorted(f for f in os.listdir(frames_dir) if f.endswith(".png"))
        assert names == [f"frame_{k:04d}.png" for k in range(frames)]
        assert not [f for f in os.listdir(frames_dir) if f.endswith(".tmp")]
        assert sorted(_journal(frames_dir)) == list(range(frames))
        ref = jaxcgt.AnimationRenderer(anim, devices=1, **size)
        for k, t in enumerate(anim.times(frames)):
            img, _ = ref.render(t)
            np.testing.assert_array_equal(np.asarray(Image.open(frame_path(frames_dir, k))),
                                          to_uint8(img))
        # a re-run renders nothing; after losing two frames it renders exactly those
        stamp = {k: os.stat(frame_path(frames_dir, k)).st_mtime_ns for k in range(frames)}
        again = farm(slow, frames_dir, frames=frames, scheduler=client, progress=False, **size)
        assert again.rendered == [] and again.skipped == list(range(frames))
        assert stamp == {k: os.stat(frame_path(frames_dir, k)).st_mtime_ns
                         for k in range(frames)}
        for k in (3, 7):
            os.unlink(frame_path(frames_dir, k))
        resumed = farm(slow, frames_dir, frames=frames, scheduler=client, progress=False, **size)
        assert resumed.rendered == [3, 7]
        assert sorted(_journal(frames_dir)) == sorted(list(range(frames)) + [3, 7])
    finally:
        client.close()
        cluster.close()


def test_farm_rejects_what_it_cannot_render(tmp_path):
    with pytest.raises(TypeError, match="Animation"):
        farm(object(), tmp_path)
    with pytest.raises(ValueError, match="built-in"):
        farm("no-such-scene", tmp_path)
    with pytest.raises(ValueError, match="workers"):
        farm("marbles", tmp_path, workers=0)
    with pytest.raises(ValueError, match="gif"):
        farm("marbles", tmp_path, output=tmp_path / "x.avi")


def test_farm_checks_the_video_writer_before_rendering(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)      # not installed
    with pytest.raises(ImportError, match="imageio-ffmpeg"):
        farm("marbles", tmp_path / "frames", frames=2, output=tmp_path / "out.mp4")
    assert not (tmp_path / "frames").exists()                       # nothing was rendered
    with pytest.raises(ImportError, match="imageio-ffmpeg"):
        jaxcgt.animate(jaxcgt.builtin_animation("marbles"), tmp_path / "a.mp4", frames=2)


def test_farm_command_line_renders_and_assembles_a_gif(tmp_path, capsys):
    from jaxcgt.cli import main

    args = ["farm", "marbles", "--frames-dir", str(tmp_path / "f"), "--workers", "1",
            "--frames", "3", "--width", "24", "--height", "16", "--mode", "raycast", "--quiet",
            "-o", str(tmp_path / "m.gif")]
    main(args)
    assert "rendered 3, already there 0" in capsys.readouterr().out
    assert (tmp_path / "m.gif").stat().st_size > 0
    main(args[:-2])
    assert "rendered 0, already there 3" in capsys.readouterr().out


def test_farm_workers_play_the_chosen_clip_of_a_glb(tmp_path):
    path = shared_scene("gltf_fox", "Fox.glb")
    report = farm(path, tmp_path / "f", frames=2, width=24, height=16, mode="raycast",
                  workers=1, clip="Walk", progress=False)
    assert sorted(report.rendered) == [0, 1]
    anim = jaxcgt.load_animation(path, clip="Walk")
    r = jaxcgt.AnimationRenderer(anim, 24, 16, mode="raycast")
    for k, t in enumerate(anim.times(2)):
        with Image.open(tmp_path / "f" / f"frame_{k:04d}.png") as im:
            np.testing.assert_array_equal(np.asarray(im), to_uint8(r.render(t)[0]))
    with pytest.raises(ValueError, match="no animation named 'Wakl'"):
        farm(path, tmp_path / "g", frames=1, clip="Wakl")
