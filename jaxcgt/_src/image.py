"""Images and videos out: linear radiance to sRGB bytes, PNG frames, GIF / MP4 files."""

from __future__ import annotations

import os
import warnings

import numpy as np

__all__ = ["save_image", "to_uint8", "check_image_path", "check_video_path", "write_video",
           "write_hdr"]

#: linear (unclamped, no sRGB) formats; everything else goes through Pillow as sRGB bytes
LINEAR_FORMATS = (".exr", ".hdr", ".npy")


def to_uint8(img, gamma: bool = True) -> np.ndarray:
    """``(H, W, 3) uint8`` of a linear float image (clipped to [0, 1], sRGB-encoded)."""
    a = np.asarray(img, np.float32)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"image must have shape (H, W, 3), got {a.shape}")
    _check_nan(a)
    a = np.clip(a, 0.0, 1.0)
    if gamma:
        a = np.where(a <= 0.0031308, 12.92 * a, 1.055 * a ** (1 / 2.4) - 0.055)
    return (a * 255 + 0.5).astype(np.uint8)


def _check_nan(a) -> None:
    if np.isnan(a).any():
        raise ValueError(f"image has {int(np.isnan(a).any(axis=-1).sum())} NaN pixels (a "
                         "failed render is NaN on purpose: check its result code)")


def save_image(path, img, gamma: bool = True) -> None:
    """Write an ``(H, W, 3)`` float image (linear radiance) to ``path``: PNG (or any format
    Pillow writes) as sRGB bytes of the image clipped to [0, 1] (``gamma=False``: linear
    bytes); ``.exr`` (through imageio, where a plugin that writes it is installed),
    ``.hdr`` (Radiance RGBE) and ``.npy`` keep the float values as they are."""
    check_image_path(path)
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext in LINEAR_FORMATS:
        a = np.asarray(img, np.float32)
        if a.ndim != 3 or a.shape[-1] not in (3, 4):
            raise ValueError(f"image must have shape (H, W, 3), got {a.shape}")
        _check_nan(a)
        path = _prepare_path(path)
        if ext == ".npy":
            np.save(path, a)
        elif ext == ".hdr" and not _imageio_writes(ext):
            write_hdr(path, a[..., :3])
        else:
            import imageio.v3 as iio
            iio.imwrite(path, a[..., :3])
        return
    from PIL import Image

    Image.fromarray(to_uint8(img, gamma)).save(_prepare_path(path))


def _imageio_writes(ext: str) -> bool:
    """Whether an installed imageio plugin writes float images as ``ext`` (tried on a
    1 x 1 image, so the answer is the plugins', not a guess)."""
    import tempfile

    try:
        import imageio.v3 as iio
        with tempfile.TemporaryDirectory() as tmp:
            iio.imwrite(os.path.join(tmp, "probe" + ext), np.zeros((1, 1, 3), np.float32))
        return True
    except Exception:          # noqa: BLE001 -- a missing plugin fails in many ways
        return False


def check_image_path(path) -> None:
    """Raise (before any rendering) unless ``path`` names an image format this machine
    can write: one Pillow writes, ``.npy``, ``.hdr``, or ``.exr`` with an imageio plugin
    for it."""
    from PIL import Image

    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext in (".npy", ".hdr"):
        return
    if ext == ".exr":
        if not _imageio_writes(ext):
            raise ImportError("writing .exr needs an imageio plugin that writes EXR (pip "
                              "install opencv-python-headless, or imageio's freeimage); "
                              "or write .hdr or .npy (linear float32)")
        return
    Image.init()
    if ext not in Image.registered_extensions() or \
            Image.registered_extensions()[ext] not in Image.SAVE:
        raise ValueError(f"cannot write images as {ext or 'a file without an extension'!r} "
                         f"({os.fspath(path)}): use .png, .jpg, .tiff, .exr, .hdr or .npy")


def write_hdr(path, img) -> None:
    """Write linear ``(H, W, 3)`` radiance as a Radiance RGBE ``.hdr`` (uncompressed
    scanlines, which every reader accepts)."""
    a = np.maximum(np.asarray(img, np.float64), 0.0)
    h, w = a.shape[:2]
    m = a.max(axis=-1)
    mant, exp = np.frexp(m)
    scale = np.where(m > 1e-32, mant * 256.0 / np.where(m > 1e-32, m, 1.0), 0.0)
    rgbe = np.zeros((h, w, 4), np.uint8)
    rgbe[..., :3] = np.clip(a * scale[..., None], 0, 255).astype(np.uint8)
    rgbe[..., 3] = np.where(m > 1e-32, exp + 128, 0).astype(np.uint8)
    with open(path, "wb") as fh:
        fh.write(f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n".encode())
        fh.write(rgbe.tobytes())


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
    with warnings.catch_warnings():
        # ffmpeg runs as a subprocess; JAX warns about any fork of its threaded process,
        # which is harmless here (the child only execs ffmpeg)
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        _write_mp4(imageio, path, images, fps)


def _write_mp4(imageio, path, images, fps):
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
