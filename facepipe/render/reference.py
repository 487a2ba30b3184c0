"""NumPy (float64) reference implementations of the kernels, used by the tests.

They follow the kernels' definitions exactly (same fixed-point coverage rule, same
barycentrics, texture addressing, Phong model and shadow test) but are written
independently, vectorized over (triangle, pixel) pairs or pixels. The per-vertex host step
(``geometry.vertex_data``) is shared, as it is host code already. The reference of the
Jacobian kernel is central differences of :func:`render` in float64
(``fd.fd_jacobian(lambda p: render(...), ...)``), not a second analytic derivation; its
result also says where the image is smooth in the parameters (``ReferenceResult``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facepipe.render import geometry as geo
from facepipe.render.camera import Camera, Params
from facepipe.render.results import DepthIds, RenderResult


@dataclass
class ReferenceResult(RenderResult):
    """A ``RenderResult`` plus the switches of the image model at each pixel, which make it
    non-differentiable where they flip: ``ndotl`` (H,W) N.L (0 where empty; the diffuse term's
    kink and the specular term's cut are at N.L = 0, the terminator) and ``texel`` (H,W,2) int
    the bilinear lookup's cell (x0, y0) (-1 where empty; the texture's gradient jumps
    between cells)."""

    ndotl: np.ndarray | None = None
    texel: np.ndarray | None = None


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _covers(a, b, px, py):
    dx, dy = b[0] - a[0], b[1] - a[1]
    e = dx * (py - a[1]) - dy * (px - a[0])
    return (e > 0) | ((e == 0) & ((dy > 0) | ((dy == 0) & (dx > 0))))


def rasterize(q: np.ndarray, z: np.ndarray, triangles: np.ndarray, camera: Camera,
              keep: np.ndarray | None = None) -> DepthIds:
    """Visibility buffer of projected vertices q (N,2) px with depth z (N,) (only the
    triangles in ``keep`` (M,) bool, when given).

    Vectorized over all (triangle, pixel-in-bounding-box) pairs; the nearest covering
    triangle wins per pixel, the lower id on equal depth.
    """
    h, w = camera.height, camera.width
    tri = np.asarray(triangles, dtype=np.int64)
    qfix = geo.snap(q).astype(np.int64)
    valid = geo.vertex_valid(q, z, camera)[tri].all(axis=1)
    one, half = 1 << geo.SUBPIXEL_BITS, 1 << (geo.SUBPIXEL_BITS - 1)
    a, b, c = qfix[tri[:, 0]], qfix[tri[:, 1]], qfix[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    flip = area < 0
    b, c = np.where(flip[:, None], c, b), np.where(flip[:, None], b, c)
    lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
    j0, j1 = np.maximum(-((half - lo[:, 0]) // one), 0), np.minimum((hi[:, 0] - half) // one, w - 1)
    i0, i1 = np.maximum(-((half - lo[:, 1]) // one), 0), np.minimum((hi[:, 1] - half) // one, h - 1)
    ok = valid & (area != 0) & (j0 <= j1) & (i0 <= i1)
    if keep is not None:
        ok &= keep
    nx, ny = np.where(ok, j1 - j0 + 1, 0), np.where(ok, i1 - i0 + 1, 0)
    count = nx * ny
    t = np.repeat(np.arange(tri.shape[0]), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    jj, ii = j0[t] + k % nx[t], i0[t] + k // nx[t]
    px, py = jj * one + half, ii * one + half
    inside = _covers(a[t].T, b[t].T, px, py) & _covers(b[t].T, c[t].T, px, py) & _covers(c[t].T, a[t].T, px, py)
    t, jj, ii = t[inside], jj[inside], ii[inside]
    p = np.stack([jj + 0.5, ii + 0.5], axis=1)
    bb = [q[tri[t, m]] - p for m in range(3)]
    e = np.stack([_cross2(bb[1], bb[2]), _cross2(bb[2], bb[0]), _cross2(bb[0], bb[1])], axis=1)
    lam = e / e.sum(axis=1, keepdims=True)
    zz = z[tri[t]]
    if camera.is_weak:
        d, beta = np.sum(lam * zz, axis=1), lam
    else:
        wgt = lam / zz
        d = 1.0 / wgt.sum(axis=1)
        beta = wgt * d[:, None]
    pix = ii * w + jj
    order = np.lexsort((t, d, pix))
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]] if order.size else order
    depth = np.full(h * w, np.inf)
    tri_id = np.full(h * w, -1, np.int32)
    bary = np.zeros((h * w, 3))
    depth[pix[first]], tri_id[pix[first]], bary[pix[first]] = d[first], t[first], beta[first]
    return DepthIds(depth.reshape(h, w), tri_id.reshape(h, w), bary.reshape(h, w, 3))


def interpolate(tri_id: np.ndarray, bary: np.ndarray, triangles: np.ndarray, attr: np.ndarray) -> np.ndarray:
    """sum_i bary_i attr[v_i] per pixel (H,W,D); 0 where tri_id < 0."""
    attr = np.asarray(attr, dtype=np.float64).reshape(np.asarray(attr).shape[0], -1)
    t = np.maximum(tri_id, 0)
    v = np.asarray(triangles)[t]                                  # (H,W,3)
    out = np.einsum("hwk,hwkd->hwd", bary, attr[v])
    out[tri_id < 0] = 0.0
    return out


def texel_cell(s: np.ndarray, th: int, tw: int):
    """The bilinear lookup's set-up at texture coordinates s (...,2) of a (th, tw) texture:
    cell (x0, y0) int, fractions (fx, fy) and the not-clamped flags (inx, iny) float."""
    x, y = s[..., 0] * tw - 0.5, (1.0 - s[..., 1]) * th - 0.5
    inx = ((x >= 0) & (x <= tw - 1)).astype(float)
    iny = ((y >= 0) & (y <= th - 1)).astype(float)
    x, y = np.clip(x, 0, tw - 1), np.clip(y, 0, th - 1)
    x0 = np.minimum(np.floor(x).astype(int), tw - 2)
    y0 = np.minimum(np.floor(y).astype(int), th - 2)
    return (x0, y0), (x - x0, y - y0), (inx, iny)


def texture_lookup(s: np.ndarray, tex: np.ndarray):
    """Bilinear (clamp-to-edge) value (...,C) and gradient (...,C,2) of tex (Ht,Wt,C) at s (...,2)."""
    tex = np.asarray(tex, dtype=np.float64)
    th, tw, _ = tex.shape
    (x0, y0), (fx, fy), (inx, iny) = texel_cell(s, th, tw)
    fx, fy, inx, iny = fx[..., None], fy[..., None], inx[..., None], iny[..., None]
    t00, t10, t01, t11 = tex[y0, x0], tex[y0, x0 + 1], tex[y0 + 1, x0], tex[y0 + 1, x0 + 1]
    a, b = t00 + fx * (t10 - t00), t01 + fx * (t11 - t01)
    du = inx * ((1 - fy) * (t10 - t00) + fy * (t11 - t01)) * tw
    dv = -iny * ((1 - fx) * (t01 - t00) + fx * (t11 - t10)) * th
    return a + fy * (b - a), np.stack([du, dv], axis=-1)


def shadow_lit(P: np.ndarray, ndotl: np.ndarray, Y: np.ndarray, triangles: np.ndarray, L: np.ndarray,
               size: int) -> np.ndarray:
    """Self-shadow visibility (bool) of camera-frame points P (n,3) against the light-view
    depth map of the triangles facing the light."""
    M, offset, lcam = geo.shadow_frame(L, Y, size)
    ql, zl = geo.project(Y @ M.T + offset, lcam)
    smap = rasterize(ql, zl, triangles, lcam, geo.facing(Y, triangles, L)).depth
    pl = P @ M.T + offset
    jj = np.floor(lcam.fx * pl[:, 0] + lcam.cx).astype(int)
    ii = np.floor(lcam.fx * pl[:, 1] + lcam.cy).astype(int)
    inside = (jj >= 0) & (ii >= 0) & (jj < size) & (ii < size)
    c = np.clip(ndotl, 0.1, 1.0)
    bias = (1.0 / lcam.fx) * (1.5 + 2.0 * np.minimum(np.sqrt(1 - c * c) / c, 8.0))
    d = smap[np.clip(ii, 0, size - 1), np.clip(jj, 0, size - 1)]
    return ~inside | (pl[:, 2] <= d + bias)


def phong(N, V, light: np.ndarray, lit, channels: int):
    """Per-pixel light factor (n,C) for unit normals N (n,3), eye vectors V (n,3)."""
    L = geo.light_direction(light[0], light[1])[0]
    nl = N @ L
    rv = np.sum((2 * nl[:, None] * N - L) * V, axis=1)
    spec = np.where((nl > 0) & (rv > 0), np.maximum(rv, 0) ** light[5], 0.0)
    direct = np.where(lit, light[3] * np.maximum(nl, 0) + light[4] * spec, 0.0)
    col = np.array([1 + light[6], 1.0, 1 - light[6]]) if channels == 3 else np.ones(1)
    return light[2] + direct[:, None] * col[None], nl


def render(model, topo: geo.Topology, params: Params, camera: Camera, shadow_size: int = 256) -> ReferenceResult:
    """Reference of ``Renderer.render`` in float64 (image (H,W,C), mask, tri_id, depth, lit;
    and ndotl, texel)."""
    vd = geo.vertex_data(model, topo, params, camera)
    vis = rasterize(vd.q, vd.z, model.triangles, vd.camera)
    h, w, C = camera.height, camera.width, model.channels
    mask = vis.tri_id >= 0
    P = interpolate(vis.tri_id, vis.bary, model.triangles, vd.Y)[mask]
    n = interpolate(vis.tri_id, vis.bary, model.triangles, vd.normals)[mask]
    s = interpolate(vis.tri_id, vis.bary, model.triangles, model.uv)[mask]
    N = n / np.linalg.norm(n, axis=1, keepdims=True)
    V = np.broadcast_to([0.0, 0.0, -1.0], P.shape) if camera.is_weak else \
        -P / np.linalg.norm(P, axis=1, keepdims=True)
    L = geo.light_direction(params.light[0], params.light[1])[0]
    lit = shadow_lit(P, N @ L, vd.Y, model.triangles, L, shadow_size) if shadow_size else np.ones(len(P), bool)
    light, nl = phong(N, V, params.light, lit, C)
    tex = model.texture_mean.astype(np.float64)
    if params.texture.size:
        tex = tex + np.tensordot(params.texture, model.texture_modes[:params.texture.size].astype(np.float64), 1)
    T, _ = texture_lookup(s, tex)
    image = np.zeros((h, w, C))
    image[mask] = light * T
    lit_img = np.full((h, w), -1, np.int32)
    lit_img[mask] = lit
    ndotl = np.zeros((h, w))
    ndotl[mask] = nl
    texel = np.full((h, w, 2), -1)
    texel[mask] = np.stack(texel_cell(s, *tex.shape[:2])[0], axis=-1)
    return ReferenceResult(image, mask, vis.tri_id, vis.depth, lit_img, ndotl, texel)


def gram(J: np.ndarray, r: np.ndarray):
    """(J^T J, J^T r) in float64 for J (rows, P) and r (rows,)."""
    J = np.asarray(J, dtype=np.float64)
    return J.T @ J, J.T @ np.asarray(r, dtype=np.float64)


def _clamped(im, i, j):
    return im[np.clip(i, 0, im.shape[0] - 1)][:, np.clip(j, 0, im.shape[1] - 1)]


def blur5(image: np.ndarray) -> np.ndarray:
    """5x5 binomial blur with clamp to edge, (H,W,C)."""
    k = np.array([1, 4, 6, 4, 1]) / 16.0
    h, w = image.shape[:2]
    out = np.zeros(image.shape)
    for a in range(5):
        for b in range(5):
            out += k[a] * k[b] * _clamped(image, np.arange(h) + a - 2, np.arange(w) + b - 2)
    return out


def pyr_down(image: np.ndarray) -> np.ndarray:
    """[1 3 3 1]/8 separable blur sampled at input pixels 2i-1..2i+2, (H//2, W//2, C)."""
    k = np.array([1, 3, 3, 1]) / 8.0
    h, w = image.shape[:2]
    oh, ow = max(1, h // 2), max(1, w // 2)
    out = np.zeros((oh, ow) + image.shape[2:])
    for a in range(4):
        for b in range(4):
            out += k[a] * k[b] * _clamped(image, 2 * np.arange(oh) + a - 1, 2 * np.arange(ow) + b - 1)
    return out


def bands(image: np.ndarray) -> np.ndarray:
    """I, R, G, B, H, S, V of an RGB image (H,W,3) -> (H,W,7), via the standard HSV formulas."""
    import colorsys

    flat = image.reshape(-1, 3).astype(np.float64)
    hsv = np.array([colorsys.rgb_to_hsv(*px) for px in flat]).reshape(image.shape)
    return np.concatenate([image.mean(axis=2, keepdims=True), image, hsv], axis=2)
