"""Full frames: grid rebuild, primary rays, shading, textures, shadows.

A frame is the paper's "raytrace + shade + texture + shadows" (Sec. 5). The stages are
separate jitted functions so that an animation can time each of them (`render_frame` with
``timings``) while one call of `render` runs them back to back. Only the discrete searches
(grid build and traversals) are kept out of differentiation (`lax.stop_gradient` on their
inputs); everything they feed is recomputed differentiably in `shading`.

`check_frame` validates a frame's data once (the `Scene`'s tables, vertices, camera, lights,
image size), and the stages below run on checked data. Rows are shaded over the devices by
`devices.pixel_plan`; images go out through `image`.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from .camera import Camera, bad_camera, check_camera, padded_size, untile
from .config import MODES, RenderConfig, one_of, resolve, traced
from .devices import (by_pixel, device_mesh, on_mesh, reorder_packets, row_plan,
                      tile_order)
from .errors import (ERRORS, MemoryBudgetError, ResultCode, check, memory_budget,
                     raise_in_jit, result_code)
from .build import build_checked, build_grid, known_value, values_known
from .grid import Grid
from .mesh import Mesh, check_vertices, is_trimesh
from .image import srgb_bytes
from .numerics import fence
from .runtime import relieve_memory_maps
from .query import run_query, trace
from .scene import (Frame, Lights, Material, Scene, check_lights, check_scene, headlight,
                    make_scene)
from .shading import (combine, face_table, shade_eye_light, shade_eye_light_scene,
                      shade_terms, shadow_directions, shadow_ends, surface)
from .visibility import attach

__all__ = ["render", "render_frame", "render_buffers", "render_tiled", "check_frame",
           "check_image_size", "MODES"]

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


def check_frame(scene, frame, width, height, mode="full", errors="raise", values=True):
    """The per-frame checks, once per frame: types, image size, the scene's tables
    (`check_scene`), vertex positions (on the host unless traced), camera and lights.
    ``values=False`` checks types and shapes only (no device array is read; the frame's
    result code checks the values on the device). Returns ``(width, height)`` as ints."""
    one_of("errors", errors, ERRORS)
    if not isinstance(scene, Scene) or not isinstance(frame, Frame):
        raise TypeError("render_frame needs a jaxcgt.Scene and a jaxcgt.Frame")
    check_scene(scene, values=values)
    width, height = check_image_size(width, height, mode)
    if tuple(frame.vertices.shape) != (scene.num_vertices, 3):
        raise ValueError(f"frame.vertices must have shape ({scene.num_vertices}, 3), got "
                         f"{tuple(frame.vertices.shape)}")
    if not values:
        if not isinstance(frame.camera, Camera) or not isinstance(frame.lights, Lights):
            raise TypeError("frame.camera must be a jaxcgt.Camera and frame.lights "
                            "jaxcgt.Lights")
        return width, height
    check_vertices(frame.vertices, "frame.vertices")
    check_camera(frame.camera)
    check_lights(frame.lights)
    return width, height


def _primary_rays(camera, width, height, packet_size, order=None):
    """A frame's primary rays in tile order, or with ``order`` (packet indices) in that
    order of their packets (`_dealing`)."""
    o, d = camera.rays(width, height, packet_size)
    if order is None:
        return o, d
    R = packet_size ** 2
    return reorder_packets(o, R, order), reorder_packets(d, R, order)


_PRIMARY_STATIC = ("width", "height", "packet_size")
_primary = jax.jit(_primary_rays, static_argnames=_PRIMARY_STATIC)


@functools.lru_cache(maxsize=8)
def _primary_split(rows):
    """`_primary` with its rays made split over the devices as ``rows`` (a sharding), each
    device making its own: Marbles at 1024x1024 on two devices, 7.4 / 9.9 ms (min /
    median) against 8.8 / 16.8 made on one device and then split."""
    return jax.jit(_primary_rays, static_argnames=_PRIMARY_STATIC, out_shardings=(rows, rows))


def _traversal_mesh(config, scene, frame, grid):
    """The devices the traversals of a frame under an eager ``jax.grad`` / ``jvp`` shard
    over, or None. Its per-pixel stages run on one device (traced values), but the rays'
    values are known (the traversals take them through `lax.stop_gradient`), so `trace`
    splits them over all local devices. The frame then makes and splits its rays as the
    same frame of concrete values does (`_dealing`), and its traversals are the programs
    that frame compiled: dealt one way and the other, a full frame and its gradient
    compiled 4 traversal programs, now 2."""
    if (jax.process_count() > 1 or not traced(scene, frame)
            or not values_known(grid, frame.camera)):
        return None           # several processes, concrete values, or under jit / vmap
    return device_mesh(config.devices, False)


def _dealing(n: int, packet: int, devmesh, tiles: str):
    """``(order, inverse)`` of a frame's packets, when its rays are made in the order the
    traversals deal packets to devices (``tiles``) instead of tile order, or None.

    A frame's rows are sharded as contiguous blocks (surface, shading and shadow rays run
    on the rows each device holds), and the traversal deals packets out of them in its
    interleaved order: every trace regrouped half of its rays across devices and back,
    through host collectives. Made in that order from the start, the rays are traced as
    contiguous blocks, every packet still on the device the interleaving gives it; only the
    results a caller gets are put back in tile order. Marbles' primary rays on 2 devices:
    190 against 163 ms (the same as contiguous dealing's 167: the interleaving's balance
    costs nothing here, its shuffle did); Hand's 160 against 146."""
    if devmesh is None or devmesh.size == 1 or tiles == "contiguous" or n % packet:
        return None
    npk = n // packet
    if npk % devmesh.size:
        return None
    order, inverse = _deal_order(npk, devmesh.size, tiles)
    return jnp.asarray(order), jnp.asarray(inverse)


