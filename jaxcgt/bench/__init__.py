"""Benchmark suite: ``jaxcgt bench`` (or ``python -m jaxcgt.bench``).

Reproduces the paper's per-scene figures (build time, raycast fps, CGT vs single-ray DDA,
packet sizes, triangle tests with and without mailboxing and culling) on the shared and
built-in scenes, printing markdown tables and writing every figure as JSON. Compile time is
reported apart from run time (median of several runs after a warm-up), and every method's
hits are validated against brute force on a sample of rays: a mismatch fails the run.

Modules: `common` (machine, timing, named scenes, validation), `suites` (what is measured),
`peers` (Embree, trimesh, Mitsuba on the same rays), `report` (Markdown), `cli` (flags).
Results of past runs, and the scripts that made them, are in the repository's ``bench/``.
"""

from .cli import main
from .peers import PEERS, bench_peers
from .report import (markdown, markdown_animated, markdown_builds, markdown_peers,
                     markdown_scale, markdown_watertight)
from .suites import (bench_animated, bench_build_scaling, bench_devices, bench_scale,
                     bench_scene, bench_watertight)

__all__ = ["main", "PEERS", "bench_peers", "bench_scene", "bench_devices",
           "bench_build_scaling", "bench_animated", "bench_scale", "bench_watertight",
           "markdown", "markdown_animated", "markdown_builds", "markdown_peers",
           "markdown_scale", "markdown_watertight"]
