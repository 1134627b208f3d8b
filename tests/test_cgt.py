"""Coherent grid traversal specifics: packets, statistics, switches, fallback, compiles."""

import numpy as np
import jax
import pytest

import jaxcgt
from jaxcgt._src.cgt import trace_cgt
from conftest import assert_hits_match, camera_rays, count_compiles, shared_scene


@pytest.fixture(scope="module")
def teapot():
    mesh = jaxcgt.load_mesh(shared_scene("utah_teapot", "teapot.obj"))
    grid = jaxcgt.build_grid(mesh)
    o, d = camera_rays(grid.lo, grid.hi, 64, P=8)
    return mesh, grid, o, d


def test_ray_count_not_a_multiple_of_the_packet(teapot):
    mesh, grid, o, d = teapot
    full = jaxcgt.intersect(grid, o, d, method="dda")
    for n in (1, 63, 1000, len(o) - 5):
        h = jaxcgt.intersect(grid, o[:n], d[:n], method="cgt", packet_size=8)
        assert h.t.shape == (n,) and h.prim.shape == (n,)
        np.testing.assert_array_equal(np.asarray(h.prim), np.asarray(full.prim)[:n])


def test_plain_vmapped_driver_equals_persistent_slots(teapot):
    import jax.numpy as jnp
    from jaxcgt import CGTConfig
    mesh, grid, o, d = teapot
    t0, t1 = jnp.zeros(len(o)), jnp.full(len(o), jnp.inf)
    a, _ = trace_cgt(grid, o, d, t0, t1, CGTConfig(persistent=True))
    b, _ = trace_cgt(grid, o, d, t0, t1, CGTConfig(persistent=False, batch=8))
    np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(b.prim))
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))


@pytest.mark.parametrize("batch, refill, drain", [(8, 1, None), (8, 3, None), (5, 8, None),
                                                  (8, 4, 2), (16, 8, 1)])
def test_slots_refilled_a_few_at_a_time_give_the_same_hits(teapot, batch, refill, drain):
    """Whatever the slots, the refills a trip and the slots the last walks are gathered
    into (``drain``), every packet runs the same walk."""
    import jax.numpy as jnp
    from jaxcgt import CGTConfig
    mesh, grid, o, d = teapot
    t0, t1 = jnp.zeros(len(o)), jnp.full(len(o), jnp.inf)
    a, sa = trace_cgt(grid, o, d, t0, t1, CGTConfig(stats=True, batch=32, refill=16))
    b, sb = trace_cgt(grid, o, d, t0, t1, CGTConfig(batch=batch, refill=refill, drain=drain,
                                                   stats=True))
    np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(b.prim))
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))
    # each packet ran the same walk, whichever slot it waited for
    np.testing.assert_array_equal(np.asarray(sa), np.asarray(sb))


class _LoopTrips:
    """Stands in for `jax.lax` in the traversal's module and counts, by the name of its
    body, the trips each `lax.while_loop` runs (on the device, by a debug callback)."""

    def __init__(self):
        self.trips = {}

    def __getattr__(self, name):
        return getattr(jax.lax, name)

    def while_loop(self, cond, body, init):
        name = body.__name__
        self.trips.setdefault(name, 0)

        def counted(c):
            jax.debug.callback(lambda: self.trips.__setitem__(name, self.trips[name] + 1))
            return body(c)
        return jax.lax.while_loop(cond, counted, init)


def _loop_trips(monkeypatch, *args):
    """``(hits, stats, {loop body name: trips})`` of `trace_cgt` on ``args``."""
    from jaxcgt._src import cgt
    loops = _LoopTrips()
    with monkeypatch.context() as m:
        m.setattr(cgt, "lax", loops)
        hits, stats = trace_cgt(*args)
        jax.block_until_ready((hits, stats))
        jax.effects_barrier()
    return hits, stats, loops.trips


