"""NumPy's sort inside jit (`hostsort`): XLA's sort's result, in every program a build runs."""

import subprocess
import sys
import textwrap
import threading

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from jax import lax

from jaxcgt._src import hostsort

EDGES = np.array([0, -1, 1, 7, 7, -7, np.iinfo(np.int32).min, np.iinfo(np.int32).max], np.int32)


def test_on_this_cpu_the_handler_is_registered_and_used():
    """If a new jaxlib changes the FFI's C ABI, this fails (and builds fall back to XLA's
    sort, 6-8x slower on large grids) instead of the slow path going unnoticed."""
    assert hostsort.available()
    program = jax.jit(hostsort.sort).lower(jnp.asarray(EDGES)).as_text()
    assert hostsort.TARGET in program


@pytest.mark.parametrize("n", [0, 1, 8, 1000, 100_003])
def test_int32_keys_sort_as_xla_sorts_them(n):
    rng = np.random.default_rng(n)
    keys = np.concatenate([EDGES, rng.integers(-(1 << 31), (1 << 31) - 1, n, np.int32)])[:n]
    keys = jnp.asarray(keys)
    got = jax.jit(hostsort.sort)(keys)
    assert got.dtype == jnp.int32 and got.shape == (n,)
    np.testing.assert_array_equal(got, lax.sort(keys))


def test_int64_keys_sort_as_xla_sorts_them():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        keys = jnp.asarray(np.concatenate([rng.integers(-(1 << 62), 1 << 62, 5000),
                                           [np.iinfo(np.int64).min, np.iinfo(np.int64).max,
                                            0, 0]]))
        got = jax.jit(lambda k: hostsort.sort(k * 1) + 0)(keys)
        assert got.dtype == jnp.int64
        np.testing.assert_array_equal(got, lax.sort(keys))


@pytest.fixture(params=hostsort.KERNELS)
def kernel(request, monkeypatch):
    """Each sort a handler may run (NumPy's AVX2 sort where this NumPy exports it)."""
    assert hostsort.available()
    if request.param == "avx2" and hostsort._avx2_sorts() is None:
        pytest.skip("this NumPy does not export its AVX2 sort")
    monkeypatch.setitem(hostsort._state, "kernel", request.param)
    return request.param


@pytest.mark.parametrize("n", [0, 1, 2, 17, 1000, 300_001])
def test_every_kernel_sorts_as_xla_sorts(kernel, n):
    """Small sizes run sorting networks, large ones partitions: both, for both widths, and
    rows of a batch (contiguous, as XLA's buffers are)."""
    rng = np.random.default_rng(n)
    keys = jnp.asarray(rng.integers(-(1 << 31), (1 << 31) - 1, n, np.int32))
    np.testing.assert_array_equal(jax.jit(lambda k: hostsort.sort(k + 0))(keys),
                                  lax.sort(keys))
    rows = jnp.asarray(rng.integers(-3, 3, (3, n), np.int32))
    np.testing.assert_array_equal(jax.jit(jax.vmap(hostsort.sort))(rows),
                                  lax.sort(rows, dimension=-1))
    with jax.enable_x64(True):
        wide = jnp.asarray(rng.integers(-(1 << 62), 1 << 62, n))
        np.testing.assert_array_equal(jax.jit(lambda k: hostsort.sort(k + 0))(wide),
                                      lax.sort(wide))


def test_the_avx2_kernel_is_chosen_on_zen4_only():
    """NumPy's own dispatch elsewhere: the AVX2 sort only where NumPy's AVX-512 one is slow."""
    assert hostsort.kernel() == ("avx2" if hostsort._zen4() and hostsort._avx2_sorts()
                                 else "numpy")


def test_under_vmap_each_row_is_sorted():
    rows = jnp.asarray(np.random.default_rng(2).integers(-50, 50, (4, 300), np.int32))
    got = jax.jit(jax.vmap(hostsort.sort))(rows)
    np.testing.assert_array_equal(got, lax.sort(rows, dimension=-1))
    got = jax.vmap(hostsort.sort, in_axes=1, out_axes=1)(rows.T)
    np.testing.assert_array_equal(got, lax.sort(rows, dimension=-1).T)


