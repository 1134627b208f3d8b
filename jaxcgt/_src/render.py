"""Full frames: grid rebuild, primary rays, shading, textures, shadows, image output.

A frame is the paper's "raytrace + shade + texture + shadows" (Sec. 5). The stages are
separate jitted functions so that an animation can time each of them (`render_frame` with
``timings``) while one call of `render` runs them back to back. Only the discrete searches
(grid build and traversals) are kept out of differentiation (`lax.stop_gradient` on their
inputs); everything they feed is recomputed differentiably in `shading`.
"""

from __future__ import annotations

import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from .camera import Camera, untile
from .devices import device_mesh
from .errors import (ERRORS, MemoryBudgetError, ResultCode, memory_budget, raise_in_jit,
                     result_code)
from .grid import Grid, build_grid
from .mesh import Mesh
from .numerics import safe_normalize
from .query import METHODS, PACKET_SIZES, _trace
from .scene import Frame, Material, Scene, make_scene, point_lights
from .shading import shade, shade_eye_light_scene, shadow_rays, surface, vertex_normals

__all__ = ["render", "render_frame", "render_buffers", "save_image", "shade_eye_light", "MODES",
           "headlight"]

MODES = ("raycast", "full")


def shade_eye_light(grid: Grid, directions, hits, color=(0.8, 0.8, 0.8),
                    background=(0.1, 0.1, 0.12)):
    """``(N, 3)`` radiance: albedo times ``0.15 + 0.85 |cos|`` of the geometric normal with
    the view ray (a headlight); background for misses."""
    tri = grid.tris[jnp.maximum(hits.prim, 0)]
    n = safe_normalize(jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    cos = jnp.abs(jnp.sum(n * safe_normalize(directions), axis=-1))
    rgb = jnp.asarray(color, jnp.float32) * (0.15 + 0.85 * cos)[:, None]
    return jnp.where(hits.hit[:, None], rgb, jnp.asarray(background, jnp.float32))


def headlight(camera: Camera, extent: float, strength: float = 1.0):
    """One white point light above and right of the eye, bright enough for a scene of size
    ``extent`` seen from that camera (intensity scaled by the squared distance)."""
    right, up, fwd = camera.basis()
    dist = jnp.linalg.norm(camera.target - camera.eye)
    pos = camera.eye + 0.3 * dist * (right + up)
    return point_lights(pos, strength * 1.2 * (dist * dist + (0.5 * extent) ** 2))


def _check_camera(camera):
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a jaxcgt.Camera, got {type(camera)}")
    leaves = [camera.eye, camera.target, camera.up, camera.fov]
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    eye, tgt, up, fov = (np.asarray(x, np.float64) for x in leaves)
    for name, a in (("eye", eye), ("target", tgt), ("up", up), ("fov", fov)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"camera.{name} contains NaN or inf")
    if np.linalg.norm(tgt - eye) == 0:
        raise ValueError("camera.eye and camera.target coincide")
    if np.linalg.norm(np.cross(tgt - eye, up)) <= 1e-12 * np.linalg.norm(tgt - eye):
        raise ValueError("camera.up is parallel to the view direction")
    if not 0 < float(fov) < 180:
        raise ValueError(f"camera.fov must be in (0, 180) degrees, got {float(fov)}")


def _check_lights(lights):
    if any(isinstance(x, jax.core.Tracer) for x in (lights.position, lights.intensity)):
        return
    if not (np.all(np.isfinite(np.asarray(lights.position)))
            and np.all(np.isfinite(np.asarray(lights.intensity)))):
        raise ValueError("lights contain NaN or inf")
    if np.any(np.asarray(lights.intensity) < 0):
        raise ValueError("light intensities must be non-negative")


#: bytes a frame holds per pixel at its peak (rays, hits, surface records, shadow rays and
#: shading temporaries), by mode: a full Marbles frame's peak RSS grew by 350 bytes per
#: pixel from 1024^2 to 2048^2; these leave about 2x of margin
FRAME_BYTES_PER_PIXEL = {"raycast": 400, "full": 800}


def check_image_size(width, height, mode="full", budget=None):
    """Integer, positive and within the memory budget (`errors.memory_budget`), checked
    before anything is allocated; returns ``(width, height)`` as ints."""
    for name, x in (("width", width), ("height", height)):
        if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {x!r}")
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    need = width * height * FRAME_BYTES_PER_PIXEL.get(mode, FRAME_BYTES_PER_PIXEL["full"])
    have = memory_budget(budget)
    if need > have:
        raise MemoryBudgetError(
            f"a {width}x{height} {mode} frame needs about {need / 2**30:.1f} GiB, over the "
            f"memory budget of {have / 2**30:.1f} GiB (lower the resolution, or raise "
            "JAXCGT_MEMORY_BUDGET)")
    return width, height


@functools.partial(jax.jit, static_argnames=("width", "height", "packet_size"))
def _primary(camera, width, height, packet_size):
    return camera.rays(width, height, packet_size)


def _surface_body(scene, frame, grid, o, d, prim, mode, normals=None):
    surf = surface(scene, frame.vertices, o, d, prim, normals)
    if mode != "full":
        return surf, None
    extent = jnp.max(grid.hi - grid.lo)
    return surf, shadow_rays(surf, frame.lights, extent)


def _shade_body(scene, frame, surf, d, vis, mode):
    if mode == "raycast":
        return shade_eye_light_scene(scene, surf, d)
    return shade(scene, surf, d, frame.lights, vis)


#: rows per chunk of the per-pixel stages (at most; a power of two dividing the ray count)
PIXEL_CHUNK = 4096


def pixel_plan(n: int, mesh):
    """``(chunk, mesh)`` for the per-pixel stages of ``n`` rays.

    Surface and shading run as a loop over chunks of ``chunk`` rows, the same compiled
    chunk on any number of devices: XLA compiles a whole-array stage differently for
    different row counts (measured: 1-ulp differences between 1 and 2 devices), a fixed
    chunk keeps the image bit-identical. The chunks are split over ``mesh`` when they
    divide evenly (else the stage runs on one device)."""
    chunk = PIXEL_CHUNK
    while chunk > 8 and (n % chunk or n // chunk < 16):
        chunk //= 2
    if n % chunk:
        return None, None
    ok = mesh is not None and (n // chunk) % mesh.size == 0
    return chunk, (mesh if ok else None)


def _rows(fn, chunk, *arrays):
    """``fn`` over consecutive ``chunk``-row slices of per-pixel arrays (a `lax.map`)."""
    n = jax.tree.leaves(arrays)[0].shape[0]
    split = jax.tree.map(lambda a: a.reshape((n // chunk, chunk) + a.shape[1:]), arrays)
    out = jax.lax.map(lambda xs: fn(*xs), split)
    return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), out)


def _by_pixel(fn, chunk, mesh, replicated, pixels):
    """``fn(*replicated, *pixels)`` chunk by chunk, on each device's rows of ``pixels``."""
    def run(*args):
        rep, pix = args[:len(replicated)], args[len(replicated):]
        return _rows(lambda *xs: fn(*rep, *xs), chunk, *pix)
    if mesh is None:
        return run(*replicated, *pixels)
    P = PartitionSpec
    return jax.shard_map(run, mesh=mesh, in_specs=(P(),) * len(replicated) + (P("rays"),)
                         * len(pixels), out_specs=P("rays"), check_vma=False)(
                             *replicated, *pixels)


@functools.partial(jax.jit, static_argnames=("mode", "chunk", "mesh"))
def _surface_and_shadow_rays(scene, frame, grid, o, d, prim, mode, chunk=None, mesh=None):
    """Surface record, and shadow rays ``(L * N, ...)`` in light-major order."""
    if chunk is None:
        return _surface_body(scene, frame, grid, o, d, prim, mode)
    normals = vertex_normals(frame.vertices, scene.faces)

    def body(scene, frame, grid, normals, o, d, prim):
        surf, sr = _surface_body(scene, frame, grid, o, d, prim, mode, normals)
        if sr is None:
            return surf, None
        n, nl = o.shape[0], frame.lights.count      # per pixel: (n, L, ...)
        rays = tuple(x.reshape((nl, n) + x.shape[1:]).swapaxes(0, 1) for x in sr[:4])
        return surf, rays + (sr[4].T,)
    surf, sr = _by_pixel(body, chunk, mesh, (scene, frame, grid, normals), (o, d, prim))
    if sr is None:
        return surf, None
    sr = tuple(x.swapaxes(0, 1) for x in sr)
    return surf, tuple(x.reshape((-1,) + x.shape[2:]) for x in sr[:4]) + (sr[4],)


@functools.partial(jax.jit, static_argnames=("mode", "chunk", "mesh"))
def _shade(scene, frame, surf, d, occluded, mode, chunk=None, mesh=None):
    n = surf.t.shape[0]
    vis = None if occluded is None else 1.0 - occluded.reshape(-1, n).astype(jnp.float32)
    if chunk is None:
        return _shade_body(scene, frame, surf, d, vis, mode)
    if vis is None:
        return _by_pixel(lambda sc, fr, su, dd: _shade_body(sc, fr, su, dd, None, mode),
                         chunk, mesh, (scene, frame), (surf, d))
    return _by_pixel(lambda sc, fr, su, dd, v: _shade_body(sc, fr, su, dd, v.T, mode),
                     chunk, mesh, (scene, frame), (surf, d, vis.T))


@functools.partial(jax.jit, static_argnames=("width", "height", "packet_size"))
def _untile(rgb, width, height, packet_size):
    return untile(rgb, width, height, packet_size)


def _grid_for(scene, frame, grid, kw):
    if grid is not None:
        if not isinstance(grid, Grid):
            raise TypeError(f"grid must be a jaxcgt.Grid, got {type(grid)}")
        return grid
    v = jax.lax.stop_gradient(frame.vertices)
    return build_grid(v, scene.faces, **kw)


def _check_frame(scene, frame, width, height, mode, method, packet_size):
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if packet_size not in PACKET_SIZES:
        raise ValueError(f"packet_size must be one of {PACKET_SIZES}, got {packet_size!r}")
    if not isinstance(scene, Scene) or not isinstance(frame, Frame):
        raise TypeError("render_frame needs a jaxcgt.Scene and a jaxcgt.Frame")
    check_image_size(width, height, mode)
    if tuple(frame.vertices.shape) != (scene.num_vertices, 3):
        raise ValueError(f"frame.vertices must have shape ({scene.num_vertices}, 3), got "
                         f"{tuple(frame.vertices.shape)}")
    if not isinstance(frame.vertices, jax.core.Tracer):
        if not np.all(np.isfinite(np.asarray(frame.vertices))):
            raise ValueError("frame.vertices contain NaN or inf")
    _check_camera(frame.camera)
    _check_lights(frame.lights)


def _frame_code(grid, frame):
    """Result code of a frame's values (checked on device: under jit they are unknown)."""
    cam = frame.camera
    bad_cam = ~(jnp.all(jnp.isfinite(cam.eye)) & jnp.all(jnp.isfinite(cam.target))
                & jnp.all(jnp.isfinite(cam.up)) & jnp.isfinite(cam.fov))
    bad_lights = ~(jnp.all(jnp.isfinite(frame.lights.position))
                   & jnp.all(jnp.isfinite(frame.lights.intensity))
                   & jnp.all(frame.lights.intensity >= 0))
    code = result_code(grid, vertices=frame.vertices)
    return code | jnp.where(bad_cam | bad_lights, ResultCode.BAD_FRAME, 0)


def _pixel_plan(o, grid, tree, devices):
    """`pixel_plan` for a frame, or ``(None, None)`` (whole-array stages on one device)
    under an outer trace (``tree``: any pytree whose tracers rule it out). With several
    processes each shades the whole frame."""
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((o, grid, tree)))
    if traced:
        return None, None
    mesh = device_mesh(devices) if jax.process_count() == 1 else None
    return pixel_plan(o.shape[0], mesh)


def _render_core(scene, frame, width, height, mode, grid, method, packet_size, shadows,
                 timings, grid_kwargs, errors="raise", devices=None, tiles="interleaved"):
    """Tiled ``(rgb (N, 3), Surface, origins, directions, occluded, code)`` of a frame."""
    if errors not in ERRORS:
        raise ValueError(f"errors must be one of {ERRORS}, got {errors!r}")
    _check_frame(scene, frame, width, height, mode, method, packet_size)
    sync = timings is not None
    clock = [time.perf_counter()]

    def lap(name, value):
        if sync:
            jax.block_until_ready(value)
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + now - clock[0]
            clock[0] = now
        return value

    grid = lap("build", _grid_for(scene, frame, grid, grid_kwargs or {}))
    f32 = lambda x: jax.lax.stop_gradient(x).astype(jnp.float32)      # noqa: E731
    o, d = _primary(frame.camera, int(width), int(height), packet_size)
    n = o.shape[0]
    chunk, mesh = _pixel_plan(o, grid, (scene, frame), devices)
    if mesh is not None:
        rows = NamedSharding(mesh, PartitionSpec("rays"))
        o, d = jax.device_put(o, rows), jax.device_put(d, rows)
    hits, _, _ = _trace(grid, f32(o), f32(d), jnp.zeros(n), jnp.full(n, jnp.inf), method,
                        packet_size, False, False, True, True, devices, tiles)
    prim = lap("primary", hits.prim)
    surf, srays = _surface_and_shadow_rays(scene, frame, grid, o, d, prim, mode, chunk,
                                           mesh)
    occ = None
    if mode == "full" and shadows and frame.lights.count > 0:
        lap("shade", srays)
        so, sd, t0, t1, _ = (f32(x) for x in srays)
        occ = lap("shadows", _trace(grid, so, sd, t0, t1, method, packet_size, True, False,
                                    True, True, devices, tiles)[0].prim >= 0)
    rgb = _shade(scene, frame, surf, d, occ, mode, chunk, mesh)
    code = None
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((frame, grid)))
    if traced or errors == "return":
        code = _frame_code(grid, frame)
        rgb = jnp.where(code == 0, rgb, jnp.nan)          # never a plausible wrong picture
        if errors == "raise":
            rgb = raise_in_jit(code, rgb)
    return lap("shade", rgb), surf, o, d, occ, code


def render_frame(scene: Scene, frame: Frame, width: int, height: int, *, mode: str = "full",
                 grid: Grid | None = None, method: str = "cgt", packet_size: int = 8,
                 shadows: bool = True, timings: dict | None = None, grid_kwargs=None,
                 errors: str = "raise", devices=None, tiles: str = "interleaved"):
    """Render one frame of a `Scene`: ``(H, W, 3) float32`` linear radiance.

    Args:
      mode: ``"raycast"`` (primary rays, eye-light shading: the paper's first number) or
        ``"full"`` (Lambert + Blinn-Phong, textures, one shadow ray per light per hit).
      grid: a grid over ``frame.vertices`` (built here when None, from scratch: no refit).
        Inside `jax.jit` pass one (built outside, or with static ``resolution`` and
        ``capacity`` in ``grid_kwargs``). A grid built here takes its resolution from this
        frame's bounds, so a loop over frames may recompile when they change: animation
        loops should use `AnimationRenderer`, which fixes the resolution once.
      shadows: trace shadow rays in ``"full"`` mode (False: every light visible).
      timings: a dict to fill with seconds per stage (``build``, ``primary``, ``shade``,
        ``shadows``); stages are then synchronised one by one, which costs a little.
      grid_kwargs: passed to `build_grid` (``resolution``, ``capacity``, ...).
      errors: ``"raise"``: bad values raise (on the host, or when a jitted computation
        runs); ``"return"``: return ``(image, code)`` (a `ResultCode`; the image is NaN
        when the code fails).
      devices, tiles: the devices a frame's tiles run on, as in `jaxcgt.intersect` (the
        traversals shard their packets, surface and shading their rows); the image does
        not depend on them. After
        `jax.distributed.initialize` every process must call this alike (see
        `jaxcgt.distributed`).
    """
    out = _render_core(scene, frame, width, height, mode, grid, method, packet_size,
                       shadows, timings, grid_kwargs, errors, devices, tiles)
    img = _untile(out[0], int(width), int(height), packet_size)
    return (img, out[-1]) if errors == "return" else img


def render_buffers(scene: Scene, frame: Frame, width: int, height: int, *,
                   mode: str = "full", grid: Grid | None = None, method: str = "cgt",
                   packet_size: int = 8, shadows: bool = True, grid_kwargs=None,
                   devices=None, tiles: str = "interleaved") -> dict:
    """The image and its geometry buffers, all ``(H, W, ...)`` and differentiable where
    continuous: ``rgb``; ``depth`` (distance along the camera's forward axis) and ``t``
    (along the unit ray), both ``inf`` on a miss; ``position``, ``normal`` (shading),
    ``geometric`` normal, ``uv``; and the discrete ``prim`` (``-1``), ``hit`` and
    ``occluded`` ``(H, W, L)`` (True where light ``l`` is blocked; all False without
    shadow rays)."""
    rgb, surf, o, d, occ, _ = _render_core(scene, frame, width, height, mode, grid, method,
                                           packet_size, shadows, None, grid_kwargs,
                                           "raise", devices, tiles)
    _, _, fwd = frame.camera.basis()
    depth = jnp.where(surf.hit, jnp.sum((surf.position - o) * fwd, axis=-1), jnp.inf)
    out = {"rgb": rgb, "depth": depth, "t": surf.t, "position": surf.position,
           "normal": surf.shading, "geometric": surf.geometric, "uv": surf.uv,
           "prim": surf.prim, "hit": surf.hit}
    n, nl = surf.t.shape[0], frame.lights.count
    out["occluded"] = (jnp.zeros((n, nl), bool) if occ is None
                       else occ.reshape(nl, n).T)
    return {k: _untile(v, int(width), int(height), packet_size) for k, v in out.items()}


def _mesh_frame(mesh: Mesh, camera: Camera, lights):
    scene, v = make_scene([(mesh, Material())])
    if lights is None:
        vv = np.asarray(v)
        lights = headlight(camera, float(np.linalg.norm(vv.max(0) - vv.min(0))))
    return scene, Frame(vertices=v, camera=camera, lights=lights)


def render(subject, camera, width: int, height: int, *, mode: str | None = None,
           method: str = "cgt", packet_size: int = 8, lights=None, grid: Grid | None = None,
           devices=None, tiles: str = "interleaved", **kwargs):
    """Render an ``(H, W, 3) float32`` image (linear radiance).

    ``render(scene, frame, W, H)`` renders a `Scene` with a `Frame` (default
    ``mode="full"``, see `render_frame` for the keyword arguments);
    ``render(mesh_or_grid, camera, W, H)`` renders a bare `Mesh` or `Grid` with a grey
    eye-light (default ``mode="raycast"``; ``"full"`` on a `Mesh` adds ``lights``, by
    default a `headlight`, and shadows). ``devices`` and ``tiles`` shard the traversals'
    packets as in `jaxcgt.intersect`.
    """
    if isinstance(subject, Scene):
        if not isinstance(camera, Frame):
            raise TypeError("render(scene, frame, ...): the second argument must be a "
                            f"jaxcgt.Frame, got {type(camera)}")
        if lights is not None:
            raise ValueError("a Scene's lights are in its Frame: pass Frame(lights=...)")
        return render_frame(subject, camera, width, height, mode=mode or "full",
                            method=method, packet_size=packet_size, grid=grid,
                            devices=devices, tiles=tiles, **kwargs)
    mode = mode or "raycast"
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    check_image_size(width, height, mode)
    _check_camera(camera)
    if isinstance(subject, Mesh) and mode == "full":
        scene, frame = _mesh_frame(subject, camera, lights)
        return render_frame(scene, frame, width, height, mode=mode, method=method,
                            packet_size=packet_size, grid=grid, devices=devices, tiles=tiles,
                            **kwargs)
    if isinstance(subject, Grid):
        if mode == "full":
            raise ValueError("mode='full' needs a Mesh or a Scene (a Grid has no materials)")
        grid = subject
    elif isinstance(subject, Mesh):
        grid = grid if grid is not None else build_grid(subject)
    else:
        raise TypeError(f"cannot render a {type(subject)}: pass a Scene, a Mesh or a Grid")
    o, d = _primary(camera, int(width), int(height), packet_size)
    from .query import intersect
    hits = intersect(grid, o, d, method=method, packet_size=packet_size, devices=devices,
                     tiles=tiles)
    rgb = shade_eye_light(grid, d, hits)
    return _untile(rgb, int(width), int(height), packet_size)


def save_image(path, img, gamma: bool = True) -> None:
    """Write an ``(H, W, 3)`` float image in [0, 1] (linear; sRGB-encoded when ``gamma``)
    to PNG (or any format Pillow knows from the extension)."""
    from PIL import Image

    Image.fromarray(to_uint8(img, gamma)).save(_prepare_path(path))


def to_uint8(img, gamma: bool = True) -> np.ndarray:
    """``(H, W, 3) uint8`` of a linear float image (clipped to [0, 1], sRGB-encoded)."""
    a = np.asarray(img, np.float32)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"image must have shape (H, W, 3), got {a.shape}")
    if np.isnan(a).any():
        raise ValueError(f"image has {int(np.isnan(a).any(axis=-1).sum())} NaN pixels (a "
                         "failed render is NaN on purpose: check its result code)")
    a = np.clip(a, 0.0, 1.0)
    if gamma:
        a = np.where(a <= 0.0031308, 12.92 * a, 1.055 * a ** (1 / 2.4) - 0.055)
    return (a * 255 + 0.5).astype(np.uint8)


def _prepare_path(path):
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    return path
