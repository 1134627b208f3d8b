"""Shape from silhouette: recover an object's position and size from its outline alone.

The target is a coverage image (``render_buffers(...)["alpha"]``: 1 where a pixel sees
the object, 0 where not). Coverage is piecewise constant, so its derivative at fixed
visibility is zero everywhere: without the edges' term (``silhouettes=False``) gradient
descent cannot move at all. With it (`jaxcgt.visibility`, the default), the outline's
motion gives the gradient, and Adam finds the object's offset and scale. The loss compares
blurred images (a linear blur of both), so that every pixel near a misplaced edge pulls on
it, not only those whose centres it has crossed. Run ``python -m jaxcgt.examples.silhouette``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

import jaxcgt
from jaxcgt.examples import adam

TRUE = {"shift": (0.35, -0.2), "log_scale": 0.25}
START = {"shift": (0.0, 0.0), "log_scale": 0.0}


def setup(size: int = 64):
    """Scene (a tilted ellipsoid), rest vertices, camera and the target coverage."""
    m = trimesh.creation.icosphere(subdivisions=3)
    tilt = trimesh.transformations.rotation_matrix(0.6, [0.3, 0.2, 1.0])[:3, :3]
    v = (np.asarray(m.vertices) * [1.0, 0.55, 0.7]) @ tilt.T
    scene, verts = jaxcgt.make_scene([((v.astype(np.float32), np.asarray(m.faces)),
                                       jaxcgt.Material())])
    cam = jaxcgt.Camera(eye=[0.0, 0.0, 5.0], target=[0.0, 0.0, 0.0], fov=40.0)
    target = coverage(scene, verts, cam, _params(TRUE), size)
    return scene, verts, cam, target


def _params(p):
    return {"shift": jnp.asarray(p["shift"], jnp.float32),
            "log_scale": jnp.asarray(p["log_scale"], jnp.float32)}


def placed(verts, params):
    """The object scaled about its centre and moved in the image plane."""
    shift = jnp.concatenate([params["shift"], jnp.zeros(1, jnp.float32)])
    return verts * jnp.exp(params["log_scale"]) + shift


def coverage(scene, verts, cam, params, size, grid=None, silhouettes=True):
    frame = jaxcgt.Frame(vertices=placed(verts, params), camera=cam,
                         lights=jaxcgt.point_lights([0.0, 0.0, 5.0]))
    return jaxcgt.render_buffers(scene, frame, size, size, mode="raycast", grid=grid,
                                 silhouettes=silhouettes)["alpha"]


def blur(img, passes: int = 3):
    """A separable [1, 2, 1] / 4 blur, ``passes`` times (linear, so it blurs gradients)."""
    for _ in range(passes):
        p = jnp.pad(img, 1, mode="edge")
        img = (p[:-2] + 2 * p[1:-1] + p[2:])[:, 1:-1] / 4
        p = jnp.pad(img, 1, mode="edge")
        img = (p[:, :-2] + 2 * p[:, 1:-1] + p[:, 2:])[1:-1] / 4
    return img


@functools.partial(jax.jit, static_argnames=("size", "silhouettes"))
def _loss_and_grad(params, grid, scene, verts, cam, target, size, silhouettes):
    def loss(p):
        a = coverage(scene, verts, cam, p, size, grid, silhouettes)
        return jnp.mean((blur(a) - blur(target)) ** 2)
    return jax.value_and_grad(loss)(params)


def solve(steps: int = 150, size: int = 64, lr: float = 0.02, silhouettes: bool = True,
          verbose: bool = True):
    """Adam from `START`; returns ``(history of losses, found, true)``."""
    scene, verts, cam, target = setup(size)
    params = _params(START)
    state = adam.init(params)
    history = []
    for k in range(1, steps + 1):
        # the discrete search, outside the differentiated function: a fresh grid over the
        # placed object (its structure kept while the bounds move: no recompiles)
        grid = jaxcgt.build_grid(placed(verts, params), scene.faces, reuse=True)
        value, g = _loss_and_grad(params, grid, scene, verts, cam, target, size, silhouettes)
        history.append(float(value))
        params, state = adam.step(params, g, state, k, lr)
        if verbose and (k % 25 == 0 or k == 1):
            print(f"step {k:4d}  loss {value:.3e}  shift {np.round(params['shift'], 3)}  "
                  f"scale {float(jnp.exp(params['log_scale'])):.3f}")
    return history, params, _params(TRUE)


def main():
    for edges in (False, True):
        print(f"silhouettes={edges}")
        history, found, true = solve(silhouettes=edges)
        down = (f"{history[0] / history[-1]:.0f}x down" if history[-1] > 0 else "to 0")
        print(f"  loss {history[0]:.3e} -> {history[-1]:.3e} ({down}); shift "
              f"{np.round(found['shift'], 3)} (true {np.round(true['shift'], 3)}), scale "
              f"{float(jnp.exp(found['log_scale'])):.3f} "
              f"(true {float(jnp.exp(true['log_scale'])):.3f})")


if __name__ == "__main__":
    main()
