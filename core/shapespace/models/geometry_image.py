"""Resampling a disc-shaped template mesh onto the wavelet model's regular grid.

The local (wavelet-PCA) model works on a geometry image: a regular grid of
3D points. All training faces are in correspondence with one template
mesh, so the resampling is one fixed sparse matrix ``R`` (grid points from
face vertices) built once from the template, plus a matrix ``G`` mapping
grid points back to the template's vertices. Steps:

1. :func:`fill_holes`: every boundary loop but the outer rim (the longest)
   is closed by a ring-shaped patch whose new vertices are fixed linear
   combinations of the original ones (a discrete membrane: each new vertex
   a convex combination of its hole's loop), so the same fill applies to
   every face in correspondence.
2. :func:`parametrize`: the filled disc is mapped onto the rectangle
   ``[0, w-1] x [0, h-1]`` (``(w, h)`` the wavelet base grid): the outer rim
   onto the rectangle's boundary by arc length, with the four corners at the
   rim vertices nearest to the diagonal directions from the centroid in the
   xy-plane (+u = +x = subject's left, +v = +y = up); the interior by
   Floater's mean-value coordinates (positive weights, so the map is
   bijective on the convex rectangle), then reweighted a few rounds to
   reduce stretch (Yoshizawa et al.), which keeps the weights positive.
3. :func:`locate`: each grid point ``(u, v) = (col, row) / 2**(L-1)`` gets
   the barycentric weights of the parameter-space triangle containing it.
4. :class:`GeometryImage` holds ``R = B @ E`` and the inverse map ``G``
   (bilinear weights of each template vertex's grid cell).

Grid points are flattened row-major, row ``i`` at ``v = i / 2**(L-1)``
(rows run along +y), matching :mod:`shapespace.models.lifting`.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from shapespace.errors import ShapespaceError
from shapespace.models import lifting

__all__ = [
    "boundary_loops",
    "fill_holes",
    "parametrize",
    "signed_areas",
    "triangle_stretch",
    "grid_uv",
    "locate",
    "bilinear_matrix",
    "GeometryImage",
]

_TOL = 1e-9  # barycentric tolerance for grid points on triangle edges


# --------------------------------------------------------------------------
# input checks and mesh topology
# --------------------------------------------------------------------------
def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Return (vertices float64 (n, 3), faces int64 (F, 3)) or raise."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ShapespaceError(f"template vertices must have shape (n, 3) with n >= 3, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1 or not np.issubdtype(f.dtype, np.integer):
        raise ShapespaceError(f"template faces must be an integer array of shape (F, 3), got {f.shape} {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ShapespaceError(f"template faces index vertices outside 0..{v.shape[0] - 1}")
    if not np.all(np.isfinite(v)):
        raise ShapespaceError("template vertices contain NaN or inf")
    if np.unique(f).size != v.shape[0]:
        raise ShapespaceError(f"template has {v.shape[0] - np.unique(f).size} vertices used by no face")
    return v, f


def _half_edges(faces) -> np.ndarray:
    """Directed edges (3F, 2) of the triangles, in face order."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def boundary_loops(faces) -> list[np.ndarray]:
    """Boundary loops of an oriented manifold triangle mesh.

    Parameters
    ----------
    faces : ndarray, shape (F, 3), int
        Consistently oriented triangles.

    Returns
    -------
    list of ndarray (k,), int64
        Vertex indices of each loop, ordered along the boundary half-edges
        (each consecutive pair, cyclically, is a directed edge of a face).
        Loops start at their smallest vertex index; the list is sorted by
        that index.
    """
    faces = np.asarray(faces, dtype=np.int64)
    he = _half_edges(faces)
    n = int(faces.max()) + 1
    key = he[:, 0] * n + he[:, 1]
    if np.unique(key).size != key.size:
        raise ShapespaceError("template mesh is non-manifold or inconsistently oriented (a directed edge repeats)")
    is_boundary = ~np.isin(he[:, 1] * n + he[:, 0], key)
    start, end = he[is_boundary, 0], he[is_boundary, 1]
    if np.unique(start).size != start.size:
        raise ShapespaceError("template mesh has a boundary vertex shared by two boundary loops (pinched boundary)")
    nxt = np.full(n, -1, dtype=np.int64)
    nxt[start] = end
    loops, seen = [], np.zeros(n, dtype=bool)
    for v0 in np.sort(start):  # once per template; loops are short
        if seen[v0]:
            continue
        loop = [v0]
        seen[v0] = True
        v = nxt[v0]
        while v != v0:
            loop.append(v)
            seen[v] = True
            v = nxt[v]
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def _loop_length(vertices, loop) -> float:
    """Length (mm) of a closed polygon through ``vertices[loop]``."""
    p = vertices[loop]
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def _euler_characteristic(faces) -> int:
    """V - E + F of a triangle mesh."""
    edges = np.unique(np.sort(_half_edges(faces), axis=1), axis=0)
    return int(np.unique(faces).size - edges.shape[0] + faces.shape[0])


