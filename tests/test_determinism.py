"""The same inputs give bit-identical grids, hits and images, run to run."""

import numpy as np

import jaxcgt


def test_bit_identical_runs():
    mesh = jaxcgt.builtin_scene("marbles")
    cam = jaxcgt.default_camera(mesh)
    o, d = cam.rays(40, 40, 8)
    outs = []
    for _ in range(2):
        grid = jaxcgt.build_grid(mesh)
        hits = [jaxcgt.intersect(grid, o, d, method=m) for m in jaxcgt.METHODS]
        img = jaxcgt.render(grid, cam, 40, 40)
        outs.append((np.asarray(grid.tri_ids), [np.asarray(h.t) for h in hits],
                     [np.asarray(h.prim) for h in hits], np.asarray(img)))
    a, b = outs
    np.testing.assert_array_equal(a[0], b[0])
    for x, y in zip(a[1] + a[2], b[1] + b[2]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[3], b[3])