def test_programs_over_two_devices_complete():
    """The programs in which a host callback deadlocked XLA:CPU's host devices: the sort
    inside a ``shard_map`` over two devices, and on keys sharded over two devices."""
    if len(jax.local_devices()) < 2:
        pytest.skip("needs two devices")
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    mesh = Mesh(np.array(jax.local_devices()[:2]), ("d",))
    keys = jnp.asarray(np.random.default_rng(3).integers(0, 1 << 30, 1 << 16, np.int32))
    shard_map = getattr(jax, "shard_map", None)
    if shard_map is None:                                          # jax < 0.7
        from jax.experimental.shard_map import shard_map
    halves = jax.jit(shard_map(hostsort.sort, mesh=mesh, in_specs=P("d"), out_specs=P("d")))
    got = np.asarray(halves(keys)).reshape(2, -1)
    np.testing.assert_array_equal(got, np.sort(np.asarray(keys).reshape(2, -1), axis=-1))
    spread = jax.device_put(keys, NamedSharding(mesh, P("d")))
    np.testing.assert_array_equal(jax.jit(hostsort.sort)(spread), lax.sort(keys))


def test_many_threads_sort_at_once():
    """As a farm's Dask worker threads do: every sort right, every thread done."""
    keys = jnp.asarray(np.random.default_rng(4).integers(0, 1 << 20, 50_000, np.int32))
    want, sort, results = np.sort(np.asarray(keys)), jax.jit(hostsort.sort), []

    def work(k):
        device = jax.local_devices()[k % len(jax.local_devices())]
        for _ in range(10):
            results.append(np.array_equal(sort(jax.device_put(keys, device)), want))
    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads)
    assert len(results) == 40 and all(results)


def test_keys_that_are_not_integers_are_refused():
    with pytest.raises(TypeError, match="integer keys"):
        hostsort.sort(jnp.zeros(4, jnp.float32))


def test_a_buffer_the_handler_cannot_sort_is_an_error_not_a_crash():
    """Called around `sort`'s checks, the handler reports an XLA error with its name."""
    wrong = jax.ffi.ffi_call(hostsort.TARGET, jax.ShapeDtypeStruct((4,), jnp.float32))
    with pytest.raises(Exception, match=hostsort.TARGET):
        jax.block_until_ready(jax.jit(wrong)(jnp.zeros(4, jnp.float32)))


def test_a_program_with_the_sort_is_kept_in_the_compilation_cache(tmp_path):
    """Unlike a program with a host callback, which JAX never writes to its cache."""
    script = textwrap.dedent(f"""
        import os, jax, jax.numpy as jnp
        from jaxcgt._src import hostsort
        jax.config.update("jax_compilation_cache_dir", {str(tmp_path)!r})
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        assert hostsort.available()
        def sorted_plus_one(k):
            return hostsort.sort(k) + 1
        jax.jit(sorted_plus_one)(jnp.arange(9, 0, -1)).block_until_ready()
        print(sorted(os.listdir({str(tmp_path)!r})))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert "jit_sorted_plus_one" in out


@pytest.mark.parametrize("keep", [True, False])
def test_a_process_that_exits_with_sorts_in_flight_exits(keep):
    """JAX waits for them before it tears its clients down (the sort is a JAX effect): a
    handler started after that would wait for the GIL held by the exiting thread, forever."""
    script = textwrap.dedent(f"""
        import numpy as np, jax, jax.numpy as jnp
        from jaxcgt._src import hostsort
        assert hostsort.available()
        keys = jnp.asarray(np.random.default_rng(0).integers(0, 1 << 30, 2_000_000, np.int32))
        step = jax.jit(lambda k: hostsort.sort(k * 3) + 1)
        kept = [step(keys + i) for i in range(6)] if {keep} else None
        if not {keep}:
            for i in range(6):
                step(keys + i)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr


def test_each_process_of_a_distributed_run_checks_the_handler_on_its_own_device():
    """With ``jax.distributed``, ``jax.devices()`` lists the other process's devices too; the
    check must run on one of this process's, or a follower would silently lose the sort."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    script = textwrap.dedent("""
        import sys, jax
        jax.distributed.initialize("127.0.0.1:%d", num_processes=2,
                                   process_id=int(sys.argv[1]))
        from jaxcgt._src import hostsort
        print("available", hostsort.available(), len(jax.devices()), flush=True)
        jax.distributed.shutdown()
    """ % port)
    procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for i in range(2)]
    try:
        logs = [p.communicate(timeout=120)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait()                              # none outlives its test
    assert [p.returncode for p in procs] == [0, 0], logs
    for log in logs:
        assert "available True" in log, log
