import numpy as np

from facepipe.geom.topology import (boundary_edges, boundary_loops, connected_components, manifoldness, mesh_summary,
                                    unique_edges)

SQ_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQ_F = np.array([[0, 1, 2], [0, 2, 3]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def grid(n):
    """(n+1)^2 vertices, 2 n^2 consistently oriented triangles."""
    g = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, :-1].ravel(), g[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    y, x = np.mgrid[0:n + 1, 0:n + 1]
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1).astype(float), f


def test_edges_of_the_square():
    e, c = unique_edges(SQ_F, 4)
    assert e.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [2, 3]] and c.tolist() == [1, 2, 1, 1, 1]
    assert len(boundary_edges(SQ_F, 4)) == 4 and len(boundary_edges(TET_F, 4)) == 0


def test_components_numbered_by_first_vertex_and_unused_is_minus_one():
    f = np.vstack([SQ_F + 5, SQ_F])                               # vertices 0-3 and 5-8; 4 unused
    lab = connected_components(f, 9)
    assert lab.tolist() == [0, 0, 0, 0, -1, 1, 1, 1, 1]


def test_boundary_loop_of_a_square_follows_the_winding():
    loops = boundary_loops(SQ_F, 4)
    assert len(loops) == 1 and loops[0].tolist() == [0, 1, 2, 3]
    assert boundary_loops(TET_F, 4) == []


def test_grid_with_a_hole_has_two_loops():
    v, f = grid(4)
    centre = {(1, 1), (1, 2), (2, 1), (2, 2)}                      # cells of the middle 2x2 block
    cell = np.concatenate([np.arange(16), np.arange(16)])
    keep = np.array([(c // 4, c % 4) not in centre for c in cell])
    loops = boundary_loops(f[keep], len(v))
    assert sorted(len(L) for L in loops) == [8, 16]
    hole = next(L for L in loops if len(L) == 8)
    assert set(hole.tolist()) == {6, 7, 8, 11, 13, 16, 17, 18}
    s = mesh_summary(v, f[keep])
    assert s["boundary_loops"] == 2 and s["components"] == 1 and s["faces"] == 24


def test_manifoldness_counts():
    assert manifoldness(TET_F, 4) == {"nonmanifold_edges": 0, "misoriented_edges": 0, "nonmanifold_vertices": 0,
                                      "degenerate_faces": 0}
    flipped = TET_F.copy()
    flipped[3] = flipped[3][::-1]                                  # one face against the others: its 3 edges
    assert manifoldness(flipped, 4)["misoriented_edges"] == 3
    fin = np.vstack([TET_F, [[0, 1, 4]]])                          # a third face on edge 0-1
    assert manifoldness(fin, 5)["nonmanifold_edges"] == 1
    bowtie = np.array([[0, 1, 2], [0, 3, 4]])                      # two triangles sharing only vertex 0
    m = manifoldness(bowtie, 5)
    assert m["nonmanifold_vertices"] == 1 and m["nonmanifold_edges"] == 0
    assert manifoldness([[0, 0, 1]], 2)["degenerate_faces"] == 1
    v, f = grid(3)
    assert manifoldness(f, len(v))["nonmanifold_vertices"] == 0


def test_mesh_summary_of_two_squares_and_a_tetrahedron():
    s = mesh_summary(np.vstack([SQ_V, SQ_V + 5]), np.vstack([SQ_F, SQ_F + 4]))
    assert s["vertices"] == 8 and s["faces"] == 4 and s["components"] == 2 and s["boundary_loops"] == 2
    assert s["boundary_edges"] == 8 and np.isclose(s["bbox_diag_mm"], np.linalg.norm([6, 6, 5]))
    tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    assert mesh_summary(tet_v, TET_F)["boundary_edges"] == 0


def test_edge_length_graph_counts_a_shared_edge_once():
    from facepipe.geom.topology import edge_length_graph

    V = np.array([[0.0, 0, 0], [3, 0, 0], [0, 4, 0], [3, 4, 0]])
    A = edge_length_graph(V, np.array([[0, 1, 2], [1, 3, 2]]))
    assert A.shape == (4, 4) and A.nnz == 10 and (A != A.T).nnz == 0
    assert A[1, 2] == 5.0 and A[0, 1] == 3.0 and A[3, 2] == 3.0 and A[0, 3] == 0.0
