"""The suites: per-scene primary rays, devices, build scaling, animations, scale-out and
watertightness. Each returns plain dicts (the JSON) and validates its hits."""

from __future__ import annotations

import statistics
import tempfile
import time

import jax
import numpy as np

from .._src.animate import AnimationRenderer
from .._src.config import TILES, CGTConfig
from .._src.devices import device_loads, device_mesh
from .._src.farm import farm
from .._src.grid import build_grid_static, build_static, sort_mode
from .._src.mesh import Mesh
from .._src.query import intersect
from .._src.build import build_checked, build_grid, build_mesh, grid_buckets
from .._src.scenes import default_camera, icosphere, scene_camera
from .common import (ANIMATED, EXTRA_MESHES, ICOSPHERES, SCENES, load_animation_named,
                     load_mesh_named, page_faults, time_runs, validate)

def bench_scene(name, width, height, packets, methods, runs, tighten=False, levels="auto"):
    mesh = load_mesh_named(name)
    if mesh is None:
        return None
    paper = SCENES.get(name, (None,))[0]
    out = {"scene": name, "paper_scene": paper, "triangles": mesh.num_triangles,
           "width": width, "height": height}
    t0 = time.perf_counter()
    grid = jax.block_until_ready(build_grid(mesh, tighten=tighten, levels=levels))
    first = time.perf_counter() - t0                             # choice and compilation
    same = grid_buckets(grid)
    _, med = time_runs(lambda: build_checked(mesh.vertices, mesh.faces, tighten=tighten,
                                             **same), runs)
    out.update(tighten=tighten, stored_refs=int(grid.cell_start[-1]),
               resolution=list(grid.resolution), levels_asked=levels, levels=grid.levels,
               refs_per_tri=int(grid.num_refs) / mesh.num_triangles,
               capacity=grid.capacity, build_compile_s=first - med, build_ms=1e3 * med)
    cam = scene_camera(name, mesh)
    mismatches = 0
    nrays = width * height
    if "dda" in methods:
        o, d = cam.rays(width, height, 8)
        first, med = time_runs(lambda: intersect(grid, o, d, method="dda").t, runs)
        hits, st = intersect(grid, o, d, method="dda", stats=True)
        mismatches += validate(grid, o, d, hits, f"{name}/dda")
        out["dda"] = {"compile_s": first - med, "ms": 1e3 * med, "mrays_s": nrays / med / 1e6,
                      "fps": 1 / med,
                      "iterations_per_ray": float(np.mean(np.asarray(st["iterations"])))}
    if "cgt" in methods:
        out["cgt"] = {}
        for P in packets:
            o, d = cam.rays(width, height, P)
            first, med = time_runs(lambda: intersect(grid, o, d, method="cgt", packet_size=P).t, runs)
            hits = intersect(grid, o, d, method="cgt", packet_size=P)
            mismatches += validate(grid, o, d, hits, f"{name}/cgt{P}")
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
                loaded = int(np.sum(np.asarray(st["iterations"]) > 0))
                tests[f"mailbox={mb},cull={cull}"] = {
                    # share of the test buffer's slots that held a triangle
                    "test_occupancy": s["tested"] / max(s["iterations"] * CGTConfig().test, 1),
                    "packets_loaded": loaded / (len(o) // P ** 2),
                    "iterations_per_loaded_packet": s["iterations"] / max(loaded, 1),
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
    mesh = load_mesh_named(name)
    if mesh is None:
        return None
    grid = build_grid(mesh)
    cam = default_camera(mesh)
    rows = []
    ndev = len(jax.local_devices())
    for method, P in (("dda", 8), ("cgt", 8), ("cgt", 16)):
        o, d = cam.rays(width, height, P)
        for dev in sorted({1, ndev}):
            _, med = time_runs(lambda: intersect(grid, o, d, method=method, packet_size=P,
                                             devices=dev).t, runs)
            rows.append({"method": method, "packet": P, "devices": dev, "ms": 1e3 * med,
                         "mrays_s": len(o) / med / 1e6})
    return {"scene": name, "width": width, "height": height, "rows": rows}


def _mesh_to_build(name):
    """A mesh to build from: a static scene, or frame 0 of an animated one (BrainStem)."""
    mesh = load_mesh_named(name) if name in SCENES or name in ICOSPHERES or \
        name in EXTRA_MESHES else None
    if mesh is None and name in ANIMATED:
        anim = load_animation_named(name)
        if anim is not None:
            mesh = Mesh(vertices=np.asarray(anim.frame(0.0).vertices),
                        faces=np.asarray(anim.scene.faces))
    return mesh


def bench_build_scaling(names, runs, peers=False):
    """The per-frame rebuild (`build_grid_static` at the structure `build_grid` chose for
    frame 0: no count, no growth) as `build_grid` runs it by default, and shared over every
    local device, with the sort it ran, rates and XLA's peak buffer memory."""
    rows = []
    mesh_all = device_mesh("all")
    default = build_mesh(None, False)
    for name in names:
        mesh = _mesh_to_build(name)
        if mesh is None:
            continue
        t0 = time.perf_counter()
        grid = jax.block_until_ready(build_grid(mesh, levels=1))
        first = time.perf_counter() - t0
        tris = mesh.triangles
        res, cap = grid.resolution, grid.capacity
        row = {"scene": name, "triangles": mesh.num_triangles, "resolution": list(res),
               "refs": int(grid.num_refs), "capacity": cap,
               "sort": sort_mode(int(np.prod(res)), mesh.num_triangles),
               "devices": 1 if default is None else default.size,
               "sharded_devices": 1 if mesh_all is None else mesh_all.size}
        for label, dmesh in (("", default), ("_sharded", mesh_all)):
            _, med = time_runs(lambda: build_grid_static(tris, res, cap, mesh=dmesh), runs)
            row["build_ms" + label] = 1e3 * med
        row["page_faults"], row["kernel_ms"] = page_faults(
            lambda: build_grid_static(tris, res, cap, mesh=default), runs)
        # peak device memory of the build: XLA's buffer assignment (inputs, outputs, temps)
        ma = build_static.lower(tris, res, cap, False, "auto", default).compile().memory_analysis()
        peak = ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
        med = row["build_ms"] / 1e3
        if peers:
            from .peers import peer_builds
            for k, sec in peer_builds(mesh.vertices, mesh.faces, runs).items():
                row[k + "_ms"] = None if sec is None else 1e3 * sec
        row.update(compile_s=first - med, peak_mb=peak / 2 ** 20,
                   mtris_s=mesh.num_triangles / med / 1e6, mrefs_s=row["refs"] / med / 1e6)
        rows.append(row)
    if len(rows) >= 2:
        x = np.array([r["triangles"] for r in rows]) / 1e6
        y = np.array([r["build_ms"] for r in rows])
        slope = float(np.polyfit(x, y, 1)[0])
    else:
        slope = None
    return {"rows": rows, "ms_per_million_triangles": slope}


def bench_animated(name, width, height, frames, packet=8):
    """Per-frame rebuild + raycast and full frames of one animation: build ms, fps by mode,
    per-stage breakdown (medians over frames 2..N; frame 1 is reported as compile time),
    and the same frames submitted and encoded as `animate` renders them (``encoded_ms``)."""
    anim = load_animation_named(name)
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
        # the same frames as `animate` renders them: submitted, encoded to sRGB bytes on
        # the device, read back once (`PendingFrame.result`), the wall clock of each; frame
        # 1 first, untimed: its encoding program is not `render`'s and compiles then
        r.submit(times[0], encode=True).result()
        encoded = []
        for t in times[1:]:
            t0 = time.perf_counter()
            r.submit(t, encode=True).result()
            encoded.append(time.perf_counter() - t0)
        out["resolution"] = list(r.resolution)
        out[mode] = {"ms": 1e3 * med("total"), "fps": 1.0 / med("total"),
                     "motion_ms": 1e3 * med("motion"),
                     "build_ms": 1e3 * med("build"), "primary_ms": 1e3 * med("primary"),
                     "shade_ms": 1e3 * med("shade"), "shadows_ms": 1e3 * med("shadows"),
                     "refs": [x.refs for x in [first] + stats],
                     "first_frame_s": first.total,
                     "compile_s": first.total - med("total"),
                     "encoded_ms": 1e3 * statistics.median(encoded) if encoded else None}
    out["build_ms"] = out["full"]["build_ms"]
    # validate the primary hits of the last frame against brute force
    frame = anim.frame(times[-1])
    grid = build_grid(frame.vertices, anim.scene.faces)
    o, d = frame.camera.rays(width, height, packet)
    hits = intersect(grid, o, d, packet_size=packet)
    out["mismatches"] = validate(grid, np.asarray(o), np.asarray(d), hits, f"{name} frame")
    return out


def bench_scale(names, width, height, runs, farm_frames=24, farm_size=(512, 512),
                farm_scene="marbles"):
    """Scale-out: one frame on 1 vs all local devices (both modes, bit-identity checked),
    2-device time per tile assignment, the iteration-count imbalance each assignment would
    have on 2..64 devices, and farm frames per minute with 1 vs 2 workers."""

    ndev = len(jax.local_devices())
    out = {"frames": [], "tiles": [], "imbalance": [], "farm": []}
    for name in names:
        anim = load_animation_named(name)
        if anim is None:
            continue
        fr = anim.frame(0.0)
        for mode in ("raycast", "full"):
            row = {"scene": name, "mode": mode, "width": width, "height": height,
                   "mismatches": 0}
            ref = None
            for dev in sorted({1, ndev}):
                r = AnimationRenderer(anim, width, height, mode=mode, devices=dev)
                first, med = time_runs(lambda: r.render(0.0)[0], runs)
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
        _, one = time_runs(lambda: intersect(grid, o, d, devices=1).t, runs)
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


def bench_watertight(n, runs, subdivisions=6, packet=8):
    """Watertightness at scale: ``n`` rays from random points inside a closed icosphere
    (``20 * 4**subdivisions`` triangles) in random directions must all hit. Random rays
    make no coherent packet, so CGT hands them to the DDA (see `cgt.INCOHERENT`)."""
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
        first, med = time_runs(run, runs)
        misses = int(np.sum(~np.asarray(out["hits"].hit)))
        rows.append({"scene": f"icosphere({subdivisions})", "triangles": int(len(f)),
                     "method": method, "rays": n, "first_s": first, "run_s": med,
                     "compile_s": max(first - med, 0.0), "mrays_s": n / med / 1e6,
                     "misses": misses, "mismatches": misses})
    return rows


def bench_gradients(names, width, height, runs, mode="full"):
    """Cost of a reverse-mode gradient of an image loss, with and without the edges' term
    (`jaxcgt.visibility`): run ms (median) and compile s of the jitted forward frame and of
    ``jax.grad`` w.r.t. vertices, and XLA's working memory (temp bytes) of each program.
    The grid is built outside, as an optimisation loop does."""
    import dataclasses

    import jax.numpy as jnp

    from .._src.render import render_frame
    rows = []
    for name in names:
        anim = load_animation_named(name)
        if anim is None:
            continue
        scene, frame = anim.scene, anim.frame(0.0)
        grid = build_grid(frame.vertices, scene.faces)

        def loss(v, silhouettes):
            fr = dataclasses.replace(frame, vertices=v)
            return jnp.mean(render_frame(scene, fr, width, height, mode=mode, grid=grid,
                                         silhouettes=silhouettes))
        programs = {"forward": jax.jit(lambda v: loss(v, False)),
                    "grad": jax.jit(jax.grad(lambda v: loss(v, False))),
                    "grad_edges": jax.jit(jax.grad(lambda v: loss(v, True)))}
        row = {"scene": name, "triangles": anim.scene.num_triangles, "width": width,
               "height": height, "mode": mode, "mismatches": 0}
        for key, fn in programs.items():
            t0 = time.perf_counter()
            compiled = fn.lower(frame.vertices).compile()
            compile_s = time.perf_counter() - t0
            _, run = time_runs(lambda: compiled(frame.vertices), runs)
            row[key] = {"ms": 1e3 * run, "compile_s": compile_s,
                        "temp_mb": compiled.memory_analysis().temp_size_in_bytes / 2**20}
        rows.append(row)
    return rows
