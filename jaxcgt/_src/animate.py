"""Rendering animations: per-frame rebuild with one compiled pipeline, timing, video files.

Every frame rebuilds the grid from scratch (the paper's point: no refit). The structure
(uniform or two-level) and its resolution are fixed from the first frame and the buckets
only grow, so frames 2..N reuse the compiled build, traversals and shading even when the
reference count changes between frames (a grown bucket compiles once more, and never drops
a triangle).

`AnimationRenderer.render` checks a frame on the host and times it stage by stage.
`AnimationRenderer.submit` renders a frame reading nothing back: its checks (vertex
values, camera, lights, the reference bucket) run on the device and come back with its
image in one transfer (`animate` renders every frame so, and writes each on a thread
while the next renders).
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
from .image import FrameWriter, check_video_path, no_nan, to_uint8
from .numerics import next_pow2
from .runtime import relieve_memory_maps
from .render import check_frame, check_image_size, render_tiled

__all__ = ["AnimationRenderer", "animate", "FrameTiming", "PendingFrame"]


@dataclasses.dataclass
class FrameTiming:
    """Seconds spent on one frame, by stage; ``refs`` references, ``capacity`` bucket.

    ``motion``: evaluating the frame's vertices, camera and lights (a glTF scene's
    skinning); ``total`` includes it. ``submitted``: rendered by
    `AnimationRenderer.submit` (checked on the device, read back once)."""

    time: float
    build: float
    primary: float
    shade: float
    shadows: float
    total: float
    refs: int
    capacity: int
    motion: float = 0.0
    submitted: bool = False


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
        first = build_checked(np.asarray(animation.vertices_at(0.0)), animation.scene.faces,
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
        """``(image (H, W, 3), FrameTiming)`` of the frame at time ``t``, checked on the
        host (a bucket the frame outgrows is grown before it is used)."""
        img, _, grid, timings, start = self._frame(t, host_checks=True, deferred=False)
        return img, self._timing(t, timings, start, grid.num_refs, submitted=False)

    def submit(self, t, encode: bool = False, host_checks: bool = False) -> "PendingFrame":
        """Render the frame at time ``t`` on the device and read nothing back (no reference
        count, no value checks on the host: they run on the device and come back with
        the image, `PendingFrame.result`). ``encode``: the image comes back as sRGB
        ``uint8`` bytes, encoded on the device. ``host_checks``: also check the frame's
        values on the host first, with `render`'s messages (`animate` does for frame 1).

        Stages are waited for one by one (a wait, not a transfer) and timed, as in
        `render`: dispatched all at once, XLA:CPU's two host devices deadlocked in a
        frame's collectives (5 runs of 9 at 1024x1024, BENCHMARKS.md)."""
        img, code, grid, timings, start = self._frame(t, host_checks, deferred=True,
                                                      image="srgb" if encode else "float")
        nan = None
        if encode:
            img, nan = img
        return PendingFrame(self, float(t), img, code, grid.num_refs, nan, start, timings)

    def _frame(self, t, host_checks, deferred, image="float"):
        """The frame at ``t`` built and rendered stage by stage: ``(image, code, grid,
        timings, start)``; ``code`` is the on-device result code when ``deferred`` (the
        build then reads nothing back and the buckets stay), else None. ``image`` as in
        `render_tiled` (``"srgb"``: the image is ``(bytes, NaN pixel count)``)."""
        relieve_memory_maps()
        start = time.perf_counter()
        scene, frame = self.animation.scene, self.animation.frame(t)
        jax.block_until_ready(frame.vertices)
        timings = {"motion": time.perf_counter() - start}
        check_frame(scene, frame, self.width, self.height, self.config.mode,
                    values=host_checks)
        grid = build_checked(frame.vertices, scene.faces, tighten=self.tighten,
                             deferred=deferred, **self.buckets)
        if not deferred:
            grown = grid_buckets(grid)                           # buckets only grow
            self.buckets = {k: max(v, grown[k]) if k.endswith("capacity") else v
                            for k, v in self.buckets.items()}
        jax.block_until_ready(grid)
        timings["build"] = time.perf_counter() - start - timings["motion"]
        img, *_, code, _ = render_tiled(scene, frame, self.width, self.height, self.config,
                                        grid, timings,
                                        errors="return" if deferred else "raise",
                                        records=False, distance=False, image=image)
        return img, code, grid, timings, start

    def _timing(self, t, timings, start, refs, submitted):
        return FrameTiming(time=float(t), build=timings["build"],
                           primary=timings.get("primary", 0.0),
                           shade=timings.get("shade", 0.0),
                           shadows=timings.get("shadows", 0.0),
                           total=time.perf_counter() - start, refs=int(refs),
                           capacity=self.capacity, motion=timings["motion"],
                           submitted=submitted)


@dataclasses.dataclass
class PendingFrame:
    """A frame `AnimationRenderer.submit` rendered; `result` reads it back."""

    renderer: AnimationRenderer
    time: float
    image: jax.Array
    code: jax.Array
    refs: jax.Array
    nan: jax.Array | None
    start: float
    timings: dict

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
        return img, r._timing(self.time, self.timings, self.start, refs, submitted=True)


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
      list of `FrameTiming`, one per frame (the first includes compilation), from
      `AnimationRenderer.submit`: each frame is read back once.
    """
    check_video_path(output)                           # before any work
    r = AnimationRenderer(animation, width, height, **renderer_kw)
    times = animation.times(frames)
    fps = float(fps or animation.fps)
    stats = []
    # the first frame compiles: it is shown apart, and left out of the bar's rate and ETA
    bar = tqdm(total=1, desc=f"{animation.name}: compiling frame 1", unit="frame",
               disable=not progress)
    # every frame is read back once, its bytes encoded (sRGB on the device) and written on
    # a thread while the next frame renders; the first is also checked on the host, and
    # compiles everything the others run
    with FrameWriter(output, fps, frames_dir) as writer:
        for k, t in enumerate(times):
            img, timing = r.submit(t, encode=True, host_checks=(k == 0)).result()
            stats.append(timing)
            writer.add(k, img)
            bar.update(1)
            if k == 0:
                bar.reset(total=len(times) - 1)
                bar.set_description(f"{animation.name} (frame 1: {timing.total:.1f} s)")
    bar.close()
    return stats
