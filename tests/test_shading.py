"""Shading against formulas: Lambert and Blinn-Phong radiance, shadows, textures, no acne."""

import numpy as np
import pytest

import jaxcgt
from conftest import count_compiles, shared_scene
from reference import pair_test

W = H = 32


def _hit_points(cam, plane_z=0.0):
    """Pixel grid ``(H, W, 3)`` of hit points of the camera rays on the plane z = plane_z."""
    o, d = (np.asarray(jaxcgt.untile(a, W, H, 8), np.float64) for a in cam.rays(W, H, 8))
    t = (plane_z - o[..., 2]) / d[..., 2]
    return o + t[..., None] * d, d


def _quad_scene(material, ambient=(0.0, 0.0, 0.0), half=2.0):
    v, f, uv = jaxcgt._src.scenes.quad([-half, -half, 0], [2 * half, 0, 0], [0, 2 * half, 0])
    return jaxcgt.make_scene([((v, f), material, uv)], ambient=ambient, background=(0, 0, 0))


def test_lambert_quad_has_the_formula_radiance_everywhere():
    kd = np.array([0.5, 0.7, 0.9])
    scene, verts = _quad_scene(jaxcgt.Material(diffuse=tuple(kd), smooth=False))
    cam = jaxcgt.Camera(eye=[0.3, -0.2, 4.0], target=[0.0, 0.0, 0.0], fov=40.0)
    light, power = np.array([0.7, 0.4, 2.0]), 3.0
    frame = jaxcgt.Frame(vertices=verts, camera=cam, lights=jaxcgt.point_lights(light, power))
    img = np.asarray(jaxcgt.render(scene, frame, W, H, mode="full"))
    p, _ = _hit_points(cam)
    inside = np.all(np.abs(p[..., :2]) < 2.0 - 1e-3, axis=-1)
    assert inside.mean() > 0.5
    to_l = light - p
    r2 = np.sum(to_l ** 2, -1)
    cos = to_l[..., 2] / np.sqrt(r2)                       # the quad's normal is +z
    want = kd * (power * cos / r2)[..., None]
    np.testing.assert_allclose(img[inside], want[inside], rtol=2e-5, atol=1e-6)
    assert np.all(img[~inside] == 0)                        # background


def test_blinn_phong_highlight_matches_the_formula():
    ks, shin = np.array([0.4, 0.4, 0.4]), 20.0
    scene, verts = _quad_scene(jaxcgt.Material(diffuse=(0, 0, 0), specular=tuple(ks),
                                               shininess=shin, smooth=False))
    cam = jaxcgt.Camera(eye=[0.0, -1.0, 3.0], target=[0.0, 0.0, 0.0], fov=50.0)
    light = np.array([0.0, 1.0, 2.0])
    frame = jaxcgt.Frame(vertices=verts, camera=cam, lights=jaxcgt.point_lights(light, 2.0))
    img = np.asarray(jaxcgt.render(scene, frame, W, H, mode="full"))
    p, _ = _hit_points(cam)
    inside = np.all(np.abs(p[..., :2]) < 2.0 - 1e-3, axis=-1)
    l = light - p
    r2 = np.sum(l ** 2, -1)
    l /= np.sqrt(r2)[..., None]
    v = np.asarray(cam.eye, np.float64) - p
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    h = l + v
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    want = ks * (2.0 / r2 * np.maximum(h[..., 2], 0) ** shin)[..., None]
    np.testing.assert_allclose(img[inside], want[inside], rtol=1e-4, atol=1e-6)
    assert img[inside].max() > 0.1                          # a real highlight is in view


