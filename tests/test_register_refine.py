"""The dense refinement's local step (facepipe/register/refine.py): ARAP rotations and the
stretch-tolerant maps of ``RefineParams.stretch_limit``, on cases with a known answer."""

from __future__ import annotations

import igl
import numpy as np
import pytest

from facepipe import PROJECT_ROOT
from facepipe.register import Params, load_prototype
from facepipe.register.refine import ArapSolver, RefineParams, arap_refine
from facepipe.register.registration import ScanSide, _stretch_mask

PROTO = PROJECT_ROOT / "data" / "prototype"
CANON = ("36", "39", "42", "45", "30", "31", "35", "33", "48", "54", "51", "57", "8")


@pytest.fixture(scope="module")
def proto():
    return load_prototype(PROTO / "prototype.ply", PROTO / "prototype.pp", PROTO / "prototype.npz")


def _grid(n: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat n×n vertex grid of spacing h (mm) in the z = 0 plane, two triangles per cell."""
    x, y = np.meshgrid(np.arange(n) * h, np.arange(n) * h)
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    k = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    F = np.concatenate([np.stack([k, k + 1, k + n], 1), np.stack([k + 1, k + n + 1, k + n], 1)])
    return V, F.astype(np.int64)


def test_local_maps_find_a_uniform_stretch_and_clamp_it():
    """A flat grid stretched 20 % along x and turned: the stretch-tolerant local step's maps
    stretch x by ~1.2 (κ holds them a little towards the rotation: ≥ 1.15), leave y and the
    normal at 1 and carry the turn; ARAP's are rotations; a limit of 0.1 clamps at e^0.1;
    limit 0 and an empty mask give ARAP's rotations exactly."""
    V, F = _grid(8, 2.0)
    S = ArapSolver(V, F, "cotan")
    a = np.radians(30.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Y = (V * [1.2, 1.0, 1.0]) @ Rz.T
    inner = np.flatnonzero(~np.asarray(igl.is_border_vertex(F), bool))
    T = S.local_maps(Y, stretch_limit=0.5)[inner]
    U = np.einsum("ba,pbc->pac", Rz, T)                      # the turn taken off: the stretch itself
    assert np.all(U[:, 0, 0] > 1.15) and np.all(U[:, 0, 0] < 1.2 + 1e-9), U[:, 0, 0]
    assert np.allclose(U[:, 1, 1], 1.0, atol=0.02) and np.allclose(U[:, 2, 2], 1.0, atol=1e-6)
    assert np.allclose(U[:, 0, 1], 0.0, atol=0.02) and np.allclose(U[:, 1, 0], 0.0, atol=0.02)
    R = S.rotations(Y)[inner]
    assert np.allclose(np.einsum("pab,pcb->pac", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(R, Rz, atol=0.03)
    C = np.einsum("ba,pbc->pac", Rz, S.local_maps(Y, stretch_limit=0.1)[inner])
    assert np.allclose(C[:, 0, 0], np.exp(0.1), atol=1e-6)
    assert np.array_equal(S.local_maps(Y, 0.0), S.rotations(Y))
    assert np.array_equal(S.local_maps(Y, 0.5, np.zeros(len(V), bool)), S.rotations(Y))


def _stretched(x: np.ndarray, y33: float) -> np.ndarray:
    """A known smooth, expression-like stretch (mm): below the nose's base (height y33) the face
    is stretched 25 % downwards (a smooth ramp) and up to 10 % wider."""
    y = x.copy()
    below = 5.0 * np.logaddexp(0.0, (y33 - x[:, 1]) / 5.0)
    y[:, 1] -= 0.25 * below
    y[:, 0] *= 1.0 + 0.1 * below / (below + 20.0)
    return y


@pytest.mark.parametrize("levels, factor", [(5, 0.35), (2, 0.9)])
def test_a_smooth_stretch_is_kept_where_arap_drifts_away(proto, levels, factor):
    """The prototype's own surface (upsampled once) under a known smooth stretch of the lower
    face, the refinement started AT the true placement with exact landmarks: the point-to-plane
    data term cannot hold the tangential placement, so the refinement drifts to its
    regulariser's preferred shape. ARAP (rotations only) leaves the lower face ~3 mm off; with
    the stretch-tolerant local step below landmark 33 (limit 0.5) in every level the error there
    is under 0.35× ARAP's (measured 0.86 against 3.02 mm), in the stage's last 2 levels under
    0.9× (2.41)."""
    y33 = proto.vertices[proto.output_landmarks["33"], 1]
    V, F = igl.upsample(proto.vertices, proto.faces.astype(np.int64), 1)
    scan = ScanSide(_stretched(np.asarray(V), y33), np.asarray(F, np.int64), Params())
    truth = _stretched(proto.vertices, y33)
    li = np.array([proto.landmarks[n] for n in CANON])
    mask = _stretch_mask(proto, Params())
    assert 0.2 * len(mask) < mask.sum() < 0.7 * len(mask)
    err = {}
    for lim in (0.0, 0.5):
        Y, *_ = arap_refine(scan.query, scan.face_normals(), scan.border_face, proto.vertices, proto.faces, truth,
                            li, truth[li], RefineParams(prior_weight=0.0, area_weights=True, stretch_limit=lim,
                                                        stretch_levels=levels),
                            solver=ArapSolver(proto.vertices, proto.faces, "cotan"),
                            boundary_opposite=scan.boundary_opposite, stretch_mask=mask)
        err[lim] = np.linalg.norm(Y - truth, axis=1)
    assert err[0.0][mask].mean() > 2.0, err[0.0][mask].mean()         # the case does show ARAP's bias
    assert err[0.5][mask].mean() < factor * err[0.0][mask].mean(), (err[0.5][mask].mean(), err[0.0][mask].mean())
    assert err[0.5][~mask].mean() < err[0.0][~mask].mean()


def test_stretch_mask_follows_the_named_landmark(proto):
    """arap_stretch_below: the vertices below the landmark's height; "" every vertex (None);
    an unknown name a ValueError."""
    m33 = _stretch_mask(proto, Params(arap_stretch_below="33"))
    m8 = _stretch_mask(proto, Params(arap_stretch_below="8"))
    assert m8.sum() < m33.sum() and not (m8 & ~m33).any()
    assert not m33[proto.output_landmarks["30"]] and m33[proto.output_landmarks["57"]]
    assert _stretch_mask(proto, Params(arap_stretch_below="")) is None
    with pytest.raises(ValueError, match="no landmark"):
        _stretch_mask(proto, Params(arap_stretch_below="nose"))
