"""Central finite differences of a renderer, and the pixel mask where they are meaningful.

Used by the Jacobian tests (against the float64 reference renderer) and by the benchmark
(through the OpenCL renderer, for the analytic-vs-FD speed ratio).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.ndimage import binary_erosion

from facepipe.render.camera import Camera, Params


def default_steps(params: Params, camera: Camera, scale: float = 1.0) -> np.ndarray:
    """Per-parameter FD steps moving the image by ~1e-3 px (x ``scale``): rotations 1e-6 rad,
    translations 1e-4 mm, focal/scale 2e-6 relative, light 1e-5 (shininess 1e-4), shape and
    texture 1e-5. Suited to float64 renders; use ``scale`` ~100 for float32 renders."""
    k, l_ = params.shape.size, params.texture.size
    f = 2e-6 * params.pose[6]
    steps = [1e-6] * 3 + [1e-4] * 3 + [f] + [1e-5] * 5 + [1e-4, 1e-5] + [1e-5] * (k + l_)
    return scale * np.array(steps)


def fd_jacobian(render: Callable[[Params], object], params: Params, steps: np.ndarray,
                columns: np.ndarray | None = None):
    """Central differences (I(p + h e_i) - I(p - h e_i)) / 2h of ``render(params).image``.

    Returns (J (H,W,C,P') float64 for the ``columns`` (default all), stable (H,W,P') bool:
    pixels whose triangle and shadow flag (and, for a ``reference.ReferenceResult``, the side
    of the terminator N.L > 0 and the texel cell) are the same at p - h, p and p + h: where
    the image is differentiable across the step)."""
    x0 = params.to_vector()
    cols = np.arange(x0.size) if columns is None else np.asarray(columns)
    base = render(params)
    out, stable = [], []
    for i in cols:
        xp, xm = x0.copy(), x0.copy()
        xp[i] += steps[i]
        xm[i] -= steps[i]
        a, b = render(params.from_vector(xp)), render(params.from_vector(xm))
        out.append((a.image.astype(np.float64) - b.image) / (2 * steps[i]))
        stable.append(_same(a, base) & _same(b, base))
    return np.stack(out, axis=-1), np.stack(stable, axis=-1)


def _same(a, base) -> np.ndarray:
    """Pixels (H,W) where render results ``a`` and ``base`` are on the same smooth piece."""
    same = (a.tri_id == base.tri_id) & (a.lit == base.lit)
    if getattr(base, "ndotl", None) is not None:
        same &= (a.ndotl > 0) == (base.ndotl > 0)
    if getattr(base, "texel", None) is not None:
        same &= (a.texel == base.texel).all(axis=-1)
    return same


def interior_mask(result) -> np.ndarray:
    """Pixels (H,W) whose 3x3 neighbourhood is all face, has no depth discontinuity
    (silhouette: neighbour depth step > 3x the median step), no shadow boundary and (for a
    ``reference.ReferenceResult``) no terminator: N.L > 0 on all of it or on none (the
    diffuse term has a kink there and the specular one a step; pixels near it gave FD
    column errors up to 3e-3 at 512²)."""
    mask, depth, lit = result.mask, np.where(result.mask, result.depth, 0.0), result.lit
    box = np.ones((3, 3), bool)
    inside = binary_erosion(mask, box, border_value=0)
    step = np.zeros(mask.shape)
    for axis in (0, 1):
        d = np.abs(np.diff(depth, axis=axis))
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, 1)
        step = np.maximum(step, np.pad(d, pad))
        pad[axis] = (1, 0)
        step = np.maximum(step, np.pad(d, pad))
    typical = np.median(step[inside]) if inside.any() else 0.0
    smooth = binary_erosion(step <= 3 * typical + 1e-9, box, border_value=1)
    shadow = binary_erosion(lit != 0, box, border_value=1) | binary_erosion(lit == 0, box, border_value=1)
    out = inside & smooth & shadow
    if getattr(result, "ndotl", None) is not None:
        front = result.ndotl > 0
        out &= binary_erosion(front, box, border_value=1) | binary_erosion(~front, box, border_value=1)
    return out
