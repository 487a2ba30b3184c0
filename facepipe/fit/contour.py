"""Contour jaw landmarks ("landmark marching", Zhu et al., CVPR 2015, HPEN).

iBUG-68 annotators place the jaw points 0-16 on the face's visible outline (its occluding
contour), not on fixed points of the skin: on a face turned away from the camera the far
side's jaw points lie on the cheek's silhouette, well inside the fixed jaw vertices (which
are hidden behind it). A model whose jaw landmarks are fixed mesh vertices is then wrong
by the width of the turned-away cheek.

Marching: for each jaw landmark k in ``MARCH`` (0-6 and 10-16; the chin 7-9 stays fixed)
a fixed set of candidate vertices is chosen once from the model's mean mesh: the vertices
within ``half_height`` mm of the landmark's height (model frame: x lateral, y up, z out of
the face) that lie between the landmark and the face's midline (``inner`` x |x_k| <= s x <=
s x_k, s the landmark's side) and not behind it (z >= z_k - ``behind`` mm), plus the
landmark's own position. At a pose the landmark is the candidate whose projection lies
farthest outwards along the image direction of the model's lateral axis on that side.
On the side turned away that is the point of the line on the occluding contour (the
silhouette of the cheek); on the side turned towards the camera, or frontal, no
candidate lies outside the landmark itself, so it stays the fixed vertex (to within the
perspective of a candidate nearer the camera, well under a millimetre).

Candidates move with the shape coefficients (their mean and modes are the mesh's), so a
marched landmark is a linear function of the shape for a fixed choice; the choice is
re-made at each evaluation (the landmark term's Jacobian is that of the chosen vertex).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facepipe.render.geometry import F_AXES, euler

MARCH = tuple(range(0, 7)) + tuple(range(10, 17))


@dataclass
class JawContour:
    """Candidate lines of the marched jaw landmarks.

    landmark (J,) iBUG indices; start (J+1,) offsets into the candidate arrays (line j is
    start[j]:start[j+1], its first entry the fixed landmark); mean (M,3) mm model frame;
    modes (K,M,3) mm per unit shape coefficient; side (J,) +1/-1 (sign of the landmark's x)."""

    landmark: np.ndarray
    start: np.ndarray
    mean: np.ndarray
    modes: np.ndarray
    side: np.ndarray

    @property
    def sizes(self) -> np.ndarray:
        return np.diff(self.start)


def build_contour(vertices: np.ndarray, vertex_modes: np.ndarray, landmarks_mean: np.ndarray,
                  landmarks_modes: np.ndarray, half_height: float = 2.0, inner: float = 0.3,
                  behind: float = 1.0, min_candidates: int = 8) -> JawContour:
    """The candidate lines (see module docstring) from the mean mesh ``vertices`` (N,3) mm,
    its shape modes (K,N,3) and the 68 fixed landmarks (68,3) / (K,68,3). A line with fewer
    than ``min_candidates`` vertices in its band widens the band (up to 4x ``half_height``)."""
    V = np.asarray(vertices, np.float64)
    Vm = np.asarray(vertex_modes, np.float64)
    starts, means, modes, sides, lms = [0], [], [], [], []
    for k in MARCH:
        x0 = landmarks_mean[k]
        s = 1.0 if x0[0] >= 0 else -1.0
        lateral = s * V[:, 0]
        base = (lateral >= inner * abs(x0[0])) & (lateral <= abs(x0[0])) & (V[:, 2] >= x0[2] - behind)
        h = half_height
        sel = base & (np.abs(V[:, 1] - x0[1]) <= h)
        while sel.sum() < min_candidates and h < 4 * half_height:
            h *= 1.5
            sel = base & (np.abs(V[:, 1] - x0[1]) <= h)
        idx = np.flatnonzero(sel)
        means.append(np.vstack([x0[None], V[idx]]))
        modes.append(np.concatenate([landmarks_modes[:, k:k + 1], Vm[:, idx]], axis=1))
        starts.append(starts[-1] + idx.size + 1)
        sides.append(s)
        lms.append(k)
    return JawContour(np.array(lms), np.array(starts), np.concatenate(means), np.concatenate(modes, axis=1),
                      np.array(sides))


def march(contour: JawContour, pose: np.ndarray, shape: np.ndarray, weak: bool = False) -> np.ndarray:
    """The chosen candidate of each marched landmark at ``pose`` (7,) (rx, ry, rz, tx, ty, tz
    mm, f) and ``shape`` (k,): (J,) indices into ``contour.mean`` (see module docstring).
    ``weak``: weak-perspective camera (image = the camera frame's x, y)."""
    c = np.asarray(shape, np.float64)
    P = contour.mean + np.tensordot(c, contour.modes[:c.size], axes=1)
    R = euler(np.asarray(pose[:3], np.float64))[0] @ F_AXES
    Y = P @ R.T + np.asarray(pose[3:6], np.float64)
    uv = Y[:, :2] if weak else Y[:, :2] / Y[:, 2:3]
    out = np.empty(contour.landmark.size, np.int64)
    for j in range(contour.landmark.size):
        a, b = contour.start[j], contour.start[j + 1]
        y0 = Y[a]
        y1 = y0 + R @ np.array([contour.side[j] * 10.0, 0.0, 0.0])       # 10 mm outwards on the side
        d = (y1[:2] - y0[:2]) if weak else (y1[:2] / y1[2] - y0[:2] / y0[2])
        d /= max(np.linalg.norm(d), 1e-12)
        score = uv[a:b] @ d
        best = int(np.argmax(score))
        # ties (within 1e-9 of the normalised image plane) keep the fixed landmark
        out[j] = a + best if score[best] > score[0] + 1e-9 else a
    return out


def landmark_basis(fm, pose: np.ndarray, shape: np.ndarray, idx: np.ndarray, weak: bool = False):
    """The landmarks ``idx`` (n,) of ``fm`` at ``pose``/``shape`` as a linear model: (mean
    (n,3) mm, modes (k,n,3)), k = shape.size: the fixed landmarks, with the marched jaw
    points (``fm.contour``, when set) replaced by their chosen candidates."""
    idx = np.asarray(idx, np.int64)
    k = np.asarray(shape).size
    mean = fm.landmarks_mean[idx].copy()
    modes = fm.landmarks_modes[:k, idx].copy()
    ct = getattr(fm, "contour", None)
    if ct is None:
        return mean, modes
    where = {int(l): j for j, l in enumerate(ct.landmark)}
    rows = [(n, where[int(i)]) for n, i in enumerate(idx) if int(i) in where]
    if not rows:
        return mean, modes
    chosen = march(ct, pose, shape, weak)
    for n, j in rows:
        mean[n] = ct.mean[chosen[j]]
        modes[:, n] = ct.modes[:k, chosen[j]]
    return mean, modes
