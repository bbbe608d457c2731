"""Exact distances from points to a triangle mesh.

:class:`Triangles` evaluates point-triangle distances for given pairs;
:class:`TriangleDistance` finds each query point's nearest triangle with a
k-d tree over points sampled on the triangles, then proves that no other
triangle can be nearer, so the answer equals a brute-force search over all
triangles. :func:`surface_distance` is the one-call form (to the nearest
scan point when there are no triangles).
"""
from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ShapespaceError
from ..threads import kdtree_workers
from .arrays import faces_array, points_array

__all__ = ["Triangles", "TriangleDistance", "enclosing_balls", "surface_distance"]

# pairs (point, triangle) evaluated per block: bounds temporary memory
_PAIR_BLOCK = 1 << 20
# pairs per vectorised distance evaluation: temporaries stay in cache
_CACHE_BLOCK = 8192
# samples cover at most this multiple of the median triangle radius
_COVER_FACTOR = 1.0
# a triangle whose smallest height is below this fraction of its longest
# edge is treated as the union of its edges (error <= that height)
_DEGENERATE_HEIGHT = 1e-8


def _dot(u, v) -> np.ndarray:
    """Row-wise dot product of coordinate triples ``(x, y, z)`` of 1-D arrays."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _segment_sq(ap, ab, inv_len2: np.ndarray) -> np.ndarray:
    """Squared distance of points to segments ``[a, a + ab]``.

    Parameters
    ----------
    ap : tuple of 3 ndarray (q,)
        Point minus segment start, by coordinate.
    ab : tuple of 3 ndarray (q,)
        Segment vector, by coordinate.
    inv_len2 : ndarray (q,)
        ``1 / |ab|^2``, 0 for a zero-length segment (a point).
    """
    t = _dot(ap, ab) * inv_len2
    np.clip(t, 0.0, 1.0, out=t)
    rx, ry, rz = (ap[i] - t * ab[i] for i in range(3))
    return rx * rx + ry * ry + rz * rz


def _cross_rows(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross products (3, F) of coordinate rows ``u``, ``v`` (3, F)."""
    return np.stack([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


class Triangles:
    """Per-triangle data for exact distance queries, packed in one array.

    Column ``t`` of :attr:`data` (28, F) holds corner ``a`` (rows 0-2);
    edges ``e0 = b - a``, ``e1 = c - b``, ``e2 = a - c`` (3-11); their
    reciprocal squared lengths, 0 for zero-length edges (12-14); the unit
    normal, zero for degenerate triangles (15-17); the inward in-plane edge
    normals ``normal x e_i`` (18-26); and 1.0 where the triangle has a usable
    plane (27). One gather per query pair fetches everything, and every
    quantity is a contiguous 1-D array.
    """

    def __init__(self, corners: np.ndarray):
        # built row by row in the packed (28, F) layout: no (F, 3) temporaries, no transpose
        data = self.data = np.empty((28, len(corners)))
        data[0:3] = corners[:, 0].T
        np.subtract(corners[:, 1].T, data[0:3], out=data[3:6])        # e0 = b - a
        np.subtract(corners[:, 2].T, corners[:, 1].T, out=data[6:9])  # e1 = c - b
        np.subtract(data[0:3], corners[:, 2].T, out=data[9:12])       # e2 = a - c
        e0, e1, e2 = data[3:6], data[6:9], data[9:12]
        len2 = np.stack([_dot(e, e) for e in (e0, e1, e2)])
        data[12:15] = 0.0
        np.divide(1.0, len2, out=data[12:15], where=len2 > 0)
        longest2 = len2.max(axis=0)
        normal = _cross_rows(e0, -e2)
        nlen = np.sqrt(_dot(normal, normal))
        # smallest height = |n| / longest edge, relative to the longest edge
        flat = nlen > _DEGENERATE_HEIGHT * longest2
        unit = data[15:18]
        unit[:] = 0.0
        np.divide(normal, nlen, out=unit, where=flat)
        data[18:21] = _cross_rows(unit, e0)
        data[21:24] = _cross_rows(unit, e1)
        data[24:27] = _cross_rows(unit, e2)
        data[27] = flat

    def distance(self, p: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """Exact distance of points ``p`` (q, 3) to triangles ``tri`` (q,), mm.

        The nearest point of a triangle is either inside it (the distance is
        then the distance to its plane) or on one of its three edges. The
        inside test uses the sign of the in-plane distance to each edge line,
        which stays accurate for thin triangles; degenerate triangles (no
        usable plane) are the union of their edges.
        """
        g = self.data[:, tri]
        e0, e1, e2 = g[3:6], g[6:9], g[9:12]
        ap = tuple(p[:, i] - g[i] for i in range(3))
        bp = tuple(ap[i] - e0[i] for i in range(3))
        cp = tuple(bp[i] - e1[i] for i in range(3))
        d2 = np.minimum(_segment_sq(ap, e0, g[12]), _segment_sq(bp, e1, g[13]))
        np.minimum(d2, _segment_sq(cp, e2, g[14]), out=d2)
        inside = ((g[27] > 0) & (_dot(ap, g[18:21]) >= 0)
                  & (_dot(bp, g[21:24]) >= 0) & (_dot(cp, g[24:27]) >= 0))
        plane = _dot(ap, g[15:18])
        return np.sqrt(np.where(inside, np.minimum(d2, plane * plane), d2))


def enclosing_balls(corners: np.ndarray):
    """Smallest enclosing ball of each triangle.

    Its centre is the circumcentre of an acute triangle, else the midpoint
    of the longest edge (this also covers degenerate triangles).

    Parameters
    ----------
    corners : ndarray (F, 3, 3)
        Triangle, corner, xyz.

    Returns
    -------
    beta : ndarray (F, 3)
        Barycentric weights of the centre (non-negative, summing to 1).
    radius : ndarray (F,)
        Largest distance from the centre to a corner, mm.
    """
    # coordinate rows (3, F) of the corners, and the squared lengths (3, F) of the sides
    # opposite a, b, c
    a, b, c = corners[:, 0].T, corners[:, 1].T, corners[:, 2].T
    s2 = np.stack([_dot(d, d) for d in (c - b, a - c, b - a)])
    w = s2 * (s2.sum(axis=0) - 2.0 * s2)
    total = w.sum(axis=0)
    acute = (w > 0).all(axis=0) & (total > 0)
    beta = np.full(w.shape, 1.0 / 3.0)
    np.divide(w, total, out=beta, where=acute)
    longest = np.argmax(s2, axis=0)
    blunt = ~acute & (s2.max(axis=0) > 0)
    beta[:, blunt] = 0.5
    beta[longest[blunt], np.flatnonzero(blunt)] = 0.0     # corner opposite the longest side
    centre = beta[0] * a + beta[1] * b + beta[2] * c
    r2 = np.maximum(np.maximum(_dot(a - centre, a - centre), _dot(b - centre, b - centre)),
                    _dot(c - centre, c - centre))
    return np.ascontiguousarray(beta.T), np.sqrt(r2)


def _subdivision_samples(corners, beta, radius, m):
    """Cover points of the regular ``m``-fold subdivision of each triangle.

    A triangle is split into ``m**2`` sub-triangles, all congruent to it
    scaled by ``1 / m`` (half of them point-reflected); each gets the centre
    of its smallest enclosing ball as sample.

    Parameters
    ----------
    corners : ndarray (F, 3, 3)
        Triangle, corner, xyz.
    beta, radius : ndarray (F, 3), (F,)
        Enclosing balls, from :func:`enclosing_balls`.
    m : ndarray (F,) int >= 1
        Subdivisions per edge.

    Returns
    -------
    samples : ndarray (S, 3)
    owner : ndarray (S,) int64
        Triangle index of each sample.
    radius : ndarray (S,)
        Largest distance from a sample to its sub-triangle's points, mm.
    """
    samples, owners, radii = [], [], []
    for mm in np.unique(m):
        tri = np.flatnonzero(m == mm)
        i, j = np.meshgrid(np.arange(mm), np.arange(mm), indexing="ij")
        up, down = (i + j <= mm - 1), (i + j <= mm - 2)
        bu, bv = beta[tri, 1][:, None], beta[tri, 2][:, None]   # (T, 1)
        u = np.concatenate([i[up] + bu, i[down] + 1 - bu], axis=1) / mm
        v = np.concatenate([j[up] + bv, j[down] + 1 - bv], axis=1) / mm
        a = corners[tri, 0][:, None]
        pts = (a + u[..., None] * (corners[tri, 1] - corners[tri, 0])[:, None]
               + v[..., None] * (corners[tri, 2] - corners[tri, 0])[:, None])
        samples.append(pts.reshape(-1, 3))
        owners.append(np.repeat(tri, u.shape[1]))
        radii.append(np.repeat(radius[tri] / mm, u.shape[1]))
    return (np.concatenate(samples), np.concatenate(owners).astype(np.int64),
            np.concatenate(radii))


def _cover_plan(radius: np.ndarray, factor: float | None = None,
                max_per_edge: int = 16) -> np.ndarray:
    """Subdivisions per edge so that samples cover at most ``factor`` x median.

    Parameters
    ----------
    radius : ndarray (F,)
        Smallest enclosing radius of each triangle, mm.
    factor : float, optional
        Target cover radius relative to the median triangle radius (default
        ``_COVER_FACTOR``).
    max_per_edge : int
        Cap on subdivisions per edge (bounds the sample count).

    Returns
    -------
    ndarray (F,) int
        Subdivisions per edge (>= 1); triangle ``t`` gets ``m[t]**2`` samples,
        each covering ``radius[t] / m[t]``.
    """
    target = (factor or _COVER_FACTOR) * float(np.median(radius))
    if target <= 0.0:
        target = float(radius.max())
    if target <= 0.0:
        return np.ones(len(radius), dtype=np.int64)
    return np.clip(np.ceil(radius / target), 1, max_per_edge).astype(np.int64)


class TriangleDistance:
    """Exact distance from query points to a triangle mesh, reusable.

    Every triangle is covered by sample points: the centre of its smallest
    enclosing ball, or for triangles larger than the median those of the
    sub-triangles ("pieces") of a regular subdivision. Every point of a
    piece lies within ``rho`` of its sample (``cover`` is the largest
    ``rho``), so a piece whose sample is ``s`` away is at least ``s - rho``
    away, and a triangle is as near as its nearest piece.

    For a query point the triangles of its ``k`` nearest samples are
    candidates (pruned by that bound before the exact evaluation). A piece
    whose sample is not among them is at least ``D_k - cover`` away (``D_k``
    the k-th sample distance). Where that bound is below the best distance
    ``d`` found, the triangles of all samples within ``d + cover`` are
    checked too (a ball query). The result equals a search over all
    triangles.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
        Mesh vertices, mm (finite).
    faces : array_like, shape (F, 3), F >= 1
        Triangles; zero-area triangles are allowed.
    k : int
        Candidate samples per query point in the first round.
    """

    def __init__(self, vertices, faces, k: int = 24):
        v = points_array(vertices, "scan_points", allow_nan=False)
        f = faces_array(faces, len(v))
        if len(f) == 0:
            raise ShapespaceError("scan_faces: no triangles")
        corners = v[f]
        self.triangles = Triangles(corners)
        beta, radius = enclosing_balls(corners)
        samples, self.owner, rho = _subdivision_samples(
            corners, beta, radius, _cover_plan(radius))
        # rounding: every triangle point is within rho of a sample
        self.sample_radius = rho * (1 + 1e-12)
        # sliding-midpoint splits: faster to build, the same answers (the tree is queried once or twice)
        self.tree = cKDTree(samples, balanced_tree=False)
        self._leaf_rank = np.empty(self.tree.n, dtype=np.int64)
        self._leaf_rank[self.tree.indices] = np.arange(self.tree.n)
        self.cover = float(self.sample_radius.max())
        self.k = int(min(max(k, 1), self.tree.n))
        extent = float(np.ptp(v, axis=0).max())
        # slack for rounding in the bounds, relative to the mesh size
        self._slack = 1e-9 * (extent + self.cover) + 1e-12

    def distance(self, points, bound=None) -> np.ndarray:
        """Distance of each point to the nearest triangle.

        Parameters
        ----------
        points : array_like, shape (q, 3)
            Query points, mm; rows with NaN give NaN.
        bound : ndarray (q,), optional
            Known upper bounds (mm, finite): the answer is then
            ``min(distance, bound)``, the same value, found without the
            triangles that cannot beat the bound (rows far from the mesh
            cost one nearest-sample query).

        Returns
        -------
        ndarray, shape (q,)
            Distances, mm.
        """
        p = points_array(points, "points")
        out = np.full(len(p), np.nan)
        ok = np.flatnonzero(np.isfinite(p).all(axis=1))
        if ok.size == 0:
            return out
        q = p[ok]
        if bound is not None:
            return self._bounded(q, np.asarray(bound, dtype=np.float64)[ok], ok, out)
        best, dk_last, first = self._nearest(q, self.k, None)
        if self.k < self.tree.n:
            unsure = np.flatnonzero(dk_last - self.cover - self._slack < best)
            # in k-d tree leaf order of their nearest sample: coherent queries
            unsure = unsure[np.argsort(self._leaf_rank[first[unsure]], kind="stable")]
            if unsure.size:
                best[unsure] = self._second_round(q[unsure], best[unsure])
        out[ok] = best
        return out

    def _bounded(self, q: np.ndarray, bound: np.ndarray, ok: np.ndarray, out: np.ndarray) -> np.ndarray:
        """:meth:`distance` of the finite rows ``ok`` (q, 3) with upper bounds ``bound`` (q,) into ``out``."""
        best = bound.copy()
        # a triangle is at least (distance to its nearest sample) - cover away: most rows stop here
        d1, i1 = self.tree.query(q, k=1, workers=kdtree_workers())
        rows = np.flatnonzero(d1 - self.cover - self._slack < best)
        if rows.size:
            sub, dk_last, _ = self._nearest(q[rows], self.k, best[rows])
            best[rows] = sub
            if self.k < self.tree.n:
                unsure = rows[dk_last - self.cover - self._slack < sub]
                unsure = unsure[np.argsort(self._leaf_rank[i1[unsure]], kind="stable")]
                if unsure.size:
                    best[unsure] = self._second_round(q[unsure], best[unsure])
        out[ok] = best
        return out

    def _second_round(self, p: np.ndarray, best: np.ndarray) -> np.ndarray:
        """Check every triangle with a sample within ``best + cover``."""
        r = best + self.cover + self._slack
        counts = self.tree.query_ball_point(p, r, return_length=True, workers=kdtree_workers())
        ends = np.cumsum(counts)
        out = best.copy()
        s = 0
        while s < len(p):
            # a run of points whose balls together hold about one pair block
            base = ends[s - 1] if s else 0
            e = max(s + 1, int(np.searchsorted(ends, base + _PAIR_BLOCK, side="right")))
            lists = self.tree.query_ball_point(p[s:e], r[s:e], workers=kdtree_workers())
            n = counts[s:e]
            samp = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(n.sum()))
            rows = np.repeat(np.arange(s, e), n)
            gap = p[rows] - self.tree.data[samp]
            lower = np.sqrt((gap * gap).sum(axis=1)) - self.sample_radius[samp] - self._slack
            keep = np.flatnonzero(lower < out[rows])
            if keep.size:
                np.minimum.at(out, rows[keep], self._pairs(p[rows[keep]], self.owner[samp[keep]]))
            s = e
        return out

    def _nearest(self, p: np.ndarray, k: int, best):
        """Exact minimum over the triangles of the ``k`` nearest samples.

        Parameters
        ----------
        p : ndarray (q, 3)
        k : int
        best : ndarray (q,) or None
            Known upper bounds on the distances (prune with them).

        Returns
        -------
        best : ndarray (q,)
        dk_last : ndarray (q,)
            Distance of each point's k-th nearest sample.
        first : ndarray (q,) int
            Index of each point's nearest sample.
        """
        out, last = np.empty(len(p)), np.empty(len(p))
        first = np.empty(len(p), dtype=np.int64)
        block = max(1, _PAIR_BLOCK // k)
        for s in range(0, len(p), block):
            q = p[s:s + block]
            dk, ik = self.tree.query(q, k=k, workers=kdtree_workers())
            dk, ik = dk.reshape(len(q), k), ik.reshape(len(q), k)
            known = None if best is None else best[s:s + block]
            out[s:s + block] = self._candidates(q, dk, ik, known)
            last[s:s + block] = dk[:, -1]
            first[s:s + block] = ik[:, 0]
        return out, last, first

    def _candidates(self, q, dk, ik, best) -> np.ndarray:
        """Exact minimum over candidate triangles, pruned by sample bounds.

        A candidate is evaluated only if its bound ``s - rho`` beats the best
        distance so far (``best``, or else that of the point's first few
        candidates).
        """
        tri = self.owner[ik]
        if best is None:
            head = min(4, ik.shape[1])
            rows = np.repeat(np.arange(len(q)), head)
            best = self._pairs(q[rows], tri[:, :head].ravel()).reshape(len(q), head).min(axis=1)
            dk, ik, tri = dk[:, head:], ik[:, head:], tri[:, head:]
        best = best.copy()
        lower = dk - self.sample_radius[ik] - self._slack
        row, col = np.nonzero(lower < best[:, None])
        if row.size:
            np.minimum.at(best, row, self._pairs(q[row], tri[row, col]))
        return best

    def _pairs(self, p: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """Point-triangle distances in cache-sized blocks, (q,)."""
        out = np.empty(len(p))
        for s in range(0, len(p), _CACHE_BLOCK):
            out[s:s + _CACHE_BLOCK] = self.triangles.distance(
                p[s:s + _CACHE_BLOCK], tri[s:s + _CACHE_BLOCK])
        return out


def surface_distance(points, scan_points, scan_faces=None) -> np.ndarray:
    """Distance from each point to the scan (paper Sec. 5.2, Surface Distance).

    Parameters
    ----------
    points : array_like, shape (n, 3)
        Points of the fitted model, mm; rows with NaN give NaN.
    scan_points : array_like, shape (m, 3)
        Scan vertices, mm (finite).
    scan_faces : array_like, shape (F, 3), optional
        Scan triangles. Without them (or with ``F == 0``) the distance is to
        the nearest scan point; with them it is the exact distance to the
        nearest triangle (vertices used by no triangle are ignored).

    Returns
    -------
    ndarray, shape (n,)
        Distances, mm.
    """
    p = points_array(points, "points")
    scan = points_array(scan_points, "scan_points", allow_nan=False)
    if len(scan) == 0:
        raise ShapespaceError("scan_points: empty scan")
    if scan_faces is not None:
        faces = faces_array(scan_faces, len(scan))
        if len(faces):
            return TriangleDistance(scan, faces).distance(p)
    out = np.full(len(p), np.nan)
    ok = np.isfinite(p).all(axis=1)
    if ok.any():
        out[ok] = cKDTree(scan).query(p[ok], workers=kdtree_workers())[0]
    return out

