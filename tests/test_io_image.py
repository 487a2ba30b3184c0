"""Images: PNG 8/16 bit, JPEG, PPM, OpenEXR; the 16-bit PNG codec against Pillow and
against a reference encoder of every PNG row filter; bad input."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.io import read_exr, read_image, write_exr, write_image


def _levels(rng, shape, bits):
    top = 2**bits - 1
    return (rng.integers(0, top + 1, size=shape) / top).astype(np.float32)


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("channels", [1, 3, 4])
def test_png_round_trip_exact(tmp_path, bits, channels):
    img = _levels(np.random.default_rng(bits + channels), (7, 9, channels), bits)
    write_image(tmp_path / "a.png", img, bits=bits)
    back = read_image(tmp_path / "a.png")
    assert back.dtype == np.float32 and back.shape == img.shape
    np.testing.assert_array_equal(back, img)  # k/(2^bits-1) levels survive exactly


def test_png16_read_by_pillow(tmp_path):
    img = _levels(np.random.default_rng(0), (5, 6, 1), 16)
    write_image(tmp_path / "g.png", img, bits=16)
    with Image.open(tmp_path / "g.png") as im:
        np.testing.assert_array_equal(np.asarray(im).astype(np.float64), np.round(img[:, :, 0] * 65535.0))


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else b if pb <= pc else c


def _filtered_png(u16: np.ndarray, ctype: int) -> bytes:
    """Reference encoder: row y uses PNG filter y % 5 (straight from the PNG spec)."""
    h, w = u16.shape[:2]
    rows = u16.astype(">u2").reshape(h, -1).view(np.uint8).astype(int)
    bpp = rows.shape[1] // w
    raw = b""
    prev = np.zeros(rows.shape[1], int)
    for y, cur in enumerate(rows):
        kind = y % 5
        out = []
        for i, x in enumerate(cur):
            a = cur[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            pred = [0, a, b, (a + b) // 2, _paeth(a, b, c)][kind]
            out.append((x - pred) % 256)
        raw += bytes([kind] + out)
        prev = cur

    def chunk(k, body):
        return struct.pack(">I", len(body)) + k + body + struct.pack(">I", zlib.crc32(k + body))

    ihdr = struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def test_png16_decoder_all_filters(tmp_path):
    rng = np.random.default_rng(5)
    u16 = rng.integers(0, 65536, size=(10, 4, 3)).astype(np.uint16)
    (tmp_path / "f.png").write_bytes(_filtered_png(u16, 2))
    np.testing.assert_array_equal(read_image(tmp_path / "f.png"), u16 / np.float32(65535.0))
    ga = rng.integers(0, 65536, size=(10, 3, 2)).astype(np.uint16)  # grey + alpha -> RGBA
    (tmp_path / "ga.png").write_bytes(_filtered_png(ga, 4))
    back = read_image(tmp_path / "ga.png")
    assert back.shape == (10, 3, 4)
    np.testing.assert_array_equal(back[:, :, 0], back[:, :, 2])
    np.testing.assert_array_equal(back[:, :, [0, 3]], ga / np.float32(65535.0))


def test_jpeg_round_trip_approximate(tmp_path):
    y, x = np.mgrid[0:64, 0:64] / 63.0
    img = np.stack([x, y, 0.5 * (x + y)], axis=2).astype(np.float32)  # smooth: JPEG's good case
    write_image(tmp_path / "a.jpg", img, quality=95)
    back = read_image(tmp_path / "a.jpg")
    assert back.shape == img.shape
    assert np.abs(back - img).mean() < 0.01 and np.abs(back - img).max() < 0.08
    write_image(tmp_path / "b.jpg", img, quality=20)
    assert (tmp_path / "b.jpg").stat().st_size < (tmp_path / "a.jpg").stat().st_size


def test_real_photos():
    e = read_image(DATA_DIR / "photos/einstein.jpg")
    assert e.shape == (1024, 817, 1) and 0.0 <= e.min() and e.max() <= 1.0
    t = read_image(DATA_DIR / "photos/takeo.ppm")
    with Image.open(DATA_DIR / "photos/takeo.ppm") as im:
        np.testing.assert_array_equal(t, np.asarray(im.convert("RGB")) / np.float32(255.0))
    assert t.shape == (225, 150, 3)


def test_exr_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    ch = {"R": rng.random((6, 8)), "depth": rng.normal(size=(6, 8)) * 1e3, "J.0": rng.normal(size=(6, 8))}
    write_exr(tmp_path / "a.exr", ch)
    back = read_exr(tmp_path / "a.exr")
    assert set(back) == set(ch)
    for k in ch:
        assert back[k].dtype == np.float32
        np.testing.assert_array_equal(back[k], ch[k].astype(np.float32))
    write_exr(tmp_path / "h.exr", ch, half=True)
    half = read_exr(tmp_path / "h.exr")
    for k in ch:  # half has an 11-bit significand: relative error <= 2^-11
        np.testing.assert_allclose(half[k], ch[k], rtol=2.0**-11, atol=2.0**-24)


def test_bad_images(tmp_path):
    for name, data in [("text.png", b"this is not an image\n"), ("empty.jpg", b"")]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError) as e:
            read_image(tmp_path / name)
        assert str(tmp_path / name) in str(e.value)
    write_image(tmp_path / "ok.png", np.zeros((32, 32, 3)))
    (tmp_path / "cut.png").write_bytes((tmp_path / "ok.png").read_bytes()[:60])
    with pytest.raises(InputError, match="cut.png"):
        read_image(tmp_path / "cut.png")
    write_image(tmp_path / "ok16.png", np.zeros((32, 32, 3)), bits=16)
    (tmp_path / "cut16.png").write_bytes((tmp_path / "ok16.png").read_bytes()[:60])
    with pytest.raises(InputError, match="cut16.png.*truncated"):
        read_image(tmp_path / "cut16.png")
    (tmp_path / "bad.exr").write_bytes(b"nope")
    with pytest.raises(InputError, match="bad.exr.*OpenEXR"):
        read_exr(tmp_path / "bad.exr")
    with pytest.raises(InputError, match="a.jpg.*16-bit"):
        write_image(tmp_path / "a.jpg", np.zeros((2, 2)), bits=16)
    with pytest.raises(InputError, match="x.png.*non-finite"):
        write_image(tmp_path / "x.png", np.full((2, 2), np.nan))


def _png_bomb(width, height, depth, ctype=2):
    """A tiny PNG declaring width x height pixels of zeros (compressed row by row)."""
    channels = {0: 1, 2: 3, 6: 4}[ctype]
    z = zlib.compressobj(9)
    row = bytes(1 + width * channels * depth // 8)
    body = b"".join(z.compress(row) for _ in range(height)) + z.flush()

    def chunk(k, b):
        return struct.pack(">I", len(b)) + k + b + struct.pack(">I", zlib.crc32(k + b))

    ihdr = struct.pack(">IIBBBBB", width, height, depth, ctype, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def test_decompression_bombs_refused_before_decoding(tmp_path, monkeypatch):
    """An 8000x8000 16-bit PNG of a few hundred KB (it took 5.3 GB to decode) and its 8-bit
    twin are refused from their headers, with the pixel count and the limit in the message."""
    import tracemalloc

    for depth in (16, 8):
        p = tmp_path / f"bomb{depth}.png"
        p.write_bytes(_png_bomb(8000, 8000, depth))
        assert p.stat().st_size < 1_000_000
        tracemalloc.start()
        with pytest.raises(InputError) as e:
            read_image(p)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        msg = str(e.value)
        assert str(p) in msg and "64000000 pixels" in msg and "50000000" in msg, msg
        assert peak < 20e6, f"{peak / 1e6:.0f} MB allocated before refusing"

    small = tmp_path / "small.jpg"
    write_image(small, np.zeros((100, 120, 3)))
    with pytest.raises(InputError, match="small.jpg.*12000 pixels is over the limit of 5000"):
        read_image(small, max_pixels=5000)
    monkeypatch.setenv("FACEPIPE_MAX_IMAGE_PIXELS", "11999")
    with pytest.raises(InputError, match="over the limit of 11999"):
        read_image(small)
    monkeypatch.setenv("FACEPIPE_MAX_IMAGE_PIXELS", "12000")
    assert read_image(small).shape == (100, 120, 3)
    monkeypatch.setenv("FACEPIPE_MAX_IMAGE_PIXELS", "lots")
    with pytest.raises(InputError, match="FACEPIPE_MAX_IMAGE_PIXELS.*'lots'"):
        read_image(small)
