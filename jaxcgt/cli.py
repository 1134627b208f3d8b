"""Command line: ``jaxcgt render SCENE -o out.png`` and ``jaxcgt animate SCENE -o out.gif``.

SCENE is a built-in scene (``marbles``, ``toys``, ``hand``, ``icosphere``), a scene built from
the shared meshes (``toasters``, ``fairy``, ``horse_poses``, ``brainstem``, ``fox``,
``horse_gallop``; found via ``$JAXCGT_SHARED`` or ``../shared/scenes``), an ``.npz`` bake or a
mesh file (OBJ/PLY/GLB/glTF: seen by an orbiting camera).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _animation(name):
    from ._src.animation import compose, load_animation
    from ._src.scene import Material
    from ._src.scenes import (BUILTIN_ANIMATIONS, BUILTIN_SCENES, SHARED_ANIMATIONS,
                              builtin_scene, shared_animation)

    if name in BUILTIN_ANIMATIONS:
        return BUILTIN_ANIMATIONS[name]()
    if name in BUILTIN_SCENES:
        return compose([(builtin_scene(name), Material(specular=(0.3, 0.3, 0.3)), None)],
                       name=name)
    if os.path.exists(name):
        return load_animation(name)
    if name in SHARED_ANIMATIONS:
        try:
            return shared_animation(name)
        except FileNotFoundError as err:
            raise SystemExit(f"jaxcgt: {name!r} needs the shared scenes: {err}") from None
    names = sorted(set(BUILTIN_ANIMATIONS) | set(BUILTIN_SCENES))
    raise SystemExit(f"jaxcgt: {name!r} is neither a built-in scene ({', '.join(names)}), "
                     f"a shared scene ({', '.join(SHARED_ANIMATIONS)}) nor a file")


def _render(args):
    import jax

    from ._src.animate import AnimationRenderer
    from ._src.render import save_image

    anim = _animation(args.scene)
    r = AnimationRenderer(anim, args.width, args.height, mode=args.mode, method=args.method,
                          packet_size=args.packet)
    t0 = time.perf_counter()
    img, timing = r.render(args.time)
    jax.block_until_ready(img)
    save_image(args.output, img)
    print(f"{anim.name}: {anim.scene.num_triangles} triangles, grid {r.resolution}, "
          f"{args.width}x{args.height} {args.mode}, "
          f"{1e3 * (time.perf_counter() - t0):.0f} ms including compilation -> {args.output}")


def _animate(args):
    from ._src.animate import animate

    anim = _animation(args.scene)
    stats = animate(anim, args.output, frames=args.frames, width=args.width,
                    height=args.height, mode=args.mode, method=args.method,
                    packet_size=args.packet, fps=args.fps, frames_dir=args.frames_dir,
                    progress=not args.quiet)
    print(f"{anim.name}: {anim.scene.num_triangles} triangles, {len(stats)} frames "
          f"{args.width}x{args.height} {args.mode} -> {args.output}")
    print("frame   build ms  primary ms  shade ms  shadows ms  total ms     refs")
    for k, s in enumerate(stats):
        print(f"{k:5d} {1e3 * s.build:10.1f} {1e3 * s.primary:11.1f} {1e3 * s.shade:9.1f} "
              f"{1e3 * s.shadows:11.1f} {1e3 * s.total:9.1f} {s.refs:8d}")
    if len(stats) > 1:
        rest = stats[1:]
        mean = sum(s.total for s in rest) / len(rest)
        print(f"frames 2..{len(stats)}: {1e3 * mean:.1f} ms/frame ({1 / mean:.2f} fps); "
              f"frame 1 includes compilation")


def _common(p, default_mode):
    p.add_argument("scene", help="built-in or shared scene name, .npz bake or mesh path")
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--height", type=int, default=512)
    p.add_argument("--mode", default=default_mode, choices=["raycast", "full"])
    p.add_argument("--method", default="cgt", choices=["cgt", "dda", "brute"])
    p.add_argument("--packet", type=int, default=8, choices=[4, 8, 16])


def main(argv=None):
    p = argparse.ArgumentParser(prog="jaxcgt", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render one frame of a scene to an image")
    _common(r, "full")
    r.add_argument("-o", "--output", default="out.png")
    r.add_argument("--time", type=float, default=0.0, help="animation time in seconds")
    a = sub.add_parser("animate", help="render an animation to a GIF or MP4")
    _common(a, "full")
    a.add_argument("-o", "--output", default="out.gif", help=".gif or .mp4")
    a.add_argument("--frames", type=int, default=None, help="default: duration x fps")
    a.add_argument("--fps", type=float, default=None)
    a.add_argument("--frames-dir", default=None, help="also write PNG frames here")
    a.add_argument("--quiet", action="store_true", help="no progress bar")
    sub.add_parser("bench", help="run the benchmark suite (see python -m jaxcgt.bench -h)",
                   add_help=False)
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "bench":
        from .bench import main as bench_main
        return bench_main(argv[1:])
    args = p.parse_args(argv)
    for name in ("width", "height") + (("frames",) if args.cmd == "animate" else ()):
        val = getattr(args, name)
        if val is not None and val < 1:
            p.error(f"--{name} must be positive, got {val}")
    if args.cmd == "render":
        _render(args)
    else:
        _animate(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
