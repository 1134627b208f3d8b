"""Pose recovery: find a character's joint rotations from a depth image of it.

The fox of the shared scenes (``gltf_fox/Fox.glb``, skinned) is posed at one time of its
"Survey" clip with its neck and upper spine turned by unknown rotations, and its depth
image rendered (what a depth camera sees). From the unturned pose, gradient descent (Adam)
on the squared depth error finds the two rotations again: each step skins the mesh in JAX
(`GltfMotion.skin`), rebuilds the grid over it outside the differentiated path, and
differentiates the re-intersected hits with respect to the joints' rotation vectors.

The loss counts the pixels where both images see the fox: there depth is a smooth
function of the pose (the depth buffer carries no edge term, see `jaxcgt.visibility`).
Depth, not colour: at the start, minus the gradient of the colour error points away from
the truth (cosine -0.26 with it at 48 px without the edges' term, -0.32 at 64 px with it,
measured; the fox's coverage is near a stationary point there), that of the depth error
towards it (+0.46); the fox's texture and shading change little inside its outline. Run
``python -m jaxcgt.examples.pose [path/to/Fox.glb]``.
"""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxcgt
from jaxcgt.examples import adam

JOINTS = ("b_Neck_04", "b_Spine02_03")
TRUE = np.array([[0.10, 0.25, -0.15], [-0.12, 0.0, 0.2]], np.float32)   # rotation vectors


def setup(size: int = 48, path=None, time: float = 0.5):
    """Animation, the clip's pose at ``time``, the joints, the camera and the target."""
    path = path or os.path.join(jaxcgt.shared_root(), "gltf_fox", "Fox.glb")
    anim = jaxcgt.load_animation(path, clip="Survey")
    motion = anim.vertices
    pose = motion.pose(time)
    joints = jnp.asarray([motion.node(n) for n in JOINTS])
    v = np.asarray(motion(time))                  # framed on this pose, not on the clip
    cam = jaxcgt.view_camera(v.min(0), v.max(0), direction=(0.6, 0.35, 1.0), points=v)
    frame = jaxcgt.Frame(vertices=v, camera=cam,
                         lights=jaxcgt.headlight(cam, float(np.ptp(v, 0).max())))
    target = buffers(anim, pose, joints, jnp.asarray(TRUE), frame, size)
    return anim, pose, joints, frame, target


def posed(motion, pose, joints, rotvecs):
    """World vertices with each joint's rotation turned by its rotation vector."""
    q = jaxcgt.quaternion_multiply(jaxcgt.axis_angle_quaternion(rotvecs),
                                   pose.rotation[joints])
    return motion.skin(pose.replace(rotation=pose.rotation.at[joints].set(q)))


def buffers(anim, pose, joints, rotvecs, frame, size, grid=None):
    """The full-frame render and its buffers (``rgb``, ``hit``, ...)."""
    v = posed(anim.vertices, pose, joints, rotvecs)
    fr = jaxcgt.Frame(vertices=v, camera=frame.camera, lights=frame.lights)
    return jaxcgt.render_buffers(anim.scene, fr, size, size, mode="full", grid=grid)


def solve(steps: int = 100, size: int = 48, lr: float = 0.03, path=None,
          verbose: bool = True):
    """Adam from the unturned pose; returns ``(history of losses, found, true)``."""
    anim, pose, joints, frame, target = setup(size, path)

    @jax.jit
    def loss_and_grad(x, grid):
        def loss(r):
            b = buffers(anim, pose, joints, r, frame, size, grid)
            # where both images see the fox: there depth is a smooth function of the pose
            both = b["hit"] & target["hit"]
            err = jnp.where(both, b["depth"] - target["depth"], 0.0)
            return jnp.sum(err ** 2) / jnp.maximum(jnp.sum(both, dtype=err.dtype), 1.0)
        return jax.value_and_grad(loss)(x)

    x = jnp.zeros_like(jnp.asarray(TRUE))
    state = adam.init(x)
    first = jaxcgt.build_grid(posed(anim.vertices, pose, joints, x), anim.scene.faces)
    history = []
    for k in range(1, steps + 1):
        # the discrete search: a fresh grid over this step's pose (static shapes: no
        # recompiles), outside the differentiated function
        grid = jaxcgt.build_grid(posed(anim.vertices, pose, joints, x), anim.scene.faces,
                                 resolution=first.resolution, capacity=first.capacity)
        value, g = loss_and_grad(x, grid)
        history.append(float(value))
        x, state = adam.step(x, g, state, k, lr)
        if verbose and (k % 20 == 0 or k == 1):
            print(f"step {k:4d}  loss {value:.3e}  rotations "
                  f"{np.round(np.asarray(x), 3).tolist()}")
    return history, np.asarray(x), TRUE


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    history, found, true = solve(path=argv[0] if argv else None)
    print(f"loss {history[0]:.3e} -> {history[-1]:.3e} ({history[0] / history[-1]:.0f}x)")
    for name, f, t in zip(JOINTS, found, true):
        print(f"{name}: found {np.round(f, 3)}, true {t}")


if __name__ == "__main__":
    main()