def test_sphere_over_plane_casts_the_geometric_shadow():
    sv, sf = jaxcgt.icosphere(3, radius=1.0, center=(0.0, 0.0, 1.5))
    pv, pf, _ = jaxcgt._src.scenes.quad([-4, -4, 0], [8, 0, 0], [0, 8, 0])
    ambient = 0.1
    scene, verts = jaxcgt.make_scene(
        [((sv, sf), jaxcgt.Material()), ((pv, pf), jaxcgt.Material(diffuse=(1, 1, 1),
                                                                   smooth=False))],
        ambient=(ambient,) * 3)
    light = np.array([0.8, 0.3, 5.0])
    cam = jaxcgt.Camera(eye=[0.0, -6.0, 7.0], target=[0.0, 0.0, 0.0], fov=45.0)
    frame = jaxcgt.Frame(vertices=verts, camera=cam, lights=jaxcgt.point_lights(light, 20.0))
    img = np.asarray(jaxcgt.render(scene, frame, 64, 64, mode="full"))
    o, d = (np.asarray(jaxcgt.untile(a, 64, 64, 8), np.float64) for a in cam.rays(64, 64, 8))
    # plane pixels: those whose ray reaches z = 0 before coming near the sphere
    t = -o[..., 2] / d[..., 2]
    p = o + t[..., None] * d
    oc = o - np.array([0, 0, 1.5])
    b = np.sum(oc * d, -1)
    disc = b * b - (np.sum(oc * oc, -1) - 1.1 ** 2)
    on_plane = (disc < 0) & np.all(np.abs(p[..., :2]) < 3.9, -1)
    # analytic shadow: the segment plane point -> light passes the sphere's centre closer
    # than the inscribed radius (in shadow) or farther than the circumscribed one (lit)
    seg = light - p
    s = np.clip(np.sum((np.array([0, 0, 1.5]) - p) * seg, -1) / np.sum(seg * seg, -1), 0, 1)
    dist = np.linalg.norm(p + s[..., None] * seg - np.array([0, 0, 1.5]), axis=-1)
    r_in = np.cos(np.deg2rad(4.0))            # icosphere(3) faces lie within 1% of r = 1
    shadowed = on_plane & (dist < 0.98 * r_in)
    lit = on_plane & (dist > 1.02)
    assert shadowed.sum() > 20 and lit.sum() > 200
    np.testing.assert_allclose(img[shadowed], ambient, rtol=1e-6)
    assert np.all(img[lit].min(-1) > ambient + 0.05)


