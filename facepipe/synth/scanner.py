"""A virtual triangulation (laser-stripe) range scanner, in the manner of a Minolta Vivid 900.

The camera sees a range image; the laser projector sits ``baseline`` away, so a surface
point is measured only where both the camera and the projector see it (shadows under the
nose and chin), and not where either sees it at a grazing angle. Dark surfaces (brows,
iris, hair) reflect too little light and drop out, as do random blobs; the depth carries
Gaussian noise along the viewing ray, a few small clusters are gross outliers, and the
range image is triangulated on its pixel grid, joining neighbours whose 3D distance is
small, which fuses surfaces that touch (closed lips). All lengths in mm, camera frame
with OpenCV axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import ndimage

from facepipe.geom.triangles import face_normals
from facepipe.render import Camera, depth_and_ids

PROJECTOR_ZOOM = 0.7     # the projector's focal length relative to the camera's (wider field)


@dataclass(frozen=True)
class ScannerConfig:
    """Scanner settings. Image ``width``×``height`` px with focal length ``focal`` px."""

    width: int = 640
    height: int = 480
    focal: float = 700.0            # px; at 700 mm range a pixel spans 1 mm
    baseline: tuple[float, float, float] = (40.0, -130.0, 0.0)   # projector offset from camera, mm (up and right)
    min_cos: float = 0.22           # drop points seen at grazing angles (cos of incidence)
    shadow_tol: float = 2.0         # mm: projector-visibility depth tolerance
    dark_level: float = 0.16        # albedo luminance below which the return is too weak
    blob_fraction: float = 0.012    # fraction of the image covered by random dropout blobs
    noise_mm: tuple[float, float] = (0.1, 0.3)   # per-scan depth noise sigma range
    n_outliers: int = 12            # clusters of gross outliers
    outlier_mm: tuple[float, float] = (8.0, 60.0)
    edge_px: float = 4.0            # join neighbours closer than edge_px pixel footprints (3D)
    near: float = 300.0
    far: float = 1100.0

    def camera(self) -> Camera:
        return Camera(self.width, self.height, self.focal, self.focal, self.width / 2, self.height / 2)

    def scaled(self, factor: float) -> "ScannerConfig":
        """The same scanner with the image scaled by ``factor`` (for small tests)."""
        from dataclasses import replace
        return replace(self, width=int(round(self.width * factor)), height=int(round(self.height * factor)),
                       focal=self.focal * factor)


@dataclass(frozen=True)
class RangeScan:
    """A triangulated range scan in the camera frame.

    vertices (V,3) float64 mm; faces (F,3) int32; tri_id (V,) int32 (triangle of the
    scanned mesh each vertex was measured on); bary (V,3) float32 on it; outlier (V,) bool;
    pixel (V,2) int32 (row, col); noise_sigma mm.
    """

    vertices: np.ndarray
    faces: np.ndarray
    tri_id: np.ndarray
    bary: np.ndarray
    outlier: np.ndarray
    pixel: np.ndarray
    noise_sigma: float


def _blobs(shape: tuple[int, int], fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Boolean mask of smooth random blobs covering about ``fraction`` of the image."""
    noise = ndimage.gaussian_filter(rng.standard_normal(shape), sigma=max(shape) / 80)
    return noise > np.quantile(noise, 1.0 - fraction)


