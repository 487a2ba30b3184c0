"""Model-based re-registration (paper §3.1 step 3, with the registration's dense refinement).

The registration (:mod:`facepipe.register`) deforms the *neutral* prototype onto every scan
as-rigidly-as-possible: on an extreme expression the ARAP energy's minimum is not at the
scan's true correspondence (the neutral rest shape makes the surface slide tangentially).
Here the PDM supplies a better rest shape per scan:

1. **PDM** of the current shapes (the iterated PDM's result): trusted placements
   (:func:`facepipe.pdm.iterate.placement_trusted`), untrusted ones from the prototype bent to
   meet them, generalised Procrustes, EM-PCA, and per scan the model of the *other* scans
   (:func:`facepipe.pdm.iterate.leave_out_models`), so a scan's rest shape is predicted, not
   copied from its own registration.
2. **Fit to the surface** (:func:`fit_to_surface`): rigid pose and coefficients b of that
   model fitted to the scan's surface itself (not to its registration): point-to-plane
   closest points both ways (model vertices to the scan, scan samples to the model's surface),
   the scan's landmarks as soft point constraints, Tukey weights, a Gaussian prior on b/√λ.
3. **Re-register** (:func:`facepipe.register.register`) with that fit as the ARAP rest shape and
   as the refinement's start, the registration's own parameters otherwise.

The stage (:mod:`facepipe.stages.pdm`) then runs the iterated PDM again with the data term
``(1 − mix)·x_reg + mix·x_model`` (the registration's placement and the model-based one,
per vertex). Lengths in mm.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import igl
import numpy as np
import scipy.sparse as sp

from facepipe.errors import InputError
from facepipe.geom.topology import graph_laplacian
from facepipe.pdm.iterate import PDMParams, Scan, _em_pca, _vertex_area, extend_residual, fit_to_shape, \
    leave_out_models, placement_trusted
from facepipe.pdm.pca import PCAModel
from facepipe.pdm.procrustes import fit_similarity, generalized_procrustes


@dataclass
class SurfaceFitParams:
    """prior: mm² (noise variance per coordinate) of the Gaussian prior on b/√λ;
    landmark_weight: of each landmark against a data vertex of mean area (weight 1);
    symmetric_weight: of the scan-to-model term; point_weight: the point-to-point share ε of
    both closest-point terms; rounds: alternations of (b, pose); max_angle_deg: normal
    compatibility; robust: Tukey cut-off × 1.4826 × the median distance, at least
    ``min_cut_mm``; samples: scan vertices used by the scan-to-model term."""

    prior: float = 1.0
    landmark_weight: float = 20.0
    symmetric_weight: float = 1.0
    point_weight: float = 0.1
    rounds: int = 12
    max_angle_deg: float = 60.0
    robust: float = 4.0
    min_cut_mm: float = 3.0
    samples: int = 2000


class FitScan:
    """A scan surface prepared for :func:`fit_to_surface`: ``side`` a
    :class:`facepipe.register.registration.ScanSide` (surface queries, normals, boundary),
    ``samples`` scan vertices (evenly spread over the vertex list) with their normals and
    Voronoi areas (mm²), each standing for the area of the vertices between samples."""

    def __init__(self, side, samples: int):
        from facepipe.register.refine import vertex_normals

        V, F = side.V, side.F
        area = sp.csr_matrix(igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)).diagonal()
        used = np.zeros(len(V), bool)
        used[F.reshape(-1)] = True
        idx = np.flatnonzero(used)
        keep = idx[:: max(1, len(idx) // max(1, samples))]
        self.side = side
        self.Q = V[keep]
        self.Qn = vertex_normals(V, F)[keep]
        self.Qa = area[keep] * (area[idx].sum() / area[keep].sum())


def fit_to_surface(model: PCAModel, scan: FitScan, faces: np.ndarray, lm_idx: np.ndarray, lm_pos: np.ndarray,
                   x_init: np.ndarray, observed: np.ndarray, p: SurfaceFitParams = SurfaceFitParams()) -> np.ndarray:
    """Rigid pose and coefficients of ``model`` (N vertices, its mean's frame) fitted to the
    scan's surface; returns the fitted shape (N,3) mm in the scan's frame.

    Start: b and pose fitted to ``x_init`` (N,3) over ``observed`` (N,) bool. Then ``p.rounds``
    alternations: b by linear least squares for the fixed pose, of
    Σ_i a_i ρ_i [(n_i·(y_i − c_i))² + ε|y_i − c_i|²] (model vertex y_i, closest scan point c_i,
    its normal n_i, a_i the prototype vertex's Voronoi area over the mean) +
    Σ_k s_k ρ_k [(m_k·(ŷ_k − q_k))² + ε|ŷ_k − q_k|²] (scan sample q_k, normal m_k, area s_k on
    the same scale, ŷ_k its closest point on the model's surface, barycentric in b) +
    μ Σ_l |y_l − L_l|² (landmark vertices ``lm_idx`` (K,) at ``lm_pos`` (K,3)) +
    prior Σ_j b_j²/λ_j; then the rigid pose by weighted Umeyama onto the normal-projected
    closest points and the landmarks. ρ: Tukey weights of the distances; 0 where normals are
    incompatible or a closest point is clamped onto a boundary with the point beyond it.
    """
    from facepipe.geom.surface import SurfaceQuery, beyond_boundary, boundary_opposite, on_surface
    from facepipe.geom.triangles import face_normals
    from facepipe.register.refine import tukey, vertex_normals

    side = scan.side
    F = np.asarray(faces, np.int64)
    N = model.dim // 3
    K = model.n_modes
    if x_init.shape != (N, 3) or observed.shape != (N,):
        raise InputError(None, f"x_init must be ({N}, 3) and observed ({N},), got {x_init.shape}, {observed.shape}",
                         "fit_to_surface")
    Phi = model.basis.reshape(N, 3, K)
    mean = model.mean.reshape(N, 3)
    w0 = observed.astype(np.float64)
    _, b, _, _ = fit_to_shape(model, x_init, observed, rounds=5)
    T = fit_similarity(mean + Phi @ b, x_init, w0)
    area = sp.csr_matrix(igl.massmatrix(mean, F, igl.MASSMATRIX_TYPE_VORONOI)).diagonal()
    pma = float(area.mean())                  # the model mean's mean Voronoi vertex area (mm²): the data terms' unit
    area = area / pma
    opp = boundary_opposite(F)
    cos_max = np.cos(np.radians(p.max_angle_deg))
    eps = p.point_weight
    lm_idx = np.asarray(lm_idx, np.int64)
    lm_pos = np.asarray(lm_pos, np.float64).reshape(-1, 3)
    prior = p.prior * np.diag(1.0 / np.maximum(model.variance, 1e-9)) if K else np.zeros((0, 0))
    for _ in range(p.rounds):
        Ym = mean + Phi @ b
        Y = T.apply(Ym)
        d2, tri, bary = side.query.query(Y)
        C = on_surface(side.V, side.F, tri, bary)
        n = side.face_normals()[tri]
        d = np.sqrt(d2)
        w = area.copy()
        w[(vertex_normals(Y, F) * n).sum(1) < cos_max] = 0.0
        w[beyond_boundary(Y, C, tri, bary, side.boundary_opposite, side.face_normals())] = 0.0
        if not (w > 0).any():
            break
        cut = max(p.robust * 1.4826 * float(np.median(d[w > 0])), p.min_cut_mm)
        w *= tukey(d, cut)
        e2, ptri, pbary = SurfaceQuery(Y, F).query(scan.Q)
        Cq = on_surface(Y, F, ptri, pbary)
        fn = face_normals(Y, F)
        ws = p.symmetric_weight * scan.Qa / pma * tukey(np.sqrt(e2), cut)
        ws[(fn[ptri] * scan.Qn).sum(1) < cos_max] = 0.0
        ws[beyond_boundary(scan.Q, Cq, ptri, pbary, opp, fn)] = 0.0
        # b step, in the model's frame (targets and normals rotated into it; the pose is rigid)
        c_m = T.inverse().apply(C)
        n_m = n @ T.R
        G = np.einsum("na,nak->nk", n_m, Phi)
        A = (G * w[:, None]).T @ G + eps * np.einsum("nak,nal->kl", Phi * w[:, None, None], Phi)
        rhs = G.T @ (w * ((c_m - mean) * n_m).sum(1)) + eps * np.einsum("nak,na->k", Phi * w[:, None, None], c_m - mean)
        corner = F[ptri]
        Pq = np.einsum("qa,qadk->qdk", pbary, Phi[corner])
        mq = np.einsum("qa,qad->qd", pbary, mean[corner])
        q_m = T.inverse().apply(scan.Q)
        qn_m = scan.Qn @ T.R
        Gq = np.einsum("qd,qdk->qk", qn_m, Pq)
        A += (Gq * ws[:, None]).T @ Gq + eps * np.einsum("qak,qal->kl", Pq * ws[:, None, None], Pq)
        rhs += Gq.T @ (ws * ((q_m - mq) * qn_m).sum(1)) + eps * np.einsum("qak,qa->k", Pq * ws[:, None, None], q_m - mq)
        if len(lm_idx):
            Pl = Phi[lm_idx]
            A += p.landmark_weight * np.einsum("lak,lam->km", Pl, Pl)
            rhs += p.landmark_weight * np.einsum("lak,la->k", Pl, T.inverse().apply(lm_pos) - mean[lm_idx])
        b = np.linalg.solve(A + prior, rhs) if K else b
        # pose step: one Gauss-Newton step of the rigid pose on the same energy (b fixed)
        Y = T.apply(mean + Phi @ b)
        T = _pose_step(T, [(Y, C, n, w), (on_surface(Y, F, ptri, pbary), scan.Q, scan.Qn, ws)],
                       Y[lm_idx], lm_pos, p.landmark_weight, eps)
    return T.apply(mean + Phi @ b)


def _pose_step(T, terms, lm_y, lm_pos, lm_weight: float, eps: float):
    """One Gauss-Newton step (small rotation ω about the points' centroid, shift δ) of the rigid
    pose ``T`` (a :class:`~facepipe.pdm.procrustes.Similarity` with s = 1) for
    Σ w [(n·(y' − c))² + ε|y' − c|²] over ``terms`` [(y (P,3), c (P,3), n (P,3), w (P,))] plus
    ``lm_weight`` Σ |y'_l − L_l|² (``lm_y`` (K,3) at ``lm_pos`` (K,3)), y' = y + ω×(y − o) + δ.
    Returns the updated pose."""
    from scipy.spatial.transform import Rotation

    from facepipe.pdm.procrustes import Similarity

    ys = [t[0] for t in terms] + [lm_y]
    ws = [t[3] for t in terms] + [np.full(len(lm_y), lm_weight)]
    o = sum((y * w[:, None]).sum(0) for y, w in zip(ys, ws)) / max(sum(w.sum() for w in ws), 1e-12)
    H, g = np.zeros((6, 6)), np.zeros(6)
    eye = np.eye(3)

    def add(y, c, axes, w):          # rows [ (y − o) × a, a ] · x = a·(c − y) per axis a (P,3), weight w
        J = np.concatenate([np.cross(y - o, axes), axes], 1)
        r = ((c - y) * axes).sum(1)
        nonlocal H, g
        H += (J * w[:, None]).T @ J
        g += J.T @ (w * r)

    for y, c, n, w in terms:
        add(y, c, n, w)
        for k in range(3):
            add(y, c, np.broadcast_to(eye[k], y.shape), eps * w)
    for k in range(3):
        add(lm_y, lm_pos, np.broadcast_to(eye[k], lm_y.shape), np.full(len(lm_y), lm_weight))
    x = np.linalg.lstsq(H + 1e-9 * np.eye(6), g, rcond=None)[0]
    E = Rotation.from_rotvec(x[:3]).as_matrix()
    return Similarity(T.s, E @ T.R, E @ (T.t - o) + o + x[3:])


def held_out_models(shapes: np.ndarray, observed: np.ndarray, scans: list[Scan], faces: np.ndarray,
                    reference: np.ndarray, params: PDMParams) -> tuple[np.ndarray, dict[int, PCAModel]]:
    """Step 1 of the module doc: (trusted (S,N) bool, {scan index: the PCA it is fitted by}) for
    shapes (S,N,3) mm with ``observed`` (S,N); reference (N,3) the prototype."""
    S, N, _ = shapes.shape
    lap = graph_laplacian(faces, N)
    ref_area = _vertex_area(reference, faces)
    obs = np.array([observed[s] & placement_trusted(shapes[s], scans[s], faces, ref_area, params.rim_mm,
                                                    params.min_area_ratio) for s in range(S)])
    X = shapes.copy()
    for s in range(S):
        y = fit_similarity(reference, shapes[s], obs[s].astype(float)).apply(reference)
        X[s] = np.where(obs[s][:, None], shapes[s], y + extend_residual(lap, shapes[s] - y, obs[s]))
    gpa = generalized_procrustes(X, obs.astype(float))
    model, filled = _em_pca(gpa.aligned, obs, params.variance_fraction, params.em_rounds)
    held = leave_out_models(filled.reshape(S, -1), dataclasses.replace(params, leave_one_out=True))
    return obs, held


def model_rest_registrations(shapes: np.ndarray, observed: np.ndarray, scans: list[Scan], meshes: list,
                             landmarks: list[dict], proto, reg_params, pdm_params: PDMParams,
                             fit_params: SurfaceFitParams = SurfaceFitParams(), progress=lambda x: x,
                             failed: list | None = None):
    """Steps 1-3 of the module doc for every scan: shapes (S,N,3), observed (S,N) the current
    (PDM) placements; scans their surfaces (:class:`facepipe.pdm.iterate.Scan`), meshes the
    cleaned scans (:class:`facepipe.io.Mesh`, with colours for the registration's colour cues),
    landmarks their landmark dicts, proto the registration prototype
    (:class:`facepipe.register.Prototype`), reg_params its :class:`facepipe.register.Params`.
    Returns (new shapes (S,N,3), placed (S,N) bool (not flagged by the registration),
    confidence (S,N) in [0, 1], fits (S,N,3) the model fits). A scan the registration refuses
    (RegistrationError) keeps its current placement; ``failed`` (a list) gets (index, message)."""
    from facepipe.register import RegistrationError, register
    from facepipe.register.registration import ScanSide

    P0 = np.asarray(proto.vertices, np.float64)
    faces = np.asarray(proto.faces, np.int64)
    trusted, held = held_out_models(shapes, observed, scans, faces, P0, pdm_params)
    S = len(shapes)
    failed = [] if failed is None else failed
    out, placed, conf, fits = np.empty_like(shapes), np.zeros(observed.shape, bool), np.zeros(observed.shape), \
        np.empty_like(shapes)
    for s in progress(range(S)):
        m, lm = meshes[s], landmarks[s]
        side = ScanSide(m.vertices, m.faces, reg_params)
        names = [n for n in reg_params.landmarks if n in lm and n in proto.landmarks]
        li = np.array([proto.landmarks[n] for n in names], np.int64)
        lp = np.array([lm[n] for n in names], np.float64).reshape(-1, 3)
        fits[s] = fit_to_surface(held[s], FitScan(side, fit_params.samples), faces, li, lp, shapes[s], trusted[s],
                                 fit_params)
        # the rest shape keeps the prototype's ARAP edge weights
        rest = proto.with_vertices(fit_similarity(fits[s], P0).apply(fits[s]), reg_params.arap_weights)
        try:
            r = register(m.vertices, m.faces, lm, rest, reg_params, scan=side, start=fits[s], scan_colors=m.colors)
        except RegistrationError as e:        # its landmarks cannot define a registration: the PDM's placement kept
            failed.append((s, str(e)))
            out[s], placed[s], conf[s] = shapes[s], observed[s], 1.0
            continue
        out[s], placed[s], conf[s] = r.vertices, r.flags == 0, r.confidence
    return out, placed, conf, fits