@functools.lru_cache(maxsize=16)
def _deal_order(num_packets: int, num_devices: int, tiles: str):
    """`tile_order` and its inverse as int32 (made once per frame size, not per frame)."""
    order = tile_order(num_packets, num_devices, tiles).astype(np.int32)
    return order, np.argsort(order).astype(np.int32)


@functools.partial(jax.jit, static_argnames=("packet",))
def _undeal(tree, inverse, packet):
    """Per-row arrays of a dealt frame (`_dealing`) back in tile order."""
    return jax.tree.map(lambda a: reorder_packets(a, packet, inverse), tree)


@functools.partial(jax.jit, static_argnames=("packet",))
def _undeal_lights(occluded, inverse, packet):
    """Light-major ``(L * N,)`` results of a dealt frame back in tile order."""
    lights = occluded.shape[0] // (inverse.shape[0] * packet)
    return occluded.reshape(lights, -1, packet)[:, inverse].reshape(-1)


def _record(surf, records, distance):
    """What a frame's pixel pass keeps of the surface record: all of it, its hit distance
    (`t`, which only the edges' derivatives read), or nothing (one output fewer out of
    its chunks)."""
    return surf if records else (surf.t if distance else None)


@functools.partial(jax.jit, static_argnames=("packet", "shadows", "records", "chunk",
                                             "devmesh", "distance"))
def _full_pixels(scene, frame, grid, o, d, prim, packet, shadows, records, chunk=None,
                 devmesh=None, distance=True):
    """A full frame's pixels up to its shadow rays, in one pass over them: ``(base, terms,
    record, shadow rays)``, the radiance in parts (`shade_terms`, ``(N, 3)`` and ``(N, L,
    3)``), the surface record (`_record`: all of it, ``t (N,)`` or None) and, with
    ``shadows``, the shadow rays ``(L * N, ...)`` in tile-major order (`shadow_rays` with
    ``packet``: their directions made chunk by chunk on the rows each device shades, their
    origins and intervals after the chunks). The record and the shading were two passes,
    the whole record stored by one and read by the other."""
    extent = jnp.max(grid.hi - grid.lo)
    nl = frame.lights.count

    def body(sc, fr, tb, ext, o, d, p):
        surf = fence(surface(sc, fr.vertices, o, d, p, table=tb), sc.faces)
        base, terms = shade_terms(sc, surf, d, fr.lights)
        rays = None
        if shadows:             # tile-major (T, L, P, ...) as (N, L, ...) rows of the chunk
            c = p.shape[0]
            sd, active = shadow_directions(surf, fr.lights, ext, packet)
            rays = (sd.reshape(c, nl, 3), active.reshape(c, nl))
        return base, terms, _record(surf, records, distance), rays

    table = face_table(scene, frame.vertices)
    base, terms, rec, rays = by_pixel(body, chunk, devmesh, (scene, frame, table, extent),
                                      (o, d, prim), miss=2)
    if rays is not None:             # the whole frame's tiles, each tile-major: (L * N, ...)
        sd, active = rays
        so, t0, t1 = shadow_ends(active.reshape(-1, nl, packet), frame.lights)
        rays = tuple(x.reshape((nl * prim.shape[0],) + x.shape[3:]) for x in
                     (so, sd.reshape(so.shape), t0, t1))
    return base, terms, rec, rays