def test_texture_coordinates_far_outside_the_unit_square_wrap_to_the_same_texels():
    # the wrap is computed without integer division; it must be the integer modulo for
    # any coordinate, negative and huge ones included
    from jaxcgt._src.shading import texture_lookup
    rng = np.random.default_rng(11)
    tex = rng.uniform(0.05, 1.0, (5, 7, 3)).astype(np.float32)
    scene, _ = _quad_scene(jaxcgt.Material(diffuse=(1, 1, 1), texture=tex), half=1.0)
    n = 4096
    periods = rng.integers(-10**6, 10**6, (n, 2))
    uv = (periods + rng.integers(0, 35, (n, 2)) / 35.0).astype(np.float32)
    # (up to where u * width still fits an int32: beyond it the float-to-int conversion,
    # and with it the texel, is the platform's)
    uv[:8] = [[-3e6, 2e6], [2.5e8, -2.5e8], [-0.5, 1.5], [0, 0], [1, 1], [-1e-7, 1e-7],
              [2.0**24, -2.0**24], [-1.0, -1.0]]
    got = np.asarray(texture_lookup(scene.materials, np.zeros(n, np.int32), uv))
    # the same bilinear lookup written out in float32, wrapped by the integer modulo
    x = uv[:, 0] * np.float32(7) - np.float32(0.5)
    y = (np.float32(1) - uv[:, 1]) * np.float32(5) - np.float32(0.5)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    T = lambda yy, xx: tex[yy % 5, xx % 7]                 # noqa: E731
    want = ((1 - fy) * ((1 - fx) * T(y0, x0) + fx * T(y0, x0 + 1))
            + fy * ((1 - fx) * T(y0 + 1, x0) + fx * T(y0 + 1, x0 + 1)))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_checker_texture_maps_to_the_right_texels():
    rng = np.random.default_rng(3)
    tex = rng.uniform(0.05, 1.0, (4, 6, 3)).astype(np.float32)
    scene, verts = _quad_scene(jaxcgt.Material(diffuse=(1, 1, 1), texture=tex, smooth=False),
                               ambient=(1, 1, 1), half=1.0)
    cam = jaxcgt.Camera(eye=[0.0, 0.0, 2.5], target=[0.0, 0.0, 0.0], fov=40.0)
    frame = jaxcgt.Frame(vertices=verts, camera=cam, lights=jaxcgt.point_lights([0, 0, 3], 0))
    img = np.asarray(jaxcgt.render(scene, frame, W, H, mode="full"))
    p, _ = _hit_points(cam)
    u, v = (p[..., 0] + 1) / 2, (p[..., 1] + 1) / 2         # the quad's UV layout
    inside = (u > 1e-3) & (u < 1 - 1e-3) & (v > 1e-3) & (v < 1 - 1e-3)
    # bilinear lookup with wrapping, row 0 at the top (v = 1), written out independently
    x, y = u * 6 - 0.5, (1 - v) * 4 - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    T = lambda yy, xx: tex[yy % 4, xx % 6]                 # noqa: E731
    want = ((1 - fy) * ((1 - fx) * T(y0, x0) + fx * T(y0, x0 + 1))
            + fy * ((1 - fx) * T(y0 + 1, x0) + fx * T(y0 + 1, x0 + 1)))
    np.testing.assert_allclose(img[inside], want[inside], atol=2e-5)

    # squares of 4 x 4 equal texels: a pixel well inside square (row i, column j) shows
    # exactly that square's colour, row 0 at the top of the image (v = 1)
    colours = rng.uniform(0.05, 1.0, (4, 4, 3)).astype(np.float32)
    blocks = np.repeat(np.repeat(colours, 4, axis=0), 4, axis=1)
    scene, verts = _quad_scene(jaxcgt.Material(diffuse=(1, 1, 1), texture=blocks, smooth=False),
                               ambient=(1, 1, 1), half=1.0)
    frame = jaxcgt.Frame(vertices=verts, camera=cam, lights=frame.lights)
    img = np.asarray(jaxcgt.render(scene, frame, W, H, mode="full"))
    i, j = np.floor((1 - v) * 4).astype(int), np.floor(u * 4).astype(int)
    margin = np.minimum(np.abs((1 - v) * 16 - 4 * np.round((1 - v) * 4)),
                        np.abs(u * 16 - 4 * np.round(u * 4)))
    well_inside = inside & (margin > 1.0)
    assert well_inside.sum() > 100
    np.testing.assert_allclose(img[well_inside], colours[i, j][well_inside], atol=1e-6)


def test_one_texel_tables_look_up_as_the_general_bilinear_lookup():
    """A table whose textures are all one texel (an untextured scene's 1x1 stack, or real
    1x1 textures) takes a shortcut; it must give what the bilinear lookup gives on the
    same table padded to 3x2 texels, values and gradients (w.r.t. texels and UVs)."""
    import jax
    import jax.numpy as jnp
    from jaxcgt._src.scene import Materials
    from jaxcgt._src.shading import texture_lookup
    rng = np.random.default_rng(5)
    m = 3
    texel = jnp.asarray(rng.uniform(0.1, 1.0, (m, 1, 1, 3)), jnp.float32)
    size = jnp.asarray([[1, 1], [0, 0], [1, 1]], jnp.int32)       # material 1: no texture
    mats = lambda tex: Materials(diffuse=jnp.ones((m, 3)), specular=jnp.zeros((m, 3)),  # noqa
                                 shininess=jnp.ones(m), smooth=jnp.ones(m, bool),
                                 texture=tex, texture_size=size)
    pad = lambda t: jnp.pad(t, ((0, 0), (0, 2), (0, 1), (0, 0)), constant_values=7.0)  # noqa
    material = jnp.asarray(rng.integers(0, m, 200), jnp.int32)
    uv = jnp.asarray(rng.uniform(-2.0, 3.0, (200, 2)), jnp.float32)
    short = texture_lookup(mats(texel), material, uv)
    general = texture_lookup(mats(pad(texel)), material, uv)
    np.testing.assert_allclose(short, general, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(short)[np.asarray(material) == 1], 1.0)
    w = jnp.asarray(rng.normal(size=(200, 3)), jnp.float32)
    loss = lambda f: lambda t, u: jnp.sum(w * texture_lookup(mats(f(t)), material, u))  # noqa
    gs = jax.grad(loss(lambda t: t), argnums=(0, 1))(texel, uv)
    gg = jax.grad(loss(pad), argnums=(0, 1))(texel, uv)
    np.testing.assert_allclose(gs[0], gg[0], rtol=1e-5)
    np.testing.assert_array_equal(gs[1], 0.0)
    np.testing.assert_allclose(gg[1], 0.0, atol=1e-5)


