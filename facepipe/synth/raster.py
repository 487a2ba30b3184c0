"""Vectorised NumPy z-buffer (stand-in until facepipe.render's depth_and_ids lands).

Same contract as ``facepipe.render.Renderer.depth_and_ids`` for a pinhole camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pinhole:
    """Pinhole intrinsics: u = fx·x/z + cx, v = fy·y/z + cy (OpenCV axes, pixel centres at +0.5)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class DepthIds:
    """depth (H,W) float32 camera z (mm, inf where empty); tri_id (H,W) int32 (−1 empty); bary (H,W,3) float32."""

    depth: np.ndarray
    tri_id: np.ndarray
    bary: np.ndarray


def depth_and_ids(vertices_cam: np.ndarray, triangles: np.ndarray, cam: Pinhole, near: float = 1.0) -> DepthIds:
    """Rasterize triangles (M,3) of camera-frame vertices (N,3) mm: nearest surface per pixel centre."""
    H, W = cam.height, cam.width
    v = np.asarray(vertices_cam, np.float64)
    z = v[:, 2]
    ok = (z[triangles] > near).all(1)
    tri_idx = np.nonzero(ok)[0]
    t = triangles[tri_idx]
    zz = np.where(z > near, z, 1.0)
    u = cam.fx * v[:, 0] / zz + cam.cx
    w = cam.fy * v[:, 1] / zz + cam.cy
    U, Vv = u[t], w[t]                                            # (T,3)
    j0 = np.clip(np.ceil(U.min(1) - 0.5), 0, W).astype(np.int64)
    j1 = np.clip(np.floor(U.max(1) - 0.5), -1, W - 1).astype(np.int64)
    i0 = np.clip(np.ceil(Vv.min(1) - 0.5), 0, H).astype(np.int64)
    i1 = np.clip(np.floor(Vv.max(1) - 0.5), -1, H - 1).astype(np.int64)
    nj, ni = np.maximum(j1 - j0 + 1, 0), np.maximum(i1 - i0 + 1, 0)
    cnt = nj * ni
    keep = cnt > 0
    tri_idx, t, U, Vv, j0, i0, nj, cnt = tri_idx[keep], t[keep], U[keep], Vv[keep], j0[keep], i0[keep], nj[keep], cnt[keep]
    owner = np.repeat(np.arange(len(cnt)), cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    pj = j0[owner] + local % nj[owner]
    pi = i0[owner] + local // nj[owner]
    px, py = pj + 0.5, pi + 0.5
    a, b, c = (np.stack([U[owner, k], Vv[owner, k]], 1) for k in range(3))
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    area = np.where(np.abs(area) < 1e-12, np.nan, area)
    l1 = ((c[:, 0] - px) * (a[:, 1] - py) - (c[:, 1] - py) * (a[:, 0] - px)) / area
    l2 = ((a[:, 0] - px) * (b[:, 1] - py) - (a[:, 1] - py) * (b[:, 0] - px)) / area
    l0 = 1.0 - l1 - l2
    inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    owner, pi, pj = owner[inside], pi[inside], pj[inside]
    L = np.stack([l0[inside], l1[inside], l2[inside]], 1)
    zt = z[t[owner]]
    invz = (L / zt).sum(1)
    depth = 1.0 / invz
    bary = L / zt * depth[:, None]
    pix = pi * W + pj
    order = np.lexsort((depth, pix))
    pix, depth, bary, owner = pix[order], depth[order], bary[order], owner[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    out_d = np.full(H * W, np.inf, np.float32)
    out_t = np.full(H * W, -1, np.int32)
    out_b = np.zeros((H * W, 3), np.float32)
    out_d[pix[first]] = depth[first]
    out_t[pix[first]] = tri_idx[owner[first]]
    out_b[pix[first]] = bary[first]
    return DepthIds(out_d.reshape(H, W), out_t.reshape(H, W), out_b.reshape(H, W, 3))
