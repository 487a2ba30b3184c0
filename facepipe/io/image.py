"""Images: PNG/JPEG/PPM to float32 (H,W,C) in [0,1], and float channels as OpenEXR.

C is 1 (grey), 3 (RGB) or 4 (RGBA); grey+alpha becomes RGBA. Row 0 is the top of the
image, column 0 the left, so pixel (row, col) = (y, x) in 0-based pixel coordinates.
Pillow decodes everything except 16-bit PNGs, which Pillow cannot hold in colour; those
are read and written by imagecodecs (libpng).

Every decoder reads the image's size from its header first and refuses an image of more
than ``max_pixels`` pixels before decoding it (a few hundred KB of PNG can declare
8000x8000 pixels and take gigabytes to decode): the limit is ``DEFAULT_MAX_PIXELS``, or the
environment variable ``FACEPIPE_MAX_IMAGE_PIXELS``, or the ``max_pixels`` argument.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from facepipe.atomic import atomic_path
from facepipe.errors import InputError

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DEFAULT_MAX_PIXELS = 50_000_000  # 50 megapixels: above any camera photo the fitting needs
MAX_PIXELS_ENV = "FACEPIPE_MAX_IMAGE_PIXELS"


def max_image_pixels() -> int:
    """The pixel limit in force: ``$FACEPIPE_MAX_IMAGE_PIXELS`` if set, else DEFAULT_MAX_PIXELS."""
    value = os.environ.get(MAX_PIXELS_ENV)
    if value is None:
        return DEFAULT_MAX_PIXELS
    try:
        limit = int(value)
    except ValueError:
        limit = 0
    if limit <= 0:
        raise InputError(MAX_PIXELS_ENV, f"must be a positive whole number of pixels, got {value!r}")
    return limit


def read_image(path: str | Path, max_pixels: int | None = None) -> np.ndarray:
    """Read a PNG/JPEG/PPM (8 or 16 bit) as float32 (H,W,C) in [0,1]; InputError if unreadable
    or larger than ``max_pixels`` (default: :func:`max_image_pixels`)."""
    path = Path(path)
    limit = max_image_pixels() if max_pixels is None else int(max_pixels)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from e
    if not data:
        raise InputError(path, "empty file")
    if data.startswith(_PNG_MAGIC) and len(data) > 25 and data[24] == 16:
        img = _png16_decode(path, data, limit)
    else:
        img = _pillow_decode(path, data, limit)
    if img.shape[2] == 2:  # grey + alpha -> RGBA
        img = np.concatenate([np.repeat(img[:, :, :1], 3, axis=2), img[:, :, 1:]], axis=2)
    return np.ascontiguousarray(img, dtype=np.float32)


def write_image(path: str | Path, image: np.ndarray, bits: int = 8, quality: int = 95) -> None:
    """Write float (H,W) or (H,W,C) in [0,1] (values outside are clipped) as PNG or JPEG/PPM.

    bits: 8 or 16 (16 only for PNG). quality: JPEG quality 1..95.
    """
    path = Path(path)
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4) or img.size == 0:
        raise InputError(path, f"image must be (H,W) or (H,W,C) with C in 1,3,4, got shape {np.shape(image)}")
    if not np.isfinite(img).all():
        raise InputError(path, "image has non-finite pixels")
    ext = path.suffix.lower()
    fmt = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG", ".ppm": "PPM"}.get(ext)
    if fmt is None:
        raise InputError(path, f"unknown image format {ext!r} (expected .png, .jpg, .ppm)")
    if bits not in (8, 16) or (bits == 16 and fmt != "PNG"):
        raise InputError(path, f"{bits}-bit {fmt} is not supported (16 bit: PNG only)")
    if fmt != "PNG" and img.shape[2] == 4:
        raise InputError(path, f"{fmt} cannot store an alpha channel")
    img = np.clip(img, 0.0, 1.0)
    with atomic_path(path) as tmp:
        if bits == 16:
            import imagecodecs

            u16 = np.round(img * 65535.0).astype(np.uint16)
            tmp.write_bytes(imagecodecs.png_encode(u16[:, :, 0] if u16.shape[2] == 1 else u16))
        else:
            from PIL import Image

            u8 = np.round(img * 255.0).astype(np.uint8)
            pil = Image.fromarray(u8[:, :, 0] if u8.shape[2] == 1 else u8)
            opts = {"quality": int(quality)} if fmt == "JPEG" else {}
            pil.save(tmp, format=fmt, **opts)


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """Read an OpenEXR file's channels: name -> (H,W) float32 (half is widened)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        chans = {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError with the library's text
        raise InputError(path, f"not a readable OpenEXR file ({e})") from e
    return chans


def write_exr(path: str | Path, channels: dict[str, np.ndarray], half: bool = False) -> None:
    """Write (H,W) float arrays as one OpenEXR part with named channels (ZIP compressed).

    half: store as 16-bit float (about 3 significant digits) instead of float32.
    """
    import OpenEXR

    path = Path(path)
    if not channels:
        raise InputError(path, "no channels to write")
    dt = np.float16 if half else np.float32
    arrs = {str(k): np.ascontiguousarray(v, dtype=dt) for k, v in channels.items()}
    shapes = {a.shape for a in arrs.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise InputError(path, f"channels must all be (H,W) of one size, got {sorted(shapes)}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        OpenEXR.File(header, arrs).write(str(tmp))


def _check_size(path: Path, width: int, height: int, limit: int) -> None:
    if width * height > limit:
        raise InputError(path, f"image of {width}x{height} = {width * height} pixels is over the limit of {limit} "
                               f"pixels (refused before decoding; raise it with {MAX_PIXELS_ENV})")


def _pillow_decode(path: Path, data: bytes, limit: int) -> np.ndarray:
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            _check_size(path, im.width, im.height, limit)  # the header is read, the pixels are not
            im.load()
            mode = im.mode
            if mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            elif mode in ("1", "CMYK", "YCbCr", "LAB", "HSV"):
                im = im.convert("L" if mode == "1" else "RGB")
            elif mode == "PA":
                im = im.convert("RGBA")
            arr = np.asarray(im)
            mode = im.mode
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise InputError(path, f"not a readable image ({e})") from e
    if mode in ("L", "LA", "RGB", "RGBA"):
        scale = 255.0
    elif mode.startswith("I;16") or mode == "I":
        scale = 65535.0
    else:
        raise InputError(path, f"unsupported image mode {mode!r} (expected 8/16-bit grey, RGB or RGBA)")
    arr = arr.astype(np.float32) / np.float32(scale)
    return arr[:, :, None] if arr.ndim == 2 else arr


def _png16_decode(path: Path, data: bytes, limit: int) -> np.ndarray:
    """Decode a 16-bit PNG to float32 (H,W,C) in [0,1] (imagecodecs), after the size check."""
    import imagecodecs

    if data[12:16] != b"IHDR":
        raise InputError(path, "PNG does not start with IHDR")
    width, height = struct.unpack(">II", data[16:24])
    _check_size(path, width, height, limit)
    try:
        u16 = imagecodecs.png_decode(data)
    except Exception as e:  # imagecodecs.PngError and friends carry libpng's message
        raise InputError(path, f"corrupt or truncated PNG ({e})") from e
    u16 = u16[:, :, None] if u16.ndim == 2 else u16
    return u16.astype(np.float32) / np.float32(65535.0)
