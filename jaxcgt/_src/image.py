"""Images and videos out: linear radiance to sRGB bytes, PNG frames, GIF / MP4 files.

The sRGB encoding runs in jitted XLA programs (a frame's last program encodes it, see
`srgb_bytes`), and `FrameWriter` encodes PNG frames and video frames on a thread of its own
while the next frame renders (a GIF frame by frame, `GifStream`: nothing is left to encode
when the last frame is done).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import io
import os
import struct
import warnings

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["save_image", "to_uint8", "check_image_path", "check_video_path", "write_video",
           "write_hdr", "FrameWriter", "PNG_LEVEL"]

#: zlib level of PNG frames (animations, the farm): 2.7x faster than Pillow's default 6 at
#: 1024x1024, files 20% larger
PNG_LEVEL = 1

#: linear (unclamped, no sRGB) formats; everything else goes through Pillow as sRGB bytes
LINEAR_FORMATS = (".exr", ".hdr", ".npy")


def to_uint8(img, gamma: bool = True) -> np.ndarray:
    """``(H, W, 3) uint8`` of a linear float image (clipped to [0, 1], sRGB-encoded), encoded
    by a jitted program where the image is (a rendered frame stays on its device until its
    bytes are read back)."""
    shape = np.shape(img)
    if len(shape) != 3 or shape[-1] not in (3, 4):
        raise ValueError(f"image must have shape (H, W, 3), got {tuple(shape)}")
    a = img if isinstance(img, jax.Array) else jax.device_put(np.asarray(img, np.float32))
    out, nan = _encode(a.astype(jnp.float32), gamma)
    no_nan(int(nan))
    return np.asarray(out)


@functools.partial(jax.jit, static_argnames=("gamma",))
def _encode(a, gamma):
    return srgb_bytes(a, gamma)


def srgb_bytes(a, gamma: bool = True):
    """``(uint8 bytes, NaN pixel count)`` of a float32 linear image ``(..., 3)``, traceable
    (a frame's last program encodes its pixels with it). NaN encodes as 0, values are
    clipped to [0, 1]; with ``gamma`` a byte is ``floor(255 s(a) + 0.5)`` for the sRGB curve
    ``s`` evaluated in float64, looked up in `_srgb_table` (exact for every float32:
    tested at every byte's threshold). The curve's float32 ``pow`` took 28-42 ms to encode
    a 1024x1024 frame on two devices; a frame's whole last program with the table takes
    8-13 ms."""
    nan = jnp.sum(jnp.any(jnp.isnan(a), axis=-1), dtype=jnp.int32)
    a = jnp.clip(jnp.where(jnp.isnan(a), 0.0, a), 0.0, 1.0)
    if not gamma:
        return (a * 255 + 0.5).astype(jnp.uint8), nan
    base, above = (jnp.asarray(x) for x in _srgb_table())
    bucket = jnp.clip(jax.lax.bitcast_convert_type(a, jnp.int32) >> _BUCKET_SHIFT, 0,
                      base.shape[0] - 1)              # -0.0 is negative as an int: bucket 0
    return base[bucket] + (a >= above[bucket]).astype(jnp.uint8), nan


#: float32 bits dropped to choose a table bucket: 7 mantissa bits stay, so that no bucket in
#: [0, 1] holds more than one byte's threshold (the curve's steepest rise per bucket is
#: 0.88 of a byte, checked where the table is made)
_BUCKET_SHIFT = 16


def _srgb_byte64(a):
    """The defining sRGB byte of float values, in float64 (NumPy)."""
    a = np.clip(np.asarray(a, np.float64), 0.0, 1.0)
    s = np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1 / 2.4) - 0.055)
    return np.floor(s * 255 + 0.5).astype(np.int64)


def _srgb_thresholds():
    """``(255,) float32``: the smallest float32 whose byte (`_srgb_byte64`) is k, for
    k = 1..255, found from the inverse curve and moved ulp by ulp to be exact."""
    k = np.arange(1, 256, dtype=np.float64)
    s = (k - 0.5) / 255
    a = np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4).astype(np.float32)
    for _ in range(64):
        low = _srgb_byte64(a) >= k                  # a is at or past its threshold
        prev = np.nextafter(a, np.float32(-1))
        down = low & (_srgb_byte64(prev) >= k)
        up = ~low
        if not (down.any() or up.any()):
            return a
        a = np.where(down, prev, np.where(up, np.nextafter(a, np.float32(2)), a))
    raise AssertionError("sRGB thresholds did not settle")


@functools.lru_cache(maxsize=1)
def _srgb_table():
    """``(base uint8, above float32)`` per bucket of float32 bits (`_BUCKET_SHIFT`) in
    [0, 1]: the byte at the bucket's smallest value, and the value from which the byte is
    one more (inf where the bucket holds no threshold)."""
    last = int(np.float32(1.0).view(np.int32)) >> _BUCKET_SHIFT
    bits = np.arange(last + 1, dtype=np.int64) << _BUCKET_SHIFT
    lo = bits.astype(np.int32).view(np.float32)
    hi = np.minimum(bits + (1 << _BUCKET_SHIFT) - 1, np.float32(1.0).view(np.int32))
    hi = hi.astype(np.int32).view(np.float32)
    thresholds = _srgb_thresholds()
    base = np.searchsorted(thresholds, lo, side="right")
    count = np.searchsorted(thresholds, hi, side="right") - base
    assert count.max() <= 1, "an sRGB table bucket holds two thresholds"
    above = np.where(count == 1, thresholds[np.minimum(base, 254)], np.inf)
    return base.astype(np.uint8), above.astype(np.float32)


def no_nan(count: int) -> None:
    """Raise ValueError when an image about to be written has NaN pixels."""
    if count:
        raise ValueError(f"image has {count} NaN pixels (a failed render is NaN on purpose: "
                         "check its result code)")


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
        no_nan(int(np.isnan(a).any(axis=-1).sum()))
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


class FrameWriter:
    """Writes an animation's frames on a background thread while the next one renders:
    PNG files into ``frames_dir`` (``frame_0000.png``, ...) and/or a GIF or MP4 at
    ``video``. ``add(k, uint8 image)`` returns at once; ``close()`` waits for every frame
    and raises the first error any write met. Frames reach the video in the order added.
    """

    def __init__(self, video=None, fps: float = 24.0, frames_dir=None):
        check_video_path(video)
        self.frames_dir = None if frames_dir is None else os.fspath(frames_dir)
        if self.frames_dir is not None:
            os.makedirs(self.frames_dir, exist_ok=True)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, "jaxcgt-writer")
        self._pending = []
        self._gif, self._mp4 = None, None
        self._video, self._fps = (None if video is None else _prepare_path(video)), fps
        if self._video is not None and self._video.lower().endswith(".mp4"):
            import imageio.v2 as imageio
            try:
                self._mp4 = imageio.get_writer(self._video, fps=fps, macro_block_size=1)
            except (ImportError, ValueError, RuntimeError) as err:
                raise RuntimeError("writing MP4 needs imageio-ffmpeg: pip install "
                                   "'jaxcgt[video]'") from err

    def add(self, k: int, image) -> None:
        self._pending.append(self._pool.submit(self._write, k, image))

    def _write(self, k, image):
        from PIL import Image

        if self.frames_dir is not None:
            Image.fromarray(image).save(os.path.join(self.frames_dir, f"frame_{k:04d}.png"),
                                        compress_level=PNG_LEVEL)
        if self._mp4 is not None:
            with _quiet_fork():                   # the first frame starts ffmpeg
                self._mp4.append_data(image)
        elif self._video is not None:        # GIF: each frame encoded as it comes
            if self._gif is None:
                self._gif = GifStream(self._video + ".part", image.shape[1], image.shape[0],
                                      self._fps)
            self._gif.add(image)

    def close(self, finish: bool = True) -> None:
        """Wait for the frames added; ``finish=False`` (the render failed or was stopped)
        leaves out the GIF, which appears only whole (it is written to ``.part`` first)."""
        written = False
        try:
            for f in self._pending:
                f.result()
            written = True
        finally:
            self._pool.shutdown()
            if self._mp4 is not None:
                self._mp4.close()
            if self._gif is not None:
                self._gif.close(self._video if finish and written else None)

    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        self.close(finish=kind is None)


class GifStream:
    """A looping GIF written frame by frame (`FrameWriter`'s, on its thread): every frame
    is mapped to the first frame's adaptive palette (Pillow's median cut, once: 70 ms at
    1024x1024, against 2 ms to map a frame to it; a frame that palette fits much worse
    than the first gets its own) and LZW-encoded by Pillow as it comes, so nothing is left
    to do at the end. ``close(path)`` moves the file to ``path``;
    ``close(None)`` deletes it. Frame delays are whole centiseconds (GIF's unit), rounded
    so that they add up to the frame times."""

    def __init__(self, path: str, width: int, height: int, fps: float):
        self.path, self.size, self.fps = path, (width, height), float(fps)
        self._palette, self._error, self._table = None, 0.0, b""
        self._count = 0
        self._file = open(path, "wb")

    def add(self, image) -> None:
        from PIL import Image

        im = Image.fromarray(np.asarray(image, np.uint8))
        if im.size != self.size:
            raise ValueError(f"GIF frames must all be {self.size}, got {im.size}")
        if self._palette is None:
            self._palette = im.convert("P", palette=Image.Palette.ADAPTIVE)
            self._error = _palette_error(im, self._palette)
            im = self._palette
        else:
            q = im.quantize(palette=self._palette, dither=Image.Dither.NONE)
            # colours the first frame lacked (something new came into view): this frame
            # gets a palette of its own
            im = (q if _palette_error(im, q) <= max(2 * self._error, 2.0)
                  else im.convert("P", palette=Image.Palette.ADAPTIVE))
        buf = io.BytesIO()
        im.save(buf, format="GIF", optimize=False)
        table, desc, data = _gif_image(buf.getvalue())
        if self._count == 0:
            self._table = table
            w, h = self.size
            self._file.write(b"GIF89a" + struct.pack("<HHBBB", w, h, 0xF0 | _table_bits(table),
                                                     0, 0) + table
                             + b"\x21\xff\x0bNETSCAPE2.0\x03\x01\x00\x00\x00")   # loop
        k = self._count
        delay = round(100 * (k + 1) / self.fps) - round(100 * k / self.fps)
        self._file.write(b"\x21\xf9\x04\x04" + struct.pack("<H", max(delay, 1)) + b"\x00\x00")
        if table == self._table:                                  # the global colour table
            self._file.write(desc[:9] + bytes([desc[9] & 0x40]) + data)
        else:                                                     # a local one
            self._file.write(desc[:9] + bytes([0x80 | (desc[9] & 0x40) | _table_bits(table)])
                             + table + data)
        self._count += 1

    def close(self, path=None) -> None:
        if self._file.closed:
            return
        self._file.write(b"\x3b")
        self._file.close()
        if path is not None and self._count:
            os.replace(self.path, path)
        else:
            os.remove(self.path)


def _palette_error(rgb, indexed, step: int = 4) -> float:
    """Mean absolute difference (levels) between an RGB image and its palette version, on
    every ``step``-th pixel of every ``step``-th row (3 ms at 1024x1024, against 21 for
    every pixel)."""
    a = np.asarray(rgb, np.int16)[::step, ::step]
    pal = np.asarray(indexed.getpalette(), np.int16).reshape(-1, 3)
    b = pal[np.asarray(indexed)[::step, ::step]]
    return float(np.abs(a - b).mean())


def _table_bits(table: bytes) -> int:
    """GIF's size field of a colour table of ``len(table) / 3 = 2 ** (bits + 1)`` entries."""
    return (len(table) // 3).bit_length() - 2


def _gif_image(data: bytes):
    """``(colour table, image descriptor, image data)`` of a one-frame GIF (Pillow's): the
    frame's table (its local one, else the global one), the descriptor's 10 bytes, and the
    LZW code size with the data sub-blocks."""
    if data[:6] not in (b"GIF87a", b"GIF89a"):
        raise ValueError("not a GIF")
    flags, pos, table = data[10], 13, b""
    if flags & 0x80:
        n = 3 << ((flags & 7) + 1)
        table, pos = data[pos:pos + n], pos + n
    while data[pos] == 0x21:                                      # extensions
        pos += 2
        while data[pos]:
            pos += data[pos] + 1
        pos += 1
    if data[pos] != 0x2C:
        raise ValueError("GIF without an image")
    desc, pos = data[pos:pos + 10], pos + 10
    if desc[9] & 0x80:
        n = 3 << ((desc[9] & 7) + 1)
        table, pos = data[pos:pos + n], pos + n
    start, pos = pos, pos + 1
    while data[pos]:
        pos += data[pos] + 1
    return table, desc, data[start:pos + 1]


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
    """Write ``uint8 (H, W, 3)`` images as a looping GIF or an MP4 (a `FrameWriter`)."""
    with FrameWriter(path, fps) as writer:
        for k, im in enumerate(images):
            writer.add(k, im)


@contextlib.contextmanager
def _quiet_fork():
    """ffmpeg runs as a subprocess; JAX warns about any fork of its threaded process, which
    is harmless here (the child only execs ffmpeg)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        yield


def _prepare_path(path) -> str:
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    return path
