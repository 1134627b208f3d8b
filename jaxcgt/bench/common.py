"""What every suite shares: the machine, timing, named scenes, validation, saving."""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import sys
import time

import jax
import numpy as np

from .._src.mesh import Mesh, load_mesh
from .._src.query import intersect
from .._src.runtime import usable_cores
from .._src.scenes import (BUILTIN_ANIMATIONS, builtin_scene, icosphere, shared_animation,
                           shared_root)

#: scene name -> (paper scene, file under shared/scenes or None for built-in)
SCENES = {
    "marbles": ("Marbles (8.8K)", None),
    "cluster": (None, None),
    "hand": ("Hand (16K)", ("utah_hand", "hand_00.obj")),
    "toasters": ("Toys (11K)", ("utah_toasters", "Toasters004.obj")),
    "ben": ("Poser (78K)", ("utah_ben", "ben_00_quantized.ply")),
    "teapot": (None, ("utah_teapot", "teapot.obj")),
    "bunny": (None, ("stanford_bunny", "stanford-bunny.obj")),
}


BUILD_SCALING = ["toasters", "hand", "ico5", "brainstem", "bunny", "horse", "ico6", "ico7",
                 "buddha"]


#: subdivided built-in meshes for build scaling (20 * 4**k triangles)
ICOSPHERES = {"ico5": 5, "ico6": 6, "ico7": 7}


EXTRA_MESHES = {"horse": ("cyberware_horse", "horse.ply"),
                "buddha": ("stanford_happy_buddha", "happy_buddha_quantized.ply"),
                "sibenik": ("mcguire_sibenik", "sibenik.ply")}   # seen from inside (VIEWS)


#: animated scene -> paper scene it stands for (built-in ones need no files)
ANIMATED = {"marbles": "Marbles (8.8K)", "toys": "Toys (11K)", "hand": "Hand (16K)",
            "toasters": "Toys (11K)", "horse_poses": "Hand (16K)",
            "brainstem": "Poser (78K)", "fairy": "Fairy (174K)"}


#: Wald et al. 2006, 1024x1024 on a dual 3.2 GHz Xeon: raycast fps / full fps
PAPER_FPS = {"Hand (16K)": (34.5, 15.3), "Poser (78K)": (15.8, 7.8), "Toys (11K)": (29.3, 10.2),
             "Marbles (8.8K)": (57.1, 26.2), "Fairy (174K)": (3.4, 1.4)}


PAPER_NOTES = ("paper: CGT 6.5x-20.9x (usually 10x) faster than single-ray 3D-DDA; mailboxing "
               "cuts tests up to 2x, frustum culling 4x-9x; best packets 4x4 or 8x8; "
               "2.2M-triangle build in 110 ms")


def machine():
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    # cores: what this process can use (`usable_cores`); host_cores: the host's
    return {"cpu": cpu, "cores": usable_cores(), "host_cores": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax.__version__, "numpy": np.__version__, "platform": platform.platform(),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def time_runs(fn, runs):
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


def page_faults(fn, runs):
    """``(minor page faults, kernel ms)`` per call of ``fn`` (already run once, so compiled:
    `time_runs` did), medians of ``runs`` calls; ``(None, None)`` where the platform has
    no `resource`. XLA:CPU allocates a program's buffers on every run, and glibc maps large
    ones afresh, so a big program pays a page fault per page every time (BENCHMARKS.md,
    "Grid build: a third of a large build is page faults")."""
    try:
        import resource
    except ImportError:                                     # Windows
        return None, None
    faults, kernel = [], []
    for _ in range(max(1, runs)):
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        jax.block_until_ready(fn())
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        faults.append(r1.ru_minflt - r0.ru_minflt)
        kernel.append(1e3 * (r1.ru_stime - r0.ru_stime))
    return int(statistics.median(faults)), statistics.median(kernel)


def shared_dir():
    """The shared scenes' folder (`jaxcgt.scenes.shared_root`), or None when absent."""
    try:
        return shared_root()
    except FileNotFoundError:
        return None


def load_mesh_named(name):
    if name in SCENES and SCENES[name][1] is None:
        return builtin_scene(name)
    if name in ICOSPHERES:
        v, f = icosphere(ICOSPHERES[name])
        return Mesh(vertices=v, faces=f)
    rel = SCENES[name][1] if name in SCENES else EXTRA_MESHES[name]
    root = shared_dir()
    path = os.path.join(root, *rel) if root else None
    if path is None or not os.path.exists(path):
        return None
    return load_mesh(path)


def load_animation_named(name):
    if name in BUILTIN_ANIMATIONS:
        return BUILTIN_ANIMATIONS[name]()
    try:
        return shared_animation(name)
    except FileNotFoundError:
        return None


def validate(grid, o, d, hits, label, sample=256, seed=0):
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


def save_and_check(result, path, rows):
    """Write the JSON (when asked) and fail the run on any validation mismatch."""
    if path:
        with open(path, "w") as fh:
            json.dump(result, fh, indent=2)
    bad = sum(r["mismatches"] for r in rows)
    if bad:
        print(f"{bad} validation mismatches", file=sys.stderr)
        return 1
    return 0