def _combine(base, terms, occluded, lights, packet):
    """A full frame's radiance: `combine` with the tile-major shadow results (None: every
    light visible)."""
    if occluded is None:
        return combine(base, terms)
    occ = occluded.reshape(-1, lights, packet).swapaxes(1, 2).reshape(-1, lights)
    return combine(base, terms, 1.0 - occ.astype(base.dtype))


@functools.partial(jax.jit, static_argnames=("lights", "packet", "image"))
def _finish(rgb, terms, occluded, code, inverse, lights, packet, image=None):
    """A frame's last program, ``(image, NaN pixel count or None)``: the radiance
    (``terms``: `_combine` it with ``rgb`` as its base; None: ``rgb`` is the radiance),
    NaN where ``code`` is set (None: no code), back in tile order (``inverse`` of
    `_dealing`, or None) and, with ``image`` ``(width, height, packet size, kind)``, as
    an ``(H, W, 3)`` image, of floats (kind ``"float"``) or of sRGB bytes (``"srgb"``:
    encoded in tile order, on the rows each device holds, so a quarter of the bytes move).
    Without ``image``: in tile order. As five programs (combine, NaN, order, untile,
    encode), each wrote a fresh image: 56-61 ms of a 1024x1024 frame on two devices, 13 in
    one."""
    if terms is not None:
        rgb = _combine(rgb, terms, occluded, lights, packet)
    if code is not None:
        rgb = jnp.where(code == 0, rgb, jnp.nan)          # never a plausible wrong picture
    nan = None
    if image is not None and image[3] == "srgb":
        rgb, nan = srgb_bytes(rgb)
    if inverse is not None:
        rgb = reorder_packets(rgb, packet, inverse)
    if image is not None:
        rgb = untile(rgb, *image[:3])
    return rgb, nan


@functools.partial(jax.jit, static_argnames=("records", "chunk", "devmesh", "distance"))
def _raycast_pixels(scene, frame, o, d, prim, records, chunk=None, devmesh=None,
                    distance=True):
    """A raycast frame's ``(rgb, t)`` straight from its hits: the surface record and the
    eye light in one pass over the pixels, keeping only what an image needs (the whole
    record, stored and read back by a second pass, cost 77 ms on Marbles at 1024x1024;
    shading normals, texture coordinates and vertex normals are not needed here). With
    ``records``: ``(rgb, Surface)``, the whole record; without ``distance`` either,
    ``(rgb, None)``."""
    def body(sc, fr, tb, o, d, p):
        surf = surface(sc, fr.vertices, o, d, p, geometric_only=not records, table=tb)
        return shade_eye_light_scene(sc, surf, d), _record(surf, records, distance)
    table = face_table(scene, frame.vertices, geometric_only=not records)
    return by_pixel(body, chunk, devmesh, (scene, frame, table), (o, d, prim), miss=2)


@functools.partial(jax.jit, static_argnames=("lights", "packet"))
def _light_major(occluded, lights, packet):
    """Tile-major shadow results (`shadow_rays` with ``packet``) as ``(L * N,)``."""
    return occluded.reshape(-1, lights, packet).swapaxes(0, 1).reshape(-1)


def _frame_code(grid, frame):
    """Result code of a frame's values (checked on device: under jit they are unknown)."""
    bad_cam = bad_camera(frame.camera)
    bad_lights = ~(jnp.all(jnp.isfinite(frame.lights.position))
                   & jnp.all(jnp.isfinite(frame.lights.intensity))
                   & jnp.all(frame.lights.intensity >= 0))
    code = result_code(grid, vertices=frame.vertices)
    return code | jnp.where(bad_cam | bad_lights, ResultCode.BAD_FRAME, 0)


