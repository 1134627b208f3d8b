"""Visibility gradients: the motion of the image's edges, sampled along them on the screen.

Shading differentiates what a pixel sees with its triangle held fixed; which triangle that
is (and whether any) is piecewise constant. Where it jumps -- silhouettes, and creases or
seams where the colour jumps -- the image (as an area average over each pixel) changes
when the edge moves, by the colour difference across it times its normal speed:

    d/dtheta I_p = shading term + sum over edges e in pixel p of
                   integral_e (f_in - f_out) * (n . dx/dtheta) dl

(Li et al., "Differentiable Monte Carlo Ray Tracing through Edge Sampling", 2018; here the
samples are deterministic and primary-visibility only). This module finds those edges
every frame from the mesh itself: a welded edge table (an edge whose two faces lie on one
side of it on the screen is a contour; an edge of one face is a boundary; edges between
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

from .camera import untile
from .config import RenderConfig
from .numerics import safe_div
from .query import trace
from .shading import shade, shade_eye_light_scene, shadow_rays, surface

__all__ = ["attach", "edge_table", "edge_samples", "default_samples", "radiance", "SIDE",
           "SILHOUETTE_SHARE", "MIN_LENGTH"]

#: how far (pixels) either side of an edge sample its two colours are read
SIDE = 1e-3
#: the silhouettes' share of the samples when creases need some too, in smooth shading
#: (where only seams and material borders are creases)
SILHOUETTE_SHARE = 0.75
#: pixels of length an edge asks samples for, at least
MIN_LENGTH = 0.5


def default_samples(width: int, height: int, num_faces: int, flat: bool):
    """Edge samples per frame and the silhouettes' share of them: 8 per pixel of the
    image's perimeter; flat shading (ray-cast mode) adds one per edge of the mesh, up to
    half the pixels, since every visible edge is then a crease whose colour jump changes
    sign from edge to edge (too few samples leave that sum noisy, measured)."""
    silhouettes = 8 * (width + height)
    creases = min(3 * num_faces // 2, width * height // 2) if flat else 0
    total = -(-(silhouettes + creases) // 128) * 128
    return total, (silhouettes / total if flat else SILHOUETTE_SHARE)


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
    """What `attach` is specialised on (hashable): image size, samples and the
    silhouettes' share, flat shading, the `RenderConfig` (mode, shadows, how side rays are
    traced), and whether an alpha channel follows the colour."""

    width: int
    height: int
    samples: int
    share: float
    flat: bool
    config: RenderConfig
    alpha: bool = False


def _plane(camera, width, height):
    """Half extents ``(x, y)`` of the image plane at unit distance."""
    tan_half, aspect = camera.image_plane(width, height)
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


def _maybe_visible(camera, points, distance, width, height):
    """Whether world ``points (..., 3)`` may be seen, judged from the frame's distance
    buffer ``(H, W)``: not farther than the farthest hit among the nearest 3 x 3 pixels by
    more than those pixels' spread (a miss is infinitely far). Conservative: it only
    steers where samples go; the rays either side of a sample decide what it adds."""
    x, z = camera.project(points, width, height)
    r = jnp.linalg.norm(points - camera.eye, axis=-1)
    ix = jnp.clip(jnp.floor(x[..., 0]).astype(jnp.int32), 0, width - 1)
    iy = jnp.clip(jnp.floor(x[..., 1]).astype(jnp.int32), 0, height - 1)
    pad = jnp.pad(distance, 1, mode="edge")
    near = jnp.stack([pad[iy + dy, ix + dx] for dy in range(3) for dx in range(3)], -1)
    far, close = jnp.max(near, -1), jnp.min(near, -1)
    slack = jnp.where(jnp.isfinite(far), far - close, 0.0) + 1e-4 * r
    return (z > 0) & (r <= far + slack)


def edge_samples(scene, vertices, camera, distance, width: int, height: int, samples: int,
                 flat: bool, share: float = SILHOUETTE_SHARE):
    """Where the image's edges are, as ``samples`` points spread over their projected
    length: ``(vertex_a, vertex_b, lam, normal, weight, pair)`` per sample -- the sample
    lies at ``lam`` along the edge from ``vertices[vertex_a]`` to ``vertices[vertex_b]``,
    ``normal (S, 2)`` is its screen normal pointing away from the face that is "in",
    ``weight`` the length (pixels) it stands for (0: unused), ``pair (S, 2)`` a crease's
    two faces (``-1`` on a silhouette). Silhouettes get ``share`` of the samples when
    there are creases too; an edge none of whose five probe points the frame's distance
    buffer ``(H, W)`` may see gets none. ``flat``: every face is flat-shaded (ray-cast
    mode). Nothing here carries derivatives."""
    sg = jax.lax.stop_gradient
    v = sg(vertices)
    faces = scene.faces
    nf = faces.shape[0]
    mate, degenerate = edge_table(v, faces)
    h = jnp.arange(3 * nf, dtype=jnp.int32)
    f, j = h // 3, h % 3
    ia, ib = faces[f, j], faces[f, (j + 1) % 3]
    A, B, C = v[ia], v[ib], v[faces[f, (j + 2) % 3]]
    eye = sg(camera.eye)
    # the plane through the eye and the edge: which side of it each face lies on
    m = jnp.cross(A - eye, B - eye)
    side = jnp.sign(jnp.sum(m * (C - eye), axis=-1))
    has_mate = mate >= 0
    mm = jnp.maximum(mate, 0)
    mf = mm // 3
    mate_side = jnp.sign(jnp.sum(m * (v[faces[mf, (mm % 3 + 2) % 3]] - eye), axis=-1))
    # one face over the edge, or two on the same side of it on the screen: a contour
    silhouette = ~has_mate | (side == mate_side)
    mat, mat_b = scene.face_material[f], scene.face_material[mf]
    smooth = scene.materials.smooth
    ma, mb = faces[mf, mm % 3], faces[mf, (mm % 3 + 1) % 3]
    seam = ~(((ma == ib) & (mb == ia)) | ((ma == ia) & (mb == ib)))   # unwelded ends
    jump = flat | ~smooth[mat] | ~smooth[mat_b] | (mat != mat_b) | seam
    crease = has_mate & ~silhouette & jump
    # the reference face's side is "in" (on a contour both faces are on one side; an
    # edge-on face defers to its mate)
    ref_side = jnp.where(side != 0, side, jnp.where(has_mate, mate_side, 0.0))
    keep = ~degenerate & (ref_side != 0) & (silhouette | crease) & (~has_mate | (h < mate))
    l0, l1 = _clip(camera, A, B, width, height)
    p0, p1 = A + l0[:, None] * (B - A), B + (l1 - 1.0)[:, None] * (B - A)
    (x0, z0), (x1, z1) = (camera.project(p, width, height) for p in (p0, p1))
    probe = jnp.stack([p0 + k / 4 * (p1 - p0) for k in range(5)], 1)      # (E, 5, 3)
    seen = jnp.any(_maybe_visible(camera, probe, distance, width, height), -1)
    live = keep & (l1 > l0) & seen
    length = jnp.where(live, jnp.linalg.norm(x1 - x0, axis=-1), 0.0)
    length = jnp.where(jnp.isfinite(length), length, 0.0)
    # what an edge asks for: its length, and at least MIN_LENGTH (short edges count)
    ask = jnp.where(length > 0, jnp.maximum(length, MIN_LENGTH), 0.0)
    l_sil = jnp.sum(jnp.where(silhouette, ask, 0.0))
    l_cre = jnp.sum(jnp.where(silhouette, 0.0, ask))
    share = jnp.where(l_cre > 0, jnp.where(l_sil > 0, share, 0.0), 1.0)
    density = jnp.where(silhouette, safe_div(share, l_sil), safe_div(1.0 - share, l_cre))
    w_len = ask * density                        # sums to 1 over the edges
    cum = jnp.cumsum(w_len)
    step = 1.0 / samples
    pos = (jnp.arange(samples, dtype=cum.dtype) + 0.5) * step
    e = jnp.minimum(jnp.searchsorted(cum, pos, side="right"), 3 * nf - 1)
    # an edge sure of a sample splits its length among its samples; a shorter one's
    # sample stands for the length one sample covers (the expected share)
    count = jnp.zeros(3 * nf, jnp.int32).at[e].add(1)[e]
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
    sure = w_len[e] >= step
    wt = jnp.where(sure, safe_div(length[e], count.astype(length.dtype)),
                   safe_div(step * length[e], w_len[e]))
    wt = jnp.where((cum[-1] > 0) & (w_len[e] > 0), wt, 0.0)
    pair = jnp.where(silhouette[e][:, None], -1, jnp.stack([f[e], mf[e]], -1))
    return ia[e], ib[e], sg(lam), sg(normal), sg(wt), pair


def _sample_points(vertices, camera, ia, ib, lam, used, width, height):
    """Image positions ``(S, 2)`` of the samples; an unused sample sits at a fixed point
    in front of the camera (finite, and its weight is 0)."""
    p = vertices[ia] + lam[:, None] * (vertices[ib] - vertices[ia])
    _, _, fwd = camera.basis()
    p = jnp.where(used[:, None], p, camera.eye + fwd)
    return camera.project(p, width, height)[0]


def radiance(scene, frame, grid, o, d, config):
    """``(N, 3)`` colour a frame shows along rays ``o, d`` (as `render_frame` shades its
    primary rays) and ``(N,)`` the triangle hit (``-1``); traced on one device, no
    derivatives. The rays are scattered along edges all over the screen, so the
    single-ray DDA traces them (CGT's packets would span the screen: 7x slower,
    measured on Marbles' 8192 side rays)."""
    cfg = dataclasses.replace(config, devices=1, method="dda")
    n = o.shape[0]
    hits = trace(grid, o, d, jnp.zeros(n), jnp.full(n, jnp.inf), cfg, record=False)[0]
    surf = surface(scene, frame.vertices, o, d, hits.prim)
    if config.mode == "raycast":
        return shade_eye_light_scene(scene, surf, d), surf.prim
    vis = None
    if config.shadows and frame.lights.count > 0:
        so, sd, t0, t1, _ = shadow_rays(surf, frame.lights, jnp.max(grid.hi - grid.lo))
        occ = trace(grid, so, sd, t0, t1, cfg, any_hit=True)[0].prim >= 0
        vis = 1.0 - occ.reshape(-1, n).astype(jnp.float32)
    return shade(scene, surf, d, frame.lights, vis), surf.prim


def _edge_term(static, scene, frame, grid, distance, d_vertices, d_camera):
    """The tangent of the image ``(H, W, C)`` that the edges' motion adds."""
    sg = jax.lax.stop_gradient
    W, H = static.width, static.height
    cam = jax.tree.map(sg, frame.camera)
    verts = sg(frame.vertices)
    distance = untile(distance, W, H, static.config.packet_size)
    ia, ib, lam, normal, wt, pair = edge_samples(scene, verts, cam, distance, W, H,
                                                 static.samples, static.flat, static.share)
    used = wt > 0
    x = _sample_points(verts, cam, ia, ib, lam, used, W, H)
    pts = jnp.concatenate([x - SIDE * normal, x + SIDE * normal])
    o, d = cam.rays_at(pts[:, 0], pts[:, 1], W, H)
    fr = jax.tree.map(sg, frame)
    rgb, prim = radiance(scene, fr, jax.tree.map(sg, grid), o.astype(jnp.float32),
                         d.astype(jnp.float32), static.config)
    hit = (prim >= 0)[:, None].astype(rgb.dtype)
    f = jnp.concatenate([rgb, hit], -1) if static.alpha else rgb
    s = ia.shape[0]
    jump = f[:s] - f[s:]                                        # inside minus outside
    # a crease counts where its own two faces are seen either side of it (not where a
    # sample near its end straddles a silhouette, or something hides it)
    own = lambda p: (p == pair[:, 0]) | (p == pair[:, 1])      # noqa: E731
    used = used & ((pair[:, 0] < 0) | (own(prim[:s]) & own(prim[s:])))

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
def _attach(static, image, scene, frame, grid, distance):
    return image


@_attach.defjvp
def _attach_jvp(static, primals, tangents):
    image, scene, frame, grid, distance = primals
    d_image, _, d_frame, _, _ = tangents
    term = _edge_term(static, scene, frame, grid, distance, d_frame.vertices,
                      d_frame.camera)
    return image, d_image + term.astype(d_image.dtype)


def attach(image, scene, frame, grid, distance, config, alpha: bool = False):
    """``image (H, W, C)`` unchanged, with the edges' term added to its derivatives
    (``C`` is 3, or 4 with ``alpha``: colour then coverage). ``distance`` is the
    frame's primary hit distance (inf: miss), in tile order (`render_tiled`'s)."""
    height, width = image.shape[:2]
    flat = config.mode == "raycast"
    samples, share = default_samples(width, height, scene.faces.shape[0], flat)
    static = Static(width, height, config.edge_samples or samples, share, flat, config, alpha)
    return _attach(static, image, scene, frame, grid, jax.lax.stop_gradient(distance))
