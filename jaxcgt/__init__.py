"""jaxcgt: ray tracing animated triangle scenes with Coherent Grid Traversal, in JAX.

Pipeline stages, one module each: `mesh` (I/O, topology), `grid` (per-frame rebuild),
`camera` (primary rays in packet order), `cgt` / `dda` / `brute` (traversals), `triangle`
(watertight ray/triangle test), `query` (the `intersect` / `occluded` API), `render`.
"""

from ._src.devices import configure_host_devices as _configure_host_devices

_configure_host_devices()      # one XLA CPU device per core (see jaxcgt/_src/devices.py)

from ._src.camera import Camera, untile  # noqa: E402
from ._src.cgt import STAT_NAMES, CGTConfig
from ._src.grid import Grid, build_grid, build_grid_static, grid_resolution
from ._src.hits import Hits
from ._src.mesh import Mesh, load_mesh
from ._src.query import METHODS, PACKET_SIZES, intersect, occluded
from ._src.render import render, save_image
from ._src.scenes import BUILTIN_SCENES, builtin_scene, default_camera, icosphere
from ._src.triangle import intersect_triangles

__version__ = "0.1.0"

__all__ = ["Camera", "untile", "STAT_NAMES", "CGTConfig", "Grid", "build_grid",
           "build_grid_static", "grid_resolution", "Hits", "Mesh", "load_mesh", "METHODS",
           "PACKET_SIZES", "intersect", "occluded", "render", "save_image", "BUILTIN_SCENES",
           "builtin_scene", "default_camera", "icosphere", "intersect_triangles"]
