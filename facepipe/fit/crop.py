"""The working crop (paper §3.3 fits a face image; photographs come at any size with the
face anywhere): a square box around the face in the original image, resampled to the
working resolution, and the camera that sees that crop.

Coordinates: renderer convention (pixel (row i, col j) has its centre at (j + 0.5, i + 0.5)).
A crop is (x0, y0, side) in original pixels; crop pixel u_c maps to original u = x0 + u_c / s
with s = size / side. The crop's camera has f_c = s * f, c_c = s * (c - (x0, y0)), so the
pose (rotation, translation in mm) is the same in both cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from facepipe.render import Camera


@dataclass
class Crop:
    """x0, y0: top-left corner in original pixels; side: edge in original pixels; size: the
    working resolution (px)."""

    x0: float
    y0: float
    side: float
    size: int

    @property
    def scale(self) -> float:
        """Working pixels per original pixel."""
        return self.size / self.side

    def camera(self, original: Camera) -> Camera:
        """The crop's camera (size x size) for the original image's camera."""
        s = self.scale
        return Camera(self.size, self.size, original.fx * s, original.fy * s, (original.cx - self.x0) * s,
                      (original.cy - self.y0) * s, original.model)

    def to_original(self, uv: np.ndarray) -> np.ndarray:
        """Crop pixel coordinates (..., 2) -> original pixel coordinates."""
        return np.asarray(uv) / self.scale + np.array([self.x0, self.y0])

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        """Original pixel coordinates (..., 2) -> crop pixel coordinates."""
        return (np.asarray(uv) - np.array([self.x0, self.y0])) * self.scale

    def as_dict(self) -> dict:
        return {"x0": float(self.x0), "y0": float(self.y0), "side": float(self.side), "size": int(self.size)}


def box_crop(points: np.ndarray, size: int, margin: float = 1.25) -> Crop:
    """A square crop centred on the bounding box of ``points`` (N,2) (original px), with
    edge ``margin`` times the box's longer edge."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    c = (lo + hi) / 2
    side = max(float((hi - lo).max()) * margin, 8.0)
    return Crop(c[0] - side / 2, c[1] - side / 2, side, size)


def whole_image_crop(width: int, height: int, size: int) -> Crop:
    """The square crop holding the whole image, centred (the padding is outside the image)."""
    side = float(max(width, height))
    return Crop((width - side) / 2, (height - side) / 2, side, size)


def resample(image: np.ndarray, crop: Crop) -> tuple[np.ndarray, np.ndarray]:
    """The crop of ``image`` (H,W,C) at the working resolution: (crop (size,size,C) float32,
    valid (size,size) bool: pixels whose source lies inside the image).

    Downsampling is anti-aliased by a Gaussian of sigma 0.5/s original pixels (s < 1), then
    bilinear; only the part of the image under the crop (plus the filter margin) is filtered.
    """
    h, w, C = image.shape
    s = crop.scale
    sigma = 0.5 / s if s < 1 else 0.0
    pad = int(np.ceil(3 * sigma)) + 2
    ax0, ay0 = int(max(0, np.floor(crop.x0) - pad)), int(max(0, np.floor(crop.y0) - pad))
    ax1 = int(min(w, np.ceil(crop.x0 + crop.side) + pad))
    ay1 = int(min(h, np.ceil(crop.y0 + crop.side) + pad))
    n = crop.size
    centres = (np.arange(n) + 0.5) / s
    xs = crop.x0 + centres - 0.5             # 0-based index coordinates in the original
    ys = crop.y0 + centres - 0.5
    out = np.zeros((n, n, C), np.float32)
    valid = (ys[:, None] >= -0.5) & (ys[:, None] <= h - 0.5) & (xs[None] >= -0.5) & (xs[None] <= w - 0.5)
    if ax1 <= ax0 or ay1 <= ay0:
        return out, np.zeros((n, n), bool)
    part = image[ay0:ay1, ax0:ax1].astype(np.float32)
    if sigma > 0:
        part = ndimage.gaussian_filter(part, (sigma, sigma, 0), mode="nearest")
    yy, xx = np.meshgrid(ys - ay0, xs - ax0, indexing="ij")
    for c in range(C):
        out[..., c] = ndimage.map_coordinates(part[..., c], [yy, xx], order=1, mode="nearest")
    return out, valid
