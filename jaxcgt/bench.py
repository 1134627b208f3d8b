"""Benchmark suite: ``python -m jaxcgt.bench`` (or ``jaxcgt bench``).

Reproduces the paper's per-scene figures (build time, raycast fps, CGT vs single-ray DDA,
packet sizes, triangle tests with and without mailboxing and culling) on the shared and
built-in scenes, printing markdown tables and writing every figure as JSON. Compile time is
reported apart from run time (median of several runs after a warm-up), and every method's
hits are validated against brute force on a sample of rays: a mismatch fails the run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time

import jax
import numpy as np

from ._src.grid import build_grid, build_grid_static
from ._src.mesh import load_mesh
from ._src.query import intersect
from ._src.scenes import builtin_scene, default_camera

SHARED = os.environ.get("JAXCGT_SHARED", os.path.join(os.getcwd(), "..", "shared", "scenes"))

#: scene name -> (paper scene, file under shared/scenes or None for built-in)
SCENES = {
    "marbles": ("Marbles (8.8K)", None),
    "hand": ("Hand (16K)", ("utah_hand", "hand_00.obj")),
    "toasters": ("Toys (11K)", ("utah_toasters", "Toasters004.obj")),
    "ben": ("Poser (78K)", ("utah_ben", "ben_00_quantized.ply")),
    "teapot": (None, ("utah_teapot", "teapot.obj")),
    "bunny": (None, ("stanford_bunny", "stanford-bunny.obj")),
}
BUILD_SCALING = ["toasters", "hand", "ico5", "bunny", "horse", "ico6", "ico7", "buddha"]
#: subdivided built-in meshes for build scaling (20 * 4**k triangles)
ICOSPHERES = {"ico5": 5, "ico6": 6, "ico7": 7}
EXTRA_MESHES = {"horse": ("cyberware_horse", "horse.ply"),
                "buddha": ("stanford_happy_buddha", "happy_buddha_quantized.ply")}

#: Wald et al. 2006, 1024x1024 on a dual 3.2 GHz Xeon: raycast fps / full fps
PAPER_FPS = {"Hand (16K)": (34.5, 15.3), "Poser (78K)": (15.8, 7.8), "Toys (11K)": (29.3, 10.2),
             "Marbles (8.8K)": (57.1, 26.2), "Fairy (174K)": (3.4, 1.4)}
PAPER_NOTES = ("paper: CGT 6.5x-20.9x (usually 10x) faster than single-ray 3D-DDA; mailboxing "
               "cuts tests up to 2x, frustum culling 4x-9x; best packets 4x4 or 8x8; "
               "2.2M-triangle build in 110 ms")


def _machine():
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "numpy": np.__version__, "platform": platform.platform(),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def _time(fn, runs):
    """(first-call seconds, median of ``runs`` later calls)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return first, statistics.median(ts)


def _load(name):
    if name in SCENES and SCENES[name][1] is None:
        return builtin_scene(name)
    if name in ICOSPHERES:
        from ._src.mesh import Mesh
        from ._src.scenes import icosphere
        v, f = icosphere(ICOSPHERES[name])
        return Mesh(vertices=v, faces=f)
    rel = SCENES[name][1] if name in SCENES else EXTRA_MESHES[name]
    path = os.path.join(SHARED, *rel)
    if not os.path.exists(path):
        return None
    return load_mesh(path)


