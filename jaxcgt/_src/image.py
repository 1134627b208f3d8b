"""Images and videos out: linear radiance to sRGB bytes, PNG frames, GIF / MP4 files."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["save_image", "to_uint8", "check_video_path", "write_video"]


def to_uint8(img, gamma: bool = True) -> np.ndarray:
    """``(H, W, 3) uint8`` of a linear float image (clipped to [0, 1], sRGB-encoded)."""
    a = np.asarray(img, np.float32)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"image must have shape (H, W, 3), got {a.shape}")
    if np.isnan(a).any():
        raise ValueError(f"image has {int(np.isnan(a).any(axis=-1).sum())} NaN pixels (a "
                         "failed render is NaN on purpose: check its result code)")
    a = np.clip(a, 0.0, 1.0)
    if gamma:
        a = np.where(a <= 0.0031308, 12.92 * a, 1.055 * a ** (1 / 2.4) - 0.055)
    return (a * 255 + 0.5).astype(np.uint8)


def save_image(path, img, gamma: bool = True) -> None:
    """Write an ``(H, W, 3)`` float image in [0, 1] (linear; sRGB-encoded when ``gamma``)
    to PNG (or any format Pillow knows from the extension)."""
    from PIL import Image

    Image.fromarray(to_uint8(img, gamma)).save(_prepare_path(path))


def check_video_path(path) -> None:
    """Raise unless ``path`` is None or names a ``.gif`` / ``.mp4`` whose writer is
    installed (checked before any rendering, so no run ends in a missing encoder)."""
    if path is None:
        return
    if not os.fspath(path).lower().endswith((".gif", ".mp4")):
        raise ValueError(f"output must end in .gif or .mp4, got {path!r}")
    if os.fspath(path).lower().endswith(".mp4"):
        try:
            import imageio_ffmpeg
            imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError) as err:
            raise ImportError("writing MP4 needs imageio-ffmpeg: pip install "
                              "'jaxcgt[video]' (or write a .gif)") from err


def write_video(path, images, fps: float) -> None:
    """Write ``uint8 (H, W, 3)`` images as a looping GIF or an MP4 (imageio)."""
    import imageio.v2 as imageio

    path = _prepare_path(path)
    if path.lower().endswith(".gif"):
        imageio.mimsave(path, images, duration=1000.0 / fps, loop=0)
        return
    try:
        writer = imageio.get_writer(path, fps=fps, macro_block_size=1)
    except (ImportError, ValueError, RuntimeError) as err:
        raise RuntimeError("writing MP4 needs imageio-ffmpeg: pip install 'jaxcgt[video]'"
                           ) from err
    with writer:
        for im in images:
            writer.append_data(im)


def _prepare_path(path) -> str:
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    return path
