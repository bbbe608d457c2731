"""Triangle surfaces: area-uniform sampling, face cross products, vertex normals, edges and border loops.

Shared by scans (fitting against a mesh's surface), the synthetic scan
generator and the benchmarks.
"""
from __future__ import annotations

import numpy as np


def sample_triangles(vertices, faces, n: int, rng=None, cross=None):
    """Area-uniform random points on a triangle mesh.

    A triangle is picked with probability proportional to its area, then a
    point uniformly inside it (``r1 = sqrt(u1)``, ``r2 = u2``: barycentric
    weights ``1 - r1``, ``r1 (1 - r2)``, ``r1 r2``).

    Parameters
    ----------
    vertices : ndarray, shape (m, 3)
    faces : ndarray, shape (F, 3)
        At least one with non-zero area.
    n : int
        Number of samples.
    rng : numpy.random.Generator or int or None
    cross : ndarray, shape (F, 3), optional
        The triangles' :func:`face_cross`, when the caller has them already.

    Returns
    -------
    points : ndarray, shape (n, 3)
    face_index : ndarray, shape (n,), int64
        The triangle each sample lies on.
    """
    rng = np.random.default_rng(rng)
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    if cross is None:
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cdf = np.cumsum(np.linalg.norm(cross, axis=1))
    pick = np.minimum(_search_right(cdf, rng.random(n) * cdf[-1]), len(cdf) - 1)
    r1 = np.sqrt(rng.random(n))[:, None]
    r2 = rng.random(n)[:, None]
    weights = np.concatenate([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    points = np.einsum("nk,nkx->nx", weights, tri[pick])
    return points, pick.astype(np.int64)


def _search_right(cdf: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``np.searchsorted(cdf, u, side="right")`` for many unsorted ``u`` (n,) in ``[0, cdf[-1])``.

    Random lookups into a long ``cdf`` (m,) miss the cache on every step of
    the binary search; a table of where each of ``4 m`` equal bins starts
    puts every lookup within a few entries of its answer, and the entries
    left are stepped over together (the same answers).
    """
    m = len(cdf)
    total = float(cdf[-1]) if m else 0.0
    if m < 64 or not total > 0:
        return np.searchsorted(cdf, u, side="right")
    bins = 4 * m
    step = total / bins
    start = np.searchsorted(cdf, np.arange(bins + 1) * step, side="right")
    idx = start[np.clip((u / step).astype(np.int64) - 1, 0, bins - 1)]   # one bin early: rounding
    act = np.flatnonzero(idx < m)
    act = act[cdf[idx[act]] <= u[act]]
    while act.size:
        idx[act] += 1
        act = act[idx[act] < m]
        act = act[cdf[idx[act]] <= u[act]]
    return idx


def face_cross(vertices, faces) -> np.ndarray:
    """Cross products (F, 3) of the triangles' edges: normal times twice the area."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def vertex_normals(vertices, faces, cross=None) -> np.ndarray:
    """Area-weighted unit vertex normals (m, 3); zero for vertices in no triangle.

    ``cross`` (F, 3): the triangles' :func:`face_cross`, when the caller has them already.
    """
    cross = face_cross(vertices, faces) if cross is None else cross
    m = len(vertices)
    idx = np.asarray(faces).ravel()
    acc = np.stack([np.bincount(idx, weights=np.repeat(cross[:, k], 3), minlength=m)
                    for k in range(3)], axis=1)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, length, out=np.zeros_like(acc), where=length > 0)


def mesh_edges(faces, counts: bool = False):
    """The undirected edges (E, 2) int64 of triangles (F, 3), each once as (low, high), sorted.

    With ``counts``, also how many triangles share each edge (E,): 1 on a border.
    """
    f = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    base = int(f.max()) + 1 if f.size else 1
    # one int64 key per edge, ordered as the (low, high) rows are: a 1-D unique (np.unique's axis=0 is slower)
    key = np.unique(edges[:, 0] * base + edges[:, 1], return_counts=counts)
    key, n = key if counts else (key, None)
    out = np.stack([key // base, key % base], axis=1)
    return (out, n) if counts else out


def border_loops(faces, n: int) -> list:
    """The border loops of a triangle mesh on ``n`` vertices: vertex indices (k,) int64 each, ascending.

    A loop is a connected set of border edges (edges of one triangle only);
    the loops come shortest first (equal lengths in the order of their
    smallest vertex), so a face template's outer rim is the last and its eye
    and mouth openings the others. Empty for a closed mesh.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    uniq, count = mesh_edges(faces, counts=True)
    border = uniq[count == 1]
    if not len(border):
        return []
    graph = coo_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    on = np.unique(border)
    loops = [on[label[on] == lb] for lb in np.unique(label[on])]
    loops.sort(key=len)
    return loops
