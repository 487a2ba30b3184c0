"""Image bands for the fit's residual (paper §3.3: "optimization may be done in different
image bands (I,R,G,B,H,S,V) and different combinations of these").

Host NumPy versions of the formulas of ``kernels/image.cl`` (``Renderer.bands``):
I = (R+G+B)/3, H = hue in [0,1), S = (max-min)/max (0 where max = 0), V = max. A residual
in H is wrapped to [-0.5, 0.5) (hue is an angle).
"""

from __future__ import annotations

import numpy as np

from facepipe.errors import InputError

ALL_BANDS = "IRGBHSV"
RGB = ("R", "G", "B")


def parse_bands(spec) -> tuple[str, ...]:
    """``"RGB"``, ``"I"``, ``"HSV"``, ``"I,S,V"`` or a list -> tuple of band letters."""
    letters = [c for c in (spec if isinstance(spec, str) else "".join(spec)).upper() if c not in ", +"]
    bad = [c for c in letters if c not in ALL_BANDS]
    if not letters or bad or len(set(letters)) != len(letters):
        raise InputError(None, f"bands must be distinct letters of {ALL_BANDS}, got {spec!r}", "bands")
    return tuple(letters)


def compute(image: np.ndarray, bands: tuple[str, ...]) -> np.ndarray:
    """Bands (..., B) float32 of an RGB image (..., 3) (or grey (..., 1), taken as R=G=B)."""
    im = np.asarray(image, np.float32)
    if im.shape[-1] == 1:
        im = np.repeat(im, 3, axis=-1)
    r, g, b = im[..., 0], im[..., 1], im[..., 2]
    out = []
    mx, mn = None, None
    for c in bands:
        if c == "I":
            out.append((r + g + b) / 3)
        elif c in RGB:
            out.append(im[..., RGB.index(c)])
        else:
            if mx is None:
                mx, mn = im.max(axis=-1), im.min(axis=-1)
            if c == "V":
                out.append(mx)
            elif c == "S":
                out.append(np.where(mx > 0, (mx - mn) / np.where(mx > 0, mx, 1), 0))
            else:
                d = mx - mn
                dd = np.where(d > 0, d, 1)
                h = np.where(mx == r, (g - b) / dd, np.where(mx == g, 2 + (b - r) / dd, 4 + (r - g) / dd)) / 6
                out.append(np.where(d > 0, np.mod(h, 1.0), 0))
    return np.stack(out, axis=-1).astype(np.float32)


def residual(model_bands: np.ndarray, sample_bands: np.ndarray, bands: tuple[str, ...]) -> np.ndarray:
    """model - sample per band, hue wrapped to [-0.5, 0.5)."""
    r = model_bands - sample_bands
    if "H" in bands:
        k = bands.index("H")
        r[..., k] = np.mod(r[..., k] + 0.5, 1.0) - 0.5
    return r


def derivative(rgb: np.ndarray, bands: tuple[str, ...], h: float = 1e-3) -> np.ndarray:
    """d band / d (R,G,B) per pixel, (..., B, 3), by central differences of ``compute``
    (exact for I, R, G, B; H, S, V are piecewise smooth)."""
    rgb = np.asarray(rgb, np.float32)
    cols = []
    for c in range(3):
        e = np.zeros(3, np.float32)
        e[c] = h
        d = residual(compute(rgb + e, bands), compute(rgb - e, bands), bands) / (2 * h)
        cols.append(d)
    return np.stack(cols, axis=-1)
