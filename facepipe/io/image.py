"""Images: PNG/JPEG/PPM to float32 (H,W,C) in [0,1], and float channels as OpenEXR.

C is 1 (grey), 3 (RGB) or 4 (RGBA); grey+alpha becomes RGBA. Row 0 is the top of the
image, column 0 the left, so pixel (row, col) = (y, x) in 0-based pixel coordinates.
Pillow decodes everything except 16-bit PNGs, which Pillow cannot hold in colour; those
are read and written by the small PNG codec here (all five PNG row filters, no interlace).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from facepipe.atomic import atomic_path
from facepipe.errors import InputError

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> samples per pixel


def read_image(path: str | Path) -> np.ndarray:
    """Read a PNG/JPEG/PPM (8 or 16 bit) as float32 (H,W,C) in [0,1]; InputError if unreadable."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from e
    if not data:
        raise InputError(path, "empty file")
    if data.startswith(_PNG_MAGIC) and len(data) > 25 and data[24] == 16:
        img = _png16_decode(path, data)
    else:
        img = _pillow_decode(path, data)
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
            tmp.write_bytes(_png16_encode(np.round(img * 65535.0).astype(np.uint16)))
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


def _pillow_decode(path: Path, data: bytes) -> np.ndarray:
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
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


def _png_chunks(path: Path, data: bytes):
    pos = len(_PNG_MAGIC)
    while pos + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[pos : pos + 8])
        body = data[pos + 8 : pos + 8 + n]
        if len(body) < n:
            raise InputError(path, f"truncated PNG chunk {kind!r}")
        yield kind, body
        if kind == b"IEND":
            return
        pos += 12 + n
    raise InputError(path, "truncated PNG (no IEND chunk)")


def _png16_decode(path: Path, data: bytes) -> np.ndarray:
    """Decode a 16-bit non-interlaced PNG to float32 (H,W,C) in [0,1]."""
    chunks = list(_png_chunks(path, data))
    if chunks[0][0] != b"IHDR":
        raise InputError(path, "PNG does not start with IHDR")
    w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", chunks[0][1][:13])
    if ctype not in _PNG_CHANNELS or interlace:
        raise InputError(path, f"unsupported 16-bit PNG (colour type {ctype}, interlace {interlace})")
    c = _PNG_CHANNELS[ctype]
    try:
        raw = zlib.decompress(b"".join(b for k, b in chunks if k == b"IDAT"))
    except zlib.error as e:
        raise InputError(path, f"corrupt PNG image data ({e})") from e
    stride = w * c * 2
    if len(raw) != h * (stride + 1):
        raise InputError(path, f"PNG image data has {len(raw)} bytes, expected {h * (stride + 1)}")
    rows = np.frombuffer(raw, np.uint8).reshape(h, stride + 1)
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.uint8)
    bpp = c * 2
    for y in range(h):
        kind, line = rows[y, 0], rows[y, 1:]
        if kind == 0:
            cur = line.copy()
        elif kind == 1:
            cur = (np.cumsum(line.reshape(w, bpp).astype(np.int64), axis=0) & 255).astype(np.uint8).reshape(-1)
        elif kind == 2:
            cur = line + prev
        elif kind in (3, 4):
            cur = _unfilter_sequential(kind, line, prev, bpp)
        else:
            raise InputError(path, f"bad PNG filter type {kind}", f"row {y}")
        out[y] = cur
        prev = cur
    return (out.view(">u2").reshape(h, w, c).astype(np.float32) / np.float32(65535.0))


def _unfilter_sequential(kind: int, line: np.ndarray, prev: np.ndarray, bpp: int) -> np.ndarray:
    """PNG Average (3) and Paeth (4) filters, which depend on the already decoded left pixel."""
    f, b = line.tolist(), prev.tolist()
    x = [0] * len(f)
    for i in range(len(f)):
        a = x[i - bpp] if i >= bpp else 0
        if kind == 3:
            x[i] = (f[i] + ((a + b[i]) >> 1)) & 255
        else:
            cc = b[i - bpp] if i >= bpp else 0
            p = a + b[i] - cc
            pa, pb, pc = abs(p - a), abs(p - b[i]), abs(p - cc)
            pred = a if pa <= pb and pa <= pc else b[i] if pb <= pc else cc
            x[i] = (f[i] + pred) & 255
    return np.array(x, np.uint8)


def _png16_encode(img: np.ndarray) -> bytes:
    """Encode uint16 (H,W,C), C in 1,3,4, as a PNG with the Up filter on every row."""
    h, w, c = img.shape
    ctype = {1: 0, 3: 2, 4: 6}[c]
    rows = img.astype(">u2").reshape(h, w * c).view(np.uint8)
    up = rows - np.concatenate([np.zeros((1, rows.shape[1]), np.uint8), rows[:-1]])
    raw = np.concatenate([np.full((h, 1), 2, np.uint8), up], axis=1).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0)
    return _PNG_MAGIC + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