# --------------------------------------------------------------------------
# hole filling
# --------------------------------------------------------------------------
def _ring_patch(loop, n_rings, first_new) -> tuple[np.ndarray, int]:
    """Triangles of a concentric-ring patch closing one hole.

    Ring 0 is the loop itself (k vertices, in boundary half-edge order);
    rings 1 .. n_rings-1 have k new vertices each, then one centre vertex.
    Triangles are oriented to match the mesh (each boundary edge a -> b is
    used as b -> a by the patch).

    Returns
    -------
    faces : ndarray (P, 3), int64
    n_new : int
        Number of new vertices, numbered from ``first_new``.
    """
    k = loop.size
    n_new = (n_rings - 1) * k + 1
    new = first_new + np.arange((n_rings - 1) * k).reshape(n_rings - 1, k)
    rings = np.vstack([loop[None, :], new])
    centre = first_new + n_new - 1
    a, b = rings[:-1], np.roll(rings[:-1], -1, axis=1)  # ring t, i and i+1
    c, d = rings[1:], np.roll(rings[1:], -1, axis=1)  # ring t+1, i and i+1
    quads = np.concatenate([
        np.stack([b, a, c], axis=-1).reshape(-1, 3),
        np.stack([b, c, d], axis=-1).reshape(-1, 3),
    ])
    last, last_next = rings[-1], np.roll(rings[-1], -1)
    fan = np.stack([last_next, last, np.full(k, centre)], axis=1)
    return np.concatenate([quads, fan]).astype(np.int64), n_new


def _umbrella(faces, n) -> sp.csr_matrix:
    """Uniform (umbrella) Laplacian ``I - D^-1 A`` of the mesh graph, (n, n)."""
    e = np.unique(np.sort(_half_edges(faces), axis=1), axis=0)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.identity(n, format="csr") - sp.diags(1.0 / deg) @ A).tocsr()


def _fill_weights(faces_filled, n, n_filled, order=1) -> sp.csr_matrix:
    """Weights (n_filled - n, n) of the new vertices of the hole patches.

    Solves ``(L^order x)_i = 0`` at every new vertex i with the original
    vertices fixed (L the umbrella Laplacian of the filled mesh). Order 1
    (membrane): each new vertex is a convex combination of its hole's loop,
    so the patch stays inside the loop's convex hull. Order 2 (thin plate):
    the patch also continues the surface's slope from the ring outside the
    loop, which can bulge into the head where the rim curls inwards. Rows
    sum to 1 either way (affine: the fill moves rigidly with the face).
    """
    L = _umbrella(faces_filled, n_filled)
    L2 = L if order == 1 else (L @ L).tocsr()
    unknown = np.arange(n, n_filled)
    A = L2[unknown][:, unknown].tocsc()
    rhs = -L2[unknown][:, :n]
    used = np.unique(rhs.nonzero()[1])
    weights = spla.splu(A).solve(rhs[:, used].toarray())
    weights[np.abs(weights) < 1e-14] = 0.0
    rows, cols = np.nonzero(weights)
    return sp.csr_matrix((weights[rows, cols], (rows, used[cols])), shape=(unknown.size, n))


