"""Command line: ``jaxcgt render SCENE -o out.png``."""

from __future__ import annotations

import argparse
import os
import sys
import time


def _load_scene(name):
    from ._src.mesh import load_mesh
    from ._src.scenes import BUILTIN_SCENES, builtin_scene

    if name in BUILTIN_SCENES:
        return builtin_scene(name)
    if os.path.exists(name):
        return load_mesh(name)
    raise SystemExit(f"jaxcgt: {name!r} is neither a built-in scene "
                     f"({', '.join(sorted(BUILTIN_SCENES))}) nor a mesh file")


def _render(args):
    import jax

    from ._src.grid import build_grid
    from ._src.render import render, save_image
    from ._src.scenes import default_camera

    mesh = _load_scene(args.scene)
    cam = default_camera(mesh)
    t0 = time.perf_counter()
    grid = build_grid(mesh)
    jax.block_until_ready(grid)
    t1 = time.perf_counter()
    img = jax.block_until_ready(render(grid, cam, args.width, args.height, method=args.method,
                                       packet_size=args.packet))
    t2 = time.perf_counter()
    save_image(args.output, img)
    print(f"{args.scene}: {mesh.num_triangles} triangles, grid {grid.resolution}, "
          f"build {1e3 * (t1 - t0):.0f} ms, trace+shade {1e3 * (t2 - t1):.0f} ms "
          f"(first call includes compilation) -> {args.output}")


def main(argv=None):
    p = argparse.ArgumentParser(prog="jaxcgt", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render a built-in scene or a mesh file to an image")
    r.add_argument("scene", help="built-in scene name (marbles, icosphere) or mesh path")
    r.add_argument("-o", "--output", default="out.png")
    r.add_argument("--width", type=int, default=512)
    r.add_argument("--height", type=int, default=512)
    r.add_argument("--method", default="cgt", choices=["cgt", "dda", "brute"])
    r.add_argument("--packet", type=int, default=8, choices=[4, 8, 16])
    sub.add_parser("bench", help="run the benchmark suite (see python -m jaxcgt.bench -h)",
                   add_help=False)
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "bench":
        from .bench import main as bench_main
        return bench_main(argv[1:])
    args = p.parse_args(argv)
    if args.cmd == "render":
        _render(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
