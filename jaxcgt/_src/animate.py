"""Rendering animations: per-frame rebuild with one compiled pipeline, timing, video files.

Every frame rebuilds the grid from scratch (the paper's point: no refit). The structure
(uniform or two-level) and its resolution are fixed from the first frame and the buckets
only grow, so frames 2..N reuse the compiled build, traversals and shading even when the
reference count changes between frames (a grown bucket compiles once more, and never drops
a triangle).

`AnimationRenderer.render` times a frame stage by stage (each stage waits for the
device). `AnimationRenderer.submit` dispatches a frame without reading anything back: its
checks (vertex values, camera, lights, the reference bucket) run on the device and come
back with its image, so `animate` renders frame k+1 while frame k's bytes travel to the
writer.
"""

from __future__ import annotations

import dataclasses
import time

from tqdm.auto import tqdm

import jax
import numpy as np

from .animation import Animation
from .config import RenderConfig, resolve
from .build import build_checked, grid_buckets
from .errors import ResultCode, describe
from .image import FrameWriter, check_video_path, encode_srgb, no_nan, to_uint8
from .numerics import next_pow2
from .camera import untile
from .render import check_frame, check_image_size, render_tiled

__all__ = ["AnimationRenderer", "animate", "FrameTiming", "PendingFrame"]


@dataclasses.dataclass
class FrameTiming:
    """Seconds spent on one frame, by stage; ``refs`` references, ``capacity`` bucket.

    ``motion``: evaluating the frame's vertices, camera and lights (a glTF scene's
    skinning); ``total`` includes it. A frame from `AnimationRenderer.submit`
    (``pipelined``) has no stage times (0): its ``total`` runs from its submission to its
    image on the host, overlapping the frames around it."""

    time: float
    build: float
    primary: float
    shade: float
    shadows: float
    total: float
    refs: int
    capacity: int
    motion: float = 0.0
    pipelined: bool = False


class AnimationRenderer:
    """Renders frames of one `Animation` with static grid resolution and a growing bucket.

    ``config`` (a `RenderConfig`) and the options ``mode``, ``method``, ``packet_size``,
    ``shadows``, ``devices``, ``tiles`` are as in `jaxcgt.render_frame`;
    ``cells_per_triangle`` sets the resolution and ``levels`` the structure (as in
    `jaxcgt.build_grid`, from the first frame);
    ``headroom`` pads the first bucket so that later frames rarely need a bigger one.
    """

    def __init__(self, animation: Animation, width: int, height: int, *,
                 config: RenderConfig | None = None, mode: str | None = None,
                 method: str | None = None, packet_size: int | None = None,
                 shadows: bool | None = None, devices=None, tiles: str | None = None,
                 cells_per_triangle: float = 4.0, headroom: float = 1.25, resolution=None,
                 tighten: bool = False, levels=None):
        if not isinstance(animation, Animation):
            raise TypeError(f"expected a jaxcgt.Animation, got {type(animation)}")
        self.animation = animation
        self.config = resolve(RenderConfig, config, mode=mode, method=method,
                              packet_size=packet_size, shadows=shadows, devices=devices,
                              tiles=tiles)
        self.width, self.height = check_image_size(width, height, self.config.mode)
        self.tighten = tighten
        # the structure, resolution and buckets come from the first frame (its own build),
        # the buckets padded by ``headroom`` and rounded up to a power of two (not a quarter
        # octave as a single build's: a character's references vary over its frames, and a
        # bucket that grows mid-animation costs a compilation)
        first = build_checked(np.asarray(animation.vertices(0.0)), animation.scene.faces,
                              levels=levels, resolution=resolution,
                              cells_per_triangle=cells_per_triangle, tighten=tighten)
        self.buckets = {k: (next_pow2(max(1024, int(v * headroom))) if k.endswith("capacity")
                            else v) for k, v in grid_buckets(first).items()}

    @property
    def resolution(self):
        return self.buckets["resolution"]

    @property
    def capacity(self):
        return self.buckets["capacity"]

    @property
    def devices(self):
        return self.config.devices

    def render(self, t):
        """``(image (H, W, 3), FrameTiming)`` of the frame at time ``t``."""
        start = time.perf_counter()
        scene, frame = self.animation.scene, self.animation.frame(t)
        jax.block_until_ready(frame.vertices)
        timings = {"motion": time.perf_counter() - start}
        check_frame(scene, frame, self.width, self.height, self.config.mode)   # once
        grid = build_checked(frame.vertices, scene.faces, tighten=self.tighten,
                             **self.buckets)
        grown = grid_buckets(grid)                               # buckets only grow
        self.buckets = {k: max(v, grown[k]) if k.endswith("capacity") else v
                        for k, v in self.buckets.items()}
        jax.block_until_ready(grid)
        timings["build"] = time.perf_counter() - start - timings["motion"]
        rgb = render_tiled(scene, frame, self.width, self.height, self.config, grid,
                           timings)[0]
        img = untile(rgb, self.width, self.height, self.config.packet_size)
        total = time.perf_counter() - start
        return img, FrameTiming(time=float(t), build=timings["build"],
                                primary=timings.get("primary", 0.0),
                                shade=timings.get("shade", 0.0),
                                shadows=timings.get("shadows", 0.0), total=total,
                                refs=int(grid.num_refs), capacity=grid.capacity,
                                motion=timings["motion"])


    def submit(self, t, encode: bool = False) -> "PendingFrame":
        """Dispatch the frame at time ``t`` and return at once: nothing is read back from
        the device (no reference count, no value checks on the host; they run on the
        device and come back with the image). Call it after a first `render` (which
        compiles, and checks the first frame on the host). ``encode``: the image comes
        back as sRGB ``uint8`` bytes, encoded on the device."""
        start = time.perf_counter()
        scene, frame = self.animation.scene, self.animation.frame(t)
        check_frame(scene, frame, self.width, self.height, self.config.mode, values=False)
        grid = build_checked(frame.vertices, scene.faces, tighten=self.tighten,
                             deferred=True, **self.buckets)
        rgb, *_, code, _ = render_tiled(scene, frame, self.width, self.height, self.config,
                                        grid, errors="return")
        img = untile(rgb, self.width, self.height, self.config.packet_size)
        nan = None
        if encode:
            img, nan = encode_srgb(img)
        return PendingFrame(self, float(t), img, code, grid.num_refs, nan, start)


