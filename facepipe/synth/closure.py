"""Close the ICT model's openings the way a scanner sees a face.

The ICT topology has open eyelids and a mouth opening between the lips. A scanner sees
eyeballs and, between the lips, either nothing (lips touch: one fused surface) or the
mouth interior (teeth, tongue). :class:`Closure` adds that geometry to any deformed ICT
shape with a fixed topology: an eyeball-like spherical cap in each eye opening, and a
sheet across the mouth opening that is flat where the lips touch and recessed into the
mouth in proportion to how far they are apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np

from facepipe.geom.triangles import orient_towards
from facepipe.io.ict import IctModel

KIND_MODEL, KIND_EYE, KIND_MOUTH = 0, 1, 2
EYE_RADIUS_MM = 12.0
EYE_RINGS = 5
MOUTH_COLUMNS = 40
MOUTH_ROWS = 8
MOUTH_DEPTH_PER_GAP = 0.8       # recess depth (mm) per mm of lip gap
MOUTH_MAX_DEPTH_MM = 28.0


@dataclass(frozen=True)
class ClosedMesh:
    """A deformed ICT shape with eye caps and mouth sheet.

    vertices (N+E,3) float64 mm: the first N are the model's; faces (M+T,3) int32: the
    first M are the model's; tri_kind (M+T,) uint8: KIND_MODEL / KIND_EYE / KIND_MOUTH;
    local_uv (N+E,2) float32: a cap-local coordinate for colouring the added surfaces (eye
    caps and their rims: offset from the cap centre in units of the opening radius; mouth
    sheet: (column, row) in [0,1]; 0 elsewhere).
    """

    vertices: np.ndarray
    faces: np.ndarray
    tri_kind: np.ndarray
    local_uv: np.ndarray


def _loops(model: IctModel) -> tuple[list[np.ndarray], np.ndarray]:
    """The two eye-opening loops and the mouth-opening loop (vertex indices), found by landmarks."""
    v = model.neutral
    lm = v[model.landmarks68]
    targets = {"eye_r": lm[36:42].mean(0), "eye_l": lm[42:48].mean(0), "mouth": lm[60:68].mean(0)}
    loops = [np.asarray(L) for L in igl.boundary_loop_all(model.faces)]
    found = {}
    for key, c in targets.items():
        d = [np.linalg.norm(v[L].mean(0) - c) for L in loops]
        found[key] = loops[int(np.argmin(d))]
    return [found["eye_r"], found["eye_l"]], found["mouth"]


class Closure:
    """Fixed-topology eye caps and mouth sheet for one :class:`IctModel`; ``close(v)`` per shape."""

    def __init__(self, model: IctModel):
        self.model = model
        self.n = model.n_vertices
        self.eye_loops, mouth = _loops(model)
        v = model.neutral
        # split the mouth loop at its corners (extreme x) into upper and lower lip edges
        i0, i1 = int(np.argmin(v[mouth, 0])), int(np.argmax(v[mouth, 0]))
        roll = np.roll(mouth, -i0)
        k1 = (i1 - i0) % len(mouth)
        a, b = roll[: k1 + 1], np.concatenate([roll[k1:], roll[:1]])[::-1]
        upper, lower = (a, b) if v[a, 1].mean() > v[b, 1].mean() else (b, a)
        self.mouth_upper, self.mouth_lower = upper, lower
        s = np.linspace(0.0, 1.0, MOUTH_COLUMNS)
        self._up_w = self._resample(v[upper], s)
        self._lo_w = self._resample(v[lower], s)
        self._build_topology()

    @staticmethod
    def _resample(poly: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment index and weight of arc-length fractions ``s`` along polyline ``poly`` (P,3)."""
        seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
        j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(poly) - 2)
        w = np.clip((s - cum[j]) / np.maximum(cum[j + 1] - cum[j], 1e-12), 0.0, 1.0)
        return j, w

    def _build_topology(self) -> None:
        n = self.n
        tris, kinds = [], []
        nxt = n
        self._eye_ranges = []
        for loop in self.eye_loops:
            L = len(loop)
            rings = [loop]                     # ring 0: the loop itself
            for _ in range(1, EYE_RINGS):
                rings.append(np.arange(nxt, nxt + L)); nxt += L
            apex = nxt; nxt += 1
            self._eye_ranges.append((rings[1][0], apex + 1))
            for r in range(EYE_RINGS - 1):
                a, b = rings[r], rings[r + 1]
                for i in range(L):
                    j = (i + 1) % L
                    tris += [(a[i], a[j], b[j]), (a[i], b[j], b[i])]
            last = rings[-1]
            tris += [(last[i], last[(i + 1) % L], apex) for i in range(L)]
            kinds += [KIND_EYE] * (2 * L * (EYE_RINGS - 1) + L)
        self._n_eye_tris = len(tris)
        C, R = MOUTH_COLUMNS, MOUTH_ROWS
        base = nxt
        grid = base + np.arange((R + 1) * C).reshape(R + 1, C)
        nxt += (R + 1) * C
        self._mouth_range = (base, nxt)
        for r in range(R):
            for c in range(C - 1):
                tris += [(grid[r, c], grid[r, c + 1], grid[r + 1, c + 1]), (grid[r, c], grid[r + 1, c + 1], grid[r + 1, c])]
        kinds += [KIND_MOUTH] * (2 * R * (C - 1))
        self.n_extra = nxt - n
        self._tris = np.array(tris, np.int32)
        self._kinds = np.concatenate([np.zeros(len(self.model.faces), np.uint8), np.array(kinds, np.uint8)])
        self._oriented = None

    def close(self, v: np.ndarray) -> ClosedMesh:
        """Add eye caps and the mouth sheet to a deformed ICT shape ``v`` (N,3) mm (model frame)."""
        fwd = np.array([0.0, 0.0, 1.0])
        extra = np.empty((self.n_extra, 3))
        local_uv = np.zeros((self.n + self.n_extra, 2), np.float32)
        for loop, (lo, hi) in zip(self.eye_loops, self._eye_ranges):
            P = v[loop]
            c = P.mean(0)
            radial = np.linalg.norm((P - c) - np.outer((P - c) @ fwd, fwd), axis=1).mean()
            r = max(EYE_RADIUS_MM, radial * 1.05)
            centre = c - fwd * np.sqrt(r * r - radial * radial)
            pts = []
            for k in range(1, EYE_RINGS + 1):
                t = k / EYE_RINGS
                q = (1 - t) * P + t * c if k < EYE_RINGS else c[None]
                on_sphere = centre + r * (q - centre) / np.linalg.norm(q - centre, axis=1, keepdims=True)
                blend = np.sin(0.5 * np.pi * t)
                pts.append(q + blend * (on_sphere - q))
            extra[lo - self.n: hi - self.n] = np.concatenate(pts)
            local_uv[lo:hi] = (extra[lo - self.n: hi - self.n] - c)[:, :2] / max(radial, 1e-6)
            local_uv[loop] = (P - c)[:, :2] / max(radial, 1e-6)
        (ju, wu), (jl, wl) = self._up_w, self._lo_w
        pu, pl = v[self.mouth_upper], v[self.mouth_lower]
        U = pu[ju] * (1 - wu)[:, None] + pu[ju + 1] * wu[:, None]
        Lw = pl[jl] * (1 - wl)[:, None] + pl[jl + 1] * wl[:, None]
        gap = np.linalg.norm(U - Lw, axis=1)
        depth = np.minimum(MOUTH_DEPTH_PER_GAP * gap, MOUTH_MAX_DEPTH_MM)
        t = np.linspace(0.0, 1.0, MOUTH_ROWS + 1)[:, None, None]
        sheet = (1 - t) * U[None] + t * Lw[None] - fwd * (depth[None, :, None] * np.sin(np.pi * t))
        lo, hi = self._mouth_range
        extra[lo - self.n: hi - self.n] = sheet.reshape(-1, 3)
        cc, rr = np.meshgrid(np.linspace(0, 1, MOUTH_COLUMNS), np.linspace(0, 1, MOUTH_ROWS + 1))
        local_uv[lo:hi] = np.stack([cc.ravel(), rr.ravel()], 1)
        verts = np.concatenate([v, extra])
        if self._oriented is None:   # orient once, on the first shape (topology is fixed)
            self._oriented = orient_towards(verts, self._tris, fwd)
        tris = np.concatenate([self.model.faces, self._oriented])
        return ClosedMesh(verts, tris, self._kinds, local_uv)
