"""Command line: ``jaxcgt render SCENE -o out.png``, ``jaxcgt animate SCENE -o out.gif`` and
``jaxcgt farm SCENE --frames-dir DIR --workers N`` (Dask workers; the ``farm`` extra).

SCENE is a built-in scene (``marbles``, ``toys``, ``hand``, ``icosphere``), a scene built from
the shared meshes (``toasters``, ``fairy``, ``horse_poses``, ``brainstem``, ``fox``,
``horse_gallop``; found via ``$JAXCGT_SHARED`` or ``../shared/scenes``), an ``.npz`` bake or a
mesh file (OBJ/PLY/GLB/glTF: seen by an orbiting camera).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax

from ._src import distributed
from ._src.animate import AnimationRenderer, animate
from ._src.config import METHODS, MODES, PACKET_SIZES, TILES, RenderConfig
from ._src.runtime import configure_compilation_cache, configure_host_devices
from ._src.farm import farm
from ._src.image import check_image_path, check_video_path, save_image
from ._src.scenes import SHARED_ANIMATIONS, animation_by_name, check_scene_name


def _config(args) -> RenderConfig:
    """The one configuration a command runs with (validated here, passed whole)."""
    devices = None if args.cmd == "farm" or getattr(args, "num_processes", 1) > 1 \
        else args.devices
    return RenderConfig(mode=args.mode, method=args.method, packet_size=args.packet,
                        shadows=not args.no_shadows, devices=devices, tiles=args.tiles)


def _host_devices(count):
    """One device per core (or ``count``) when this process starts JAX; when ``main`` runs
    inside a program that already started it, ``--devices`` still chooses how many of its
    devices a frame uses (the config's ``devices``)."""
    try:
        configure_host_devices(count)
    except RuntimeError:
        pass


def _animation(name, clip=None):
    try:
        return animation_by_name(name, clip)
    except FileNotFoundError as err:
        if name in SHARED_ANIMATIONS:
            raise SystemExit(f"jaxcgt: {name!r} needs the shared scenes: {err}") from None
        raise SystemExit(f"jaxcgt: {err}") from None
    except ValueError as err:
        raise SystemExit(f"jaxcgt: {err}") from None


def _render(args):
    if args.num_processes > 1:
        if not args.coordinator:
            raise SystemExit("jaxcgt: --num-processes needs --coordinator HOST:PORT")
        distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                               local_devices=args.devices)
    check_image_path(args.output)          # before any work: no render ends in a bad name
    anim = _animation(args.scene, _clip(args.clip))
    r = AnimationRenderer(anim, args.width, args.height, config=_config(args))
    if jax.process_index() == 0:
        print(f"jaxcgt: rendering {anim.name} (a first run compiles for up to a minute; "
              "later runs load the programs from the compilation cache)", file=sys.stderr,
              flush=True)
    t0 = time.perf_counter()
    img, timing = r.render(args.time)
    jax.block_until_ready(img)
    ms = 1e3 * (time.perf_counter() - t0)
    if jax.process_index() == 0:
        save_image(args.output, img)
        n = jax.local_device_count()
        where = (f"{jax.device_count()} devices in {jax.process_count()} processes"
                 if jax.process_count() > 1 else f"{min(r.devices or n, n)} device(s)")
        two = " (2 levels)" if r.buckets["levels"] == 2 else ""
        print(f"{anim.name}: {anim.scene.num_triangles} triangles, grid {r.resolution}{two}, "
              f"{args.width}x{args.height} {args.mode} on {where}, {ms:.0f} ms including "
              f"compilation -> {args.output}")
    if args.num_processes > 1:
        distributed.shutdown()


def _animate(args):
    check_video_path(args.output)                # before any work
    anim = _animation(args.scene, _clip(args.clip))
    stats = animate(anim, args.output, frames=args.frames, width=args.width,
                    height=args.height, config=_config(args), fps=args.fps,
                    frames_dir=args.frames_dir, progress=not args.quiet)
    print(f"{anim.name}: {anim.scene.num_triangles} triangles, {len(stats)} frames "
          f"{args.width}x{args.height} {args.mode} -> {args.output}")
    print("frame  motion ms   build ms  primary ms  shade ms  shadows ms  total ms     refs")
    for k, s in enumerate(stats):
        print(f"{k:5d} {1e3 * s.motion:10.1f} {1e3 * s.build:10.1f} {1e3 * s.primary:11.1f} "
              f"{1e3 * s.shade:9.1f} {1e3 * s.shadows:11.1f} {1e3 * s.total:9.1f} {s.refs:8d}")
    if len(stats) > 1:
        rest = stats[1:]
        mean = sum(s.total for s in rest) / len(rest)
        print(f"frames 2..{len(stats)}: {1e3 * mean:.1f} ms/frame ({1 / mean:.2f} fps); "
              f"frame 1 includes compilation")


