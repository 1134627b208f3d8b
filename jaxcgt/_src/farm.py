"""Animation farm: frames spread over Dask workers, written atomically, resumable.

Why Dask (``pip install 'jaxcgt[farm]'``) rather than Ray: it is pure Python and small, its
`LocalCluster` runs the same code on one machine (what the tests do) as on a cluster
(``dask scheduler`` / ``dask worker``, or dask-jobqueue and dask-kubernetes for HPC and cloud
clusters), and its scheduler already re-runs the tasks of a worker that dies. Ray would bring
a ~70 MB wheel, its own daemons and object store to a job that only ships a frame index out
and a file name back.

Each worker keeps one `AnimationRenderer` per job, so it compiles once and then rebuilds its
grid from scratch every frame. A frame is written to a temporary file and hard-linked into
place, which succeeds for exactly one writer: a frame on disk is complete and written once,
even when a killed worker's task is re-run elsewhere. A run skips the frames already on disk,
so re-running an interrupted job renders only what is missing.
"""

from __future__ import annotations

import dataclasses
import os
import time
import uuid

from tqdm.auto import tqdm

from .animate import AnimationRenderer
from .animation import Animation
from .config import RenderConfig, resolve
from .runtime import DEVICE_COUNT_ENV, cache_environment, usable_cores
from .image import PNG_LEVEL, check_video_path, write_video
from .scenes import animation_by_name

__all__ = ["farm", "FarmReport", "local_cluster", "frame_path", "JOURNAL"]

#: one line ``frame pid seconds`` per frame written, appended by the worker that wrote it
JOURNAL = "farm-journal.txt"


def frame_path(frames_dir, k: int) -> str:
    """Where frame ``k`` goes (the same names as `jaxcgt.animate`'s ``frames_dir``)."""
    return os.path.join(os.fspath(frames_dir), f"frame_{k:04d}.png")


@dataclasses.dataclass
class FarmReport:
    """What one `farm` run did: frames it rendered, frames it found on disk, wall time
    (including cluster start-up and compilation), and ``timeline``: ``(frame, seconds since
    the start)`` as each rendered frame came back."""

    frames: int
    rendered: list
    skipped: list
    seconds: float
    workers: int
    frames_dir: str
    timeline: list = dataclasses.field(default_factory=list)

    @property
    def steady_frames_per_minute(self) -> float:
        """Throughput once every worker has finished its first (compiling) frame."""
        done = sorted(s for _, s in self.timeline)
        w = max(1, self.workers)
        if len(done) <= w:
            return 0.0
        return 60.0 * (len(done) - w) / max(done[-1] - done[w - 1], 1e-9)

    @property
    def frames_per_minute(self) -> float:
        return 60.0 * len(self.rendered) / self.seconds if self.seconds > 0 else 0.0


@dataclasses.dataclass(frozen=True)
class _Job:
    token: str
    frames_dir: str
    width: int
    height: int
    options: tuple          # AnimationRenderer keyword arguments, sorted items
    clip: object = None     # a glTF scene's animation (name or index) when scene is a name


_RENDERERS: dict = {}      # per worker process: job token -> AnimationRenderer


def _renderer(job: _Job, scene):
    r = _RENDERERS.get(job.token)
    if r is None:
        anim = animation_by_name(scene, job.clip) if isinstance(scene, str) else scene
        r = AnimationRenderer(anim, job.width, job.height, **dict(job.options))
        _RENDERERS.clear()                     # one job at a time per worker
        _RENDERERS[job.token] = r
    return r


def _write_once(path: str, image) -> bool:
    """Write a PNG to ``path`` unless it exists; True if this call wrote it."""
    from PIL import Image

    d, name = os.path.split(path)
    tmp = os.path.join(d, f".{name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as f:
            Image.fromarray(image).save(f, format="PNG", compress_level=PNG_LEVEL)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)                 # atomic, and fails if the frame exists
            return True
        except FileExistsError:
            return False
        except OSError:                        # a file system without hard links
            if os.path.exists(path):
                return False
            os.replace(tmp, path)
            return True
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _render_task(job: _Job, scene, k: int, t: float):
    """Render and write frame ``k`` (at time ``t``) on a worker; ``(k, wrote, seconds)``."""
    path = frame_path(job.frames_dir, k)
    if os.path.exists(path):
        return k, False, 0.0
    start = time.perf_counter()
    # the sRGB bytes come out of the frame's last program (a frame that outgrew its bucket
    # is rendered again with a grown one)
    img, _ = _renderer(job, scene).submit(t, encode=True, host_checks=True).result()
    wrote = _write_once(path, img)
    secs = time.perf_counter() - start
    if wrote:
        fd = os.open(os.path.join(job.frames_dir, JOURNAL),
                     os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, f"{k} {os.getpid()} {secs:.3f}\n".encode())
        finally:
            os.close(fd)
    return k, wrote, secs


def _scene_task(anim):
    """The animation as a task's result: Dask recomputes a lost result from its task (the
    animation is in it), where scattered data that a killed worker held is lost for good
    (the active memory manager keeps one replica of it)."""
    return anim


def _pin_worker(dask_worker):
    """Pin a local worker's threads to one core (by its name: 0, 1, ...)."""
    cores = sorted(os.sched_getaffinity(0))
    core = cores[int(dask_worker.name) % len(cores)]
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {core})
        except OSError:
            pass
    return core