@pytest.mark.parametrize("path", [("keenan_spot", "spot_triangulated.obj"),
                                  ("utah_teapot", "teapot.obj")])
def test_shadow_rays_never_hit_their_own_surface(path):
    mesh = jaxcgt.load_mesh(shared_scene(*path))
    scene, verts = jaxcgt.make_scene([(mesh, jaxcgt.Material())])
    grid = jaxcgt.build_grid(verts, scene.faces)
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    size = np.linalg.norm(hi - lo)
    cam = jaxcgt.view_camera(lo, hi)
    c = 0.5 * (lo + hi)
    lights = jaxcgt.point_lights(c + size * np.array([[0.6, 1.0, 0.8], [-1.0, 0.1, 1.0]]))
    o, d = cam.rays(64, 64, 8)
    hits = jaxcgt.intersect(grid, o, d)
    surf = jaxcgt.surface(scene, verts, o, d, hits.prim)
    so, sd, t0, t1, active = jaxcgt.shadow_rays(surf, lights, float(np.max(hi - lo)))
    act = np.asarray(active).reshape(-1)
    assert act.sum() > 500
    so, sd = np.asarray(so)[act], np.asarray(sd)[act]
    own = np.tile(np.asarray(hits.prim), 2)[act]
    tris = np.asarray(mesh.triangles)
    # the ray's own triangle is not hit on [0, 1], by the float32 test nor in float64
    t_own, _, _ = jaxcgt.intersect_triangles(so, sd, tris[own], 0.0, 1.0)
    assert np.all(np.isinf(np.asarray(t_own)))
    t64, bmin = pair_test(tris[own], so, sd)
    assert not np.any((bmin >= 0) & (t64 >= 0) & (t64 <= 1))
    # any-hit agrees with closest-hit on every shadow ray
    occ = np.asarray(jaxcgt.occluded(grid, so, sd, tmax=1.0))
    closest = jaxcgt.intersect(grid, so, sd, tmax=1.0)
    np.testing.assert_array_equal(occ, np.asarray(closest.hit))
    assert np.all(np.asarray(closest.prim)[np.asarray(closest.hit)] >= 0)
    assert 0 < occ.mean() < 1


