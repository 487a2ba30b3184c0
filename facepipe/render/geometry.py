"""Host-side (NumPy, float64) per-vertex work shared by the OpenCL path and the reference.

For ~1.6k vertices the per-vertex part (shape blend, pose, projection, normals and their
derivatives) costs well under a millisecond in NumPy, so it stays on the host; the
per-pixel work runs in the kernels. Also here: fixed-point snapping and tile binning for
the rasterizer (its edge functions are set up on the device, kernels/raster.cl), the light
direction and the light's (orthographic) shadow-map frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from facepipe.geom.frames import FLIP_YZ, render_pose_rotation
from facepipe.geom.triangles import face_cross
from facepipe.render.camera import Camera, Params

SUBPIXEL_BITS = 8            # rasterizer fixed point: 1/256 px
GUARD_PX = 16384.0           # vertices beyond +-GUARD_PX px drop their triangles (int64-safe)
NEAR_MM = 1e-3               # pinhole vertices with z <= NEAR_MM drop their triangles (no clipping)
TILE = 8                     # rasterizer tile edge (pixels)
F_AXES = FLIP_YZ                      # model axes (y up, facing +z) -> OpenCV camera axes (geom.frames)
euler = render_pose_rotation          # R = Rz Ry Rx and dR/dr (geom.frames: the render pose convention)


def light_direction(az: float, el: float):
    """Unit vector towards the light (camera frame) and its derivatives d/daz, d/del."""
    ca, sa, ce, se = np.cos(az), np.sin(az), np.cos(el), np.sin(el)
    L = np.array([sa * ce, -se, -ca * ce])
    return L, np.array([ca * ce, 0.0, sa * ce]), np.array([-sa * se, -ce, ca * se])


class Topology:
    """Per-mesh constants: triangles (M,3), their transpose ``corners`` (3,M) and the
    vertex-face incidence (N,M) sparse matrix (``incidence``; ``incidence32_t``: its
    transpose in float32)."""

    def __init__(self, triangles: np.ndarray, n_vertices: int):
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.corners = np.ascontiguousarray(self.triangles.T)           # (3,M) vertex of each corner
        m = self.triangles.shape[0]
        rows = self.triangles.ravel()
        cols = np.repeat(np.arange(m), 3)
        self.incidence = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices, m))
        self.incidence32_t = sp.csr_matrix(self.incidence.T, dtype=np.float32)   # (M,N)
        self._normal_terms: tuple | None = None

    def mode_edges(self, modes: np.ndarray):
        """The shape modes' triangle edge vectors d1 = modes[X1] - modes[X0], d2 = modes[X2] -
        modes[X0], each (3,K,M) float32 (component-major), cached per modes array (a model
        constant; keyed by identity and size). O(K M) memory: 2 x 8.9 MB at 40 modes on the
        18k-triangle face (the earlier constant of the quadratic form, O(K^2 N), was 367 MB and
        took 4 s to build)."""
        key = (id(modes), modes.shape)
        if self._normal_terms is None or self._normal_terms[0] != key:
            P = np.take(np.ascontiguousarray(modes.transpose(2, 0, 1)), self.corners, axis=2)   # (3,K,3 corners,M)
            d1 = (P[:, :, 1] - P[:, :, 0]).astype(np.float32)
            d2 = (P[:, :, 2] - P[:, :, 0]).astype(np.float32)
            self._normal_terms = (key, d1, d2, modes)                                 # keeps the id unique
        return self._normal_terms[1], self._normal_terms[2]


def _cross(a, b):
    """Cross product over the last axis (faster than np.cross for many small vectors)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def vertex_normals(topo: Topology, X: np.ndarray):
    """Unit area-weighted vertex normals n (N,3) and the lengths |m| (N,) of the sums.

    Face normal m_f = (X1-X0) x (X2-X0) (length = twice the area, orientation from the
    winding); vertex normal n = m / |m|, m = sum_f m_f (|m| = 1 where m = 0).
    """
    P = np.take(np.ascontiguousarray(X.T), topo.corners, axis=1)    # (3 xyz, 3 corners, M): fast 1-D gathers
    e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]                   # (3,M)
    m = topo.incidence @ _cross(e1.T, e2.T)
    norm = np.linalg.norm(m, axis=1)
    norm[norm == 0] = 1.0
    return m / norm[:, None], norm