@pytest.mark.parametrize("levels", [1, 2])
def test_the_longest_walks_finish_in_a_drain_loop_of_few_slots(monkeypatch, levels):
    """With ``drain`` below ``batch``, the slots' loop stops once at most ``drain`` walks
    are in flight, and a loop over that many slots finishes them: both loops run, the
    first for fewer trips than it runs alone, and every packet gets the walk (hits and
    counters) it gets without the drain."""
    import jax.numpy as jnp
    from jaxcgt import CGTConfig
    from scenes_gen import clustered_scene
    v, f = clustered_scene(0, n_objects=12)
    grid = jaxcgt.build_grid(v, f, levels=levels)
    o, d = camera_rays((-2, -2, -2), (2, 2, 2), 48, P=8)          # framing the cluster
    t0, t1 = jnp.zeros(len(o)), jnp.full(len(o), jnp.inf)
    a, sa, alone = _loop_trips(monkeypatch, grid, o, d, t0, t1,
                               CGTConfig(stats=True, batch=16, refill=8, drain=16))
    b, sb, drained = _loop_trips(monkeypatch, grid, o, d, t0, t1,
                                 CGTConfig(stats=True, batch=16, refill=8, drain=3))
    assert "drain_step" not in alone and alone["body"] > 0
    assert drained["drain_step"] > 0 and drained["body"] < alone["body"]
    np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(b.prim))
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))
    np.testing.assert_array_equal(np.asarray(sa), np.asarray(sb))
    assert np.asarray(a.prim).max() >= 0


def test_slot_widths_follow_the_cores_each_device_has():
    from jaxcgt import CGTConfig
    from jaxcgt._src.cgt import SLOTS_ONE_CORE, SLOTS_SEVERAL_CORES, slot_widths
    # one XLA device per core (configure_host_devices): narrow trips, no drain loop
    assert slot_widths(CGTConfig(), cores_per_device=1) == SLOTS_ONE_CORE
    assert SLOTS_ONE_CORE[2] >= SLOTS_ONE_CORE[0]
    # one device for several cores: wide trips, the last walks drained into few slots
    assert slot_widths(CGTConfig(), cores_per_device=2) == SLOTS_SEVERAL_CORES
    assert SLOTS_SEVERAL_CORES[2] < SLOTS_SEVERAL_CORES[0]
    # slots given: half of them refilled a trip, no drain unless asked
    assert slot_widths(CGTConfig(batch=10), cores_per_device=2) == (10, 5, 10)
    assert slot_widths(CGTConfig(batch=10, refill=3, drain=2), 1) == (10, 3, 2)


def test_packets_that_miss_the_grid_never_take_a_slot(teapot):
    import jax.numpy as jnp
    from jaxcgt import CGTConfig
    mesh, grid, o, d = teapot
    o, d = np.asarray(o).reshape(-1, 64, 3), np.asarray(d).reshape(-1, 64, 3)
    centre = len(o) // 2 + 4                       # packets that see the teapot
    o, d = o[centre - 6:centre + 6].copy(), d[centre - 6:centre + 6].copy()
    # packets 0, 4, 8 keep their camera rays; 1, 5, 9 end before the grid; the others
    # point away from it
    k = np.arange(12) % 4
    d[k >= 2] *= -1
    t1 = np.repeat(np.where(k == 1, 1e-3, np.inf), 64).astype(np.float32)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    n = len(o)
    hits, st = trace_cgt(grid, jnp.asarray(o), jnp.asarray(d), jnp.zeros(n), jnp.asarray(t1),
                         CGTConfig(stats=True, batch=4, refill=2))
    st = np.asarray(st)
    ref = jaxcgt.intersect(grid, o, d, method="brute", tmax=t1)
    np.testing.assert_array_equal(np.asarray(hits.prim), np.asarray(ref.prim))
    hit_packets = np.asarray(hits.prim).reshape(12, 64).max(1) >= 0
    assert hit_packets[k == 0].all() and not hit_packets[k != 0].any()
    assert np.all(st[k != 0] == 0)                  # never loaded, nothing done
    assert np.all(st[k == 0, 0] > 0)


def test_mailbox_and_culling_change_statistics_not_hits(teapot):
    mesh, grid, o, d = teapot
    runs = {}
    for mb in (True, False):
        for cull in (True, False):
            h, st = jaxcgt.intersect(grid, o, d, method="cgt", stats=True, mailbox=mb, cull=cull)
            runs[mb, cull] = (h, {k: int(np.sum(v)) for k, v in st.items()})
    base = runs[True, True][0]
    for key, (h, st) in runs.items():
        np.testing.assert_array_equal(np.asarray(h.prim), np.asarray(base.prim), err_msg=str(key))
        np.testing.assert_array_equal(np.asarray(h.t), np.asarray(base.t), err_msg=str(key))
    s = {k: v[1] for k, v in runs.items()}
    assert s[False, False]["tested"] > s[True, False]["tested"] > 0      # mailbox saves tests
    assert s[False, False]["tested"] > s[False, True]["tested"] > 0      # culling saves tests
    assert s[True, True]["mailboxed"] > 0 and s[True, True]["culled"] > 0
    assert s[False, True]["mailboxed"] == 0 and s[True, False]["culled"] == 0
    # every fetched reference is culled, mailboxed or tested
    for st in s.values():
        assert st["refs"] == st["culled"] + st["mailboxed"] + st["tested"]