def local_cluster(workers: int = 2, devices_per_worker: int = 1):
    """A Dask `LocalCluster` of ``workers`` single-threaded processes, each with
    ``devices_per_worker`` XLA host devices (and no dashboard)."""
    try:
        from distributed import LocalCluster
    except ImportError as err:
        raise ImportError("the farm needs Dask: pip install 'jaxcgt[farm]'") from err
    env = {DEVICE_COUNT_ENV: str(int(devices_per_worker)),    # read when JAX starts there
           **cache_environment()}                              # workers share the cache
    return LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                        dashboard_address=None, env=env)


def farm(scene, frames_dir, *, frames: int | None = None, width: int = 256,
         height: int = 256, config: RenderConfig | None = None, mode: str | None = None,
         method: str | None = None, packet_size: int | None = None, workers: int = 2,
         devices_per_worker: int = 1, scheduler=None,
         pin: bool | None = None, output=None,
         fps: float | None = None, progress: bool = True, clip=None,
         **renderer_kw) -> FarmReport:
    """Render ``frames`` frames of ``scene`` on Dask workers into ``frames_dir``.

    Args:
      scene: a name `jaxcgt.cli` knows (a built-in or shared scene, an ``.npz`` or mesh
        path: each worker builds it itself) or an `Animation` (sent to each worker once).
      clip: which animation of a named glTF file (name or index; default: its first).
      config, mode, method, packet_size: as in `jaxcgt.render_frame` (``renderer_kw``
        go to each worker's `AnimationRenderer`).
      scheduler: None for a `local_cluster` of ``workers`` processes; a Dask scheduler
        address (``"tcp://host:8786"``, workers must share ``frames_dir``) or a
        ``distributed.Client``.
      devices_per_worker: XLA host devices of each local worker (its frames' tiles are
        sharded over them).
      pin: pin each local worker to its own core (default: when there is one device per
        worker and the workers fit the cores).
      output: also assemble ``frame_*.png`` into a ``.gif`` / ``.mp4``.
    Returns:
      a `FarmReport`. Frames already in ``frames_dir`` are skipped; a frame whose worker
      dies is re-run on another one, and is written exactly once. A frame that kills
      workers repeatedly fails the run (Dask's ``allowed-failures``); what was written
      stays, and a re-run renders the rest.
    """
    try:
        from distributed import Client, as_completed
    except ImportError as err:
        raise ImportError("the farm needs Dask: pip install 'jaxcgt[farm]'") from err
    if isinstance(scene, str):
        anim = animation_by_name(scene, clip)
    elif isinstance(scene, Animation):
        anim = scene
    else:
        raise TypeError(f"scene must be a name or a jaxcgt.Animation, got {type(scene)}")
    if scheduler is None and int(workers) < 1:
        raise ValueError(f"workers must be positive, got {workers}")
    check_video_path(output)
    times = [float(t) for t in anim.times(frames)]
    frames_dir = os.path.abspath(os.fspath(frames_dir))
    os.makedirs(frames_dir, exist_ok=True)
    config = resolve(RenderConfig, config, mode=mode, method=method, packet_size=packet_size)
    options = dict(config=config, **renderer_kw)
    job = _Job(token=uuid.uuid4().hex, frames_dir=frames_dir, width=int(width),
               height=int(height), options=tuple(sorted(options.items())), clip=clip)
    todo = [k for k in range(len(times)) if not os.path.exists(frame_path(frames_dir, k))]
    skipped = sorted(set(range(len(times))) - set(todo))
    start = time.perf_counter()
    timeline = []
    cluster = client = None
    nworkers = int(workers)
    try:
        if todo:
            if isinstance(scheduler, Client):
                client = scheduler
            else:
                if scheduler is None:
                    cluster = local_cluster(workers, devices_per_worker)
                client = Client(cluster if cluster is not None else scheduler)
                fits = devices_per_worker == 1 and workers <= usable_cores()
                if cluster is not None and (pin if pin is not None else fits):
                    client.run(_pin_worker)
            nworkers = len(client.scheduler_info().get("workers", {})) or nworkers
            payload = scene if isinstance(scene, str) else client.submit(
                _scene_task, anim, pure=False, key=f"jaxcgt-scene-{job.token}")
            futures = [client.submit(_render_task, job, payload, k, times[k], pure=False,
                                     key=f"jaxcgt-frame-{job.token}-{k}") for k in todo]
            with tqdm(total=len(todo), desc=f"farm {anim.name}", unit="frame",
                      disable=not progress) as bar:
                for fut in as_completed(futures):
                    k, wrote, _ = fut.result()
                    if wrote:
                        timeline.append((k, time.perf_counter() - start))
                    bar.update()
    finally:
        if client is not None and client is not scheduler:
            client.close()
        if cluster is not None:
            cluster.close()
    # what this run did: every frame it found missing and leaves on disk (a worker killed
    # after writing its frame wrote it for this run, though the retry found it there)
    rendered = [k for k in todo if os.path.exists(frame_path(frames_dir, k))]
    for name in os.listdir(frames_dir):        # what killed workers left half-written
        if name.startswith(".frame_") and name.endswith(".tmp"):
            try:
                os.unlink(os.path.join(frames_dir, name))
            except FileNotFoundError:
                pass
    report = FarmReport(frames=len(times), rendered=sorted(rendered), skipped=sorted(skipped),
                        seconds=time.perf_counter() - start,
                        workers=nworkers, frames_dir=frames_dir, timeline=timeline)
    if output is not None:
        import imageio.v2 as imageio

        write_video(output, [imageio.imread(frame_path(frames_dir, k))
                             for k in range(len(times))], float(fps or anim.fps))
    return report
