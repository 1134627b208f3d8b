"""``jaxcgt bench`` / ``python -m jaxcgt.bench``: pick the suites, print, save, check."""

from __future__ import annotations

import argparse
import sys

import jax
from tqdm import tqdm

from .._src.runtime import configure_host_devices
from .._src.errors import did_you_mean
from .common import (ANIMATED, BUILD_SCALING, EXTRA_MESHES, SCENES, machine, save_and_check,
                     shared_dir)
from .peers import bench_incoherent, bench_peers
from .report import (markdown, markdown_animated, markdown_builds, markdown_gradients,
                     markdown_incoherent, markdown_peers, markdown_scale, markdown_watertight)
from .suites import (bench_animated, bench_build_scaling, bench_devices, bench_gradients,
                     bench_scale, bench_scene, bench_watertight)

def _check_names(p, what, names, choices):
    """Unknown names fail before anything is compiled, with a did-you-mean."""
    for n in names:
        if n not in choices:
            p.error(f"unknown {what} {n!r} (choose from {', '.join(choices)})"
                    + did_you_mean(n, choices))


def main(argv=None):
    p = argparse.ArgumentParser(prog="jaxcgt bench", description="jaxcgt benchmark suite",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small sizes, for CI (a smoke test)")
    p.add_argument("--json", help="write every figure to this JSON file")
    p.add_argument("--scenes", help="comma-separated: " + ",".join(SCENES))
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--packet", help="comma-separated packet sizes (4,8,16)")
    p.add_argument("--methods", default="cgt,dda")
    p.add_argument("--runs", type=int)
    p.add_argument("--build-scaling", action="store_true", help="also time builds up to 1M tris")
    p.add_argument("--levels", default="auto",
                   help="comma-separated grid structures to run each scene with (1,2,auto)")
    p.add_argument("--tighten", action="store_true",
                   help="build grids with the triangle-plane/cell overlap test")
    p.add_argument("--animated", nargs="?", const="default",
                   help="animated scenes, per-frame rebuild, raycast and full fps "
                        "(comma-separated: " + ",".join(ANIMATED) + ")")
    p.add_argument("--frames", type=int, help="frames per animated scene")
    p.add_argument("--gradients", nargs="?", const="marbles,hand",
                   help="cost of image gradients with and without the edges' term "
                        "(comma-separated animated scenes; --width/--height, default 256)")
    p.add_argument("--peers", action="store_true",
                   help="Embree (embreex), trimesh and Mitsuba 3 on the same rays, if installed")
    p.add_argument("--watertight", nargs="?", type=int, const=1_000_000,
                   help="only the watertightness run: N rays (default 1M) from inside a "
                        "closed icosphere; --quick runs 20K of them after the scenes")
    p.add_argument("--incoherent", nargs="?", type=int, const=100_003,
                   help="only a batch of N random rays at the Stanford bunny (hit points and "
                        "normals), jaxcgt next to Embree and Open3D on the same rays")
    p.add_argument("--builds", nargs="?", const="default",
                   help="only the grid build scaling table (comma-separated meshes, default: "
                        + ",".join(BUILD_SCALING) + "); with --peers, Embree's and "
                        "Mitsuba's builds of the same triangles next to it")
    p.add_argument("--scale", nargs="?", const="default",
                   help="scale-out: 1 vs all devices, tile assignments, farm with 1 vs 2 "
                        "workers (comma-separated animated scenes; --frames: farm frames)")
    a = p.parse_args(argv)
    if a.scenes:
        _check_names(p, "scene", a.scenes.split(","), list(SCENES) + list(EXTRA_MESHES))
    for opt in (a.animated, a.scale):
        if opt and opt != "default":
            _check_names(p, "animated scene", opt.split(","), list(ANIMATED))
    configure_host_devices()       # one XLA device per core, before JAX starts
    if a.builds:
        names = BUILD_SCALING if a.builds == "default" else a.builds.split(",")
        bs = bench_build_scaling(names, a.runs or 3, peers=a.peers)
        result = {"machine": machine(), "build_scaling": bs,
                  "local_devices": len(jax.local_devices())}
        print(markdown_builds(bs))
        return save_and_check(result, a.json, [])
    if a.watertight:
        rows = bench_watertight(a.watertight, a.runs or 2)
        print(f"Machine: {machine()['cpu']}, {machine()['cores']} cores; "
              f"{len(jax.local_devices())} XLA devices\n")
        print(markdown_watertight(rows))
        return save_and_check({"machine": machine(), "watertight": rows}, a.json, rows)
    if a.scale:
        return _main_scale(a)
    if a.incoherent:
        res = bench_incoherent((a.scenes or "bunny").split(",")[0], a.incoherent, a.runs or 3)
        if res is None:
            raise SystemExit("jaxcgt bench: --incoherent needs the shared scenes")
        print(f"Machine: {machine()['cpu']}, {machine()['cores']} cores; "
              f"{len(jax.local_devices())} XLA devices\n")
        print(markdown_incoherent(res))
        return save_and_check({"machine": machine(), "incoherent": res}, a.json,
                              [r for r in res["rows"] if "mismatches" in r])
    if a.animated:
        return _main_animated(a)
    if a.gradients:
        rows = bench_gradients(a.gradients.split(","), a.width or 256, a.height or 256,
                               a.runs or 3)
        print(f"Machine: {machine()['cpu']}, {machine()['cores']} cores; "
              f"{len(jax.local_devices())} XLA devices\n")
        print(markdown_gradients(rows))
        return save_and_check({"machine": machine(), "gradients": rows}, a.json, rows)
    scenes = (a.scenes.split(",") if a.scenes else
              (["marbles", "hand"] if a.quick else ["marbles", "hand", "toasters", "ben"]))
    w = a.width or (96 if a.quick else 1024)
    h = a.height or (96 if a.quick else 1024)
    packets = [int(x) for x in a.packet.split(",")] if a.packet else ([8] if a.quick else [4, 8, 16])
    runs = a.runs or (2 if a.quick else 5)
    methods = a.methods.split(",")
    result = {"machine": machine(), "devices": None, "packets": packets, "scenes": [],
              "local_devices": len(jax.local_devices())}
    levels = [x if x == "auto" else int(x) for x in a.levels.split(",")]
    try:
        for name in tqdm(scenes, desc="scenes", file=sys.stderr):
            for lv in levels:
                r = bench_scene(name, w, h, packets, methods, runs, a.tighten, lv)
                if r is None:
                    print(f"skipped {name}: shared scene not found (under {shared_dir()})",
                          file=sys.stderr)
                    break
                result["scenes"].append(r)
                print(f"\n{name} (levels={lv}):\n" + markdown(
                    {**result, "scenes": [r], "devices": None}), file=sys.stderr, flush=True)
    except KeyboardInterrupt:                  # keep (and save) what is done
        print(f"interrupted: {len(result['scenes'])} runs done", file=sys.stderr)
    if not a.quick and "hand" in scenes:
        result["devices"] = bench_devices("hand", w, h, runs)
    if a.build_scaling:
        result["build_scaling"] = bench_build_scaling(BUILD_SCALING, runs, peers=a.peers)
    if a.peers:
        result["peers"] = [r for r in (bench_peers(n, w, h, runs) for n in scenes) if r]
    if a.quick:
        result["watertight"] = bench_watertight(20_000, runs)
    print(markdown(result))
    if result.get("watertight"):
        print("\nWatertightness, rays from inside a closed mesh:\n")
        print(markdown_watertight(result["watertight"]))
    if result.get("peers"):
        print("\nPeers, same rays, same run:\n")
        print(markdown_peers(result["peers"]))
    return save_and_check(result, a.json, result["scenes"] + result.get("watertight", []))


def _main_scale(a):
    names = a.scale.split(",") if a.scale != "default" else (
        ["marbles"] if a.quick else ["marbles", "toys", "hand"])
    w = a.width or (64 if a.quick else 1024)
    h = a.height or (64 if a.quick else 1024)
    runs = a.runs or (1 if a.quick else 3)
    frames = a.frames if a.frames is not None else (0 if a.quick else 24)
    res = bench_scale(names, w, h, runs, farm_frames=frames)
    res["machine"] = machine()
    m = res["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores; jax {m['jax']}; {m['date']}; "
          f"{len(jax.local_devices())} XLA devices; {w}x{h}\n")
    print(markdown_scale(res))
    return save_and_check(res, a.json, res["frames"])


def _main_animated(a):
    names = (list(ANIMATED) if a.animated == "default" and not a.quick else
             ["marbles"] if a.animated == "default" else a.animated.split(","))
    w = a.width or (64 if a.quick else 1024)
    h = a.height or (64 if a.quick else 1024)
    frames = a.frames or (3 if a.quick else 6)
    packet = int(a.packet) if a.packet else 8
    result = {"machine": machine(), "local_devices": len(jax.local_devices()),
              "animated": []}
    try:
        for name in tqdm(names, desc="animated scenes", file=sys.stderr):
            r = bench_animated(name, w, h, frames, packet)
            if r is None:
                print(f"skipped {name}: shared scenes not found", file=sys.stderr)
                continue
            result["animated"].append(r)
            print("\n" + markdown_animated([r]), file=sys.stderr, flush=True)  # as it is done
    except KeyboardInterrupt:                  # keep (and save) what is done
        print(f"interrupted: {len(result['animated'])} of {len(names)} scenes done",
              file=sys.stderr)
    m = result["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores; jax {m['jax']}; {m['date']}; "
          f"{result['local_devices']} XLA devices; {w}x{h}, {frames} frames, packets {packet}\n")
    print(markdown_animated(result["animated"]))
    return save_and_check(result, a.json, result["animated"])