def _farm(args):
    if args.scheduler is None and args.workers < 1:
        raise SystemExit(f"jaxcgt: --workers must be positive, got {args.workers}")
    check_video_path(args.output)
    check_scene_name(args.scene)             # a bad name fails here, not in every worker
    try:
        report = farm(args.scene, args.frames_dir, frames=args.frames, width=args.width,
                      height=args.height, config=_config(args), workers=args.workers,
                      scheduler=args.scheduler,
                      devices_per_worker=args.devices or 1,
                      output=args.output, fps=args.fps, progress=not args.quiet,
                      clip=_clip(args.clip))
    except ImportError as err:
        raise SystemExit(f"jaxcgt: {err}") from None
    print(f"{args.scene}: {report.frames} frames in {report.frames_dir}: rendered "
          f"{len(report.rendered)}, already there {len(report.skipped)}, "
          f"{report.workers} workers, {report.seconds:.1f} s "
          f"({report.frames_per_minute:.1f} frames/min including start-up and compilation)"
          + (f" -> {args.output}" if args.output else ""))


def _clip(text):
    """``--clip``: an animation's name, or its index in the file."""
    return int(text) if text is not None and text.lstrip("-").isdigit() else text


def _common(p, default_mode):
    p.add_argument("scene", help="built-in or shared scene name, .npz bake or mesh path "
                   "(.glb / .gltf: skinned, morphing and node animation)")
    p.add_argument("--clip", default=None,
                   help="which animation of a .glb / .gltf file: its name or index "
                   "(default: the first)")
    p.add_argument("--width", type=int, default=512, help="image width in pixels")
    p.add_argument("--height", type=int, default=512, help="image height in pixels")
    d = RenderConfig()
    p.add_argument("--mode", default=default_mode, choices=MODES,
                   help="full: shading, textures, shadows; raycast: eye-light grey")
    p.add_argument("--method", default=d.method, choices=METHODS, help="traversal")
    p.add_argument("--packet", type=int, default=d.packet_size, choices=PACKET_SIZES,
                   help="CGT packet side (rays per packet: its square)")
    p.add_argument("--tiles", default=d.tiles, choices=TILES,
                   help="how each frame's tiles are dealt to devices")
    p.add_argument("--no-shadows", action="store_true", help="full mode without shadow rays")
    p.add_argument("--devices", type=int, default=None,
                   help="XLA host devices to shard each frame's tiles over (default: one "
                   "per core; farm: per worker)")


def main(argv=None):
    fmt = {"formatter_class": argparse.ArgumentDefaultsHelpFormatter}
    p = argparse.ArgumentParser(prog="jaxcgt", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render one frame of a scene to an image", **fmt)
    _common(r, "full")
    r.add_argument("-o", "--output", default="out.png",
                   help=".png, .jpg, ... (sRGB), or linear radiance: .exr, .hdr, .npy")
    r.add_argument("--time", type=float, default=0.0, help="animation time in seconds")
    r.add_argument("--coordinator", default=None,
                   help="HOST:PORT of process 0, to render one frame over many processes")
    r.add_argument("--num-processes", type=int, default=1, help="processes of one frame")
    r.add_argument("--process-id", type=int, default=0, help="this process's rank")
    a = sub.add_parser("animate", help="render an animation to a GIF or MP4", **fmt)
    _common(a, "full")
    a.add_argument("-o", "--output", default="out.gif", help=".gif or .mp4")
    a.add_argument("--frames", type=int, default=None, help="default: duration x fps")
    a.add_argument("--fps", type=float, default=None, help="default: the animation's")
    a.add_argument("--frames-dir", default=None, help="also write PNG frames here")
    a.add_argument("--quiet", action="store_true", help="no progress bar")
    f = sub.add_parser("farm", help="render an animation's frames on Dask workers (resumable)",
                       **fmt)
    _common(f, "full")
    f.add_argument("--frames-dir", required=True, help="frame_0000.png, ... go here")
    f.add_argument("--workers", type=int, default=2, help="local worker processes")
    f.add_argument("--scheduler", default=None,
                   help="address of a running Dask scheduler (instead of local workers)")
    f.add_argument("-o", "--output", default=None, help="also assemble a .gif or .mp4")
    f.add_argument("--frames", type=int, default=None, help="default: duration x fps")
    f.add_argument("--fps", type=float, default=None, help="default: the animation's")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    sub.add_parser("bench", help="run the benchmark suite (see python -m jaxcgt.bench -h)",
                   add_help=False)
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "bench":
        from .bench import main as bench_main
        return bench_main(argv[1:])
    args = p.parse_args(argv)
    for name in ("width", "height", "devices") + (("frames",) if args.cmd != "render" else ()):
        val = getattr(args, name)
        if val is not None and val < 1:
            p.error(f"--{name} must be positive, got {val}")
    try:
        configure_compilation_cache()  # a second run loads its executables (opt out:
        if args.cmd != "farm":         # JAXCGT_CACHE_DIR=0); farm workers get their device
            _host_devices(args.devices)              # count from the farm
        {"render": _render, "animate": _animate, "farm": _farm}[args.cmd](args)
    except (ValueError, TypeError, OSError, MemoryError, ImportError) as err:
        # bad input (files, sizes, values) and missing extras: one clear line, no traceback
        raise SystemExit(f"jaxcgt: {err}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