def render_tiled(scene: Scene, frame: Frame, width: int, height: int, config: RenderConfig,
                 grid: Grid | None = None, timings: dict | None = None,
                 grid_kwargs=None, errors: str = "raise", records: bool = True,
                 distance: bool = True, image: str | None = None):
    """The frame pipeline on data `check_frame` passed: ``(rgb (N, 3), Surface,
    origins, directions, occluded, code, grid)``, all in tile order (see
    `jaxcgt.untile`). With ``records=False`` the second value is only the surface's hit
    distance ``t (N,)`` (None too without ``distance``) and origins, directions and
    occluded are None (what an image needs; a frame traced over several devices then
    puts only those back in tile order, see `_dealing`: the distance's share of that
    cost 6 ms of 16 at 1024x1024 on two devices). ``image``: the first value is instead
    the ``(H, W, 3)`` image, ``"float"`` radiance or ``"srgb"`` ``(uint8 bytes, NaN pixel
    count)``, made by the frame's last program (`_finish`)."""
    sync = timings is not None
    clock = [time.perf_counter()]

    def lap(name, value):
        if sync:
            jax.block_until_ready(value)
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + now - clock[0]
            clock[0] = now
        return value

    if grid is None:
        grid = build_checked(jax.lax.stop_gradient(frame.vertices), scene.faces,
                             **(grid_kwargs or {}))
    elif not isinstance(grid, Grid):
        raise TypeError(f"grid must be a jaxcgt.Grid, got {type(grid)}")
    grid = lap("build", grid)
    everywhere = device_mesh(config.devices, traced(scene, frame, grid))   # the traversals'
    if everywhere is not None and jax.process_count() == 1:
        scene, frame, grid = on_mesh((scene, frame, grid), everywhere)
    f32 = lambda x: jax.lax.stop_gradient(x).astype(jnp.float32)      # noqa: E731
    P = config.packet_size
    n = int(np.prod(padded_size(int(width), int(height), P)))
    packet = P * P
    chunk, devmesh = row_plan(n, (grid, scene, frame), config.devices, packet)
    tmesh = devmesh if devmesh is not None else _traversal_mesh(config, scene, frame,
                                                                    grid)
    deal = _dealing(n, packet, tmesh, config.tiles)
    make = (_primary if devmesh is None else
            _primary_split(NamedSharding(devmesh, PartitionSpec("rays"))))
    o, d = make(frame.camera, int(width), int(height), P, None if deal is None else deal[0])
    rows = f32
    if deal is not None:             # rays made in the traversal's device order
        config = dataclasses.replace(config, tiles="contiguous")
        if devmesh is None:          # split as a frame's own are (`_traversal_mesh`)
            split = NamedSharding(tmesh, PartitionSpec("rays"))
            rows = lambda x: jax.device_put(f32(x), split)            # noqa: E731
    hits, _, _ = trace(grid, rows(o), rows(d), jnp.zeros(n), jnp.full(n, jnp.inf), config,
                       record=False)
    prim = lap("primary", hits.prim)
    terms = occ = None
    nl = frame.lights.count
    if config.mode == "raycast":
        rgb, surf = _raycast_pixels(scene, frame, o, d, prim, records, chunk, devmesh,
                                    distance)
    else:
        shadows = config.shadows and nl > 0
        rgb, terms, surf, srays = _full_pixels(scene, frame, grid, o, d, prim, packet,
                                               shadows, records, chunk, devmesh, distance)
        if shadows:
            lap("shade", srays)
            so, sd, t0, t1 = (rows(x) for x in srays)
            occ = trace(grid, so, sd, t0, t1, config, any_hit=True)[0].prim >= 0
            occ = lap("shadows", occ)
    code = None
    if traced(frame, grid) or errors == "return":
        code = _frame_code(grid, frame)
    inverse = None if deal is None else deal[1]
    rgb, nan = _finish(rgb, terms, occ, code, inverse, nl, packet,
                       None if image is None else (int(width), int(height), P, image))
    if code is not None and errors == "raise":
        rgb = raise_in_jit(code, rgb)
    if nan is not None:
        rgb = (rgb, nan)
    if not records:                      # the passes kept only what `_record` said
        o, d, occ = None, None, None
    elif occ is not None:
        occ = _light_major(occ, nl, packet)
    if deal is not None and any(x is not None for x in (surf, o, d)):   # tile order
        surf, o, d = _undeal((surf, o, d), inverse, packet)
        occ = None if occ is None else _undeal_lights(occ, inverse, packet)
    return lap("shade", rgb), surf, o, d, occ, code, grid


