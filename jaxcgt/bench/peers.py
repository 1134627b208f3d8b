"""Peers on the same rays: Embree (embreex, through trimesh), Open3D's RaycastingScene,
trimesh's own ray test and Mitsuba 3's LLVM backend, each skipped with a hint when it is not
installed. `bench_peers` casts camera rays; `bench_incoherent` casts a user's batch of random
rays at a mesh ("cast rays, get hit points and normals")."""

from __future__ import annotations

import statistics
import time

import jax
import numpy as np

from .._src.query import intersect
from .._src.build import build_checked, build_grid, grid_buckets
from .._src.scenes import scene_camera
from .common import load_mesh_named, time_runs, validate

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


def _peer_open3d(v, f, o, d, runs):
    import open3d as o3d
    t0 = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))
    rays = o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32))
    scene.cast_rays(rays[:1])                               # builds its BVH
    build = time.perf_counter() - t0
    ts, out = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        out = scene.cast_rays(rays)       # t_hit, primitive_ids, uvs, normals
        ts.append(time.perf_counter() - t0)
    t = out["t_hit"].numpy()
    prim = np.where(np.isfinite(t), out["primitive_ids"].numpy().astype(np.int64), -1)
    return build, statistics.median(ts), prim, None


PEERS = {"embree (embreex, via trimesh)": _peer_embree, "open3d RaycastingScene": _peer_open3d,
         "trimesh ray_triangle": _peer_trimesh, "mitsuba 3 llvm_ad_rgb": _peer_mitsuba}


def peer_builds(vertices, faces, runs):
    """Median build seconds of Embree (embreex, one thread, via trimesh) and Mitsuba 3
    (LLVM) over the same triangles, where installed (None otherwise): each is timed as in
    `bench_peers`, to the first cast of one ray."""
    v, f = np.asarray(vertices, np.float32), np.asarray(faces, np.int32)
    o, d = np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32)
    out = {}
    for name, peer in (("embree", _peer_embree), ("mitsuba", _peer_mitsuba)):
        try:
            out[name] = statistics.median(peer(v, f, o, d, 1)[0] for _ in range(runs))
        except ImportError:
            out[name] = None
    return out


def _with_peers(rows, v, f, o, d, runs, ours):
    """``rows`` (jaxcgt's, the first one the reference) and a row per peer on the same rays
    ``o, d``: build and cast time, Mrays/s, the share of rays on which it hits the same
    triangle as ``ours``, and the ratios of the first row to it."""
    n = len(o)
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
    return rows


def bench_peers(name, width, height, runs, packet=8):
    """jaxcgt's CGT next to the peers on the same rays: build and cast time, Mrays/s, the
    ratio jaxcgt / peer and the share of rays on which the peer hits the same triangle."""
    mesh = load_mesh_named(name)
    if mesh is None:
        return None
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int32)
    cam = scene_camera(name, mesh)
    o, d = (np.asarray(a) for a in cam.rays(width, height, packet))
    n = len(o)
    grid = jax.block_until_ready(build_grid(mesh))
    same = grid_buckets(grid)
    _, build = time_runs(lambda: build_checked(mesh.vertices, mesh.faces, **same), runs)
    _, cast = time_runs(lambda: intersect(grid, o, d, packet_size=packet).t, runs)
    ours = np.asarray(intersect(grid, o, d, packet_size=packet).prim)
    rows = [{"tracer": f"jaxcgt CGT {packet}x{packet}", "levels": grid.levels,
             "build_ms": 1e3 * build, "cast_ms": 1e3 * cast, "mrays_s": n / cast / 1e6,
             "agree": 1.0}]
    return {"scene": name, "triangles": mesh.num_triangles, "width": width, "height": height,
            "rows": _with_peers(rows, v, f, o, d, runs, ours)}


def incoherent_rays(mesh, n, seed=0):
    """``n`` rays from random points on a sphere of twice the mesh's bounding radius
    towards random points in its bounding box: every ray a different origin and direction
    (about 60% of them hit the Stanford bunny)."""
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    o = c + 2 * r * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = lo + rng.random((n, 3)) * (hi - lo) - o
    return o.astype(np.float32), d.astype(np.float32)


def bench_incoherent(name="bunny", n=100_003, runs=3):
    """A user's batch of ``n`` incoherent rays at a mesh: jaxcgt's CGT (which hands the
    packets it cannot carry to the DDA) and DDA, with hit points and normals
    (``surface=True``), first call (compilation included) apart from later calls, next to
    the peers on the same rays."""
    mesh = load_mesh_named(name)
    if mesh is None:
        return None
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int32)
    o, d = incoherent_rays(mesh, n)
    first_build, build = time_runs(lambda: build_grid(mesh).tri_ids, runs)
    grid = build_grid(mesh)
    rows, ours = [], None
    for method in ("cgt", "dda"):
        first, cast = time_runs(lambda: intersect(grid, o, d, method=method,
                                                  surface=True).t, runs)
        hits = intersect(grid, o, d, method=method, surface=True)
        ours = np.asarray(hits.prim) if ours is None else ours
        rows.append({"tracer": f"jaxcgt {method.upper()}", "levels": grid.levels,
                     "build_ms": 1e3 * build, "first_build_ms": 1e3 * first_build,
                     "first_cast_ms": 1e3 * first, "cast_ms": 1e3 * cast,
                     "mrays_s": n / cast / 1e6,
                     "agree": float(np.mean(np.asarray(hits.prim) == ours)),
                     "hit_share": float(np.mean(np.asarray(hits.prim) >= 0)),
                     "mismatches": validate(grid, o, d, hits, f"{name}/incoherent/{method}")})
    return {"scene": name, "triangles": mesh.num_triangles, "rays": n,
            "rows": _with_peers(rows, v, f, o, d, runs, ours)}
