"""Pinhole camera and primary rays in packet (screen tile) order.

CGT packets are consecutive groups of ``P * P`` rays; the camera emits rays tile by tile
so that each packet is a ``P x P`` screen tile (the coherent case the paper is built on).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .config import traced
from .numerics import safe_normalize

__all__ = ["Camera", "check_camera", "bad_camera", "pixel_order", "padded_size", "untile"]


def padded_size(width: int, height: int, packet_size: int):
    """``(Hp, Wp)``: the image rounded up to whole packets (the rays `Camera.rays` makes)."""
    P = packet_size
    return -(-height // P) * P, -(-width // P) * P


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """Look-from/look-at camera. Array leaves (differentiable): ``eye (3,)``,
    ``target (3,)``, ``up (3,)``, ``fov`` (vertical, degrees). ``aspect`` (width/height)
    defaults to the image's."""

    eye: jax.Array
    target: jax.Array
    up: jax.Array = dataclasses.field(default_factory=lambda: jnp.array([0.0, 1.0, 0.0]))
    fov: jax.Array = dataclasses.field(default_factory=lambda: jnp.float32(45.0))
    aspect: float | None = dataclasses.field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        for name in ("eye", "target", "up", "fov"):
            v = getattr(self, name)
            if isinstance(v, (list, tuple, float, int)):
                object.__setattr__(self, name, jnp.asarray(v, jnp.float32))

    def basis(self):
        """Orthonormal ``(right, up, forward)`` of the view."""
        fwd = safe_normalize(self.target - self.eye)
        right = safe_normalize(jnp.cross(fwd, self.up))
        up = jnp.cross(right, fwd)
        return right, up, fwd

    def rays(self, width: int, height: int, packet_size: int = 8):
        """Primary rays through pixel centres, in tile order.

        Returns ``origins, directions`` of shape ``(Hp * Wp, 3)`` (the camera's dtype:
        float32 unless given float64 with x64 enabled) where ``Hp, Wp`` round the
        image up to multiples of ``packet_size`` (rays past the border are real rays, cropped
        by `untile`). Directions are unit length, so ``t`` is the distance.
        """
        if width < 1 or height < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        return _rays(self, int(width), int(height), int(packet_size))

    def image_plane(self, width: int, height: int):
        """``(tan(fov / 2), aspect)``: the image plane's half height at unit distance, and
        its width over its height."""
        aspect = self.aspect if self.aspect is not None else width / height
        return jnp.tan(jnp.deg2rad(self.fov) * 0.5), aspect

    def rays_at(self, px, py, width: int, height: int):
        """Unit rays through continuous image points ``(px, py)`` (pixel ``(i, j)`` spans
        ``[j, j + 1] x [i, i + 1]``; its centre is ``(j + 0.5, i + 0.5)``)."""
        tan_half, aspect = self.image_plane(width, height)
        sx = (px / width * 2.0 - 1.0) * tan_half * aspect
        sy = (1.0 - py / height * 2.0) * tan_half
        right, up, fwd = self.basis()
        d = safe_normalize(fwd[None] + sx[:, None] * right[None] + sy[:, None] * up[None])
        o = jnp.broadcast_to(self.eye, d.shape)
        return o, d

    def project(self, points, width: int, height: int):
        """Continuous image coordinates ``(N, 2)`` of world ``points (N, 3)`` (the inverse
        of `rays_at`) and their depth along the forward axis ``(N,)``."""
        tan_half, aspect = self.image_plane(width, height)
        right, up, fwd = self.basis()
        rel = points - self.eye
        z = rel @ fwd
        px = ((rel @ right) / (z * tan_half * aspect) + 1.0) * 0.5 * width
        py = (1.0 - (rel @ up) / (z * tan_half)) * 0.5 * height
        return jnp.stack([px, py], axis=-1), z


def check_camera(camera) -> None:
    """Raise unless ``camera`` is a `Camera` with finite values that define a view
    (values under a trace are checked on the device, see `errors.result_code`)."""
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a jaxcgt.Camera, got {type(camera)}")
    leaves = [camera.eye, camera.target, camera.up, camera.fov]
    if traced(leaves):
        return
    eye, tgt, up, fov = (np.asarray(x, np.float64) for x in leaves)
    for name, a in (("eye", eye), ("target", tgt), ("up", up), ("fov", fov)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"camera.{name} contains NaN or inf")
    if np.linalg.norm(tgt - eye) == 0:
        raise ValueError("camera.eye and camera.target coincide")
    if np.linalg.norm(np.cross(tgt - eye, up)) <= 1e-12 * np.linalg.norm(tgt - eye):
        raise ValueError("camera.up is parallel to the view direction")
    if not 0 < float(fov) < 180:
        raise ValueError(f"camera.fov must be in (0, 180) degrees, got {float(fov)}")


def bad_camera(camera):
    """``() bool``: what `check_camera` refuses, computed on the device (under jit, or
    for a frame that is not read back): non-finite values, the eye at the target, up
    along the view (to float32 rounding: the cross product of parallel vectors is a few
    ulps here, where the host's float64 test sees 0), a fov outside (0, 180)."""
    eye, target, up = (jnp.asarray(x, jnp.float32) for x in (camera.eye, camera.target,
                                                            camera.up))
    fwd = target - eye
    norm = jnp.linalg.norm
    finite = (jnp.all(jnp.isfinite(eye)) & jnp.all(jnp.isfinite(target))
              & jnp.all(jnp.isfinite(up)) & jnp.isfinite(camera.fov))
    no_view = (norm(fwd) == 0) | (norm(jnp.cross(fwd, up)) <= 1e-6 * norm(fwd) * norm(up))
    return ~(finite & (camera.fov > 0) & (camera.fov < 180)) | no_view


@functools.partial(jax.jit, static_argnames=("width", "height", "packet_size"))
def _rays(camera, width, height, packet_size):
    """`Camera.rays` as one program (one per image size), the one a frame's primary rays
    run in (`render._primary`), so a user's rays are the frame's bit for bit: run eagerly,
    op by op, a 1024x1024 image's rays took 29-38 ms against 1.4-8.4 compiled, and their
    directions differed from the frame's in the last bit."""
    hp, wp = padded_size(width, height, packet_size)
    yy, xx = pixel_order(hp, wp, packet_size)
    return camera.rays_at(xx + 0.5, yy + 0.5, width, height)


def pixel_order(hp: int, wp: int, P: int):
    """Pixel ``(y, x)`` of each ray index when rays go tile by tile, row-major inside."""
    i = jnp.arange(hp * wp)
    tile, inner = i // (P * P), i % (P * P)
    ntx = wp // P
    y = (tile // ntx) * P + inner // P
    x = (tile % ntx) * P + inner % P
    return y.astype(jnp.float32), x.astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("width", "height", "packet_size"))
def untile(values, width: int, height: int, packet_size: int = 8):
    """Inverse of the tile order: ``(Hp * Wp, ...)`` per-ray values -> ``(H, W, ...)``
    (one compiled call per image size)."""
    P = packet_size
    hp, wp = padded_size(width, height, P)
    rest = values.shape[1:]
    v = values.reshape((hp // P, wp // P, P, P) + rest)
    v = jnp.moveaxis(v, 2, 1).reshape((hp, wp) + rest)
    return v[:height, :width]