def render_frame(scene: Scene, frame: Frame, width: int, height: int, *,
                 config: RenderConfig | None = None, mode: str | None = None,
                 method: str | None = None, packet_size: int | None = None,
                 shadows: bool | None = None, devices=None, tiles: str | None = None,
                 grid: Grid | None = None, timings: dict | None = None, grid_kwargs=None,
                 errors: str = "raise", silhouettes: bool | None = None):
    """Render one frame of a `Scene`: ``(H, W, 3) float32`` linear radiance.

    Args:
      config: a `jaxcgt.RenderConfig` (default ``RenderConfig()``); ``mode``, ``method``,
        ``packet_size``, ``shadows``, ``devices`` and ``tiles``, when given, replace its
        fields. ``mode`` is ``"raycast"`` (primary rays, eye-light shading: the paper's
        first number) or ``"full"`` (Lambert + Blinn-Phong, textures, one shadow ray per
        light per hit; ``shadows=False``: every light visible). ``silhouettes``
        (default True): derivatives of the image include its edges' motion
        (`jaxcgt.visibility`; False: only the shading at fixed visibility, as each pixel's
        centre sees it). ``devices``/``tiles``
        place a frame's tiles as in `jaxcgt.intersect` (the traversals shard their
        packets, surface and shading their rows); the image does not depend on them.
        After `jax.distributed.initialize` every process must call this alike (see
        `jaxcgt.distributed`).
      grid: a grid over ``frame.vertices`` (built here when None, from scratch: no refit).
        Inside `jax.jit` pass one (built outside, or with static ``resolution`` and
        ``capacity`` in ``grid_kwargs``). A grid built here keeps the structure of the
        last frames' grids while this frame's heuristic resolution stays near theirs
        (`build_grid`'s ``reuse``), so a loop over frames compiles nothing after the first;
        `AnimationRenderer` fixes the resolution once and pads the buckets.
      timings: a dict to fill with seconds per stage (``build``, ``primary``, ``shade``,
        ``shadows``); stages are then synchronised one by one, which costs a little.
      grid_kwargs: passed to `build_grid` (``resolution``, ``capacity``, ...).
      errors: ``"raise"``: bad values raise (on the host, or when a jitted computation
        runs); ``"return"``: return ``(image, code)`` (a `ResultCode`; the image is NaN
        when the code fails).
    """
    relieve_memory_maps()
    config = resolve(RenderConfig, config, mode=mode, method=method, packet_size=packet_size,
                     shadows=shadows, devices=devices, tiles=tiles, silhouettes=silhouettes)
    if _as_program(scene, frame, grid, timings):
        return _run_program(_frame_program, scene, frame, width, height, config, grid,
                            errors)
    return _frame(scene, frame, width, height, config, grid, timings, grid_kwargs, errors)


def _as_program(scene, frame, grid, timings=None) -> bool:
    """Whether a frame is rendered as one compiled program (`_frame_program`): when its
    inputs are traced (``jax.grad``, ``jvp``, ``vmap`` called without ``jax.jit``) and its
    grid is given. Else the stages' own programs run with the glue between them op by op,
    the derivatives' as well: ``jax.grad`` of a 128x128 Toys frame's mean took 462-490 ms
    that way and takes 58-61 as one program (512x512: 650-707 against 220-336), and its
    first call compiled for 30-32 s against 14-15."""
    return timings is None and grid is not None and traced(scene, frame, grid)


def _run_program(program, scene, frame, width, height, config, grid, errors="raise"):
    """A frame as one program (`_frame_program`, `_buffers_program`; see `_as_program`).

    Under an eager ``jax.grad`` / ``jvp`` the result code's value is known, so the program
    returns it and `check` raises here, on the host, instead of from inside the program
    (`errors.raise_in_jit`): a program with that check's host callback has the callback's
    address in its key, and the persistent compilation cache never finds it in another
    process. Such a frame compiled its program afresh in every process (a 32x32 full
    frame's ``jax.grad``: 81.6 s in a new process, 18-26 s with the program loaded)."""
    args = (scene, frame, int(width), int(height), config, grid)
    if errors == "raise" and values_known(scene, frame, grid):
        out, code = program(*args, errors="return")
        check(known_value(code))
        return out
    return program(*args, errors=errors)


