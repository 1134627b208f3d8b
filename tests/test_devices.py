"""Sharding packets over local devices never changes a result."""

import numpy as np
import jax
import pytest

import jaxcgt


def test_two_host_devices_are_configured():
    # jaxcgt asks XLA for one CPU device per core when imported before JAX starts
    import os
    if (os.cpu_count() or 1) < 2 or os.environ.get("JAXCGT_HOST_DEVICES") == "0":
        pytest.skip("single core")
    assert jax.local_device_count() >= 2


@pytest.mark.parametrize("method", ["cgt", "dda"])
def test_sharded_equals_single_device_bit_for_bit(method):
    mesh = jaxcgt.builtin_scene("marbles")
    grid = jaxcgt.build_grid(mesh)
    o, d = jaxcgt.default_camera(mesh).rays(72, 40, 8)
    one = jaxcgt.intersect(grid, o, d, method=method, devices=1)
    many = jaxcgt.intersect(grid, o, d, method=method)
    for a, b in zip((one.t, one.prim, one.u, one.v), (many.t, many.prim, many.u, many.v)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    occ1 = jaxcgt.occluded(grid, o, d, method=method, devices=1, tmax=5.0)
    occ = jaxcgt.occluded(grid, o, d, method=method, tmax=5.0)
    np.testing.assert_array_equal(np.asarray(occ1), np.asarray(occ))