def test_statistics_are_consistent(teapot):
    mesh, grid, o, d = teapot
    h, st = jaxcgt.intersect(grid, o, d, method="cgt", stats=True, packet_size=8)
    assert set(st) == set(jaxcgt.STAT_NAMES)
    npk = len(o) // 64
    for v in st.values():
        assert v.shape == (npk,) and np.all(np.asarray(v) >= 0)
    it = np.asarray(st["iterations"])
    assert it.max() > 0
    assert np.all(np.asarray(st["ray_tests"]) <= 64 * np.asarray(st["tested"]))
    # coherent primary rays fall back only where a packet straddles a change of dominant
    # axis: then its minority rays, whose own shear frame differs, go to the DDA
    dn = np.asarray(d).reshape(npk, 64, 3)
    ax = np.argmax(np.abs(dn), axis=-1)
    bins = ax * 2 + (np.take_along_axis(dn, ax[..., None], -1)[..., 0] < 0)
    minority = 64 - np.max([(bins == b).sum(1) for b in range(6)], axis=0)
    fb = np.asarray(st["fallback_rays"])
    assert np.all(fb <= minority) and fb.sum() <= 0.01 * len(o)


def test_only_rays_that_reach_the_grid_choose_the_packet_axis():
    """16 rays of a packet go up (+y) through a sphere; the other 48 point along +x but
    miss the grid, or have an empty interval (as shadow rays that need no test come to
    the traversal). The packet walks along +y and traces all 16 itself: the others do not
    vote (when they did, the 16 went to the DDA fallback)."""
    import jax.numpy as jnp
    v, f = jaxcgt.icosphere(3)
    grid = jaxcgt.build_grid(v, f)
    g = np.linspace(-0.3, 0.3, 4, dtype=np.float32)
    up_o = np.stack(np.meshgrid(g, [-3.0], g, indexing="ij"), -1).reshape(-1, 3)
    up_d = np.tile(np.float32([0.01, 1.0, 0.02]), (16, 1))
    side_o = np.tile(np.float32([-3.0, 5.0, 0.0]), (48, 1))     # above the grid, along +x
    side_d = np.tile(np.float32([1.0, 0.1, 0.05]), (48, 1))
    o = np.concatenate([side_o, up_o]).astype(np.float32)
    d = np.concatenate([side_d, up_d]).astype(np.float32)
    h, st = jaxcgt.intersect(grid, o, d, method="cgt", stats=True, packet_size=8)
    assert int(st["fallback_rays"][0]) == 0
    assert np.all(np.asarray(h.hit)[48:]) and not np.any(np.asarray(h.hit)[:48])
    assert_hits_match(h, v[f], o, d)
    # empty intervals: rays through the sphere along +x, given tmin > tmax
    o2 = np.concatenate([np.tile(np.float32([-3.0, 0.0, 0.0]), (48, 1)), up_o])
    d2 = np.concatenate([np.tile(np.float32([1.0, 0.0, 0.0]), (48, 1)), up_d])
    t0 = jnp.asarray(np.r_[np.ones(48), np.zeros(16)], jnp.float32)
    t1 = jnp.asarray(np.r_[np.zeros(48), np.full(16, np.inf)], jnp.float32)
    h2, st2 = trace_cgt(grid, jnp.asarray(o2), jnp.asarray(d2), t0, t1,
                        jaxcgt.CGTConfig(stats=True))
    assert int(np.asarray(st2)[0, -1]) == 0
    np.testing.assert_array_equal(np.asarray(h2.prim)[48:], np.asarray(h.prim)[48:])
    assert np.all(np.asarray(h2.prim)[:48] == -1)