def _frame(scene, frame, width, height, config, grid, timings=None, grid_kwargs=None,
           errors="raise"):
    """`render_frame` once its options are resolved."""
    width, height = check_frame(scene, frame, width, height, config.mode, errors)
    # the hit distance is needed only by the edges' derivatives (`attach`), of a call whose
    # inputs are traced
    edges = config.silhouettes and traced(scene, frame, grid)
    img, t, _, _, _, code, grid = render_tiled(scene, frame, width, height, config, grid,
                                               timings, grid_kwargs, errors, records=False,
                                               distance=edges, image="float")
    if edges:
        img = attach(img, scene, frame, grid, t, config)
    return (img, code) if errors == "return" else img


_frame_program = jax.jit(_frame, static_argnames=("width", "height", "config", "errors"))


def render_buffers(scene: Scene, frame: Frame, width: int, height: int, *,
                   config: RenderConfig | None = None, mode: str | None = None,
                   method: str | None = None, packet_size: int | None = None,
                   shadows: bool | None = None, devices=None, tiles: str | None = None,
                   grid: Grid | None = None, grid_kwargs=None,
                   silhouettes: bool | None = None) -> dict:
    """The image and its geometry buffers, all ``(H, W, ...)`` and differentiable where
    continuous: ``rgb``; ``depth`` (distance along the camera's forward axis) and ``t``
    (along the unit ray), both ``inf`` on a miss; ``position``, ``normal`` (shading),
    ``geometric`` normal, ``uv``; and the discrete ``prim`` (``-1``), ``hit`` and
    ``occluded`` ``(H, W, L)`` (True where light ``l`` is blocked; all False without
    shadow rays); ``alpha`` is 1 where a pixel hits, 0 where not. At a pixel that hits
    nothing, ``position``, ``normal``, ``geometric`` and ``uv`` are 0 and ``rgb`` the
    background, with zero gradient to the scene. With ``silhouettes`` (default) the
    derivatives of ``rgb`` and ``alpha`` include the motion of the image's edges
    (`jaxcgt.visibility`); the other buffers' are those at fixed visibility.
    Arguments as in `render_frame`."""
    relieve_memory_maps()
    config = resolve(RenderConfig, config, mode=mode, method=method, packet_size=packet_size,
                     shadows=shadows, devices=devices, tiles=tiles, silhouettes=silhouettes)
    if _as_program(scene, frame, grid):
        return _run_program(_buffers_program, scene, frame, width, height, config, grid)
    return _buffers(scene, frame, width, height, config, grid, grid_kwargs)


def _buffers(scene, frame, width, height, config, grid, grid_kwargs=None, errors="raise"):
    """`render_buffers` once its options are resolved (``errors="return"``: ``(buffers,
    code)``, as in `render_frame`)."""
    width, height = check_frame(scene, frame, width, height, config.mode, errors)
    rgb, surf, o, d, occ, code, grid = render_tiled(scene, frame, width, height, config, grid,
                                                    grid_kwargs=grid_kwargs, errors=errors)
    _, _, fwd = _alongside(frame.camera, surf.t).basis()
    depth = jnp.where(surf.hit, jnp.sum((surf.position - o) * fwd, axis=-1), jnp.inf)
    out = {"rgb": rgb, "depth": depth, "t": surf.t, "position": surf.position,
           "normal": surf.shading, "geometric": surf.geometric, "uv": surf.uv,
           "prim": surf.prim, "hit": surf.hit}
    n, nl = surf.t.shape[0], frame.lights.count
    out["occluded"] = (jnp.zeros((n, nl), bool) if occ is None
                       else occ.reshape(nl, n).T)
    out = {k: untile(v, width, height, config.packet_size) for k, v in out.items()}
    rgba = jnp.concatenate([out["rgb"], out["hit"][..., None].astype(out["rgb"].dtype)], -1)
    if config.silhouettes:
        rgba = attach(rgba, scene, frame, grid, surf.t, config, alpha=True)
    out["rgb"], out["alpha"] = rgba[..., :3], rgba[..., 3]
    return (out, code) if errors == "return" else out


_buffers_program = jax.jit(_buffers, static_argnames=("width", "height", "config", "errors"))