def normal_derivatives(topo: Topology, n: np.ndarray, length: np.ndarray, X: np.ndarray, modes: np.ndarray,
                       k: int, rows: np.ndarray) -> np.ndarray:
    """dn/dc (3,k,R) (component-major) of the unit vertex normals ``n`` (R,3) (sum lengths
    ``length`` (R,)) of the vertices ``rows`` (R,) of the shape ``X`` (N,3) = mean + c . modes[:k].

    The face normal m_f = e1 x e2 (e1 = X1 - X0, e2 = X2 - X0) has dm_f/dc_i = d1_i x e2 + e1 x d2_i
    (d1_i, d2_i: mode i's edges, ``Topology.mode_edges``); the vertex sums m = sum_f m_f and
    dn = (dm - n (n . dm)) / |m|. O(k M) per call (M triangles); dm in float32 (the
    derivative table is float32; 3x faster than float64 at 40 modes on the 18k-triangle face)."""
    d1, d2 = topo.mode_edges(modes)                                     # (3,K,M)
    P = np.take(np.ascontiguousarray(X.T, dtype=np.float32), topo.corners, axis=1)   # (3 xyz, 3 corners, M)
    e1, e2 = (P[:, 1] - P[:, 0])[:, None], (P[:, 2] - P[:, 0])[:, None]  # (3,1,M)
    a, b = d1[:, :k], d2[:, :k]                                         # (3,k,M)
    dmf = np.empty((3, k, a.shape[-1]), np.float32)                     # dm_f/dc (3,k,M)
    tmp = np.empty(a.shape[1:], np.float32)
    for c in range(3):                                                  # a x e2 + e1 x b, in place
        c1, c2, o = (c + 1) % 3, (c + 2) % 3, dmf[c]
        np.multiply(a[c1], e2[c2], out=o)
        o -= np.multiply(a[c2], e2[c1], out=tmp)
        o += np.multiply(e1[c1], b[c2], out=tmp)
        o -= np.multiply(e1[c2], b[c1], out=tmp)
    dm = (dmf.reshape(3 * k, -1) @ topo.incidence32_t).reshape(3, k, -1)[:, :, rows]   # (3,k,R)
    nT = n.T[:, None]                                                 # (3,1,R)
    along = nT[0] * dm[0] + nT[1] * dm[1] + nT[2] * dm[2]
    return (dm - nT * along) / length


def project(Y: np.ndarray, camera: Camera):
    """Camera-frame points (N,3) -> pixel coordinates (N,2) and depth (N,)."""
    z = Y[:, 2]
    if camera.is_weak:
        q = np.stack([camera.fx * Y[:, 0] + camera.cx, camera.fy * Y[:, 1] + camera.cy], axis=1)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.stack([camera.fx * Y[:, 0] / z + camera.cx, camera.fy * Y[:, 1] / z + camera.cy], axis=1)
    return q, z


def vertex_valid(q: np.ndarray, z: np.ndarray, camera: Camera) -> np.ndarray:
    """Vertices the rasterizer accepts: finite, inside the guard band, in front (pinhole)."""
    ok = np.isfinite(q).all(axis=1) & np.isfinite(z) & (np.abs(q) < GUARD_PX).all(axis=1)
    if not camera.is_weak:
        ok &= z > NEAR_MM
    return ok


@dataclass
class VertexData:
    """Per-vertex state in the camera frame for one parameter set.

    Y (N,3) mm, q (N,2) px, z (N,), normals (N,3) unit, camera (with the pose's focal
    length); X (N,3) the blended shape (model frame, mm) and normal_len (N,) the lengths of
    the normal sums (for ``vertex_derivatives``). ``deriv`` (N,8,GP) float32 when asked:
    ``vertex_derivatives`` of all vertices.
    """

    Y: np.ndarray
    q: np.ndarray
    z: np.ndarray
    normals: np.ndarray
    camera: Camera
    X: np.ndarray
    normal_len: np.ndarray
    deriv: np.ndarray | None = None