def test_tile_major_shadow_rays_are_the_light_major_ones_regrouped():
    mesh = jaxcgt.load_mesh(shared_scene("keenan_spot", "spot_triangulated.obj"))
    scene, verts = jaxcgt.make_scene([(mesh, jaxcgt.Material())])
    grid = jaxcgt.build_grid(verts, scene.faces)
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    lights = jaxcgt.point_lights(hi + (hi - lo) * np.array([[0.5, 1.0, 0.2], [-2.0, 0.3, 1.0],
                                                             [0.1, -1.5, 2.0]]))
    o, d = jaxcgt.view_camera(lo, hi).rays(32, 32, 8)
    surf = jaxcgt.surface(scene, verts, o, d, jaxcgt.intersect(grid, o, d).prim)
    major = jaxcgt.shadow_rays(surf, lights, 1.0)
    tiles = jaxcgt.shadow_rays(surf, lights, 1.0, packet=64)
    n, nl = o.shape[0], 3
    # row (tile k, light l, ray r) of the tile-major order is row (l, k * 64 + r)
    for a, b in zip(major[:4], tiles[:4]):
        a = np.asarray(a).reshape((nl, n // 64, 64) + a.shape[1:]).swapaxes(0, 1)
        np.testing.assert_array_equal(a.reshape(np.shape(b)), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(major[4]), np.asarray(tiles[4]))   # (L, N)
    assert 0 < np.asarray(tiles[4]).mean() < 1
    with pytest.raises(ValueError, match="does not divide"):
        jaxcgt.shadow_rays(surf, lights, 1.0, packet=48)


def test_smooth_normals_interpolate_and_flat_materials_do_not():
    v, f = jaxcgt.icosphere(2)
    cam = jaxcgt.Camera(eye=[0.0, 0.0, 3.0], target=[0.0, 0.0, 0.0], fov=40.0)
    o, d = cam.rays(W, H, 8)
    out = []
    for smooth in (True, False):
        scene, verts = jaxcgt.make_scene([((v, f), jaxcgt.Material(smooth=smooth))])
        grid = jaxcgt.build_grid(verts, scene.faces)
        hits = jaxcgt.intersect(grid, o, d)
        s = jaxcgt.surface(scene, verts, o, d, hits.prim)
        hit = np.asarray(s.hit)
        out.append((np.asarray(s.shading)[hit], np.asarray(s.geometric)[hit],
                    np.asarray(s.position)[hit]))
    (ns, ng, p), (fs, fg, _) = out
    np.testing.assert_allclose(fs, fg)                      # flat: the geometric normal
    # smooth normals are closer to the true sphere normal than the facets are
    err_s = np.linalg.norm(ns - p / np.linalg.norm(p, axis=1, keepdims=True), axis=1)
    err_f = np.linalg.norm(ng - p / np.linalg.norm(p, axis=1, keepdims=True), axis=1)
    assert err_s.mean() < 0.5 * err_f.mean()
    assert np.all(np.sum(ns * ng, 1) > 0)                   # both face the viewer


def test_shading_in_parts_is_the_radiance_formula_light_by_light():
    """`shade_terms` splits the radiance into the ambient base and each light's term
    (module docstring, here in float64 NumPy), and `combine` adds the terms weighed by
    visibility; a miss is the background with no light term."""
    from jaxcgt._src.shading import combine, shade_terms
    mat = jaxcgt.Material(diffuse=(0.7, 0.5, 0.3), specular=(0.3, 0.3, 0.3), shininess=20.0)
    mesh = jaxcgt.load_mesh(shared_scene("keenan_spot", "spot_triangulated.obj"))
    scene, verts = jaxcgt.make_scene([(mesh, mat)], ambient=(0.1, 0.1, 0.1),
                                     background=(0.2, 0.3, 0.4))
    grid = jaxcgt.build_grid(verts, scene.faces)
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    lpos = hi + (hi - lo) * np.array([[0.5, 1.0, 0.2], [-2.0, 0.3, 1.0]])
    lights = jaxcgt.point_lights(lpos, [[2.0, 2.0, 2.0], [1.0, 0.5, 0.25]])
    o, d = jaxcgt.view_camera(lo, hi).rays(32, 32, 8)
    surf = jaxcgt.surface(scene, verts, o, d, jaxcgt.intersect(grid, o, d).prim)
    hit = np.asarray(surf.hit)
    assert hit.any() and not hit.all()
    base, terms = (np.asarray(x, np.float64) for x in shade_terms(scene, surf, d, lights))
    assert terms.shape == (o.shape[0], 2, 3)
    np.testing.assert_array_equal(terms[~hit], 0.0)
    np.testing.assert_array_equal(base[~hit], np.broadcast_to(np.float32([0.2, 0.3, 0.4]),
                                                             base[~hit].shape))
    kd, ks = np.array(mat.diffuse), np.array(mat.specular)
    np.testing.assert_allclose(base[hit], np.broadcast_to(kd * 0.1, base[hit].shape), rtol=1e-6)
    p, n, ng = (np.asarray(x, np.float64)[hit] for x in (surf.position, surf.shading,
                                                          surf.geometric))
    view = -np.asarray(d, np.float64)[hit]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    lit_any = False
    for k in range(2):
        to_l = lpos[k] - p
        r = np.linalg.norm(to_l, axis=1, keepdims=True)
        ldir = to_l / r
        ndl = np.sum(n * ldir, axis=1, keepdims=True)
        lit = (ndl > 0) & (np.sum(ng * ldir, axis=1, keepdims=True) > 0)
        h = ldir + view
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        ndh = np.maximum(np.sum(n * h, axis=1, keepdims=True), 0.0)
        want = np.where(lit, np.asarray(lights.intensity[k]) / r ** 2
                        * (kd * ndl + ks * ndh ** 20.0), 0.0)
        np.testing.assert_allclose(terms[hit, k], want, rtol=2e-4, atol=1e-6)
        lit_any |= lit.any()
    assert lit_any
    vis = (np.random.default_rng(0).random((o.shape[0], 2)) < 0.5).astype(np.float32)
    rgb = np.asarray(combine(*shade_terms(scene, surf, d, lights), vis), np.float64)
    np.testing.assert_allclose(rgb, base + np.sum(vis[..., None] * terms, axis=1), rtol=1e-6,
                               atol=1e-7)


def test_a_surface_refuses_a_face_table_of_the_wrong_kind():
    scene, verts = _quad_scene(jaxcgt.Material())
    o, d = jaxcgt.view_camera(np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 1.0])).rays(
        8, 8, 8)
    prim = np.zeros(o.shape[0], np.int32)
    geo = jaxcgt._src.shading.face_table(scene, verts, geometric_only=True)
    with pytest.raises(ValueError, match="columns"):
        jaxcgt.surface(scene, verts, o, d, prim, table=geo)
    full = jaxcgt._src.shading.face_table(scene, verts)
    a = jaxcgt.surface(scene, verts, o, d, prim, table=full)
    b = jaxcgt.surface(scene, verts, o, d, prim)
    np.testing.assert_array_equal(np.asarray(a.uv), np.asarray(b.uv))