@functools.partial(jax.jit, static_argnames=("width", "height", "packet", "chunk",
                                             "devmesh"))
def _eye_light_image(grid, d, prim, width, height, packet, chunk=None, devmesh=None):
    """A bare grid's eye-light image from its hits (tile order) in one program: shaded a
    chunk of rows at a time on the rows each device holds (`by_pixel`, as a frame's pixel
    pass), then untiled. Run eagerly, op by op on whole arrays, the shading took 87-99 ms
    of a 1024x1024 Marbles image whose traversal took 32-35 ms."""
    rgb = by_pixel(shade_eye_light, chunk, devmesh, (grid,), (d, prim), miss=1)
    return untile(rgb, width, height, packet)


def _alongside(tree, like):
    """``tree`` with its committed arrays copied onto the devices ``like`` (a traversal's
    or a frame's result) is split over, when several (see `on_mesh`)."""
    sharding = getattr(like, "sharding", None)
    return on_mesh(tree, sharding.mesh) if isinstance(sharding, NamedSharding) else tree


def _mesh_frame(mesh: Mesh, camera: Camera, lights):
    scene, v = make_scene([(mesh, Material())])
    if lights is None:
        vv = np.asarray(v)
        lo, hi = vv.min(0), vv.max(0)
        lights = headlight(camera, float(np.linalg.norm(hi - lo)), bounds=(lo, hi))
    return scene, Frame(vertices=v, camera=camera, lights=lights)


def render(subject, camera, width: int, height: int, *, config: RenderConfig | None = None,
           mode: str | None = None, method: str | None = None,
           packet_size: int | None = None, lights=None, grid: Grid | None = None,
           devices=None, tiles: str | None = None, **kwargs):
    """Render an ``(H, W, 3) float32`` image (linear radiance).

    ``render(scene, frame, W, H)`` renders a `Scene` with a `Frame` (default
    ``mode="full"``, see `render_frame` for the keyword arguments);
    ``render(mesh_or_grid, camera, W, H)`` renders a bare `Mesh` (or ``trimesh.Trimesh``)
    or `Grid` with a grey
    eye-light (default ``mode="raycast"`` when neither ``config`` nor ``mode`` is given;
    ``"full"`` on a `Mesh` adds ``lights``, by default a `headlight`, and shadows).
    ``config`` and the options as in `render_frame`.
    """
    relieve_memory_maps()
    if is_trimesh(subject):
        subject = Mesh(subject)
    if mode is None and config is None:
        mode = "full" if isinstance(subject, Scene) else "raycast"
    config = resolve(RenderConfig, config, mode=mode, method=method, packet_size=packet_size,
                     devices=devices, tiles=tiles)
    if isinstance(subject, Scene):
        if not isinstance(camera, Frame):
            raise TypeError("render(scene, frame, ...): the second argument must be a "
                            f"jaxcgt.Frame, got {type(camera)}")
        if lights is not None:
            raise ValueError("a Scene's lights are in its Frame: pass Frame(lights=...)")
        return render_frame(subject, camera, width, height, config=config, grid=grid,
                            **kwargs)
    width, height = check_image_size(width, height, config.mode)
    check_camera(camera)
    if isinstance(subject, Mesh) and config.mode == "full":
        scene, frame = _mesh_frame(subject, camera, lights)
        return render_frame(scene, frame, width, height, config=config, grid=grid, **kwargs)
    if isinstance(subject, Grid):
        if config.mode == "full":
            raise ValueError("mode='full' needs a Mesh or a Scene (a Grid has no materials)")
        grid = subject
    elif isinstance(subject, Mesh):
        grid = grid if grid is not None else build_grid(subject)
    else:
        raise TypeError(f"cannot render a {type(subject)}: pass a Scene, a Mesh or a Grid")
    o, d = _primary(camera, width, height, config.packet_size)
    # the checks and traversal of `intersect`, without the winners' record (the eye light
    # needs only which triangle each ray hit)
    hits = run_query(grid, o, d, 0.0, jnp.inf, "raise", config, False, record=False)[0]
    P = config.packet_size
    chunk, devmesh = row_plan(o.shape[0], (grid, o, camera), config.devices, P * P)
    grid = _alongside(grid, hits.prim) if devmesh is None else on_mesh(grid, devmesh)
    return _eye_light_image(grid, d, hits.prim, width, height, P, chunk, devmesh)
