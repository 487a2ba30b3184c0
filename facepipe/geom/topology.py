"""Connectivity of a triangle mesh: edges, connected components, boundary loops,
manifoldness, and the summary numbers the report prints.

``faces`` (M,3) integer vertex indices; ``n_vertices`` the length of the vertex array
(vertices in no face are isolated: they belong to no component and no loop).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components as _cc


def _half_edges(faces: np.ndarray) -> np.ndarray:
    """Directed edges (3M,2) in winding order: (v0,v1), (v1,v2), (v2,v0) of each face,
    all faces' first edges first."""
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


def unique_edges(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E,2) (smaller index first, sorted) and the number of faces (E,)
    that use each."""
    e = np.sort(_half_edges(faces), axis=1)
    n = max(int(n_vertices), 1)
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)   # 1-D: far faster than axis=0
    return np.stack([keys // n, keys % n], axis=1), counts


def boundary_edges(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Undirected edges (B,2) used by exactly one face."""
    edges, counts = unique_edges(faces, n_vertices)
    return edges[counts == 1]


def _labels(edges: np.ndarray, n_vertices: int) -> np.ndarray:
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    return _cc(graph, directed=False)[1]


def connected_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Component label (N,) int of every vertex, components joined by shared edges
    (a vertex touched only at a corner joins too: components of the edge graph), numbered
    0.. by first appearance in vertex order; -1 for vertices in no face."""
    f = np.asarray(faces, dtype=np.int64)
    out = np.full(int(n_vertices), -1, dtype=np.int64)
    if len(f) == 0:
        return out
    lab = _labels(_half_edges(f), int(n_vertices))
    used = np.unique(f)
    _, first, inverse = np.unique(lab[used], return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))          # renumber by first appearance
    out[used] = order[inverse.reshape(-1)]
    return out


def boundary_loops(faces: np.ndarray, n_vertices: int) -> list[np.ndarray]:
    """Boundary loops (holes and outer rims): the components of the boundary-edge graph,
    each an int array of vertex indices. A loop whose vertices all have two boundary edges
    (a simple cycle) is ordered along the cycle, following the faces' winding; others
    (boundaries that touch at a vertex) are listed in increasing index order.
    Loops are sorted by their smallest vertex index."""
    f = np.asarray(faces, dtype=np.int64)
    n = int(n_vertices)
    if len(f) == 0:
        return []
    half = _half_edges(f)
    und = np.sort(half, axis=1)
    keys, inverse, counts = np.unique(und[:, 0] * n + und[:, 1], return_inverse=True, return_counts=True)
    directed = half[counts[inverse.reshape(-1)] == 1]        # boundary half-edges in winding order
    if len(directed) == 0:
        return []
    lab = _labels(directed, n)
    nodes = np.unique(directed)
    degree = np.bincount(directed.ravel(), minlength=n)
    succ = np.full(n, -1, dtype=np.int64)
    succ[directed[:, 0]] = directed[:, 1]
    loops = []
    for comp in np.unique(lab[nodes]):
        verts = nodes[lab[nodes] == comp]
        if (degree[verts] == 2).all():
            walk = [int(verts[0])]
            while True:
                nxt = int(succ[walk[-1]])
                if nxt == walk[0] or nxt < 0 or len(walk) > len(verts):
                    break
                walk.append(nxt)
            if len(walk) == len(verts):
                loops.append(np.array(walk, dtype=np.int64))
                continue
        loops.append(verts)
    return sorted(loops, key=lambda v: int(v.min()))


def manifoldness(faces: np.ndarray, n_vertices: int) -> dict[str, int]:
    """Counts of what makes a triangle mesh non-manifold or inconsistently oriented.

    ``nonmanifold_edges``: edges used by more than two faces; ``misoriented_edges``: edges
    shared by exactly two faces that traverse it in the same direction (the faces' windings
    disagree); ``nonmanifold_vertices``: vertices whose faces form more than one fan
    (joined through edges at that vertex used by exactly two faces: a "bow tie");
    ``degenerate_faces``: faces that repeat a vertex index. All 0 for a closed or open
    oriented 2-manifold."""
    f = np.asarray(faces, dtype=np.int64)
    n = int(n_vertices)
    m = len(f)
    if m == 0:
        return {"nonmanifold_edges": 0, "misoriented_edges": 0, "nonmanifold_vertices": 0, "degenerate_faces": 0}
    half = _half_edges(f)                                          # row r: face r % m, corner r // m
    und = np.sort(half, axis=1)
    keys, inverse, counts = np.unique(und[:, 0] * n + und[:, 1], return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    pair = counts[inverse[order]] == 2
    a, b = order[pair][0::2], order[pair][1::2]                   # the two half-edges of each 2-face edge
    misoriented = int((half[a, 0] == half[b, 0]).sum())
    # corners (face, vertex) -> fan components: corner id = face*3 + k
    face = np.tile(np.arange(m), 3)
    ca0, cb0 = _match(f, face[a], half[a, 0]), _match(f, face[b], half[a, 0])
    ca1, cb1 = _match(f, face[a], half[a, 1]), _match(f, face[b], half[a, 1])
    links = np.stack([np.concatenate([ca0, ca1]), np.concatenate([cb0, cb1])], axis=1)
    graph = sp.coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(3 * m, 3 * m))
    fan = _cc(graph, directed=False)[1]
    corner_vertex = f.reshape(-1)
    fans = np.unique(np.stack([corner_vertex, fan], axis=1), axis=0)
    per_vertex = np.bincount(fans[:, 0], minlength=n)
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    return {"nonmanifold_edges": int((counts > 2).sum()), "misoriented_edges": misoriented,
            "nonmanifold_vertices": int((per_vertex > 1).sum()), "degenerate_faces": int(degenerate.sum())}


def _match(f: np.ndarray, faces_idx: np.ndarray, vertex: np.ndarray) -> np.ndarray:
    """Corner ids (face*3 + k) of ``vertex`` (K,) in faces ``faces_idx`` (K,)."""
    k = (f[faces_idx] == vertex[:, None]).argmax(axis=1)
    return faces_idx * 3 + k


def mesh_summary(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Topology numbers of a triangle mesh (the report's table).

    vertices (N,3) mm; faces (M,3) int. Returns ``vertices`` (N), ``faces`` (M),
    ``components`` (connected components of the faces' vertices), ``boundary_edges``,
    ``boundary_loops`` (holes and outer rims: components of the boundary-edge graph) and
    ``bbox_diag_mm`` (bounding-box diagonal of the vertices used by faces).
    """
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    edges, counts = unique_edges(faces, n)
    boundary = edges[counts == 1]
    used = np.unique(faces)

    def n_components(e: np.ndarray, nodes: np.ndarray) -> int:
        if len(nodes) == 0:
            return 0
        return len(np.unique(_labels(e, n)[nodes]))

    diag = float(np.linalg.norm(np.ptp(np.asarray(vertices)[used], axis=0))) if len(used) else 0.0
    return {
        "vertices": n, "faces": len(faces),
        "components": n_components(edges, used),
        "boundary_edges": len(boundary),
        "boundary_loops": n_components(boundary, np.unique(boundary)),
        "bbox_diag_mm": diag,
    }


def edge_length_graph(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Symmetric (N,N) adjacency of the mesh's edges, each once, weighted by its length (input
    units; vertices (N,3)): the graph for Dijkstra distances along the edges."""
    e, _ = unique_edges(faces, len(vertices))
    v = np.asarray(vertices, np.float64)
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    n = len(v)
    return sp.csr_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))


def graph_laplacian(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Uniform graph Laplacian L = D − A (N,N) of a triangle mesh's edges."""
    e = _half_edges(faces)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    return (sp.diags(np.asarray(A.sum(1)).ravel()) - A).tocsr()
