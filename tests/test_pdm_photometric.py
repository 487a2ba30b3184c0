"""The appearance step of the PDM (facepipe.pdm.photometric) on a textured plane with known
correspondences: a tangentially slid placement comes back, lighting does not matter, a scan
without colour is left alone, and the group step removes the group's common displacement."""

import numpy as np
import pytest

from facepipe.geom.topology import graph_laplacian
from facepipe.pdm.iterate import PDMParams, _appearance_update
from facepipe.pdm.photometric import ColourScan, patch_operator, photometric_step, reference_colours
from tests.helpers import ict  # noqa: F401  (a module-scoped fixture)


def grid_mesh(n: int, step: float, origin: float):
    xs = origin + step * np.arange(n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V = np.c_[X.ravel(), Y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    return V, F


def texture(p):
    """Colours (P,3) in [0,1] of a pattern with ~10 mm features, different per channel."""
    x, y = p[:, 0], p[:, 1]
    return np.clip(np.c_[0.5 + 0.3 * np.sin(2 * np.pi * x / 10) * np.cos(2 * np.pi * y / 12),
                         0.4 + 0.25 * np.cos(2 * np.pi * (x + y) / 11),
                         0.45 + 0.2 * np.sin(2 * np.pi * y / 9)], 0, 1)


@pytest.fixture(scope="module")
def setup():
    V, F = grid_mesh(71, 1.0, -35.0)                 # the scan: a 70 mm plane, 1 mm triangles
    P, PF = grid_mesh(9, 4.0, -16.0)                 # the prototype: 81 vertices 4 mm apart
    return V, F, P, PF


def _ops(P, PF):
    return patch_operator(PF, len(P)), graph_laplacian(PF, len(P))


def test_slid_placement_slides_back(setup):
    V, F, P, PF = setup
    scan = ColourScan(V, F, texture(V))
    patch, lap = _ops(P, PF)
    _, ref_vals, _ = scan.sample(P)
    ref, defined = reference_colours(np.stack([ref_vals] * 3), np.ones((3, len(P)), bool))
    slid = P + np.array([1.0, -0.6, 0.0])                            # 1.17 mm along the surface
    new, conf = photometric_step(scan, slid, np.ones(len(P), bool), ref, defined, patch, lap)
    before = np.linalg.norm(slid - P, axis=1).mean()
    after = np.linalg.norm(new - P, axis=1).mean()
    assert after < 0.4 * before, (before, after)
    assert np.abs(new[:, 2]).max() < 1e-9                            # still on the surface
    assert conf.max() > 0.1


def test_lighting_gain_is_normalised_away(setup):
    V, F, P, PF = setup
    shading = (0.55 + 0.4 * (V[:, :1] + 35) / 70)                    # slow left-to-right light falloff
    a = ColourScan(V, F, texture(V))
    b = ColourScan(V, F, texture(V) * shading)
    inner = np.abs(V[:, :2]).max(1) < 20
    r = np.corrcoef(a.values[inner].ravel(), b.values[inner].ravel())[0, 1]
    raw = np.corrcoef(texture(V)[inner].ravel(), (texture(V) * shading)[inner].ravel())[0, 1]
    assert r > 0.97 and r > raw


def test_scan_without_colour_is_left_alone(setup):
    V, F, P, PF = setup
    scan = ColourScan(V, F, None)
    assert not scan.has_colour
    patch, lap = _ops(P, PF)
    slid = P + np.array([1.0, 0.0, 0.3])
    new, conf = photometric_step(scan, slid, np.ones(len(P), bool), np.zeros((len(P), 3)),
                                 np.ones(len(P), bool), patch, lap)
    assert np.allclose(new, P + np.array([1.0, 0.0, 0.0]))          # only projected onto the plane
    assert not conf.any()


def test_unplaced_vertices_do_not_move(setup):
    V, F, P, PF = setup
    scan = ColourScan(V, F, texture(V))
    patch, lap = _ops(P, PF)
    _, ref_vals, _ = scan.sample(P)
    ref, defined = reference_colours(ref_vals[None], np.ones((1, len(P)), bool))
    placed = np.ones(len(P), bool)
    placed[:20] = False
    slid = P + np.array([1.0, -0.6, 0.2])
    new, _ = photometric_step(scan, slid, placed, ref, defined, patch, lap)
    assert np.array_equal(new[:20], slid[:20])


def test_group_step_keeps_the_groups_mean_placement(setup):
    """Every scan slid by the same offset: the colours agree with each other, so the group step
    (median reference, common displacement removed) must not move them as a block."""
    V, F, P, PF = setup
    scans = [ColourScan(V, F, texture(V)) for _ in range(4)]
    patch, lap = _ops(P, PF)
    rng = np.random.default_rng(3)
    own = rng.normal(0, 0.7, (4, 1, 3)) * np.array([1, 1, 0])
    own -= own.mean(0)                                               # each scan's own slide, zero mean
    x = P[None] + np.array([0.8, 0.0, 0.0]) + own                    # + a common slide of 0.8 mm
    placed = np.ones((4, len(P)), bool)
    new = _appearance_update(scans, x, x, placed, lap, patch, PDMParams(), P)
    common_before = (x - P).mean(0).mean(0)
    common_after = (new - P).mean(0).mean(0)
    assert np.allclose(common_after, common_before, atol=0.05)
    # the scans' own slides shrink: they now agree with each other
    spread_before = np.linalg.norm(x - x.mean(0), axis=2).mean()
    spread_after = np.linalg.norm(new - new.mean(0), axis=2).mean()
    assert spread_after < 0.6 * spread_before, (spread_before, spread_after)


def test_iterated_pdm_with_colour_undoes_the_sliding(ict):
    """Known correspondence (test_pdm's smoothly slid ICT registrations, ~1.5 mm): with the
    scans coloured by one texture in the ICT layout (as people's features sit at corresponding
    places), the appearance step brings the final error well below the shape-only PDM's (measured 1.40 mm
    registered, 1.38 shape-only, 1.07 with the appearance step)."""
    from tests.helpers import PROTO
    from tests.test_pdm import _slid_registrations
    from facepipe.pdm.iterate import iterate_pdm

    rng = np.random.default_rng(21)
    S = 8
    scans, reg, truth = _slid_registrations(ict, rng, S, 1.5)
    f = ict.faces[ict.narrow_face[ict.faces].all(1)]
    colours = texture(ict.shape(np.zeros(6), None))                 # the texture in the ICT layout
    cscans = [ColourScan(sc.vertices, f, colours) for sc in scans]
    obs = np.ones((S, len(PROTO["vertices"])), bool)
    face = PROTO["kind"] == 0
    out = {}
    for photo in (False, True):
        p = PDMParams(max_iterations=3, robust=4.0, photometric=photo)
        r = iterate_pdm(reg, obs, np.arange(S, dtype=float), scans, PROTO["faces"], p, reference=PROTO["vertices"],
                        colour_scans=cscans)
        out[photo] = float(np.linalg.norm(r.shapes - truth, axis=2)[:, face].mean())
    before = float(np.linalg.norm(reg - truth, axis=2)[:, face].mean())
    assert out[True] < 0.85 * out[False] and out[True] < 0.85 * before, (before, out)