def fill_holes(vertices, faces, rings=None, order=1):
    """Close every hole of a template disc with fixed linear combinations.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
        Template vertices (mm); used to find the outer rim (the longest
        boundary loop) and to size the patches.
    faces : array_like, shape (F, 3), int
        Consistently oriented triangles; the mesh must be a disc with holes.
    rings : int, optional
        Rings per patch; default: for each hole, its mean distance from its
        centroid divided by its mean edge length (at least 1).
    order : {1, 2}
        Smoothness of the patches: 1 membrane (harmonic, default), 2 thin
        plate (bi-harmonic); see the notes.

    Returns
    -------
    fill_matrix : scipy.sparse.csr_matrix, shape (n_filled, n)
        ``E`` with ``vertices_filled = E @ vertices``; its top (n, n) block
        is the identity; each further row sums to 1.
    faces_filled : ndarray, shape (F_filled, 3), int64
        The original triangles followed by the patches' triangles.
    outer_loop : ndarray, shape (k,), int64
        The outer rim, ordered along its boundary half-edges.

    Notes
    -----
    Each hole gets concentric rings of new vertices (as many per ring as
    the hole's loop has) and a centre vertex; their positions solve a
    discrete Laplace (order 1) or bi-Laplace (order 2) equation with the
    original vertices fixed. With order 1 every new vertex is a convex
    combination of the hole's own loop vertices.
    """
    if order not in (1, 2):
        raise ShapespaceError(f"hole fill order must be 1 or 2, got {order!r}")
    v, f = _check_mesh(vertices, faces)
    loops = boundary_loops(f)
    if not loops:
        raise ShapespaceError("template mesh has no boundary: a disc-shaped face area is needed")
    lengths = np.array([_loop_length(v, lp) for lp in loops])
    outer = loops[int(np.argmax(lengths))]
    n = v.shape[0]
    new_faces, n_total = [f], n
    for i, loop in enumerate(loops):
        if i == int(np.argmax(lengths)):
            continue
        p = v[loop]
        edge = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).mean()
        radius = np.linalg.norm(p - p.mean(axis=0), axis=1).mean()
        r = int(rings) if rings is not None else max(1, int(round(radius / edge)))
        patch, n_new = _ring_patch(loop, r, n_total)
        new_faces.append(patch)
        n_total += n_new
    faces_filled = np.concatenate(new_faces)
    E = sp.identity(n, format="csr")
    if n_total > n:
        E = sp.vstack([E, _fill_weights(faces_filled, n, n_total, order)]).tocsr()
    return E, faces_filled, outer


# --------------------------------------------------------------------------
# parametrization
# --------------------------------------------------------------------------
def _corner_positions(vertices, outer) -> np.ndarray:
    """Loop positions of the corners (lower-left, lower-right, upper-right, upper-left)."""
    centre = vertices[:, :2].mean(axis=0)
    d = vertices[outer, :2] - centre
    angle = np.arctan2(d[:, 1], d[:, 0])
    targets = np.deg2rad([-135.0, -45.0, 45.0, 135.0])
    diff = np.angle(np.exp(1j * (angle[:, None] - targets[None, :])))
    return np.argmin(np.abs(diff), axis=0)


def _boundary_uv(vertices, outer, width, height) -> np.ndarray:
    """uv (k, 2) of the outer loop on the rectangle boundary, by arc length."""
    k = outer.size
    pos = _corner_positions(vertices, outer)
    if np.unique(pos).size != 4:
        raise ShapespaceError("outer rim too coarse: two rectangle corners fall on the same rim vertex")
    shift = pos - pos[0]
    order = np.argsort(shift % k)  # corners in loop order, starting at lower-left
    if order.tolist() not in ([0, 1, 2, 3], [0, 3, 2, 1]):
        raise ShapespaceError(
            "outer rim corners are not in cyclic order: the rim is not star-shaped around its centroid"
        )
    corner_uv = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    loop = np.roll(outer, -pos[0])  # start at the lower-left corner
    p = vertices[loop]
    seg = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])  # (k + 1,), closing at the start
    cpos = np.append((pos[order] - pos[0]) % k, k)  # corner loop positions, closed
    cuv = np.vstack([corner_uv[order], corner_uv[:1]])
    idx = np.arange(k)
    side = np.searchsorted(cpos, idx, side="right") - 1
    t = (arc[idx] - arc[cpos[side]]) / (arc[cpos[side + 1]] - arc[cpos[side]])
    uv = (1 - t)[:, None] * cuv[side] + t[:, None] * cuv[side + 1]
    out = np.empty((k, 2))
    out[(idx + pos[0]) % k] = uv
    return out