def scan(vertices_cam: np.ndarray, faces: np.ndarray, albedo_luminance: Callable[[np.ndarray, np.ndarray], np.ndarray],
         cfg: ScannerConfig, rng: np.random.Generator) -> RangeScan:
    """Scan a mesh (vertices (N,3) mm camera frame, faces (M,3)).

    ``albedo_luminance(tri_id (P,), bary (P,3)) -> (P,)`` gives the surface's reflectance in
    [0,1] at the hit points (for dark-surface dropout).
    """
    cam = cfg.camera()
    H, W = cam.height, cam.width
    hit = depth_and_ids(vertices_cam, faces, cam)
    valid = (hit.tri_id >= 0) & (hit.depth > cfg.near) & (hit.depth < cfg.far)
    ii, jj = np.nonzero(valid)
    tri = hit.tri_id[ii, jj]
    bary = hit.bary[ii, jj].astype(np.float64)
    P = np.einsum("pk,pkd->pd", bary, vertices_cam[faces[tri]])
    fn = face_normals(vertices_cam, faces)[tri]
    view = P / np.linalg.norm(P, axis=1, keepdims=True)
    cos_cam = -(fn * view).sum(1)
    # the projector: a second pinhole at `baseline`; the point must be the first surface it lights
    base = np.asarray(cfg.baseline)
    pcam = Camera(W, H, cam.fx * PROJECTOR_ZOOM, cam.fy * PROJECTOR_ZOOM, cam.cx, cam.cy)   # lights the whole view
    proj = depth_and_ids(vertices_cam - base, faces, pcam)
    Q = P - base
    qu = np.floor(pcam.fx * Q[:, 0] / Q[:, 2] + pcam.cx).astype(np.int64)
    qv = np.floor(pcam.fy * Q[:, 1] / Q[:, 2] + pcam.cy).astype(np.int64)
    inside = (qu >= 0) & (qu < W) & (qv >= 0) & (qv < H)
    qdir = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    cos_proj = -(fn * qdir).sum(1)
    # depth tolerance: the set value plus the depth change across a projector pixel on a slope
    tol = cfg.shadow_tol + Q[:, 2] / pcam.fx * np.sqrt(1 - np.clip(cos_proj, 0.2, 1) ** 2) / np.clip(cos_proj, 0.2, 1)
    lit = np.zeros(len(P), bool)
    lit[inside] = Q[inside, 2] <= proj.depth[qv[inside], qu[inside]] + tol[inside]
    # weak returns: grazing to camera or laser, dark reflectance (probabilistic near the thresholds)
    lum = albedo_luminance(tri, bary)
    u = rng.random(len(P))
    keep = lit & (np.minimum(cos_cam, cos_proj) > cfg.min_cos * (0.7 + 0.6 * u))
    keep &= lum > cfg.dark_level * (0.6 + 0.8 * rng.random(len(P)))
    keep &= ~_blobs((H, W), cfg.blob_fraction, rng)[ii, jj]
    ii, jj, tri, bary, P = ii[keep], jj[keep], tri[keep], bary[keep], P[keep]
    # depth noise along the ray, then a few clusters of gross outliers
    sigma = float(rng.uniform(*cfg.noise_mm))
    rng_dist = np.linalg.norm(P, axis=1)
    dist = rng_dist + rng.normal(0.0, sigma, len(P))
    outlier = np.zeros(len(P), bool)
    grid = np.full((H, W), -1, np.int64)
    grid[ii, jj] = np.arange(len(P))
    for _ in range(cfg.n_outliers):
        c = rng.integers(len(P))
        r = int(rng.integers(1, 3))
        di, dj = np.mgrid[-r: r + 1, -r: r + 1]
        disc = di ** 2 + dj ** 2 <= r * r + r          # a small round cluster of pixels
        pi, pj = np.clip(ii[c] + di[disc], 0, H - 1), np.clip(jj[c] + dj[disc], 0, W - 1)
        sel = grid[pi, pj]
        sel = np.unique(sel[sel >= 0])
        shift = rng.uniform(*cfg.outlier_mm) * rng.choice([-1.0, 1.0])
        dist[sel] += shift + rng.normal(0.0, 0.5, len(sel))
        outlier[sel] = True
    P = P / rng_dist[:, None] * dist[:, None]
    # triangulate on the pixel grid: two triangles per 2x2 block, edges shorter than edge_px footprints
    a, b, c, d = grid[:-1, :-1], grid[:-1, 1:], grid[1:, :-1], grid[1:, 1:]
    cand = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    cand = cand[(cand >= 0).all(1)]
    e = np.stack([np.linalg.norm(P[cand[:, k]] - P[cand[:, (k + 1) % 3]], axis=1) for k in range(3)], 1)
    footprint = P[cand, 2].max(1) / cam.fx
    faces = cand[e.max(1) < cfg.edge_px * footprint]
    used = np.unique(faces)
    remap = np.full(len(P), -1, np.int64)
    remap[used] = np.arange(len(used))
    return RangeScan(vertices=P[used], faces=remap[faces].astype(np.int32), tri_id=tri[used].astype(np.int32),
                     bary=bary[used].astype(np.float32), outlier=outlier[used],
                     pixel=np.stack([ii[used], jj[used]], 1).astype(np.int32), noise_sigma=sigma)