def vertex_data(model, topo: Topology, params: Params, camera: Camera, derivatives: bool = False) -> VertexData:
    """Shape blend, pose, projection and normals (and, if asked, the derivative table) of the model."""
    k = params.shape.size
    X = model.mean + np.tensordot(params.shape, model.shape_modes[:k], axes=1) if k else model.mean
    R, _ = euler(params.pose[:3])
    RF = R @ F_AXES
    Y = X @ RF.T + params.pose[3:6]
    cam = camera.with_focal(params.pose[6])
    q, z = project(Y, cam)
    n_model, length = vertex_normals(topo, X)
    vd = VertexData(Y, q, z, n_model @ RF.T, cam, X, length)
    if derivatives:
        vd.deriv = vertex_derivatives(model, topo, params, vd, np.arange(Y.shape[0]))
    return vd


def vertex_derivatives(model, topo: Topology, params: Params, vd: VertexData, rows: np.ndarray) -> np.ndarray:
    """Derivative table (R,8,GP) float32 of the vertices ``rows`` (R,) (the Jacobian kernel's
    layout): for each geometric parameter (G = 7 pose, then K shape) the derivatives
    [dY (3), dq (2), dn (3)] (computed in float64), zero-padded to GP = G rounded up to 16
    (the kernel takes 16 parameters per vector), or to 8 when G <= 8 (the pose alone: 8 per vector)."""
    k, nv, G = params.shape.size, rows.size, 7 + params.shape.size
    R, dR = euler(params.pose[:3])
    RF = R @ F_AXES
    cam, X, Y, q, z = vd.camera, vd.X[rows], vd.Y[rows], vd.q[rows], vd.z[rows]
    n_model = vd.normals[rows] @ RF                                   # RF orthogonal
    # parameter-major float64 work arrays (3 xyz, G, R): contiguous rows of R per parameter
    dY, dn = np.zeros((3, G, nv)), np.zeros((3, G, nv))
    dRF = (dR @ F_AXES).reshape(9, 3)                                 # rows (j, c) of dRF/dr_j
    dY[:, :3] = (dRF @ X.T).reshape(3, 3, nv).transpose(1, 0, 2)
    dn[:, :3] = (dRF @ n_model.T).reshape(3, 3, nv).transpose(1, 0, 2)
    for c in range(3):
        dY[c, 3 + c] = 1.0
    if k:
        modes = model.shape_modes[:k, rows]                           # (k,R,3)
        dY[:, 7:] = (RF @ modes.transpose(2, 0, 1).reshape(3, -1)).reshape(3, k, nv)
        dn_model = normal_derivatives(topo, n_model, vd.normal_len[rows], vd.X, model.shape_modes, k, rows)
        dn[:, 7:] = (RF @ dn_model.reshape(3, -1)).reshape(3, k, nv)
    if cam.is_weak:
        dqx, dqy = cam.fx * dY[0], cam.fy * dY[1]
        dqx[6] = Y[:, 0]
        dqy[6] = Y[:, 1] * cam.fy / cam.fx
    else:
        iz = 1.0 / z
        dz = dY[2] * iz
        dqx = cam.fx * iz * (dY[0] - Y[:, 0] * dz)
        dqy = cam.fy * iz * (dY[1] - Y[:, 1] * dz)
        dqx[6] = (q[:, 0] - cam.cx) / cam.fx
        dqy[6] = (q[:, 1] - cam.cy) / cam.fx
    D = np.zeros((nv, 8, 8 if G <= 8 else -(-G // 16) * 16), np.float32)
    for e, plane in enumerate((dY[0], dY[1], dY[2], dqx, dqy, dn[0], dn[1], dn[2])):
        D[:, e, :G] = plane.T
    return D


def snap(q: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N,2) -> fixed point int32 (1/256 px) for the exact coverage test."""
    qs = np.where(np.isfinite(q), q, 0.0)
    return np.round(np.clip(qs, -GUARD_PX, GUARD_PX) * (1 << SUBPIXEL_BITS)).astype(np.int32)


def bin_triangles(qfix: np.ndarray, valid: np.ndarray, triangles: np.ndarray, width: int, height: int,
                  keep: np.ndarray | None = None):
    """Per-tile triangle lists (TILE x TILE pixel tiles, row-major).

    A triangle enters every tile its pixel-centre bounding box touches; triangles with an
    invalid vertex, off screen or not in ``keep`` (M,) bool (when given) are left out (zero-area
    ones stay in: their edge functions cover nothing, see kernels/raster.cl). Lists keep
    increasing triangle order (the rasterizer's result does not depend on it).
    Returns (tile_start (ntiles+1) int32, tile_tris int32, (tiles_x, tiles_y)).
    """
    tx, ty = -(-width // TILE), -(-height // TILE)
    # component-major copies: 1-D gathers are several times faster in NumPy than (M,3,2) ones
    t = np.ascontiguousarray(np.asarray(triangles, dtype=np.intp).T)          # (3,M)
    ok = valid[t[0]] & valid[t[1]] & valid[t[2]]
    if keep is not None:
        ok &= keep
    half = 1 << (SUBPIXEL_BITS - 1)
    box = []                                                        # pixel columns, then rows
    for c, size in ((0, width), (1, height)):
        corners = np.take(np.ascontiguousarray(qfix[:, c]), t)      # (3,M) int32, |.| <= 2^22
        # first / last pixel centre in the box: ceil / floor((x - half) / 2^bits), as shifts
        box.append((np.maximum(-((half - corners.min(axis=0)) >> SUBPIXEL_BITS), 0),
                    np.minimum((corners.max(axis=0) - half) >> SUBPIXEL_BITS, size - 1)))
    (jmin, jmax), (imin, imax) = box
    ok &= (jmin <= jmax) & (imin <= imax)
    ids = np.flatnonzero(ok)
    x0, y0 = jmin[ids] // TILE, imin[ids] // TILE
    nx = jmax[ids] // TILE - x0 + 1
    count = nx * (imax[ids] // TILE - y0 + 1)
    rep = np.repeat(np.arange(ids.size), count)
    local = np.arange(rep.size, dtype=np.int32) - np.repeat((np.cumsum(count) - count).astype(np.int32), count)
    row, col = np.divmod(local, nx[rep])
    tile = (y0 * tx + x0)[rep] + row * tx + col
    # stable sort keeps increasing triangle order per tile (radix sort for 16-bit keys)
    order = np.argsort(tile.astype(np.uint16) if tx * ty < 65536 else tile, kind="stable")
    tile_tris = ids[rep[order]].astype(np.int32)
    start = np.zeros(tx * ty + 1, np.int32)
    np.cumsum(np.bincount(tile, minlength=tx * ty), out=start[1:])
    return start, tile_tris, (tx, ty)


def facing(Y: np.ndarray, triangles: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Triangles (M,) bool whose outward face normal (winding order) points towards L.

    Only these cast self-shadows: along a ray towards the light, the first surface of a
    consistently oriented face mesh is one that faces the light, so the shadow map skips
    the others (about half the triangles)."""
    return face_cross(Y, triangles) @ L > 0


def shadow_frame(L: np.ndarray, Y: np.ndarray, size: int):
    """Orthographic light view for the shadow map.

    Returns (M (3,3) rows e1, e2, -L: camera frame -> light frame; offset (3,) so that
    light-frame points are ``Y @ M.T + offset`` with depth > 0; a weak Camera of
    ``size`` x ``size`` that fits the points with a 2-texel margin).
    """
    zl = -L / np.linalg.norm(L)
    up = np.array([0.0, 1.0, 0.0]) if abs(zl[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(up, zl)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(zl, e1)
    M = np.stack([e1, e2, zl])
    P = Y @ M.T
    lo, hi = P.min(axis=0), P.max(axis=0)
    extent = max(hi[0] - lo[0], hi[1] - lo[1], 1e-6)
    scale = (size - 4) / extent
    centre = (lo + hi) / 2
    offset = np.array([0.0, 0.0, 1.0 - lo[2]])
    cam = Camera.weak(size, size, scale, size / 2 - scale * centre[0], size / 2 - scale * centre[1])
    return M, offset, cam