def test_a_packet_across_a_change_of_axis_is_walked_once_per_axis():
    """Rays from one point fanned across the diagonal between +x and +y: each ray is
    tested in its own frame, so a packet takes its second (axis, sign) bin in a second
    walk and leaves only a third bin to the DDA. Same hits as one walk plus the DDA."""
    import jax.numpy as jnp
    from jaxcgt import CGTConfig
    mesh = jaxcgt.builtin_scene("marbles")
    grid = jaxcgt.build_grid(mesh)
    rng = np.random.default_rng(7)
    c = np.asarray(grid.lo) - 0.3 * (np.asarray(grid.hi) - np.asarray(grid.lo))
    # 8 packets, each fanned over angles 0.6..0.97 in the xy plane (pi/4 in the middle)
    a = np.tile(np.linspace(0.6, 0.97, 64), 8) + 0.01 * rng.random(8 * 64)
    d = np.stack([np.cos(a), np.sin(a), 0.3 + 0.2 * rng.random(a.size)], -1)
    d[3::64] = [0.5, 0.5, 1.0]                                     # a third bin (+z)
    o = np.broadcast_to(c, d.shape).astype(np.float32)
    d = d.astype(np.float32)
    t0, t1 = jnp.zeros(len(o)), jnp.full(len(o), jnp.inf)
    one, st1 = trace_cgt(grid, o, d, t0, t1, CGTConfig(stats=True, two_pass=False))
    two, st2 = trace_cgt(grid, o, d, t0, t1, CGTConfig(stats=True))
    minority = int(np.sum(np.asarray(st1)[:, -1]))
    assert minority > 8 * 20                       # packets straddle the diagonal
    assert int(np.sum(np.asarray(st2)[:, -1])) == 8                # only the third bin
    assert np.sum(np.asarray(two.hit)) > 100
    np.testing.assert_array_equal(np.asarray(two.prim), np.asarray(one.prim))
    np.testing.assert_array_equal(np.asarray(two.t), np.asarray(one.t))
    assert_hits_match(two, np.asarray(mesh.vertices)[np.asarray(mesh.faces)], o, d)


def test_a_packet_split_by_a_wide_gap_is_walked_as_two_halves():
    """Shadow-like packets from one point to two patches of a tessellated floor far apart
    (a tile across a silhouette): one frustum spans the floor between them, two halves do
    not. Same hits (closest and any) as one walk, and far fewer iterations."""
    import jax.numpy as jnp
    from jaxcgt import CGTConfig
    n = 24
    xs = np.linspace(-4.0, 4.0, n + 1)
    gx, gz = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], -1)
    q = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]).ravel()
    f = np.concatenate([np.stack([q, q + 1, q + n + 2], -1), np.stack([q, q + n + 2, q + n + 1],
                                                                      -1)])
    sv, sf = jaxcgt.icosphere(2)                       # a blocker above one patch
    v = np.concatenate([v, 0.4 * np.asarray(sv) + [-3.0, 0.8, 0.0]])
    f = np.concatenate([f, np.asarray(sf) + (n + 1) ** 2]).astype(np.int32)
    grid = jaxcgt.build_grid(v, f)
    rng = np.random.default_rng(3)
    side = np.where(np.arange(8 * 64) % 2 == 0, -3.0, 3.0)          # interleaved patches
    z0 = np.repeat(rng.uniform(-2.5, 2.5, 8), 64)
    target = np.stack([side + rng.uniform(-0.4, 0.4, side.size), np.zeros(side.size),
                       z0 + rng.uniform(-0.4, 0.4, side.size)], -1)
    o = np.broadcast_to([0.0, 4.0, 0.0], target.shape).astype(np.float32)
    d = (target - o).astype(np.float32)
    for any_hit, t1 in ((False, np.inf), (True, 0.999)):
        t0, t1 = jnp.zeros(len(o)), jnp.full(len(o), t1, jnp.float32)
        runs = [trace_cgt(grid, o, d, t0, t1, CGTConfig(stats=True, any_hit=any_hit,
                                                        split=split)) for split in (False, True)]
        (one, st1), (two, st2) = runs
        np.testing.assert_array_equal(np.asarray(two.prim >= 0), np.asarray(one.prim >= 0))
        if not any_hit:
            np.testing.assert_array_equal(np.asarray(two.prim), np.asarray(one.prim))
            np.testing.assert_array_equal(np.asarray(two.t), np.asarray(one.t))
            assert_hits_match(two, v[f], o, d)
        else:
            assert 0 < int(np.sum(np.asarray(two.prim >= 0))) < len(o)     # some blocked
        it1, it2 = np.asarray(st1)[:, 0], np.asarray(st2)[:, 0]
        assert np.sum(it2) < 0.6 * np.sum(it1), (np.sum(it1), np.sum(it2))


