"""jaxcgt: ray tracing animated triangle scenes with Coherent Grid Traversal, in JAX.

Pipeline stages, one module each: `mesh` (I/O, topology), `grid` (per-frame rebuild),
`camera` (primary rays in packet order), `cgt` / `dda` / `brute` (traversals), `triangle`
(watertight ray/triangle test), `config` (what a query or frame is asked to do), `query`
(the `intersect` / `occluded` API), `scene` (static structure vs per-frame data, lights),
`shading`, `visibility` (edge-sampled gradients of silhouettes and creases), `render` (full
frames), `image` (PNG, GIF, MP4 out), `gltf` (skins, morph targets and glTF animation
channels in JAX), `animation` (keyframes, rigid motion), `scenes` (built-in and shared
scenes), `animate` (frame loops), `devices` (tiles and pixels over devices), `distributed`
(one frame over processes), `farm` (frames over Dask workers).

Importing jaxcgt changes no global state. On a multi-core CPU call
`jaxcgt.configure_host_devices()` first, before any JAX computation: one XLA device per
core runs the traversal 1.6-2.6x faster than XLA's own threads (see `devices`).
"""

from ._src.animate import AnimationRenderer, FrameTiming, PendingFrame, animate
from ._src.animation import (Animation, Keyframes, RigidMotion, compose, flying_objects,
                             interpolate_keyframes, load_animation, orbit_camera, view_camera)
from ._src.camera import Camera, untile
from ._src.cgt import STAT_NAMES, packet_frustum
from ._src.config import CGTConfig, RenderConfig, TraceConfig
from ._src import distributed, visibility
from ._src.devices import TILES, device_loads, tile_order
from ._src.runtime import (configure_compilation_cache, configure_fast_compile,
                           configure_host_devices, usable_cores)
from ._src.errors import MemoryBudgetError, ResultCode, check, describe
from ._src.farm import FarmReport, farm, local_cluster
from ._src.build import LEVELS, build_grid, grid_buckets
from ._src.gltf import (GltfFile, GltfMotion, Pose, axis_angle_quaternion, quaternion_multiply,
                        read_gltf)
from ._src.grid import Grid, build_grid_static, grid_resolution
from ._src.hits import Hits
from ._src.mesh import Mesh, load_mesh
from ._src.query import METHODS, PACKET_SIZES, intersect, occluded, ray_bucket
from ._src.image import save_image
from ._src.render import MODES, render, render_buffers, render_frame
from ._src.scene import (Frame, Lights, Material, Materials, Scene, headlight, load_scene,
                         make_scene, point_lights)
from ._src.scenes import (BUILTIN_ANIMATIONS, BUILTIN_SCENES, SHARED_ANIMATIONS,
                          animation_by_name, builtin_animation, builtin_scene, checker_texture,
                          default_camera, icosphere, scene_camera, shared_animation,
                          shared_root)
from ._src.shading import Surface
from ._src.shading import public_shade as shade, public_shadow_rays as shadow_rays
from ._src.shading import public_surface as surface
from ._src.shading import public_texture_lookup as texture_lookup
from ._src.triangle import intersect_triangles

__version__ = "0.1.0"

__all__ = [
    # meshes, grids, queries
    "Mesh", "load_mesh", "Grid", "build_grid", "build_grid_static", "grid_resolution",
    "grid_buckets", "LEVELS",
    "Hits", "intersect", "occluded", "ray_bucket", "intersect_triangles", "METHODS",
    "PACKET_SIZES",
    "TraceConfig", "RenderConfig", "CGTConfig", "STAT_NAMES", "packet_frustum", "ResultCode",
    "check", "describe",
    "MemoryBudgetError",
    # scenes, frames, shading, rendering
    "Camera", "untile", "Scene", "Frame", "Material", "Materials", "Lights", "point_lights",
    "make_scene", "load_scene", "Surface", "surface", "shade", "shadow_rays",
    "texture_lookup", "render", "render_frame", "render_buffers", "MODES", "headlight",
    "save_image", "visibility",
    # animation
    "Animation", "Keyframes", "RigidMotion", "compose", "flying_objects",
    "interpolate_keyframes", "load_animation", "orbit_camera", "view_camera",
    "AnimationRenderer", "FrameTiming", "PendingFrame", "animate",
    "read_gltf", "GltfFile", "GltfMotion", "Pose", "axis_angle_quaternion", "quaternion_multiply",
    # scale-out
    "configure_host_devices", "configure_compilation_cache", "configure_fast_compile",
    "usable_cores", "TILES", "tile_order",
    "device_loads", "distributed", "farm", "FarmReport",
    "local_cluster", "animation_by_name",
    # built-in scenes
    "BUILTIN_SCENES", "BUILTIN_ANIMATIONS", "SHARED_ANIMATIONS", "builtin_scene",
    "builtin_animation", "shared_animation", "shared_root", "checker_texture", "default_camera",
    "scene_camera", "icosphere",
]
