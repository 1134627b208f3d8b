"""Rendering animations: per-frame rebuild with one compiled pipeline, timing, video files.

Every frame rebuilds the grid from scratch (the paper's point: no refit). The grid resolution
is fixed from the first frame and the reference bucket only grows, so frames 2..N reuse the
compiled build, traversals and shading even when the reference count changes between frames
(a grown bucket compiles once more, and never drops a triangle).
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import numpy as np

from .animation import Animation
from .grid import build_grid, count_references, grid_resolution
from .mesh import triangle_valid
from .numerics import next_pow2
from .render import check_image_size, render_frame, save_image, to_uint8

__all__ = ["AnimationRenderer", "animate", "FrameTiming"]


@dataclasses.dataclass
class FrameTiming:
    """Seconds spent on one frame, by stage; ``refs`` references, ``capacity`` bucket."""

    time: float
    build: float
    primary: float
    shade: float
    shadows: float
    total: float
    refs: int
    capacity: int


class AnimationRenderer:
    """Renders frames of one `Animation` with static grid resolution and a growing bucket.

    ``cells_per_triangle`` sets the resolution (from the first frame's bounds);
    ``headroom`` pads the first bucket so that later frames rarely need a bigger one;
    ``devices`` and ``tiles`` shard each frame's packets (see `jaxcgt.intersect`).
    """

    def __init__(self, animation: Animation, width: int, height: int, *, mode: str = "full",
                 method: str = "cgt", packet_size: int = 8, cells_per_triangle: float = 4.0,
                 headroom: float = 1.25, resolution=None, tighten: bool = False,
                 devices=None, tiles: str = "interleaved"):
        if not isinstance(animation, Animation):
            raise TypeError(f"expected a jaxcgt.Animation, got {type(animation)}")
        self.animation = animation
        self.width, self.height = check_image_size(width, height, mode)
        self.mode, self.method, self.packet_size = mode, method, packet_size
        self.tighten = tighten
        self.devices, self.tiles = devices, tiles
        tris = np.asarray(animation.vertices(0.0))[np.asarray(animation.scene.faces)]
        valid = np.asarray(triangle_valid(tris))
        pts = tris[valid] if valid.any() else tris
        self.resolution = tuple(resolution) if resolution is not None else grid_resolution(
            pts.min(axis=(0, 1)), pts.max(axis=(0, 1)), int(valid.sum()), cells_per_triangle)
        refs = int(count_references(tris, self.resolution))
        self.capacity = next_pow2(max(1024, int(refs * headroom)))

    def render(self, t):
        """``(image (H, W, 3), FrameTiming)`` of the frame at time ``t``."""
        frame = self.animation.frame(t)
        timings = {}
        start = time.perf_counter()
        grid = build_grid(frame.vertices, self.animation.scene.faces,
                          resolution=self.resolution, capacity=self.capacity,
                          tighten=self.tighten)
        self.capacity = max(self.capacity, grid.capacity)       # the bucket only grows
        jax.block_until_ready(grid)
        timings["build"] = time.perf_counter() - start
        img = render_frame(self.animation.scene, frame, self.width, self.height,
                           mode=self.mode, grid=grid, method=self.method,
                           packet_size=self.packet_size, timings=timings,
                           devices=self.devices, tiles=self.tiles)
        total = time.perf_counter() - start
        return img, FrameTiming(time=float(t), build=timings["build"],
                                primary=timings.get("primary", 0.0),
                                shade=timings.get("shade", 0.0),
                                shadows=timings.get("shadows", 0.0), total=total,
                                refs=int(grid.num_refs), capacity=grid.capacity)


def animate(animation: Animation, output=None, *, frames: int | None = None, width: int = 256,
            height: int = 256, mode: str = "full", method: str = "cgt", packet_size: int = 8,
            fps: float | None = None, frames_dir=None, progress: bool = True, **renderer_kw):
    """Render ``frames`` frames of ``animation`` and write them.

    Args:
      output: ``.gif`` or ``.mp4`` (MP4 needs the ``video`` extra: imageio-ffmpeg) or None.
      frames_dir: also write ``frame_0000.png``, ... there.
      fps: playback rate (default: the animation's).
    Returns:
      list of `FrameTiming`, one per frame (the first includes compilation).
    """
    r = AnimationRenderer(animation, width, height, mode=mode, method=method,
                          packet_size=packet_size, **renderer_kw)
    times = animation.times(frames)
    fps = float(fps or animation.fps)
    check_video_path(output)
    if frames_dir is not None:
        os.makedirs(frames_dir, exist_ok=True)
    from tqdm.auto import tqdm
    images, stats = [], []
    for k, t in enumerate(tqdm(times, desc=animation.name, unit="frame", disable=not progress)):
        img, timing = r.render(t)
        stats.append(timing)
        images.append(to_uint8(img))
        if frames_dir is not None:
            save_image(os.path.join(frames_dir, f"frame_{k:04d}.png"), img)
    if output is not None:
        write_video(output, images, fps)
    return stats


def check_video_path(path) -> None:
    """Raise unless ``path`` is None or names a ``.gif`` / ``.mp4`` whose writer is
    installed (checked before any rendering, so no run ends in a missing encoder)."""
    if path is None:
        return
    if not os.fspath(path).lower().endswith((".gif", ".mp4")):
        raise ValueError(f"output must end in .gif or .mp4, got {path!r}")
    if os.fspath(path).lower().endswith(".mp4"):
        try:
            import imageio_ffmpeg
            imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError) as err:
            raise ImportError("writing MP4 needs imageio-ffmpeg: pip install "
                              "'jaxcgt[video]' (or write a .gif)") from err


def write_video(path, images, fps: float) -> None:
    """Write ``uint8 (H, W, 3)`` images as a looping GIF or an MP4 (imageio)."""
    import imageio.v2 as imageio

    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.lower().endswith(".gif"):
        imageio.mimsave(path, images, duration=1000.0 / fps, loop=0)
        return
    try:
        writer = imageio.get_writer(path, fps=fps, macro_block_size=1)
    except (ImportError, ValueError, RuntimeError) as err:
        raise RuntimeError("writing MP4 needs imageio-ffmpeg: pip install 'jaxcgt[video]'"
                           ) from err
    with writer:
        for im in images:
            writer.append_data(im)