def test_incoherent_packets_fall_back_and_stay_exact():
    v, f = jaxcgt.icosphere(2)
    grid = jaxcgt.build_grid(v, f)
    rng = np.random.default_rng(0)
    o = rng.uniform(-0.5, 0.5, (512, 3)).astype(np.float32)
    d = rng.normal(size=(512, 3)).astype(np.float32)
    d[::3, 0] = 0.0                                        # zero components
    h, st = jaxcgt.intersect(grid, o, d, method="cgt", stats=True)
    assert int(np.sum(st["fallback_rays"])) > 0
    assert np.all(np.asarray(h.hit))                       # inside a closed sphere
    assert_hits_match(h, v[f], o, d)


def test_camera_inside_the_grid():
    mesh = jaxcgt.builtin_scene("marbles")
    grid = jaxcgt.build_grid(mesh)
    cam = jaxcgt.Camera(eye=[0.0, 0.0, 0.9], target=[0.0, 0.0, -1.0], fov=70.0)
    o, d = cam.rays(48, 48)
    a = jaxcgt.intersect(grid, o, d, method="cgt")
    assert np.all(np.asarray(a.hit))                       # inside the box everything hits
    assert_hits_match(a, np.asarray(mesh.triangles), o, d)


def test_second_frame_compiles_nothing(teapot):
    mesh, grid, o, d = teapot
    rng = np.random.default_rng(1)

    def frame(k):
        v = (np.asarray(mesh.vertices) * (1 + 0.01 * k)
             + rng.normal(size=(3,)).astype(np.float32))
        g2 = jaxcgt.build_grid(v, mesh.faces, resolution=grid.resolution,
                               capacity=grid.capacity)
        jax.block_until_ready(jaxcgt.intersect(g2, o, d, method="cgt"))

    # the first frame may compile (conftest's memory-map guard can clear the caches
    # between tests); the frames after it must not
    frame(0)
    with count_compiles() as compiles:
        for k in (1, 2):
            frame(k)
    assert compiles[0] == 0


def test_cgt_under_jit_and_vmap(teapot):
    mesh, grid, o, d = teapot
    f = jax.jit(lambda g, o, d: jaxcgt.intersect(g, o, d, method="cgt").t)
    t = f(grid, o, d)
    np.testing.assert_array_equal(np.asarray(t), np.asarray(jaxcgt.intersect(grid, o, d).t))
    shift = np.stack([o, o + np.float32(0.01)])
    tv = jax.vmap(lambda oo: jaxcgt.intersect(grid, oo, d, method="cgt").t)(shift)
    np.testing.assert_array_equal(np.asarray(tv[0]), np.asarray(t))


def test_packet_frustum_boxes_contain_every_ray_of_the_packet():
    mesh = jaxcgt.builtin_scene("marbles")
    grid = jaxcgt.build_grid(mesh)
    cam = jaxcgt.default_camera(mesh)
    o, d = (np.asarray(a) for a in cam.rays(64, 64, 8))
    for p in (0, 27, 40):
        po, pd = o[64 * p:64 * (p + 1)], d[64 * p:64 * (p + 1)]
        fr = jaxcgt.packet_frustum(grid, po, pd)
        K, U, V = fr["axes"]
        lo, inv = np.asarray(grid.lo, np.float64), np.asarray(grid.inv_cell, np.float64)
        res = np.asarray(grid.resolution)
        boxes = {int(k): (a, b, c, e) for k, a, b, c, e in
                 zip(fr["k"], fr["u0"], fr["u1"], fr["v0"], fr["v1"])}
        ts = np.linspace(0, 3 * np.linalg.norm(np.asarray(grid.hi) - lo), 4000)
        for ro, rd in zip(po[::7], pd[::7]):
            g = (ro + ts[:, None] * rd - lo) * inv
            inside = np.all((g > 1e-3) & (g < res - 1e-3), axis=1)
            cells = np.floor(g[inside]).astype(int)
            for c in cells[::5]:
                u0, u1, v0, v1 = boxes[int(c[K])]
                assert u0 <= c[U] <= u1 and v0 <= c[V] <= v1, (p, c, boxes[int(c[K])])