def test_the_public_shading_functions_are_compiled_programs():
    """`jaxcgt.surface`, `shade`, `shadow_rays` and `texture_lookup` run as compiled
    programs (op by op, the first three took 740-786 ms for a 1024x1024 frame, compiled
    187-199; surface and shade in chunks on every device, from 65,536 rays on, about 50):
    the values of the plain functions, and nothing compiled again for the same shapes."""
    import jax
    from jaxcgt._src import shading
    anim = jaxcgt.builtin_animation("marbles")
    scene, frame = anim.scene, anim.frame(0.0)
    grid = jaxcgt.build_grid(frame.vertices, scene.faces)

    def both(public, plain, *args, **kw):
        if w > 32:       # the chunks against one whole-array program (eager rounds apart)
            plain = jax.jit(plain, static_argnames=tuple(kw))
        a, b = public(*args, **kw), plain(*args, **kw)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)
        with count_compiles() as n:
            public(*args, **kw)
        assert n[0] == 0
        return a
    # 256x256: `devices.CHUNKED_ROWS` rays, a chunk of rows at a time on every device
    for w, h in ((32, 24), (256, 256)):
        o, d = frame.camera.rays(w, h, 8)
        prim = jaxcgt.intersect(grid, o, d).prim
        assert int(np.sum(np.asarray(prim) >= 0)) > 100
        assert (shading._row_plan(prim, o)[0] is not None) == (w > 32)   # chunked or whole
        surf = both(jaxcgt.surface, shading.surface, scene, frame.vertices, o, d, prim)
        both(jaxcgt.surface, shading.surface, scene, frame.vertices, o, d, prim,
             geometric_only=True)
        both(jaxcgt.shade, shading.shade, scene, surf, d, frame.lights)
        vis = np.random.default_rng(0).random((frame.lights.count, o.shape[0]))
        both(jaxcgt.shade, shading.shade, scene, surf, d, frame.lights,
             vis.astype(np.float32))
        both(jaxcgt.shadow_rays, shading.shadow_rays, surf, frame.lights, 1.0, packet=64)
        both(jaxcgt.texture_lookup, shading.texture_lookup, scene.materials, surf.material,
             surf.uv)