def _mean_value_weights(vertices, faces) -> sp.csr_matrix:
    """Floater's mean-value weights ``W[i, j] > 0`` for mesh edges, (n, n).

    ``W[i, j] = (tan(a1 / 2) + tan(a2 / 2)) / |x_j - x_i|`` with a1, a2 the
    angles at vertex i of the two triangles on edge ij.
    """
    rows, cols, vals = [], [], []
    for r in range(3):
        i, j, k = faces[:, r], faces[:, (r + 1) % 3], faces[:, (r + 2) % 3]
        e1, e2 = vertices[j] - vertices[i], vertices[k] - vertices[i]
        l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
        sin = np.linalg.norm(np.cross(e1, e2), axis=1)
        half_tan = sin / (l1 * l2 + np.einsum("ij,ij->i", e1, e2))  # tan(angle / 2)
        rows += [i, i]
        cols += [j, k]
        vals += [half_tan / l1, half_tan / l2]
    n = vertices.shape[0]
    W = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return W.tocsr()


def signed_areas(uv, faces) -> np.ndarray:
    """Signed areas (F,) of triangles in the (u, v) plane (counter-clockwise > 0)."""
    a, b, c = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _polygon_area(p) -> float:
    """Signed area of a closed 2D polygon (k, 2), counter-clockwise > 0."""
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def _solve_interior(W, uv_boundary, outer_loop) -> np.ndarray:
    """uv (m, 2): each interior vertex the W-weighted average of its neighbours."""
    m = W.shape[0]
    uv = np.zeros((m, 2))
    uv[outer_loop] = uv_boundary
    inner = np.setdiff1d(np.arange(m), outer_loop)
    Wi = W[inner]
    A = (sp.diags(np.asarray(Wi.sum(axis=1)).ravel()) - Wi[:, inner]).tocsc()
    uv[inner] = spla.splu(A).solve(np.asarray(Wi[:, outer_loop] @ uv_boundary))
    return uv