@pytest.mark.parametrize("method", ["cgt", "dda", "brute"])
def test_hits_without_the_record_name_the_same_triangles(teapot, method):
    """A frame's and a shadow ray's traces skip the winner's record (`record.raw_hits`):
    the same triangle and hit for every ray, ``t`` the traversal's own (within rounding of
    the recomputed one), ``u = v = 0``."""
    import jax.numpy as jnp
    from jaxcgt import TraceConfig
    from jaxcgt._src.query import trace
    mesh, grid, o, d = teapot
    o, d = jnp.asarray(o[:2048]), jnp.asarray(d[:2048])
    t0, t1 = jnp.zeros(len(o)), jnp.full(len(o), jnp.inf)
    cfg = TraceConfig(method=method)
    full, _, _ = trace(grid, o, d, t0, t1, cfg)
    raw, _, _ = trace(grid, o, d, t0, t1, cfg, record=False)
    hit = np.asarray(full.prim) >= 0
    assert 0 < hit.sum() < len(hit)
    np.testing.assert_array_equal(np.asarray(raw.prim), np.asarray(full.prim))
    np.testing.assert_allclose(np.asarray(raw.t)[hit], np.asarray(full.t)[hit], rtol=1e-4)
    assert np.all(np.isinf(np.asarray(raw.t)[~hit]))
    assert not np.asarray(raw.u).any() and not np.asarray(raw.v).any()
    assert np.asarray(full.u)[hit].any()


@pytest.mark.parametrize("axis", [0, 2])
def test_the_cells_counter_counts_the_cells_a_packet_visits(axis):
    """A packet that hits nothing walks every slice of its frustum: its ``cells`` counter
    is the sum of `packet_frustum`'s boxes, whether cells are fetched one at a time or
    as runs along the grid's fastest axis (rays along x or z)."""
    rng = np.random.default_rng(3)
    c = rng.uniform(0, 10, (400, 3))
    # triangles below y = 3.8 and above 6.2: the packet's rays (y 4.6-5.5) cross none
    c[:, 1] = np.where(c[:, 1] < 5, c[:, 1] * 0.7, 6.5 + (c[:, 1] - 5) * 0.7)
    tris = (c[:, None, :] + rng.uniform(-0.3, 0.3, (400, 3, 3))).astype(np.float32)
    grid = jaxcgt.build_grid(tris.reshape(-1, 3), np.arange(1200).reshape(-1, 3))
    a, b = np.meshgrid(np.linspace(4.6, 5.4, 8), np.linspace(4.2, 5.8, 8))
    o = np.zeros((64, 3), np.float32)
    o[:, axis], o[:, 1], o[:, 2 - axis] = -1.0, a.ravel(), b.ravel()
    d = np.zeros((64, 3), np.float32)
    d[:, axis], d[:, 1] = 1.0, 0.01
    hits, st = jaxcgt.intersect(grid, o, d, method="cgt", packet_size=8, stats=True)
    assert np.all(np.asarray(hits.prim) == -1)
    fr = jaxcgt.packet_frustum(grid, o, d)
    assert fr["axes"][0] == axis
    boxes = (fr["u1"] - fr["u0"] + 1) * (fr["v1"] - fr["v0"] + 1)
    assert int(np.asarray(st["cells"])[0]) == int(boxes.sum()) > 0


def test_the_windows_cell_arithmetic_divides_exactly_for_every_int32():
    # the windows' cell positions are split into rows and columns by float quotients (XLA:CPU
    # runs an integer division lane by lane); they must equal floor division everywhere
    from jaxcgt._src.numerics import divmod_exact
    rng = np.random.default_rng(7)
    edge = np.array([-2**31, -2**31 + 1, -1, 0, 1, 2**24 - 1, 2**24, 2**24 + 1, 2**31 - 1])
    a = np.concatenate([rng.integers(-2**31, 2**31, 400_000), np.tile(edge, 9)])
    b = np.concatenate([rng.integers(1, 300, 200_000), rng.integers(1, 2**31, 200_000),
                        np.repeat([1, 2, 3, 7, 2**24 - 1, 2**24 + 1, 2**30 + 3, 2**31 - 1, 97],
                                  len(edge))])
    q, r = jax.jit(divmod_exact)(a.astype(np.int32), b.astype(np.int32))
    np.testing.assert_array_equal(np.asarray(q), np.floor_divide(a, b))
    np.testing.assert_array_equal(np.asarray(r), np.mod(a, b))