@dataclasses.dataclass
class PendingFrame:
    """A frame `AnimationRenderer.submit` dispatched; `result` waits for it."""

    renderer: AnimationRenderer
    time: float
    image: jax.Array
    code: jax.Array
    refs: jax.Array
    nan: jax.Array | None
    start: float

    def result(self):
        """``(image, FrameTiming)``, the image a NumPy array (one transfer: image, result
        code and reference count together). A frame whose references outgrew the bucket
        is rendered again by `AnimationRenderer.render` (which grows it): never a
        truncated grid's picture. Bad frame values raise ValueError."""
        img, code, refs, nan = jax.device_get((self.image, self.code, self.refs, self.nan))
        code = int(code)
        r = self.renderer
        if code == ResultCode.GRID_OVERFLOW:
            img, timing = r.render(self.time)
            return (to_uint8(img) if self.nan is not None else np.asarray(img)), timing
        if code:
            raise ValueError(f"frame at t={self.time}: {describe(code)}")
        if nan is not None:
            no_nan(int(nan))
        return img, FrameTiming(time=self.time, build=0.0, primary=0.0, shade=0.0,
                                shadows=0.0, total=time.perf_counter() - self.start,
                                refs=int(refs), capacity=r.capacity, pipelined=True)


def animate(animation: Animation, output=None, *, frames: int | None = None, width: int = 256,
            height: int = 256, fps: float | None = None, frames_dir=None,
            progress: bool = True, **renderer_kw):
    """Render ``frames`` frames of ``animation`` and write them.

    Args:
      renderer_kw: ``config``, ``mode``, ``method``, ``packet_size``, ... as in
        `AnimationRenderer`.
      output: ``.gif`` or ``.mp4`` (MP4 needs the ``video`` extra: imageio-ffmpeg) or None.
      frames_dir: also write ``frame_0000.png``, ... there.
      fps: playback rate (default: the animation's).
    Returns:
      list of `FrameTiming`, one per frame: the first rendered stage by stage (it includes
      compilation), the others pipelined (`AnimationRenderer.submit`: frame k+1 renders
      while frame k is written; their ``total`` is the frame interval).
    """
    check_video_path(output)                           # before any work
    r = AnimationRenderer(animation, width, height, **renderer_kw)
    times = animation.times(frames)
    fps = float(fps or animation.fps)
    stats = []
    # the first frame compiles: it is shown apart, and left out of the bar's rate and ETA
    bar = tqdm(total=1, desc=f"{animation.name}: compiling frame 1", unit="frame",
               disable=not progress)
    # the first frame is rendered stage by stage (it compiles, and is checked on the
    # host); each later one is submitted before the previous one's bytes are fetched, so
    # the device renders frame k+1 while frame k is encoded (sRGB on the device) and
    # written on a thread
    with FrameWriter(output, fps, frames_dir) as writer:
        img, timing = r.render(times[0])
        stats.append(timing)
        writer.add(0, to_uint8(img))
        bar.update(1)
        bar.reset(total=len(times) - 1)
        bar.set_description(f"{animation.name} (frame 1: {timing.total:.1f} s)")
        pending, last = [], [time.perf_counter()]
        for k, t in enumerate(times[1:], 1):
            try:
                pending.append((k, r.submit(t, encode=True)))
            except BaseException:                   # the frames rendered are still written
                for item in pending:
                    _finish(*item, writer, stats, bar, last)
                raise
            if len(pending) > 1:
                _finish(*pending.pop(0), writer, stats, bar, last)
        for item in pending:
            _finish(*item, writer, stats, bar, last)
    bar.close()
    return stats


def _finish(k, frame, writer, stats, bar, last):
    img, timing = frame.result()
    now = time.perf_counter()
    if timing.pipelined:                         # the frame interval (frames overlap)
        timing = dataclasses.replace(timing, total=now - last[0])
    last[0] = now
    stats.append(timing)
    writer.add(k, img)
    bar.update(1)