def triangle_stretch(vertices, uv, faces) -> tuple[np.ndarray, np.ndarray]:
    """Sander's L2 stretch of each triangle's map from (u, v) to 3D.

    Parameters
    ----------
    vertices : ndarray, shape (m, 3)
        3D positions (mm).
    uv : ndarray, shape (m, 2)
        Parameter coordinates.
    faces : ndarray, shape (F, 3), int

    Returns
    -------
    stretch : ndarray, shape (F,)
        ``sqrt((|dp/du|^2 + |dp/dv|^2) / 2)`` in mm per parameter unit
        (infinite for collapsed triangles).
    area : ndarray, shape (F,)
        3D triangle areas (mm^2).
    """
    p, q = vertices[faces], uv[faces]
    s, t = q[..., 0], q[..., 1]
    a2 = (s[:, 1] - s[:, 0]) * (t[:, 2] - t[:, 0]) - (s[:, 2] - s[:, 0]) * (t[:, 1] - t[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        du = np.einsum("fk,fkc->fc", np.roll(t, -1, axis=1) - np.roll(t, -2, axis=1), p) / a2[:, None]
        dv = np.einsum("fk,fkc->fc", np.roll(s, -2, axis=1) - np.roll(s, -1, axis=1), p) / a2[:, None]
        stretch = np.sqrt(0.5 * (np.einsum("fc,fc->f", du, du) + np.einsum("fc,fc->f", dv, dv)))
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return np.where(np.isfinite(stretch), stretch, np.inf), area


def _vertex_stretch(stretch, area, faces, m) -> np.ndarray:
    """Area-weighted RMS stretch (m,) of the triangles around each vertex."""
    num = np.bincount(faces.ravel(), weights=np.repeat(area * stretch**2, 3), minlength=m)
    den = np.bincount(faces.ravel(), weights=np.repeat(area, 3), minlength=m)
    return np.sqrt(num / den)


def parametrize(vertices_filled, faces_filled, outer_loop, width, height, stretch_iterations=8) -> np.ndarray:
    """Map a filled disc onto the rectangle ``[0, width] x [0, height]``.

    The boundary goes onto the rectangle's boundary by arc length (corners
    at the rim vertices nearest the diagonal directions from the centroid
    in the xy-plane). The interior starts from Floater's mean-value
    coordinates; then, as in Yoshizawa et al.'s stretch-minimizing
    parametrization, each weight ``W[i, j]`` is divided by the stretch
    around vertex j and the system re-solved, which gives parameter area
    back to regions the conformal-like map crushes (nostrils, the inner
    lips). All weights stay positive, so every iterate is a bijection
    (Tutte / Floater); the iterate with the least total L2 stretch is kept.

    Parameters
    ----------
    vertices_filled : ndarray, shape (m, 3)
        Disc vertices (mm).
    faces_filled : ndarray, shape (F, 3), int
        Disc triangles (one boundary loop).
    outer_loop : ndarray, shape (k,), int
        The boundary loop, in order.
    width, height : float
        Rectangle size in parameter units (``w - 1``, ``h - 1``).
    stretch_iterations : int
        Stretch-reweighting rounds after the mean-value map (0: plain
        mean-value coordinates).

    Returns
    -------
    uv : ndarray, shape (m, 2)
        Parameter coordinates; +u follows +x, +v follows +y.

    Raises
    ------
    ShapespaceError
        If the map flips or collapses any triangle.
    """
    m = vertices_filled.shape[0]
    uv_b = _boundary_uv(vertices_filled, outer_loop, width, height)
    W = _mean_value_weights(vertices_filled, faces_filled)
    best, best_stretch = None, np.inf
    for _ in range(int(stretch_iterations) + 1):
        uv = _solve_interior(W, uv_b, outer_loop)
        stretch, area = triangle_stretch(vertices_filled, uv, faces_filled)
        total = float(np.sqrt(np.sum(area * stretch**2) / np.sum(area)))
        if not np.isfinite(total) or total >= best_stretch:
            break
        best, best_stretch = uv, total
        W = (W @ sp.diags(1.0 / _vertex_stretch(stretch, area, faces_filled, m))).tocsr()
    if best is None:
        best = uv
    area = signed_areas(best, faces_filled)
    sign = np.sign(_polygon_area(best[outer_loop]))
    bad = int(np.count_nonzero(area * sign <= 1e-14 * width * height))
    if bad:
        raise ShapespaceError(f"parametrization flips or collapses {bad} of {area.size} triangles")
    return best


# --------------------------------------------------------------------------
# point location and resampling matrices
# --------------------------------------------------------------------------
def grid_uv(base, levels) -> np.ndarray:
    """Parameter coordinates (N, 2) of the grid points, row-major.

    Point ``(i, j)`` (row, column) sits at ``(u, v) = (j, i) / 2**(L-1)``.
    """
    rows, cols = lifting.grid_shape(base, levels)
    step = 1.0 / 2 ** (levels - 1)
    v, u = np.mgrid[0:rows, 0:cols]
    return np.stack([u.ravel(), v.ravel()], axis=1) * step


def _candidates(uv, faces, rows, cols, step):
    """(triangle, grid index) pairs for grid points in triangle bounding boxes."""
    tri = uv[faces]  # (F, 3, 2)
    lo, hi = tri.min(axis=1) / step, tri.max(axis=1) / step
    j0 = np.clip(np.ceil(lo[:, 0] - _TOL), 0, cols - 1).astype(np.int64)
    j1 = np.clip(np.floor(hi[:, 0] + _TOL), 0, cols - 1).astype(np.int64)
    i0 = np.clip(np.ceil(lo[:, 1] - _TOL), 0, rows - 1).astype(np.int64)
    i1 = np.clip(np.floor(hi[:, 1] + _TOL), 0, rows - 1).astype(np.int64)
    nj, ni = np.maximum(j1 - j0 + 1, 0), np.maximum(i1 - i0 + 1, 0)
    count = nj * ni
    t = np.repeat(np.arange(faces.shape[0]), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    gi = (i0[t] + k // nj[t]) * cols + j0[t] + k % nj[t]
    return t, gi


def _barycentric(uv, faces, t, points) -> np.ndarray:
    """Barycentric coordinates (K, 3) of ``points`` (K, 2) in triangles ``t``."""
    a, b, c = uv[faces[t, 0]], uv[faces[t, 1]], uv[faces[t, 2]]
    e1, e2, d = b - a, c - a, points - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    l1 = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / det
    l2 = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / det
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


def locate(uv, faces, base, levels):
    """Barycentric resampling matrix of the grid points in a parametrized mesh.

    Parameters
    ----------
    uv : ndarray, shape (m, 2)
        Parameter coordinates of the mesh vertices, covering the rectangle
        ``[0, w-1] x [0, h-1]``.
    faces : ndarray, shape (F, 3), int
        Triangles (not flipped in parameter space).
    base : (int, int)
        ``(w, h)`` of the wavelet base grid.
    levels : int
        Number of wavelet levels.

    Returns
    -------
    B : scipy.sparse.csr_matrix, shape (N, m)
        Three barycentric weights (>= 0, sum 1) per grid point.
    face_index : ndarray, shape (N,), int64
        Triangle containing each grid point.
    """
    rows, cols = lifting.grid_shape(base, levels)
    step = 1.0 / 2 ** (levels - 1)
    points = grid_uv(base, levels)
    t, gi = _candidates(uv, faces, rows, cols, step)
    bary = _barycentric(uv, faces, t, points[gi])
    score = bary.min(axis=1)
    keep = score >= -_TOL
    t, gi, bary, score = t[keep], gi[keep], bary[keep], score[keep]
    order = np.lexsort((-score, gi))  # per grid point, the most inside first
    first = order[np.r_[True, gi[order][1:] != gi[order][:-1]]]
    n = rows * cols
    if first.size != n:
        raise ShapespaceError(f"{n - first.size} of {n} grid points fall outside the parametrized template")
    t, bary = t[first], np.clip(bary[first], 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    B = sp.csr_matrix((bary.ravel(), faces[t].ravel(), np.arange(0, 3 * n + 1, 3)), shape=(n, uv.shape[0]))
    B.sum_duplicates()
    return B, t


def bilinear_matrix(uv, base, levels) -> sp.csr_matrix:
    """Bilinear interpolation weights of points in the grid, (K, N).

    Parameters
    ----------
    uv : ndarray, shape (K, 2)
        Parameter coordinates inside ``[0, w-1] x [0, h-1]``.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (K, N)
        Four weights per point on the corners of its grid cell.
    """
    rows, cols = lifting.grid_shape(base, levels)
    g = np.asarray(uv, dtype=np.float64) * 2 ** (levels - 1)
    j0 = np.clip(np.floor(g[:, 0]).astype(np.int64), 0, cols - 2)
    i0 = np.clip(np.floor(g[:, 1]).astype(np.int64), 0, rows - 2)
    fu = np.clip(g[:, 0] - j0, 0.0, 1.0)
    fv = np.clip(g[:, 1] - i0, 0.0, 1.0)
    idx = np.stack([i0 * cols + j0, i0 * cols + j0 + 1, (i0 + 1) * cols + j0, (i0 + 1) * cols + j0 + 1], axis=1)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
    k = g.shape[0]
    G = sp.csr_matrix((w.ravel(), idx.ravel(), np.arange(0, 4 * k + 1, 4)), shape=(k, rows * cols))
    G.eliminate_zeros()
    return G


# --------------------------------------------------------------------------
# the geometry image
# --------------------------------------------------------------------------
def _csr_to_arrays(prefix, M) -> dict:
    """CSR matrix -> {prefix_data, prefix_indices, prefix_indptr, prefix_shape}."""
    M = sp.csr_matrix(M)
    return {
        f"{prefix}_data": np.asarray(M.data, dtype=np.float64),
        f"{prefix}_indices": np.asarray(M.indices, dtype=np.int64),
        f"{prefix}_indptr": np.asarray(M.indptr, dtype=np.int64),
        f"{prefix}_shape": np.asarray(M.shape, dtype=np.int64),
    }


def _arrays_to_csr(arrays, prefix) -> sp.csr_matrix:
    """Inverse of :func:`_csr_to_arrays`, with one-line errors."""
    keys = [f"{prefix}_{k}" for k in ("data", "indices", "indptr", "shape")]
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ShapespaceError(f"geometry image arrays lack {missing[0]!r}")
    data, indices, indptr, shape = (np.asarray(arrays[k]) for k in keys)
    try:
        matrix = sp.csr_matrix((data, indices, indptr), shape=tuple(int(s) for s in shape))
        matrix.check_format(full_check=True)          # indices in range, indptr ordered
        return matrix
    except (ValueError, TypeError, IndexError, OverflowError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ShapespaceError(f"geometry image arrays {prefix}_*: bad sparse matrix ({reason})") from None


class GeometryImage:
    """Fixed resampling between a template's vertices and the wavelet grid.

    Attributes
    ----------
    base : (int, int)
        ``(w, h)`` of the wavelet base grid.
    levels : int
        Number of wavelet levels L.
    rows, cols : int
        Grid shape, see :func:`shapespace.models.lifting.grid_shape`.
    uv : ndarray, shape (n, 2)
        Parameter coordinates of the template vertices.
    R : scipy.sparse.csr_matrix, shape (rows * cols, n)
        "to grid": ``grid_points = R @ face_vertices``.
    G : scipy.sparse.csr_matrix, shape (n, rows * cols)
        "to template": ``template_vertices ~ G @ grid_points`` (bilinear);
        landmark vertices map through the rows ``G[landmarks]``.
    hole_mask : ndarray, shape (rows * cols,), bool
        Grid points that lie in a filled hole (eyes, mouth) rather than on
        the template's surface.
    """

    def __init__(self, base, levels, uv, R, G, hole_mask):
        self.base = tuple(int(b) for b in base)
        self.levels = int(levels)
        self.rows, self.cols = lifting.grid_shape(self.base, self.levels)
        self.uv = np.asarray(uv, dtype=np.float64)
        self.R = sp.csr_matrix(R)
        self.G = sp.csr_matrix(G)
        self.hole_mask = np.asarray(hole_mask, dtype=bool)
        n, N = self.uv.shape[0], self.rows * self.cols
        if self.R.shape != (N, n) or self.G.shape != (n, N) or self.hole_mask.shape != (N,):
            raise ShapespaceError(
                f"geometry image parts disagree: R {self.R.shape}, G {self.G.shape}, "
                f"hole_mask {self.hole_mask.shape} for {n} vertices and a {self.rows} x {self.cols} grid"
            )

    # -- construction ----------------------------------------------------
    @classmethod
    def build(cls, template_vertices, template_faces, base=(5, 7), levels=6, rings=None,
              stretch_iterations=8) -> "GeometryImage":
        """Fill, parametrize and resample a template disc.

        Parameters
        ----------
        template_vertices : array_like, shape (n, 3)
            Template vertices in mm (x to the subject's left, y up, z out
            of the face).
        template_faces : array_like, shape (F, 3), int
            Consistently oriented triangles of a disc with holes.
        base : (int, int)
            ``(w, h)`` of the wavelet base grid (paper: (5, 7)).
        levels : int
            Number of wavelet levels (paper: 6, a 193 x 129 grid).
        rings : int, optional
            Rings per hole patch, see :func:`fill_holes`.
        stretch_iterations : int
            Stretch-reweighting rounds, see :func:`parametrize`.
        """
        w, h = lifting._check_base(base)
        rows, cols = lifting.grid_shape(base, levels)
        v, f = _check_mesh(template_vertices, template_faces)
        E, faces_filled, outer = fill_holes(v, f, rings=rings)
        if len(boundary_loops(faces_filled)) != 1 or _euler_characteristic(faces_filled) != 1:
            raise ShapespaceError("template is not a disc after filling its holes")
        uv_filled = parametrize(E @ v, faces_filled, outer, w - 1, h - 1, stretch_iterations)
        B, tri = locate(uv_filled, faces_filled, (w, h), levels)
        uv = uv_filled[: v.shape[0]]
        return cls((w, h), levels, uv, (B @ E).tocsr(), bilinear_matrix(uv, (w, h), levels), tri >= f.shape[0])

    # -- mapping -----------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        """Number of template vertices n."""
        return int(self.uv.shape[0])

    @property
    def n_grid(self) -> int:
        """Number of grid points N = rows * cols."""
        return self.rows * self.cols

    def _apply(self, M, points, n_in, name) -> np.ndarray:
        """``M @ points`` for (n_in, 3) or (T, n_in, 3) arrays."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim == 2 and p.shape == (n_in, 3):
            return M @ p
        if p.ndim == 3 and p.shape[1:] == (n_in, 3):
            t = p.shape[0]
            out = M @ p.transpose(1, 0, 2).reshape(n_in, 3 * t)
            return out.reshape(-1, t, 3).transpose(1, 0, 2)
        raise ShapespaceError(f"{name} must have shape ({n_in}, 3) or (T, {n_in}, 3), got {p.shape}")

    def resample(self, vertices) -> np.ndarray:
        """Grid points of faces in correspondence with the template.

        Parameters
        ----------
        vertices : array_like, shape (n, 3) or (T, n, 3)
            Face vertices (mm).

        Returns
        -------
        ndarray, shape (N, 3) or (T, N, 3)
            Grid points, row-major (reshape to (rows, cols, 3) for the
            wavelet transform).
        """
        return self._apply(self.R, vertices, self.n_vertices, "vertices")

    def to_template(self, grid_points) -> np.ndarray:
        """Template vertices from grid points by bilinear interpolation.

        Parameters
        ----------
        grid_points : array_like, shape (N, 3) or (T, N, 3)
            Grid points (mm), row-major.

        Returns
        -------
        ndarray, shape (n, 3) or (T, n, 3)
        """
        return self._apply(self.G, grid_points, self.n_grid, "grid_points")

    def grid_uv(self) -> np.ndarray:
        """Parameter coordinates (N, 2) of the grid points."""
        return grid_uv(self.base, self.levels)

    def grid_faces(self) -> np.ndarray:
        """Triangles (2 (rows-1)(cols-1), 3) of the grid, int64.

        Each grid cell is split along its diagonal from (i, j) to
        (i+1, j+1); triangles are counter-clockwise in (u, v), so with
        u ~ x and v ~ y their normals point +z like the template's.
        """
        i, j = np.mgrid[0 : self.rows - 1, 0 : self.cols - 1]
        p00 = (i * self.cols + j).ravel()
        p01, p10, p11 = p00 + 1, p00 + self.cols, p00 + self.cols + 1
        return np.concatenate([np.stack([p00, p01, p11], axis=1), np.stack([p00, p11, p10], axis=1)]).astype(np.int64)

    # -- storage -----------------------------------------------------------
    def to_arrays(self, prefix="gi") -> dict:
        """Plain numpy arrays (no objects) for an npz model file, keys ``prefix_*``."""
        out = {
            f"{prefix}_base": np.asarray(self.base, dtype=np.int64),
            f"{prefix}_levels": np.asarray(self.levels, dtype=np.int64),
            f"{prefix}_uv": self.uv,
            f"{prefix}_hole_mask": self.hole_mask,
        }
        out.update(_csr_to_arrays(f"{prefix}_R", self.R))
        out.update(_csr_to_arrays(f"{prefix}_G", self.G))
        return out

    @classmethod
    def from_arrays(cls, arrays, prefix="gi") -> "GeometryImage":
        """Rebuild from :meth:`to_arrays` output (e.g. an opened npz file)."""
        for key in ("base", "levels", "uv", "hole_mask"):
            if f"{prefix}_{key}" not in arrays:
                raise ShapespaceError(f"geometry image arrays lack {prefix + '_' + key!r}")
        base = np.asarray(arrays[f"{prefix}_base"])
        if base.shape != (2,):
            raise ShapespaceError(f"geometry image {prefix}_base must have shape (2,), got {base.shape}")
        return cls(
            base.tolist(),
            int(np.asarray(arrays[f"{prefix}_levels"])),
            np.asarray(arrays[f"{prefix}_uv"]),
            _arrays_to_csr(arrays, f"{prefix}_R"),
            _arrays_to_csr(arrays, f"{prefix}_G"),
            np.asarray(arrays[f"{prefix}_hole_mask"]),
        )
