"""Visibility gradients: the motion of the image's edges, sampled along them on the screen.

Shading differentiates what a pixel sees with its triangle held fixed; which triangle that
is (and whether any) is piecewise constant. Where it jumps -- silhouettes, and creases or
seams where the colour jumps -- the image (as an area average over each pixel) changes
when the edge moves, by the colour difference across it times its normal speed:

    d/dtheta I_p = shading term + sum over edges e in pixel p of
                   integral_e (f_in - f_out) * (n . dx/dtheta) dl

(Li et al., "Differentiable Monte Carlo Ray Tracing through Edge Sampling", 2018; here the
samples are deterministic and primary-visibility only). This module finds those edges
every frame from the mesh itself: a welded edge table (edges of two faces that face the
camera differently are contour edges; edges of one face are boundaries; edges between
flat-shaded faces, different materials or unwelded vertices are creases), clips them to
the view, spreads a fixed budget of samples over their projected length, reads ``f_in``
and ``f_out`` with two rays just either side of each sample (an occluded edge reads the
same colour twice and adds nothing), and splats the term into the pixel under each
sample.

It enters JAX's autodiff through `attach`, a `jax.custom_jvp` identity on the image: the
forward image is exactly the point-sampled one, and the term is computed only when a
derivative is taken (forward or reverse mode, under `jit` and `vmap`). Shadow boundaries
are not sampled.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from .numerics import safe_div
from .query import trace
from .shading import shade, shade_eye_light_scene, shadow_rays, surface

__all__ = ["attach", "edge_table", "edge_samples", "SIDE", "CREASE_WEIGHT"]

#: how far (pixels) either side of an edge sample its two colours are read
SIDE = 1e-3
#: a crease's share of the sample budget per pixel of length, relative to a silhouette's
#: (crease jumps are small on fine meshes; silhouettes carry most of the term)
CREASE_WEIGHT = 0.25


def default_samples(width: int, height: int) -> int:
    """Edge samples per frame: 4 per pixel of the image's perimeter, in whole packets."""
    return -(-4 * (width + height) // 128) * 128


def _weld(vertices):
    """Canonical vertex ids: vertices at exactly the same position share one."""
    x, y, z = (jax.lax.stop_gradient(vertices[:, k]) for k in range(3))
    order = jnp.lexsort((z, y, x))
    s = jnp.stack([x[order], y[order], z[order]], axis=-1)
    new = jnp.concatenate([jnp.ones(1, bool), jnp.any(s[1:] != s[:-1], axis=-1)])
    group = jnp.cumsum(new.astype(jnp.int32)) - 1
    return jnp.zeros(vertices.shape[0], jnp.int32).at[order].set(group)


def edge_table(vertices, faces):
    """Half-edge ``h = 3 f + j`` (face ``f``'s edge from corner ``j`` to ``j + 1``): its
    mate ``(3F,) int32``, the other face's half-edge over the same welded edge, ``-1`` for a
    boundary (or an edge of three or more faces, each then treated as a boundary), and
    ``degenerate (3F,)`` where both ends weld to one vertex."""
    canon = _weld(vertices)[faces]
    a = canon.reshape(-1)
    b = jnp.roll(canon, -1, axis=1).reshape(-1)
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    order = jnp.lexsort((hi, lo))
    slo, shi = lo[order], hi[order]
    eq = (slo[1:] == slo[:-1]) & (shi[1:] == shi[:-1])          # sorted i equals i + 1
    no = jnp.zeros(1, bool)
    with_next = jnp.concatenate([eq, no])
    with_prev = jnp.concatenate([no, eq])
    after_next = jnp.concatenate([eq[1:], no, no])
    before_prev = jnp.concatenate([no, no, eq[:-1]])
    first = with_next & ~with_prev & ~after_next                 # a run of exactly two
    second = with_prev & ~with_next & ~before_prev
    idx = jnp.arange(order.shape[0], dtype=jnp.int32)
    partner = jnp.where(first, idx + 1, jnp.where(second, idx - 1, -1))
    mate_sorted = jnp.where(partner >= 0, order[jnp.maximum(partner, 0)], -1)
    mate = jnp.zeros_like(order).at[order].set(mate_sorted.astype(order.dtype))
    return mate.astype(jnp.int32), lo == hi


@dataclasses.dataclass(frozen=True)
class Static:
    """What `attach` is specialised on (hashable): image size, samples, mode, shadows and
    how side rays are traced, and whether an alpha channel follows the colour."""

    width: int
    height: int
    samples: int
    config: object
    alpha: bool = False


def _plane(camera, width, height):
    tan_half = jnp.tan(jnp.deg2rad(camera.fov) * 0.5)
    aspect = camera.aspect if camera.aspect is not None else width / height
    return tan_half * aspect, tan_half


def _clip(camera, A, B, width, height):
    """``[l0, l1]`` of each segment ``A + l (B - A)`` inside the view (a pixel of margin),
    in front of the eye; ``l0 >= l1`` where none is."""
    tx, ty = _plane(camera, width, height)
    right, up, fwd = camera.basis()
    kx, ky = tx * (1 + 2.0 / width), ty * (1 + 2.0 / height)
    planes = [(kx * fwd - right, 0.0), (kx * fwd + right, 0.0), (ky * fwd - up, 0.0),
              (ky * fwd + up, 0.0)]
    ra, rb = A - camera.eye, B - camera.eye
    near = 1e-5 * jnp.maximum(jnp.linalg.norm(ra, axis=-1), jnp.linalg.norm(rb, axis=-1))
    l0, l1 = jnp.zeros(A.shape[0], A.dtype), jnp.ones(A.shape[0], A.dtype)
    for m, c in planes + [(fwd, near)]:
        ga, gb = ra @ m - c, rb @ m - c
        cut = safe_div(ga, ga - gb)
        l0 = jnp.where((ga < 0) & (gb >= 0), jnp.maximum(l0, cut), l0)
        l1 = jnp.where((ga >= 0) & (gb < 0), jnp.minimum(l1, cut), l1)
        l1 = jnp.where((ga < 0) & (gb < 0), -1.0, l1)
    return l0, l1


def edge_samples(scene, vertices, camera, prim, width: int, height: int, samples: int,
                 flat: bool):
    """Where the image's edges are, as ``samples`` points spread over their projected
    length: ``(face_a, face_b, lam, normal, weight, reference face)`` per sample -- the
    sample lies at ``lam`` along the edge between ``vertices[face_a]`` and
    ``vertices[face_b]`` (vertex ids), ``normal (S, 2)`` is the screen normal pointing away
    from the reference face, ``weight`` the length (pixels) the sample stands for (0 for an
    unused sample). ``prim`` is the frame's primary hit buffer (a crease counts only where
    one of its faces was seen); ``flat``: every face is flat-shaded (ray-cast mode).
    Nothing here carries derivatives."""
    sg = jax.lax.stop_gradient
    v = sg(vertices)
    faces = scene.faces
    nf = faces.shape[0]
    mate, degenerate = edge_table(v, faces)
    h = jnp.arange(3 * nf, dtype=jnp.int32)
    f, j = h // 3, h % 3
    ia, ib = faces[f, j], faces[f, (j + 1) % 3]
    ic = faces[f, (j + 2) % 3]
    A, B, C = v[ia], v[ib], v[ic]
    eye = sg(camera.eye)
    # the plane through the eye and the edge: which side of it each face lies on
    m = jnp.cross(A - eye, B - eye)
    side = jnp.sign(jnp.sum(m * (C - eye), axis=-1))            # this face's side
    has_mate = mate >= 0
    mm = jnp.maximum(mate, 0)
    mate_side = jnp.sign(jnp.sum(m * (v[faces[mm // 3, (mm % 3 + 2) % 3]] - eye), axis=-1))
    # one face over the edge, or two on the same side of it on the screen: a contour
    silhouette = ~has_mate | (side == mate_side)
    mf = mm // 3
    mat, mat_b = scene.face_material[f], scene.face_material[mf]
    smooth = scene.materials.smooth
    ma, mb = faces[mf, mm % 3], faces[mf, (mm % 3 + 1) % 3]
    seam = ~(((ma == ib) & (mb == ia)) | ((ma == ia) & (mb == ib)))   # unwelded ends
    jump = flat | ~smooth[mat] | ~smooth[mat_b] | (mat != mat_b) | seam
    seen = jnp.zeros(nf + 1, bool).at[jnp.where(prim >= 0, prim, nf)].set(True)[:nf]
    crease = has_mate & ~silhouette & jump & (seen[f] | seen[mf])
    # the reference face's side is "in" (on a contour both faces are on one side; an
    # edge-on face defers to its mate)
    ref_side = jnp.where(side != 0, side, jnp.where(has_mate, mate_side, 0.0))
    keep = ~degenerate & (ref_side != 0) & (silhouette | crease) & (~has_mate | (h < mate))
    weight = jnp.where(keep, jnp.where(silhouette, 1.0, CREASE_WEIGHT), 0.0)
    l0, l1 = _clip(camera, A, B, width, height)
    live = keep & (l1 > l0)
    p0, p1 = A + l0[:, None] * (B - A), B + (l1 - 1.0)[:, None] * (B - A)
    (x0, z0), (x1, z1) = (camera.project(p, width, height) for p in (p0, p1))
    length = jnp.where(live, jnp.linalg.norm(x1 - x0, axis=-1), 0.0)
    w_len = jnp.where(live, length * weight, 0.0)
    w_len = jnp.where(jnp.isfinite(w_len), w_len, 0.0)
    cum = jnp.cumsum(w_len)
    total = cum[-1]
    step = total / samples
    pos = (jnp.arange(samples, dtype=cum.dtype) + 0.5) * step
    e = jnp.minimum(jnp.searchsorted(cum, pos, side="right"), 3 * nf - 1)
    mu = jnp.clip(safe_div(pos - (cum[e] - w_len[e]), w_len[e]), 0.0, 1.0)
    nu = safe_div(mu * z0[e], mu * z0[e] + (1.0 - mu) * z1[e])   # perspective-correct
    lam = l0[e] + nu * (l1[e] - l0[e])
    # screen normal: the gradient of m . d(x), pointed away from the reference face
    tx, ty = _plane(camera, width, height)
    right, up, _ = camera.basis()
    me = m[e]
    g = jnp.stack([2.0 * tx / width * (me @ right), -2.0 * ty / height * (me @ up)], -1)
    g = g * safe_div(1.0, jnp.linalg.norm(g, axis=-1))[:, None]
    normal = -ref_side[e][:, None] * g
    wt = jnp.where((total > 0) & (w_len[e] > 0), safe_div(step, weight[e]), 0.0)
    return ia[e], ib[e], sg(lam), sg(normal), sg(wt)


def _sample_points(vertices, camera, ia, ib, lam, used, width, height):
    """Image positions ``(S, 2)`` of the samples; an unused sample sits at a fixed point
    in front of the camera (finite, and its weight is 0)."""
    p = vertices[ia] + lam[:, None] * (vertices[ib] - vertices[ia])
    _, _, fwd = camera.basis()
    p = jnp.where(used[:, None], p, camera.eye + fwd)
    return camera.project(p, width, height)[0]


def radiance(scene, frame, grid, o, d, config):
    """``(N, 3)`` colour a frame shows along rays ``o, d`` (as `render_frame` shades its
    primary rays) and ``(N,)`` whether they hit; traced on one device, no derivatives."""
    cfg = dataclasses.replace(config, devices=1)
    n = o.shape[0]
    hits = trace(grid, o, d, jnp.zeros(n), jnp.full(n, jnp.inf), cfg)[0]
    surf = surface(scene, frame.vertices, o, d, hits.prim)
    if config.mode == "raycast":
        return shade_eye_light_scene(scene, surf, d), surf.hit
    vis = None
    if config.shadows and frame.lights.count > 0:
        so, sd, t0, t1, _ = shadow_rays(surf, frame.lights, jnp.max(grid.hi - grid.lo))
        occ = trace(grid, so, sd, t0, t1, cfg, any_hit=True)[0].prim >= 0
        vis = 1.0 - occ.reshape(-1, n).astype(jnp.float32)
    return shade(scene, surf, d, frame.lights, vis), surf.hit


def _edge_term(static, scene, frame, grid, prim, d_vertices, d_camera):
    """The tangent of the image ``(H, W, C)`` that the edges' motion adds."""
    sg = jax.lax.stop_gradient
    W, H = static.width, static.height
    cam = jax.tree.map(sg, frame.camera)
    verts = sg(frame.vertices)
    ia, ib, lam, normal, wt = edge_samples(scene, verts, cam, prim, W, H, static.samples,
                                           static.config.mode == "raycast")
    used = wt > 0
    x = _sample_points(verts, cam, ia, ib, lam, used, W, H)
    pts = jnp.concatenate([x - SIDE * normal, x + SIDE * normal])
    o, d = cam.rays_at(pts[:, 0], pts[:, 1], W, H)
    fr = jax.tree.map(sg, frame)
    rgb, hit = radiance(scene, fr, jax.tree.map(sg, grid), o.astype(jnp.float32),
                        d.astype(jnp.float32), static.config)
    f = jnp.concatenate([rgb, hit[:, None].astype(rgb.dtype)], -1) if static.alpha else rgb
    s = ia.shape[0]
    jump = f[:s] - f[s:]                                        # inside minus outside

    def position(v, c):
        return _sample_points(v, c, ia, ib, lam, used, W, H)
    _, dx = jax.jvp(position, (frame.vertices, frame.camera), (d_vertices, d_camera))
    speed = jnp.sum(normal.astype(dx.dtype) * dx, axis=-1) * wt.astype(dx.dtype)
    px = jnp.floor(x).astype(jnp.int32)
    inside = used & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    contrib = jnp.where(inside[:, None], jump.astype(dx.dtype) * speed[:, None], 0.0)
    iy, ix = jnp.clip(px[:, 1], 0, H - 1), jnp.clip(px[:, 0], 0, W - 1)
    return jnp.zeros((H, W, jump.shape[1]), dx.dtype).at[iy, ix].add(contrib)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _attach(static, image, scene, frame, grid, prim):
    return image


@_attach.defjvp
def _attach_jvp(static, primals, tangents):
    image, scene, frame, grid, prim = primals
    d_image, _, d_frame, _, _ = tangents
    term = _edge_term(static, scene, frame, grid, prim, d_frame.vertices, d_frame.camera)
    return image, d_image + term.astype(d_image.dtype)


def attach(image, scene, frame, grid, prim, config, alpha: bool = False):
    """``image (H, W, C)`` unchanged, with the edges' term added to its derivatives
    (``C`` is 3, or 4 with ``alpha``: colour then coverage). ``prim (H, W)`` is the
    frame's primary hit buffer."""
    height, width = image.shape[:2]
    samples = config.edge_samples or default_samples(width, height)
    static = Static(width, height, samples, config, alpha)
    return _attach(static, image, scene, frame, grid, prim.reshape(-1))
