"""A first render: primary rays, eye-light shading, image assembly and PNG output."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from .camera import Camera, untile
from .grid import Grid, build_grid
from .numerics import safe_normalize
from .query import intersect

__all__ = ["render", "save_image", "shade_eye_light"]


def shade_eye_light(grid: Grid, directions, hits, color=(0.8, 0.8, 0.8),
                    background=(0.1, 0.1, 0.12)):
    """``(N, 3)`` radiance: albedo times ``0.15 + 0.85 |cos|`` of the geometric normal with
    the view ray (a headlight); background for misses."""
    tri = grid.tris[jnp.maximum(hits.prim, 0)]
    n = safe_normalize(jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    cos = jnp.abs(jnp.sum(n * safe_normalize(directions), axis=-1))
    rgb = jnp.asarray(color, jnp.float32) * (0.15 + 0.85 * cos)[:, None]
    return jnp.where(hits.hit[:, None], rgb, jnp.asarray(background, jnp.float32))


def render(mesh_or_grid, camera: Camera, width: int, height: int, *, method: str = "cgt",
           packet_size: int = 8):
    """Render an ``(H, W, 3) float32`` image (linear radiance) of a `Mesh` or a `Grid`."""
    grid = mesh_or_grid if isinstance(mesh_or_grid, Grid) else build_grid(mesh_or_grid)
    o, d = camera.rays(width, height, packet_size)
    hits = intersect(grid, o, d, method=method, packet_size=packet_size)
    rgb = shade_eye_light(grid, d, hits)
    return untile(rgb, width, height, packet_size)


def save_image(path, img, gamma: bool = True) -> None:
    """Write an ``(H, W, 3)`` float image in [0, 1] (linear; sRGB-encoded when ``gamma``)
    to PNG (or any format Pillow knows from the extension)."""
    from PIL import Image

    a = np.asarray(img, np.float32)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"image must have shape (H, W, 3), got {a.shape}")
    a = np.clip(np.nan_to_num(a), 0.0, 1.0)
    if gamma:
        a = np.where(a <= 0.0031308, 12.92 * a, 1.055 * a ** (1 / 2.4) - 0.055)
    os.makedirs(os.path.dirname(os.path.abspath(os.fspath(path))), exist_ok=True)
    Image.fromarray((a * 255 + 0.5).astype(np.uint8)).save(path)