def _validate(grid, o, d, hits, label, sample=256, seed=0):
    """Compare ``hits`` with brute force on a sample of rays; returns mismatch count (ties at
    the same t, to float32 rounding, are not mismatches)."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(o), min(sample, len(o)), replace=False)
    ref = intersect(grid, o[idx], d[idx], method="brute")
    pa, pb = np.asarray(hits.prim)[idx], np.asarray(ref.prim)
    ta, tb = np.asarray(hits.t)[idx], np.asarray(ref.t)
    scale = float(np.max(np.abs(np.asarray(grid.hi) - np.asarray(grid.lo))))
    with np.errstate(invalid="ignore"):
        tie = np.isfinite(ta) & np.isfinite(tb) & (np.abs(ta - tb) <= 1e-4 * scale)
    bad = (pa != pb) & ~tie
    if bad.any():
        print(f"VALIDATION FAILED: {label}: {int(bad.sum())} of {len(idx)} sampled rays differ "
              "from brute force", file=sys.stderr)
    return int(bad.sum())


def bench_scene(name, width, height, packets, methods, runs, tighten=False):
    mesh = _load(name)
    if mesh is None:
        return None
    paper = SCENES.get(name, (None,))[0]
    out = {"scene": name, "paper_scene": paper, "triangles": mesh.num_triangles,
           "width": width, "height": height}
    t0 = time.perf_counter()
    grid = jax.block_until_ready(build_grid(mesh, tighten=tighten))   # compiles the build
    first = time.perf_counter() - t0
    tris = mesh.triangles
    _, med = _time(lambda: build_grid_static(tris, grid.resolution, grid.capacity, tighten),
                   runs)
    out.update(tighten=tighten, stored_refs=int(grid.cell_start[-1]),resolution=list(grid.resolution), refs_per_tri=int(grid.num_refs) / mesh.num_triangles,
               capacity=grid.capacity, build_compile_s=first - med, build_ms=1e3 * med)
    cam = default_camera(mesh)
    mismatches = 0
    nrays = width * height
    if "dda" in methods:
        o, d = cam.rays(width, height, 8)
        first, med = _time(lambda: intersect(grid, o, d, method="dda").t, runs)
        hits, st = intersect(grid, o, d, method="dda", stats=True)
        mismatches += _validate(grid, o, d, hits, f"{name}/dda")
        out["dda"] = {"compile_s": first - med, "ms": 1e3 * med, "mrays_s": nrays / med / 1e6,
                      "fps": 1 / med,
                      "iterations_per_ray": float(np.mean(np.asarray(st["iterations"])))}
    if "cgt" in methods:
        out["cgt"] = {}
        for P in packets:
            o, d = cam.rays(width, height, P)
            first, med = _time(lambda: intersect(grid, o, d, method="cgt", packet_size=P).t, runs)
            hits = intersect(grid, o, d, method="cgt", packet_size=P)
            mismatches += _validate(grid, o, d, hits, f"{name}/cgt{P}")
            r = {"compile_s": first - med, "ms": 1e3 * med, "mrays_s": nrays / med / 1e6,
                 "fps": 1 / med}
            if "dda" in out:
                r["speedup_vs_dda"] = out["dda"]["ms"] / r["ms"]
            out["cgt"][str(P)] = r
        # triangle tests per ray, with and without mailboxing and culling (P = 8)
        P = 8 if 8 in packets else packets[0]
        o, d = cam.rays(width, height, P)
        tests = {}
        for mb in (True, False):
            for cull in (True, False):
                _, st = intersect(grid, o, d, method="cgt", packet_size=P, stats=True,
                                  mailbox=mb, cull=cull)
                s = {k: int(np.sum(np.asarray(v))) for k, v in st.items()}
                tests[f"mailbox={mb},cull={cull}"] = {
                    "ray_tests_per_ray": s["ray_tests"] / nrays,
                    "triangles_per_packet": s["tested"] / (len(o) // P ** 2),
                    "iterations_per_packet": s["iterations"] / (len(o) // P ** 2),
                    "cells_per_packet": s["cells"] / (len(o) // P ** 2),
                    "fallback_rays": s["fallback_rays"]}
        out["tests_per_ray"] = tests
    out["mismatches"] = mismatches
    return out


def bench_devices(name, width, height, runs):
    """CGT (P = 8, 16) and DDA on 1 device vs all local devices (packets sharded)."""
    mesh = _load(name)
    if mesh is None:
        return None
    grid = build_grid(mesh)
    cam = default_camera(mesh)
    rows = []
    ndev = len(jax.local_devices())
    for method, P in (("dda", 8), ("cgt", 8), ("cgt", 16)):
        o, d = cam.rays(width, height, P)
        for dev in sorted({1, ndev}):
            _, med = _time(lambda: intersect(grid, o, d, method=method, packet_size=P,
                                             devices=dev).t, runs)
            rows.append({"method": method, "packet": P, "devices": dev, "ms": 1e3 * med,
                         "mrays_s": len(o) / med / 1e6})
    return {"scene": name, "width": width, "height": height, "rows": rows}


def bench_build_scaling(names, runs):
    rows = []
    for name in names:
        mesh = _load(name)
        if mesh is None:
            continue
        t0 = time.perf_counter()
        grid = jax.block_until_ready(build_grid(mesh))
        first = time.perf_counter() - t0
        tris = mesh.triangles
        _, med = _time(lambda: build_grid_static(tris, grid.resolution, grid.capacity), runs)
        # peak device memory of the build: XLA's buffer assignment (inputs, outputs, temps)
        mem = build_grid_static.lower(tris, grid.resolution, grid.capacity).compile()
        ma = mem.memory_analysis()
        peak = ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
        rows.append({"scene": name, "triangles": mesh.num_triangles,
                     "resolution": list(grid.resolution), "refs": int(grid.num_refs),
                     "compile_s": first - med, "build_ms": 1e3 * med,
                     "peak_mb": peak / 2 ** 20})
    if len(rows) >= 2:
        x = np.array([r["triangles"] for r in rows]) / 1e6
        y = np.array([r["build_ms"] for r in rows])
        slope = float(np.polyfit(x, y, 1)[0])
    else:
        slope = None
    return {"rows": rows, "ms_per_million_triangles": slope}


#: animated scene -> paper scene it stands for (built-in ones need no files)
ANIMATED = {"marbles": "Marbles (8.8K)", "toys": "Toys (11K)", "hand": "Hand (16K)",
            "toasters": "Toys (11K)", "horse_poses": "Hand (16K)",
            "brainstem": "Poser (78K)", "fairy": "Fairy (174K)"}


def _animation(name):
    from ._src.scenes import BUILTIN_ANIMATIONS, shared_animation
    if name in BUILTIN_ANIMATIONS:
        return BUILTIN_ANIMATIONS[name]()
    try:
        return shared_animation(name, SHARED if os.path.isdir(SHARED) else None)
    except FileNotFoundError:
        return None


def bench_animated(name, width, height, frames, packet=8):
    """Per-frame rebuild + raycast and full frames of one animation: build ms, fps by mode,
    per-stage breakdown (medians over frames 2..N; frame 1 is reported as compile time)."""
    from ._src.animate import AnimationRenderer

    anim = _animation(name)
    if anim is None:
        return None
    times = anim.times(frames)
    out = {"scene": name, "paper_scene": ANIMATED[name], "triangles": anim.scene.num_triangles,
           "frames": frames, "width": width, "height": height, "packet": packet}
    for mode in ("raycast", "full"):
        r = AnimationRenderer(anim, width, height, mode=mode, packet_size=packet)
        first = None
        stats = []
        for k, t in enumerate(times):
            _, timing = r.render(t)
            if k == 0:
                first = timing
            else:
                stats.append(timing)
        med = lambda key: statistics.median(getattr(x, key) for x in stats)  # noqa: E731
        out["resolution"] = list(r.resolution)
        out[mode] = {"ms": 1e3 * med("total"), "fps": 1.0 / med("total"),
                     "build_ms": 1e3 * med("build"), "primary_ms": 1e3 * med("primary"),
                     "shade_ms": 1e3 * med("shade"), "shadows_ms": 1e3 * med("shadows"),
                     "refs": [x.refs for x in [first] + stats],
                     "first_frame_s": first.total,
                     "compile_s": first.total - med("total")}
    out["build_ms"] = out["full"]["build_ms"]
    # validate the primary hits of the last frame against brute force
    frame = anim.frame(times[-1])
    grid = build_grid(frame.vertices, anim.scene.faces)
    o, d = frame.camera.rays(width, height, packet)
    hits = intersect(grid, o, d, packet_size=packet)
    out["mismatches"] = _validate(grid, np.asarray(o), np.asarray(d), hits, f"{name} frame")
    return out


def markdown_animated(rows):
    lines = ["| scene | paper scene | tris | grid | build ms | raycast fps | full fps | "
             "full: primary / shade / shadows ms | paper raycast / full fps | ratio raycast / full |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pr, pf = PAPER_FPS[r["paper_scene"]]
        rc, fu = r["raycast"], r["full"]
        lines.append(
            f"| {r['scene']} | {r['paper_scene']} | {r['triangles']} | "
            f"{'x'.join(map(str, r['resolution']))} | {r['build_ms']:.1f} | {rc['fps']:.2f} | "
            f"{fu['fps']:.2f} | {fu['primary_ms']:.0f} / {fu['shade_ms']:.0f} / "
            f"{fu['shadows_ms']:.0f} | {pr} / {pf} | {rc['fps'] / pr:.2f} / {fu['fps'] / pf:.2f} |")
    return "\n".join(lines)


def _peer_embree(v, f, o, d, runs):
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector
    tm = trimesh.Trimesh(v, f, process=False)
    t0 = time.perf_counter()
    rmi = RayMeshIntersector(tm)
    rmi.intersects_first(o[:1], d[:1])                     # builds the BVH
    build = time.perf_counter() - t0
    ts, prim = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        prim = rmi.intersects_first(o, d)
        ts.append(time.perf_counter() - t0)
    return build, statistics.median(ts), np.asarray(prim), None


def _peer_trimesh(v, f, o, d, runs, sample=4096):
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector
    tm = trimesh.Trimesh(v, f, process=False)
    t0 = time.perf_counter()
    rmi = RayMeshIntersector(tm)
    rmi.intersects_first(o[:1], d[:1])                     # builds its r-tree
    build = time.perf_counter() - t0
    idx = np.random.default_rng(0).choice(len(o), min(sample, len(o)), replace=False)
    t0 = time.perf_counter()
    prim = rmi.intersects_first(o[idx], d[idx])
    cast = (time.perf_counter() - t0) * len(o) / len(idx)   # scaled to all rays
    return build, cast, np.asarray(prim), idx


def _peer_mitsuba(v, f, o, d, runs):
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    t0 = time.perf_counter()
    m = mi.Mesh("m", vertex_count=len(v), face_count=len(f), has_vertex_normals=False,
                has_vertex_texcoords=False)
    params = mi.traverse(m)
    params["vertex_positions"] = dr.ravel(mi.Point3f(v[:, 0], v[:, 1], v[:, 2]))
    params["faces"] = dr.ravel(mi.Vector3u(f[:, 0], f[:, 1], f[:, 2]))
    params.update()
    scene = mi.load_dict({"type": "scene", "mesh": m})
    build = time.perf_counter() - t0
    ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
    ts = []
    for _ in range(runs + 1):                              # the first call JIT-compiles
        t0 = time.perf_counter()
        si = scene.ray_intersect_preliminary(ray, coherent=True)
        dr.eval(si.t, si.prim_index)
        dr.sync_thread()
        ts.append(time.perf_counter() - t0)
    t = np.asarray(si.t)
    prim = np.where(np.isfinite(t), np.asarray(si.prim_index).astype(np.int64), -1)
    return build, statistics.median(ts[1:]), prim, None


PEERS = {"embree (embreex, via trimesh)": _peer_embree, "trimesh ray_triangle": _peer_trimesh,
         "mitsuba 3 llvm_ad_rgb": _peer_mitsuba}


def bench_peers(name, width, height, runs, packet=8):
    """jaxcgt's CGT next to the peers on the same rays: build and cast time, Mrays/s, the
    ratio jaxcgt / peer and the share of rays on which the peer hits the same triangle."""
    mesh = _load(name)
    if mesh is None:
        return None
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int32)
    cam = default_camera(mesh)
    o, d = (np.asarray(a) for a in cam.rays(width, height, packet))
    n = len(o)
    grid = jax.block_until_ready(build_grid(mesh))
    _, build = _time(lambda: build_grid_static(mesh.triangles, grid.resolution, grid.capacity),
                     runs)
    _, cast = _time(lambda: intersect(grid, o, d, packet_size=packet).t, runs)
    ours = np.asarray(intersect(grid, o, d, packet_size=packet).prim)
    rows = [{"tracer": f"jaxcgt CGT {packet}x{packet}", "build_ms": 1e3 * build,
             "cast_ms": 1e3 * cast, "mrays_s": n / cast / 1e6, "agree": 1.0}]
    for peer, fn in PEERS.items():
        try:
            pb, pc, prim, idx = fn(v, f, o, d, runs)
        except ImportError as err:
            rows.append({"tracer": peer, "skipped": f"not installed ({err.name}); "
                         "pip install 'jaxcgt[bench]'"})
            continue
        mine = ours if idx is None else ours[idx]
        rows.append({"tracer": peer, "build_ms": 1e3 * pb, "cast_ms": 1e3 * pc,
                     "mrays_s": n / pc / 1e6, "agree": float(np.mean(prim == mine)),
                     "rays_timed": n if idx is None else len(idx)})
    for r in rows[1:]:
        if "mrays_s" in r:
            r["jaxcgt_over_peer"] = rows[0]["mrays_s"] / r["mrays_s"]
            r["build_ratio"] = rows[0]["build_ms"] / r["build_ms"]
    return {"scene": name, "triangles": mesh.num_triangles, "width": width, "height": height,
            "rows": rows}


def markdown_peers(results):
    lines = ["| scene | tris | tracer | build ms | cast ms | Mrays/s | jaxcgt / peer (speed) | "
             "build ratio (ours / peer) | same triangle |", "|---|---|---|---|---|---|---|---|---|"]
    for res in results:
        for r in res["rows"]:
            if "skipped" in r:
                lines.append(f"| {res['scene']} | {res['triangles']} | {r['tracer']} | "
                             f"skipped: {r['skipped']} | | | | | |")
                continue
            ratio = f"{r['jaxcgt_over_peer']:.2f}x" if "jaxcgt_over_peer" in r else "-"
            bratio = f"{r['build_ratio']:.2f}" if "build_ratio" in r else "-"
            lines.append(f"| {res['scene']} | {res['triangles']} | {r['tracer']} | "
                         f"{r['build_ms']:.1f} | {r['cast_ms']:.1f} | {r['mrays_s']:.2f} | "
                         f"{ratio} | {bratio} | {100 * r['agree']:.2f}% |")
    return "\n".join(lines)


def markdown(result):
    m = result["machine"]
    lines = [f"Machine: {m['cpu']}, {m['cores']} cores; jax {m['jax']}; {m['date']}; "
             f"{result['local_devices']} XLA devices", ""]
    lines.append("| scene | paper | tris | grid | refs/tri | build ms | DDA Mrays/s | "
                 + " | ".join(f"CGT{P} Mrays/s (fps)" for P in result["packets"])
                 + " | CGT/DDA | paper raycast fps |")
    lines.append("|" + "---|" * (9 + len(result["packets"])))
    for s in result["scenes"]:
        dda = s.get("dda", {})
        cg = s.get("cgt", {})
        best = max((v["mrays_s"] for v in cg.values()), default=None)
        sp = (best / dda["mrays_s"]) if best and dda else None
        paper = PAPER_FPS.get(s["paper_scene"] or "", (None,))[0]
        lines.append(
            f"| {s['scene']} | {s['paper_scene'] or '-'} | {s['triangles']} | "
            f"{'x'.join(map(str, s['resolution']))} | {s['refs_per_tri']:.2f} | "
            f"{s['build_ms']:.1f} | {dda.get('mrays_s', float('nan')):.2f} | "
            + " | ".join(f"{cg[str(P)]['mrays_s']:.2f} ({cg[str(P)]['fps']:.2f})"
                         if str(P) in cg else "-" for P in result["packets"])
            + f" | {sp:.1f}x | {paper if paper else '-'} |" if sp else " | - | - |")
    lines += ["", "Triangle tests per ray (CGT, P = 8), by mailboxing / frustum culling:", "",
              "| scene | both | mailbox only | culling only | neither | mailbox saves | culling saves |",
              "|---|---|---|---|---|---|---|"]
    for s in result["scenes"]:
        t = s.get("tests_per_ray")
        if not t:
            continue
        g = lambda mb, c: t[f"mailbox={mb},cull={c}"]["ray_tests_per_ray"]
        lines.append(f"| {s['scene']} | {g(True, True):.1f} | {g(True, False):.1f} | "
                     f"{g(False, True):.1f} | {g(False, False):.1f} | "
                     f"{g(False, True) / max(g(True, True), 1e-9):.2f}x | "
                     f"{g(True, False) / max(g(True, True), 1e-9):.2f}x |")
    lines += ["", "Compile time (s, first call minus a warm call):", "",
              "| scene | build | DDA | " + " | ".join(f"CGT{P}" for P in result["packets"]) + " |",
              "|" + "---|" * (3 + len(result["packets"]))]
    for s in result["scenes"]:
        cg = s.get("cgt", {})
        lines.append(f"| {s['scene']} | {s['build_compile_s']:.1f} | "
                     f"{s.get('dda', {}).get('compile_s', float('nan')):.1f} | "
                     + " | ".join(f"{cg[str(P)]['compile_s']:.1f}" if str(P) in cg else "-"
                                  for P in result["packets"]) + " |")
    dv = result.get("devices")
    if dv:
        lines += ["", f"Devices ({dv['scene']}, {dv['width']}x{dv['height']}; packets sharded "
                  "over XLA host devices):", "", "| method | packet | devices | ms | Mrays/s |",
                  "|---|---|---|---|---|"]
        for r in dv["rows"]:
            lines.append(f"| {r['method']} | {r['packet']} | {r['devices']} | {r['ms']:.0f} | "
                         f"{r['mrays_s']:.2f} |")
    bs = result.get("build_scaling")
    if bs and bs["rows"]:
        lines += ["", "Grid build scaling:", "",
                  "| mesh | triangles | grid | refs | build ms | peak MiB (XLA buffers) |",
                  "|---|---|---|---|---|---|"]
        for r in bs["rows"]:
            lines.append(f"| {r['scene']} | {r['triangles']} | {'x'.join(map(str, r['resolution']))} "
                         f"| {r['refs']} | {r['build_ms']:.1f} | {r.get('peak_mb', 0):.0f} |")
        if bs["ms_per_million_triangles"] is not None:
            lines.append(f"\nslope: {bs['ms_per_million_triangles']:.0f} ms per million triangles")
    lines += ["", PAPER_NOTES]
    return "\n".join(lines)


def bench_scale(names, width, height, runs, farm_frames=24, farm_size=(512, 512),
                farm_scene="marbles"):
    """Scale-out: one frame on 1 vs all local devices (both modes, bit-identity checked),
    2-device time per tile assignment, the iteration-count imbalance each assignment would
    have on 2..64 devices, and farm frames per minute with 1 vs 2 workers."""
    import tempfile

    from ._src.animate import AnimationRenderer
    from ._src.devices import TILES, device_loads
    from ._src.farm import farm

    ndev = len(jax.local_devices())
    out = {"frames": [], "tiles": [], "imbalance": [], "farm": []}
    for name in names:
        anim = _animation(name)
        if anim is None:
            continue
        fr = anim.frame(0.0)
        for mode in ("raycast", "full"):
            row = {"scene": name, "mode": mode, "width": width, "height": height,
                   "mismatches": 0}
            ref = None
            for dev in sorted({1, ndev}):
                r = AnimationRenderer(anim, width, height, mode=mode, devices=dev)
                first, med = _time(lambda: r.render(0.0)[0], runs)
                img, timing = r.render(0.0)
                if ref is None:
                    ref = np.asarray(img)
                elif not np.array_equal(ref, np.asarray(img)):
                    row["mismatches"] += 1
                row[f"ms_{dev}"] = 1e3 * med
                row[f"compile_s_{dev}"] = first - med
                row[f"stages_{dev}"] = {k: 1e3 * getattr(timing, k)
                                        for k in ("build", "primary", "shade", "shadows")}
            row["devices"] = ndev
            row["speedup"] = row["ms_1"] / row[f"ms_{ndev}"]
            out["frames"].append(row)
        grid = build_grid(fr.vertices, anim.scene.faces)
        o, d = fr.camera.rays(width, height, 8)
        trow = {"scene": name, "devices": ndev}
        laps = {t: [] for t in TILES}          # alternate the assignments: the machine drifts
        for t in TILES:
            jax.block_until_ready(intersect(grid, o, d, tiles=t).t)
        for _ in range(max(runs, 3)):
            for t in TILES:
                t0 = time.perf_counter()
                jax.block_until_ready(intersect(grid, o, d, tiles=t).t)
                laps[t].append(time.perf_counter() - t0)
        trow.update({t: 1e3 * statistics.median(v) for t, v in laps.items()})
        _, one = _time(lambda: intersect(grid, o, d, devices=1).t, runs)
        trow["one_device_ms"] = 1e3 * one
        npk = o.shape[0] // 64
        trow["packets"] = npk
        trow["ms_per_packet"] = 1e3 * one / npk
        out["tiles"].append(trow)
        _, st = intersect(grid, o, d, stats=True, devices=1)
        iters = np.asarray(st["iterations"])
        for dv in (2, 4, 8, 16, 32, 64):
            loads = {t: device_loads(iters, dv, t) for t in TILES}
            out["imbalance"].append({"scene": name, "devices": dv, **{
                t: float(x.max() / x.mean()) for t, x in loads.items()}})
    if farm_frames:
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as tmp:
                rep = farm(farm_scene, tmp, frames=farm_frames, width=farm_size[0],
                           height=farm_size[1], mode="full", workers=workers, progress=False)
            out["farm"].append({"scene": farm_scene, "workers": workers,
                                "frames": farm_frames, "width": farm_size[0],
                                "height": farm_size[1], "seconds": rep.seconds,
                                "fpm": rep.frames_per_minute,
                                "steady_fpm": rep.steady_frames_per_minute})
    return out


def markdown_scale(res):
    lines = ["| scene | mode | 1 device ms | {0} devices ms | speed-up | 1-device stages "
             "build / primary / shade / shadows ms | identical |".format(
                 res["frames"][0]["devices"] if res["frames"] else 2),
             "|---|---|---|---|---|---|---|"]
    for r in res["frames"]:
        nd = r["devices"]
        st = r["stages_1"]
        lines.append(f"| {r['scene']} | {r['mode']} | {r['ms_1']:.0f} | {r[f'ms_{nd}']:.0f} | "
                     f"{r['speedup']:.2f}x | {st['build']:.0f} / {st['primary']:.0f} / "
                     f"{st['shade']:.0f} / {st['shadows']:.0f} | "
                     f"{'yes' if not r['mismatches'] else 'NO'} |")
    lines += ["", "Primary rays on all local devices, by tile assignment (ms, median of "
              "alternated runs), and one device's cost per 8x8 tile:", "",
              "| scene | interleaved | strided | contiguous | 1 device | ms per tile |",
              "|---|---|---|---|---|---|"]
    for r in res["tiles"]:
        lines.append(f"| {r['scene']} | {r['interleaved']:.0f} | {r['strided']:.0f} | "
                     f"{r['contiguous']:.0f} | {r['one_device_ms']:.0f} | "
                     f"{r['ms_per_packet']:.4f} |")
    lines += ["", "Load imbalance (max / mean of per-device loop iterations) on D devices:", "",
              "| scene | D | interleaved | strided | contiguous |", "|---|---|---|---|---|"]
    for r in res["imbalance"]:
        lines.append(f"| {r['scene']} | {r['devices']} | {r['interleaved']:.3f} | "
                     f"{r['strided']:.3f} | {r['contiguous']:.3f} |")
    if res["farm"]:
        lines += ["", "| farm scene | workers | frames | size | wall s (incl. start-up, "
                  "compile) | frames/min | steady frames/min |", "|---|---|---|---|---|---|---|"]
        for r in res["farm"]:
            lines.append(f"| {r['scene']} | {r['workers']} | {r['frames']} | {r['width']}x"
                         f"{r['height']} | {r['seconds']:.1f} | {r['fpm']:.1f} | "
                         f"{r['steady_fpm']:.1f} |")
    return "\n".join(lines)


def _main_scale(a):
    names = a.scale.split(",") if a.scale != "default" else (
        ["marbles"] if a.quick else ["marbles", "toys", "hand"])
    w = a.width or (64 if a.quick else 1024)
    h = a.height or (64 if a.quick else 1024)
    runs = a.runs or (1 if a.quick else 3)
    frames = a.frames if a.frames is not None else (0 if a.quick else 24)
    res = bench_scale(names, w, h, runs, farm_frames=frames)
    res["machine"] = _machine()
    m = res["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores; jax {m['jax']}; {m['date']}; "
          f"{len(jax.local_devices())} XLA devices; {w}x{h}\n")
    print(markdown_scale(res))
    return _save_and_check(res, a.json, res["frames"])


def main(argv=None):
    p = argparse.ArgumentParser(prog="jaxcgt bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes, for CI (a smoke test)")
    p.add_argument("--json", help="write every figure to this JSON file")
    p.add_argument("--scenes", help="comma-separated: " + ",".join(SCENES))
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--packet", help="comma-separated packet sizes (4,8,16)")
    p.add_argument("--methods", default="cgt,dda")
    p.add_argument("--runs", type=int)
    p.add_argument("--build-scaling", action="store_true", help="also time builds up to 1M tris")
    p.add_argument("--tighten", action="store_true",
                   help="build grids with the triangle-plane/cell overlap test")
    p.add_argument("--animated", nargs="?", const="default",
                   help="animated scenes, per-frame rebuild, raycast and full fps "
                        "(comma-separated: " + ",".join(ANIMATED) + ")")
    p.add_argument("--frames", type=int, help="frames per animated scene")
    p.add_argument("--peers", action="store_true",
                   help="Embree (embreex), trimesh and Mitsuba 3 on the same rays, if installed")
    p.add_argument("--watertight", nargs="?", type=int, const=1_000_000,
                   help="only the watertightness run: N rays (default 1M) from inside a "
                        "closed icosphere; --quick runs 20K of them after the scenes")
    p.add_argument("--scale", nargs="?", const="default",
                   help="scale-out: 1 vs all devices, tile assignments, farm with 1 vs 2 "
                        "workers (comma-separated animated scenes; --frames: farm frames)")
    a = p.parse_args(argv)
    if a.watertight:
        rows = bench_watertight(a.watertight, a.runs or 2)
        print(f"Machine: {_machine()['cpu']}, {os.cpu_count()} cores; "
              f"{len(jax.local_devices())} XLA devices\n")
        print(markdown_watertight(rows))
        return _save_and_check({"machine": _machine(), "watertight": rows}, a.json, rows)
    if a.scale:
        return _main_scale(a)
    if a.animated:
        return _main_animated(a)
    scenes = (a.scenes.split(",") if a.scenes else
              (["marbles", "hand"] if a.quick else ["marbles", "hand", "toasters", "ben"]))
    w = a.width or (96 if a.quick else 1024)
    h = a.height or (96 if a.quick else 1024)
    packets = [int(x) for x in a.packet.split(",")] if a.packet else ([8] if a.quick else [4, 8, 16])
    runs = a.runs or (2 if a.quick else 5)
    methods = a.methods.split(",")
    result = {"machine": _machine(), "devices": None, "packets": packets, "scenes": [],
              "local_devices": len(jax.local_devices())}
    for name in scenes:
        r = bench_scene(name, w, h, packets, methods, runs, a.tighten)
        if r is None:
            print(f"skipped {name}: shared scene not found under {SHARED}", file=sys.stderr)
            continue
        result["scenes"].append(r)
        print(f"done {name}", file=sys.stderr, flush=True)
    if not a.quick and "hand" in scenes:
        result["devices"] = bench_devices("hand", w, h, runs)
    if a.build_scaling:
        result["build_scaling"] = bench_build_scaling(BUILD_SCALING, runs)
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
    return _save_and_check(result, a.json, result["scenes"] + result.get("watertight", []))


def bench_watertight(n, runs, subdivisions=6, packet=8):
    """Watertightness at scale: ``n`` rays from random points inside a closed icosphere
    (``20 * 4**subdivisions`` triangles) in random directions must all hit. Random rays
    make no coherent packet, so CGT hands them to the DDA (see `cgt.INCOHERENT`)."""
    from ._src.scenes import icosphere

    v, f = icosphere(subdivisions)
    grid = build_grid(v, f)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(n, 3))
    p *= (0.9 * rng.random((n, 1)) ** (1 / 3)) / np.linalg.norm(p, axis=1, keepdims=True)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    o = p.astype(np.float32)
    rows = []
    for method in ("cgt", "dda"):
        out = {}

        def run():
            out["hits"] = intersect(grid, o, d, method=method, packet_size=packet)
            return out["hits"].t
        first, med = _time(run, runs)
        misses = int(np.sum(~np.asarray(out["hits"].hit)))
        rows.append({"scene": f"icosphere({subdivisions})", "triangles": int(len(f)),
                     "method": method, "rays": n, "first_s": first, "run_s": med,
                     "compile_s": max(first - med, 0.0), "mrays_s": n / med / 1e6,
                     "misses": misses, "mismatches": misses})
    return rows


def markdown_watertight(rows):
    out = ["| scene | tris | method | rays | misses | run s | Mrays/s | compile s |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['scene']} | {r['triangles']} | {r['method']} | {r['rays']} | "
                   f"{r['misses']} | {r['run_s']:.2f} | {r['mrays_s']:.2f} | "
                   f"{r['compile_s']:.1f} |")
    return "\n".join(out)


def _save_and_check(result, path, rows):
    """Write the JSON (when asked) and fail the run on any validation mismatch."""
    if path:
        with open(path, "w") as fh:
            json.dump(result, fh, indent=2)
    bad = sum(r["mismatches"] for r in rows)
    if bad:
        print(f"{bad} validation mismatches", file=sys.stderr)
        return 1
    return 0


def _main_animated(a):
    names = (list(ANIMATED) if a.animated == "default" and not a.quick else
             ["marbles"] if a.animated == "default" else a.animated.split(","))
    w = a.width or (64 if a.quick else 1024)
    h = a.height or (64 if a.quick else 1024)
    frames = a.frames or (3 if a.quick else 6)
    packet = int(a.packet) if a.packet else 8
    result = {"machine": _machine(), "local_devices": len(jax.local_devices()),
              "animated": []}
    for name in names:
        if name not in ANIMATED:
            raise SystemExit(f"unknown animated scene {name!r}; choose from {list(ANIMATED)}")
        r = bench_animated(name, w, h, frames, packet)
        if r is None:
            print(f"skipped {name}: shared scenes not found", file=sys.stderr)
            continue
        result["animated"].append(r)
        print(f"done {name}", file=sys.stderr, flush=True)
    m = result["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores; jax {m['jax']}; {m['date']}; "
          f"{result['local_devices']} XLA devices; {w}x{h}, {frames} frames, packets {packet}\n")
    print(markdown_animated(result["animated"]))
    return _save_and_check(result, a.json, result["animated"])


if __name__ == "__main__":
    sys.exit(main())
