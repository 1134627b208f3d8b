"""Shading: the surface record of the winning hit, Lambert + Blinn-Phong, textures, shadows.

The traversal only says *which* triangle a ray hits. Here that triangle is re-intersected with
plain differentiable arithmetic (Moller-Trumbore, `safe_div`), so ``t``, the barycentrics, the
hit point, the normals, the texture coordinates and the radiance all carry gradients with
respect to vertices, camera, lights and materials (pbrt and Mitsuba build the surface record
once, for the winner, the same way). Shadow visibility is piecewise constant: it comes from a
discrete `occluded` query and carries no gradient.

Radiance at a hit (no ``1/pi``; intensities are radiance at unit distance)::

    kd = diffuse * texture(uv) * vertex colour (where the scene has colours)
    L  = kd * ambient + sum_l vis_l * I_l / r_l**2 * (kd * max(0, n.l) + ks * max(0, n.h)**s)

with ``n`` the shading normal turned towards the viewer, ``h`` the half vector, and the
specular term only where ``n.l > 0``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .devices import CHUNKED_ROWS, by_pixel, on_mesh, row_plan
from .mesh import vertex_normals
from .numerics import (divmod_exact, fence, max_last, safe_div, safe_norm, safe_normalize,
                       sum_last)
from .record import moller_trumbore, stand_in

__all__ = ["Surface", "surface", "face_table", "FACE_COLUMNS", "vertex_normals", "texture_lookup",
           "shadow_rays", "shadow_directions", "shadow_ends", "shade", "shade_terms", "combine",
           "shade_eye_light_scene", "shade_eye_light", "SHADOW_TMAX"]

#: shadow rays run from the light (t = 0) to just above the shaded point (t = 1)
SHADOW_TMAX = 1.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Surface:
    """Surface record of ``N`` primary hits (all differentiable except ``hit``/``prim``).

    ``t`` ray parameter, ``b1, b2`` barycentrics of the face's vertices 1 and 2,
    ``position (N, 3)``, ``geometric`` unit normal and ``shading`` unit normal, both turned
    towards the ray's origin, ``uv (N, 2)``, ``material (N,) int32``, ``color (N, 3)`` the
    interpolated vertex colour (None when the scene has none)."""

    hit: jax.Array
    prim: jax.Array
    t: jax.Array
    b1: jax.Array
    b2: jax.Array
    position: jax.Array
    geometric: jax.Array
    shading: jax.Array
    uv: jax.Array
    material: jax.Array
    color: jax.Array | None = None


def _dot(a, b):
    return sum_last(a * b)


#: a `face_table` row, in order: (name, columns); a geometric-only table holds the vertices
#: alone, and colours are there only for a scene that has them
FACE_COLUMNS = (("vertices", 9), ("normals", 9), ("uvs", 6), ("colors", 9))


def _face_layout(geometric_only: bool, colored: bool):
    """``({name: column slice}, row width)`` of a `face_table` row."""
    names = {"vertices"} if geometric_only else {"vertices", "normals", "uvs"} | (
        {"colors"} if colored else set())
    layout, at = {}, 0
    for name, width in FACE_COLUMNS:
        if name in names:
            layout[name], at = slice(at, at + width), at + width
    return layout, at


def face_table(scene, vertices, normals=None, geometric_only: bool = False):
    """``(F, K)`` per-face rows of what a hit on the face needs: its three vertices, and
    unless ``geometric_only`` its three vertex normals (``normals``, default
    `vertex_normals`), texture coordinates and colours, built once per frame and
    differentiable like the vertices (a dozen small tables, gathered one by one, cost
    more). `surface` gathers a vertex's 2-3 columns of it at a time: XLA:CPU gathers up
    to 6 values per index through a fast loop and a wider slice element by element, 10x
    slower a value (1M indices: 6 columns 1.2 ms, 8 columns 11.5, 24 columns 35); Fairy's
    full pixel pass, one device at 1024x1024, went from 159 to 130 ms."""
    f = scene.faces
    cols = [vertices[f].reshape(-1, 9)]
    if not geometric_only:
        vn = vertex_normals(vertices, f) if normals is None else normals
        cols += [vn[f].reshape(-1, 9), scene.uvs[f].reshape(-1, 6)]
        if scene.colors is not None:
            cols.append(scene.colors[f].reshape(-1, 9))
    return jnp.concatenate(cols, axis=1)


def surface(scene, vertices, origins, directions, prim, normals=None,
            geometric_only: bool = False, table=None) -> Surface:
    """Differentiable re-intersection of triangle ``prim (N,)`` (``-1``: miss) by the rays.

    At a miss (``hit = False``) ``t`` is inf and everything else is 0, with zero gradient:
    what is computed there is computed on a fixed stand-in triangle and ray, so nothing of
    the scene (face 0 included, however degenerate) reaches a miss's values or gradients.
    ``geometric_only``: no vertex normals, texture coordinates or colours (the shading
    normal is the geometric one, ``uv`` 0): what a raycast image needs. ``table``: the
    frame's `face_table` (made here when None; pass it when the rays come in chunks).
    """
    hit = prim >= 0
    h3 = hit[:, None]
    p = jnp.maximum(prim, 0)
    if table is None:
        table = face_table(scene, vertices, normals, geometric_only)
    cols, want = _face_layout(geometric_only, scene.colors is not None)
    if table.shape[-1] != want:
        raise ValueError(f"table has {table.shape[-1]} columns, a face_table with "
                         f"geometric_only={geometric_only} has {want}")

    def part(name):         # the face's three vertices' values, one narrow gather each
        a, w = cols[name].start, (cols[name].stop - cols[name].start) // 3
        return [table[:, a + k * w:a + (k + 1) * w][p] for k in range(3)]
    tri, o, d = stand_in(hit, jnp.stack(part("vertices"), 1), origins, directions)
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    # Moller-Trumbore: the triangle is known, only t and the barycentrics are wanted
    t, b1, b2, e1, e2 = fence(moller_trumbore(tri, o, d, lambda det: safe_div(1.0, det)),
                              scene.faces)
    b0 = 1.0 - b1 - b2
    pos = b0[:, None] * v0 + b1[:, None] * v1 + b2[:, None] * v2
    ng = safe_normalize(jnp.cross(e1, e2))
    side = jnp.where(_dot(ng, d) > 0, -1.0, 1.0)[:, None]     # face the viewer
    ng = ng * side
    m = scene.face_material[p]
    zero = jnp.zeros_like(t)
    keep = lambda x: jnp.where(h3, x, 0.0)                          # noqa: E731
    if geometric_only:
        return Surface(hit=hit, prim=jnp.where(hit, prim, -1), t=jnp.where(hit, t, jnp.inf),
                       b1=jnp.where(hit, b1, zero), b2=jnp.where(hit, b2, zero),
                       position=keep(pos), geometric=keep(ng), shading=keep(ng),
                       uv=jnp.zeros_like(pos[:, :2]), material=m)
    n0, n1, n2 = (jnp.where(h3, x, ng) for x in part("normals"))
    ns_raw = b0[:, None] * n0 + b1[:, None] * n1 + b2[:, None] * n2
    ns = safe_normalize(ns_raw) * side
    # geometric normal where the material is flat, the interpolation degenerates or turns
    # the shading normal below the surface
    use_ng = (~scene.materials.smooth[m]) | (safe_norm(ns_raw) < 1e-6) | (_dot(ns, ng) <= 0)
    ns = jnp.where(use_ng[:, None], ng, ns)
    uv_f = [jnp.where(h3, x, 0.0) for x in part("uvs")]
    uv = b0[:, None] * uv_f[0] + b1[:, None] * uv_f[1] + b2[:, None] * uv_f[2]
    color = None
    if scene.colors is not None:
        c_f = [jnp.where(h3, x, 0.0) for x in part("colors")]
        color = keep(b0[:, None] * c_f[0] + b1[:, None] * c_f[1] + b2[:, None] * c_f[2])
    return Surface(hit=hit, prim=jnp.where(hit, prim, -1), t=jnp.where(hit, t, jnp.inf),
                   b1=jnp.where(hit, b1, zero), b2=jnp.where(hit, b2, zero),
                   position=keep(pos), geometric=keep(ng), shading=keep(ns), uv=keep(uv),
                   material=m, color=color)


def texture_lookup(materials, material, uv):
    """Bilinear, wrapping lookup ``(N, 3)`` of each hit's material texture at ``uv (N, 2)``
    (1 where the material has none). ``v`` points up the image (OBJ/glTF-as-loaded
    convention): ``v = 1`` is the top row; texel ``(i, j)`` has its centre at
    ``u = (j + 0.5) / W``, ``v = 1 - (i + 0.5) / H``."""
    size = materials.texture_size[material]
    has = size[:, 0] > 0
    tex = materials.texture
    if tex.shape[1:3] == (1, 1):
        # every texture (if any) is one texel, the common case of an untextured scene:
        # the four taps coincide and their weights sum to 1, so the lookup is the texel
        # (Hand at 1024x1024, one device: shade 45 -> 27 ms)
        return jnp.where(has[:, None], tex[material, 0, 0], 1.0)
    h = jnp.maximum(size[:, 0], 1)
    w = jnp.maximum(size[:, 1], 1)
    x = uv[:, 0] * w.astype(uv.dtype) - 0.5
    y = (1.0 - uv[:, 1]) * h.astype(uv.dtype) - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    # wrapped without integer division (`divmod_exact`); the second taps by a select
    ix0, iy0 = (divmod_exact(c.astype(jnp.int32), n)[1] for c, n in ((x0, w), (y0, h)))
    ix1, iy1 = jnp.where(ix0 + 1 == w, 0, ix0 + 1), jnp.where(iy0 + 1 == h, 0, iy0 + 1)
    # the four taps' rows of the flattened textures, computed once a hit: fused into the
    # blend, XLA:CPU redid the wrap for each of a texel's three channels (Marbles' pixel
    # pass: 25 of 107 ms in that one kernel)
    rows = [(material * tex.shape[1] + iy) * tex.shape[2] + ix
            for iy, ix in ((iy0, ix0), (iy0, ix1), (iy1, ix0), (iy1, ix1))]
    rows, fx, fy = fence((rows, fx, fy), tex)
    flat = tex.reshape(-1, tex.shape[-1])
    at = [flat[r] for r in rows]
    rgb = (1 - fy) * ((1 - fx) * at[0] + fx * at[1]) + fy * ((1 - fx) * at[2] + fx * at[3])
    return jnp.where(has[:, None], rgb, 1.0)


def shadow_offset(position, extent):
    """Distance to push a shadow ray's origin off its surface: above float32 rounding of
    ``position`` (a few ulps of its magnitude) and of the scene (``extent``)."""
    mag = max_last(jnp.abs(position))
    return 1e-4 * extent + 4e-6 * mag


def shadow_rays(surf: Surface, lights, extent, packet: int | None = None):
    """Shadow rays, one per light per hit: ``origins, directions, tmin, tmax`` as
    ``(L * N, ...)`` arrays and ``active (L, N)``.

    Each ray is the segment from the light (origin) to the hit point pushed off its surface,
    towards the viewer's side, by `shadow_offset` (``t`` in ``[0, 1]``). Starting every ray
    of a packet at the light gives the packet a common origin, as for primary rays: its
    frustum is tight and CGT walked half the cells it walked for rays leaving the surface
    (measured on Marbles). The surface itself lies beyond ``t = 1`` and cannot shadow
    itself. A light behind the surface is not tested (its term is zero anyway); inactive
    rays (misses, back-lit) get an empty interval ``tmin > tmax``.

    Order: light-major (light ``l``'s rays are rows ``l * N ... (l + 1) * N``), or with
    ``packet`` (rays per packet, dividing ``N``, the hits in tile order) tile-major: the
    ``L`` packets of one tile follow each other, so each device makes the shadow rays of
    the rows it shaded where they lie (laying them out light by light moved every shadow
    ray between devices: a frame's surface records and shadow rays took 130 against 80 ms
    on Hand's two lights; the trace then deals packets to devices as for primary rays).
    """
    d, active = shadow_directions(surf, lights, extent, packet)
    o, t0, t1 = shadow_ends(active, lights)
    n, nl = surf.hit.shape[0], lights.count
    flat = lambda x: x.reshape((nl * n,) + x.shape[3:])            # noqa: E731
    return (flat(o), flat(d), flat(t0), flat(t1),
            active.transpose(1, 0, 2).reshape(nl, n))


def shadow_directions(surf: Surface, lights, extent, packet: int | None = None):
    """What of `shadow_rays` depends on the hits: ``directions (T, L, P, 3)`` and
    ``active (T, L, P)``, for ``T`` tiles of ``P = packet`` hits (one tile of all of
    them without ``packet``) and ``L`` lights; `shadow_ends` makes the rest. A frame's
    pixel pass returns these alone, 4 values a ray out of its chunks instead of 8 (Hand's
    two lights, 1024x1024 on two devices: the pass 69-74 -> 54-57 ms)."""
    pos = jax.lax.stop_gradient(surf.position)
    ng = jax.lax.stop_gradient(surf.geometric)
    lp = jax.lax.stop_gradient(lights.position)
    n = surf.hit.shape[0]
    P = max(n, 1) if packet is None else int(packet)
    if P < 1 or n % P:
        raise ValueError(f"packet={packet} does not divide the {n} hits")
    # (tiles, lights, rays of a tile, ...); light-major is the case of one tile
    tiles = lambda x: x.reshape((n // P, 1, P) + x.shape[1:])        # noqa: E731
    eps = tiles(shadow_offset(pos, extent))[..., None]
    ng = tiles(ng)
    from_light = tiles(pos) + eps * ng - lp[None, :, None, :]
    active = tiles(surf.hit) & (_dot(from_light, ng) < 0)
    return jnp.where(active[..., None], from_light, 1.0), active


def shadow_ends(active, lights):
    """``origins (T, L, P, 3), tmin, tmax (T, L, P)`` of the shadow rays of `shadow_directions`
    that are ``active``: from the light (``t = 0``) to `SHADOW_TMAX`, the others at the
    origin with an empty interval."""
    lp = jax.lax.stop_gradient(lights.position)
    shape = active.shape + (3,)
    o = jnp.where(active[..., None], jnp.broadcast_to(lp[None, :, None, :], shape), 0.0)
    return o, jnp.where(active, 0.0, 1.0), jnp.where(active, SHADOW_TMAX, 0.0)


def _safe_pow(x, s):
    pos = x > 0
    return jnp.where(pos, jnp.where(pos, x, 1.0) ** s, 0.0)


def shade_terms(scene, surf: Surface, directions, lights):
    """The radiance of the module docstring in parts: ``(base (N, 3), terms (N, L, 3))``,
    ``base`` the ambient term (the background at a miss) and ``terms[:, l]`` light ``l``'s
    contribution were it visible (0 at a miss). A frame computes them in the pass that
    makes the surface record and its shadow rays, and `combine` adds the visible terms
    once the shadow rays are traced: the record itself is never stored."""
    mats = scene.materials
    m = surf.material
    kd = mats.diffuse[m] * texture_lookup(mats, m, surf.uv)
    if surf.color is not None:
        kd = kd * surf.color
    ks = mats.specular[m]
    shin = mats.shininess[m][:, None]
    n = surf.shading
    view = -safe_normalize(directions)
    kd, ks, shin, view = fence((kd, ks, shin, view), scene.faces)
    h3 = surf.hit[:, None]
    terms = []
    for k in range(lights.count):
        to_l = lights.position[k][None] - surf.position
        r = safe_norm(to_l)
        ldir = to_l / r[:, None]
        ndl = _dot(n, ldir)
        lit = (ndl > 0) & (_dot(surf.geometric, ldir) > 0)
        ndl = jnp.where(lit, ndl, 0.0)[:, None]
        hv = safe_normalize(ldir + view)
        spec = jnp.where(lit[:, None], _safe_pow(_dot(n, hv)[:, None], shin), 0.0)
        e = lights.intensity[k][None] * safe_div(1.0, r * r)[:, None]
        terms.append(jnp.where(h3, e * (kd * ndl + ks * spec), 0.0))
    base = jnp.where(h3, kd * scene.ambient, scene.background)
    shape = base.shape[:1] + (0, 3)
    return base, (jnp.stack(terms, 1) if terms else jnp.zeros(shape, base.dtype))


def combine(base, terms, visibility=None):
    """``(N, 3)`` radiance from `shade_terms`' parts: ``base`` plus each light's term
    times its ``visibility (N, L)`` in [0, 1] (None: every light visible)."""
    rgb = base
    for k in range(terms.shape[1]):
        term = terms[:, k]
        if visibility is not None:
            term = visibility[:, k][:, None] * term
        rgb = rgb + term
    return rgb


def shade(scene, surf: Surface, directions, lights, visibility=None):
    """``(N, 3)`` radiance (see the module docstring); ``visibility (L, N)`` in [0, 1]
    (None: every light visible, no shadows)."""
    base, terms = shade_terms(scene, surf, directions, lights)
    return combine(base, terms, None if visibility is None else visibility.T)


def _eye_light(albedo, normal, directions, hit, background):
    """Albedo times ``0.15 + 0.85 |cos|`` of the normal with the view ray (a headlight);
    background for misses."""
    cos = jnp.abs(_dot(normal, safe_normalize(directions)))
    rgb = albedo * (0.15 + 0.85 * cos)[:, None]
    return jnp.where(hit[:, None], rgb, jnp.asarray(background, jnp.float32))


def shade_eye_light_scene(scene, surf: Surface, directions):
    """Ray-cast shading (the paper's first number): material diffuse times
    ``0.15 + 0.85 |cos|`` of the geometric normal with the view ray; no lights, textures or
    shadows."""
    return _eye_light(scene.materials.diffuse[surf.material], surf.geometric, directions,
                      surf.hit, scene.background)


def shade_eye_light(grid, directions, prim, color=(0.8, 0.8, 0.8),
                    background=(0.1, 0.1, 0.12)):
    """The same eye light for a bare grid's hits, triangle ids ``prim`` (-1: a miss; no
    scene: one grey ``color``)."""
    tri = grid.tris[jnp.maximum(prim, 0)]
    n = safe_normalize(jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    return _eye_light(jnp.asarray(color, jnp.float32), n, directions, prim >= 0, background)


# ---- the public entry points -----------------------------------------------------------
# A notebook calls these eagerly, where JAX runs them op by op on whole arrays: the surface
# record, shading and shadow rays of a 1024x1024 Marbles frame took 740-786 ms that way,
# 187-199 ms as three whole-array programs, and about 50 with `surface` and `shade` in
# chunks on every device (BENCHMARKS.md, 2026-12-24). The library's own stages call the
# plain functions above inside their programs.

def _row_plan(rows, *trees):
    """`devices.row_plan` of a public call on the rows of ``rows``, from
    `devices.CHUNKED_ROWS` concrete rows on over every device."""
    n = np.shape(rows)[0] if np.ndim(rows) else 0
    return row_plan(n, trees, min_rows=CHUNKED_ROWS)


def public_surface(scene, vertices, origins, directions, prim, normals=None,
                   geometric_only: bool = False, table=None) -> Surface:
    """`surface`, compiled once per shape and ``geometric_only``. From
    `devices.CHUNKED_ROWS` concrete rays on it runs as a frame's pixel pass does, a chunk of rows at a time on
    every device (`devices.by_pixel`), chunks without a hit on a few rows."""
    chunk, mesh = _row_plan(prim, scene, vertices, origins, directions, prim, normals,
                            table)
    if mesh is not None:                  # arrays committed elsewhere: copied to the mesh
        scene, vertices, origins, directions, prim, normals, table = on_mesh(
            (scene, vertices, origins, directions, prim, normals, table), mesh)
    return _surface_program(scene, vertices, origins, directions, prim, normals,
                            geometric_only, table, chunk, mesh)


@functools.partial(jax.jit, static_argnames=("geometric_only", "chunk", "mesh"))
def _surface_program(scene, vertices, origins, directions, prim, normals, geometric_only,
                     table, chunk, mesh):
    if chunk is None:
        return surface(scene, vertices, origins, directions, prim, normals, geometric_only,
                       table)
    if table is None:
        table = face_table(scene, vertices, normals, geometric_only)

    def rows(sc, tb, o, d, p):
        return surface(sc, None, o, d, p, geometric_only=geometric_only, table=tb)
    return by_pixel(rows, chunk, mesh, (scene, table), (origins, directions, prim), miss=2)


def public_shade(scene, surf: Surface, directions, lights, visibility=None):
    """`shade`, compiled once per shape; from `devices.CHUNKED_ROWS` concrete rays on a
    chunk of rows at a time on every device, as `public_surface`."""
    chunk, mesh = _row_plan(surf.hit, scene, surf, directions, lights, visibility)
    if mesh is not None:
        scene, surf, directions, lights, visibility = on_mesh(
            (scene, surf, directions, lights, visibility), mesh)
    return _shade_program(scene, surf, directions, lights, visibility, chunk, mesh)


@functools.partial(jax.jit, static_argnames=("chunk", "mesh"))
def _shade_program(scene, surf, directions, lights, visibility, chunk, mesh):
    if chunk is None:
        return shade(scene, surf, directions, lights, visibility)
    leaves, tree = jax.tree.flatten(surf)
    vis = () if visibility is None else (visibility.T,)          # (N, L): rows first

    def rows(sc, lt, prim, *xs):
        sf = jax.tree.unflatten(tree, xs[:len(leaves)])
        d, v = xs[len(leaves)], xs[len(leaves) + 1:]
        return shade(sc, sf, d, lt, v[0].T if v else None)
    return by_pixel(rows, chunk, mesh, (scene, lights), (surf.prim, *leaves, directions, *vis),
                    miss=0)


#: `shadow_rays`, compiled (once per shape and ``packet``)
public_shadow_rays = jax.jit(shadow_rays, static_argnames=("packet",))
#: `texture_lookup`, compiled
public_texture_lookup = jax.jit(texture_lookup)
