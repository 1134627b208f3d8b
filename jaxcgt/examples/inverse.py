"""Inverse rendering: recover a light's position and an object's translation from an image.

A textured poster fills the view and a point light shines on it. Starting from a wrong light
position and an unshifted poster, gradient descent (Adam) on the pixel-wise squared error
finds both again. Every step rebuilds the grid over the moved poster outside the
differentiated path (the discrete search), then differentiates the shading of the re-
intersected hits: texture lookups move with the translation, and the light's falloff and
cosine terms with both unknowns. Run ``python -m jaxcgt.examples.inverse``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import jaxcgt
from jaxcgt.examples import adam


def poster_texture(n: int = 64):
    """A smooth two-tone pattern (smooth so that the loss has a wide basin)."""
    y, x = np.mgrid[0:n, 0:n] / n * 2 * np.pi
    a = 0.5 + 0.25 * np.sin(2 * x + 0.5) * np.cos(y) + 0.2 * np.cos(x - 2 * y)
    return np.stack([a, 0.6 * a + 0.2, 1.0 - 0.7 * a], -1).astype(np.float32)


def setup(size: int = 48):
    """Scene, rest vertices, camera, true parameters and the target image."""
    v, f, uv = jaxcgt._src.scenes.quad([-4, -4, 0], [8, 0, 0], [0, 8, 0], uv_repeat=2.0)
    scene, verts = jaxcgt.make_scene(
        [((v, f), jaxcgt.Material(diffuse=(1, 1, 1), texture=poster_texture(), smooth=False),
          uv)], ambient=(0.05, 0.05, 0.05))
    cam = jaxcgt.Camera(eye=[0.0, 0.0, 4.0], target=[0.0, 0.0, 0.0], fov=40.0)
    true = {"light": jnp.array([0.6, 0.8, 2.2]), "shift": jnp.array([0.15, -0.1, 0.25])}
    target = image(scene, verts, cam, true, size)
    return scene, verts, cam, true, target


def _frame(verts, cam, params):
    lights = jaxcgt.point_lights(params["light"][None], 8.0)
    return jaxcgt.Frame(vertices=verts + params["shift"], camera=cam, lights=lights)


def image(scene, verts, cam, params, size, grid=None):
    return jaxcgt.render(scene, _frame(verts, cam, params), size, size, mode="full",
                         grid=grid)


@functools.partial(jax.jit, static_argnames=("size",))
def _loss_and_grad(params, grid, scene, verts, cam, target, size):
    def loss(p):
        return jnp.mean((image(scene, verts, cam, p, size, grid) - target) ** 2)
    return jax.value_and_grad(loss)(params)


def solve(steps: int = 200, size: int = 48, lr: float = 0.03, verbose: bool = True):
    """Adam from a wrong start; returns ``(history of losses, found, true)``."""
    scene, verts, cam, true, target = setup(size)
    params = {"light": jnp.array([-0.4, 0.1, 3.0]), "shift": jnp.zeros(3)}
    state = adam.init(params)
    first = jaxcgt.build_grid(verts, scene.faces)
    history = []
    for k in range(1, steps + 1):
        # the discrete search: a fresh grid over the moved poster (static shapes: no
        # recompiles), outside the differentiated function
        grid = jaxcgt.build_grid(verts + params["shift"], scene.faces,
                                 resolution=first.resolution, capacity=first.capacity)
        value, g = _loss_and_grad(params, grid, scene, verts, cam, target, size)
        history.append(float(value))
        params, state = adam.step(params, g, state, k, lr)
        if verbose and (k % 25 == 0 or k == 1):
            print(f"step {k:4d}  loss {value:.3e}  light {np.round(params['light'], 3)}  "
                  f"shift {np.round(params['shift'], 3)}")
    return history, params, true


def main():
    history, found, true = solve()
    print(f"loss {history[0]:.3e} -> {history[-1]:.3e} ({history[0] / history[-1]:.0f}x)")
    for key in ("light", "shift"):
        print(f"{key}: found {np.round(found[key], 3)}, true {np.asarray(true[key])}")


if __name__ == "__main__":
    main()
