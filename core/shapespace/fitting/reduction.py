"""Big scans: reduce a dense scan to the density the fit can use, and measure exactly against all of it.

A face model has vertices about 2 mm apart and truncates its energy at tau
(10 mm); a photogrammetry cloud of 2 million points has them 0.3 mm apart. The
fit gains nothing from points much closer than the model's vertices, but every
one of them costs time and memory (normals, k-d trees, queries). So a dense scan
is reduced to one point per cubic voxel of edge :func:`reduction_spacing` (three
quarters of the model's median edge, at most tau / 5): the centroid of the voxel's points
(a cloud) or the area-weighted centroid of the triangles whose centres lie in it
(a mesh; large triangles are sampled first), with the mean normal of the voxel's
triangles. Averaging also lowers the scan's noise.

The outputs stay exact against the whole scan: :class:`VoxelIndex` keeps, per
voxel, which input points (or triangles) it holds and how far they reach from
its centroid, so the distance of a fitted vertex to the nearest input point (or
triangle) is found among the few voxels that can hold it (a k-d tree over the
voxel centroids, the tree the fit uses), not by a search of all of them.

A scan that is not denser than the spacing (fewer than two input points per
voxel), or small (fewer than 200,000 points or triangles), is not reduced: its
fit is exactly what it was.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ShapespaceError
from ..threads import kdtree_workers

__all__ = ["reduction_spacing", "reduce_scan", "ReducedScan", "VoxelIndex",
           "SPACING_FRACTION", "TAU_FRACTION", "MIN_POINTS_PER_VOXEL", "MIN_SCAN_SIZE"]

#: the voxel edge is at most this fraction of the model's median edge length ...
SPACING_FRACTION = 0.75
#: ... and at most this fraction of tau
TAU_FRACTION = 0.2
#: a scan is reduced only when it has at least this many points (or triangles) per voxel on average ...
MIN_POINTS_PER_VOXEL = 2.0
#: ... and at least this many points (or triangles) in all: smaller scans cost little as they are
MIN_SCAN_SIZE = 200_000
#: points handled per block (bounds temporary memory to a few tens of MB)
_BLOCK = 1 << 20
#: query points per block of the exact distance search
_QUERY_BLOCK = 8192


def model_spacing(model) -> float:
    """Median edge length (mm, model frame) of the model's mesh, shape () float."""
    cache = model.__dict__.setdefault("_reduction_cache", {})
    if "spacing" not in cache:
        v, f = np.asarray(model.mean_, dtype=np.float64), np.asarray(model.faces_)
        edges = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2)
        cache["spacing"] = float(np.median(edges))
    return cache["spacing"]


def reduction_spacing(model, tau: float) -> float:
    """Voxel edge (mm) to which a dense scan is reduced for fitting ``model`` with truncation ``tau``.

    ``min(SPACING_FRACTION * median model edge, TAU_FRACTION * tau)``: the scan
    keeps somewhat more points than the model has vertices where it covers
    the model (each the mean of all the points in its voxel, so less noisy
    than any of them), and many points within tau of every vertex (the
    measurements behind the fractions: docs/performance.md, "Big scans").
    """
    return float(min(SPACING_FRACTION * model_spacing(model), TAU_FRACTION * float(tau)))


# ----------------------------------------------------------------------------
# voxel groups
# ----------------------------------------------------------------------------
def _voxel_keys(positions: np.ndarray, spacing: float) -> np.ndarray:
    """One int64 key per row of ``positions`` (n, 3): its voxel's index, in blocks."""
    lo = np.array([positions[:, k].min() for k in range(3)])     # by column: faster than axis=0
    hi = np.array([positions[:, k].max() for k in range(3)])
    dims = np.floor((hi - lo) / spacing).astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0 ** 62:
        raise ShapespaceError(f"scan too large for {spacing:g} mm voxels ({dims.tolist()} voxels across)")
    keys = np.empty(len(positions), dtype=np.int64)
    for s in range(0, len(positions), _BLOCK):
        ijk = np.floor((positions[s:s + _BLOCK] - lo) / spacing).astype(np.int64)
        np.minimum(ijk, dims - 1, out=ijk)
        keys[s:s + _BLOCK] = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    return keys


@dataclass
class _Groups:
    """Items sorted by voxel: ``order`` (n,) item indices, ``starts`` (k + 1,) offsets into it."""

    order: np.ndarray
    starts: np.ndarray

    @property
    def n_voxels(self) -> int:
        return len(self.starts) - 1

    def counts(self) -> np.ndarray:
        return np.diff(self.starts)

    def blocks(self):
        """Slices ``(a, b, v0, v1)`` of the sorted items covering whole voxels ``v0:v1``, ~_BLOCK items each."""
        v0 = 0
        k = self.n_voxels
        while v0 < k:
            v1 = int(np.searchsorted(self.starts, self.starts[v0] + _BLOCK, side="right")) - 1
            v1 = min(max(v1, v0 + 1), k)
            yield int(self.starts[v0]), int(self.starts[v1]), v0, v1
            v0 = v1

    def summarise(self, positions: np.ndarray, weights=None, radius=None, values=None):
        """Per voxel, in one pass over the items: centre, reach and sums.

        Parameters
        ----------
        positions : ndarray (n, 3)
        weights : ndarray (n,), optional
            The centre is the weighted mean of the positions (default: the mean).
        radius : ndarray (n,), optional
            Each item's extent around its position (a triangle's enclosing radius).
        values : ndarray (n, c), optional
            Per-item values to sum per voxel (e.g. triangle normals times area).

        Returns
        -------
        centres : ndarray (k, 3)
        reach : ndarray (k,)
            Largest distance from a voxel's centre to its items' points.
        sums : ndarray (k, c) or None
        """
        k = self.n_voxels
        centres, reach = np.empty((k, 3)), np.empty(k)
        sums = None if values is None else np.empty((k, values.shape[1]))
        counts = self.counts()
        for a, b, v0, v1 in self.blocks():
            idx = self.order[a:b]
            seg = self.starts[v0:v1] - a
            pos = positions[idx]
            if weights is None:
                c = np.add.reduceat(pos, seg, axis=0) / counts[v0:v1, None]
            else:
                w = weights[idx]
                c = np.add.reduceat(pos * w[:, None], seg, axis=0)
                c /= np.maximum(np.add.reduceat(w, seg), 1e-300)[:, None]
            centres[v0:v1] = c
            pos -= np.repeat(c, counts[v0:v1], axis=0)
            d = np.sqrt(np.einsum("ij,ij->i", pos, pos))
            if radius is not None:
                d += radius[idx]
            reach[v0:v1] = np.maximum.reduceat(d, seg)
            if values is not None:
                sums[v0:v1] = np.add.reduceat(values[idx], seg, axis=0)
        return centres, reach * (1 + 1e-12) + 1e-12, sums


def _group(positions: np.ndarray, spacing: float) -> _Groups:
    """Sort the rows of ``positions`` (n, 3) by voxel."""
    keys = _voxel_keys(positions, spacing)
    order = np.argsort(keys)
    if len(order) < 2 ** 31:
        order = order.astype(np.int32)
    sorted_keys = keys[order]
    del keys
    first = np.flatnonzero(sorted_keys[1:] != sorted_keys[:-1]) + 1
    del sorted_keys
    return _Groups(order, np.r_[0, first, len(order)].astype(np.int64))


# ----------------------------------------------------------------------------
# exact distances through the voxels
# ----------------------------------------------------------------------------
class VoxelIndex:
    """Exact distance from query points to a scan's points or triangles, through voxel groups.

    Voxel ``w`` holds input items (points, or triangles by their centre) within
    ``reach[w]`` of its centre ``centres[w]``. For a query ``q``: its nearest
    voxel centre's items give an upper bound ``D`` on its distance; an item
    nearer than ``D`` lies in a voxel with ``|q - centres[w]| - reach[w] < D``,
    and every such voxel is within ``D + max(reach)`` of ``q`` (one ball query
    of the k-d tree over the centres). The minimum over those voxels' items is
    the exact distance, as a search over all items would give.

    Parameters
    ----------
    groups : _Groups
        Items sorted by voxel.
    centres : ndarray (k, 3)
        One point per voxel inside its items' hull (mm).
    reach : ndarray (k,)
        Largest distance from a voxel's centre to any point of its items (mm).
    item_distance : callable(points (p, 3), items (p,), bound (p,) or None) -> ndarray (p,)
        Exact distance of points to items (where it may be below ``bound``;
        elsewhere anything not below it).
    tree : cKDTree, optional
        Of ``centres`` (the fit's tree, when the fit uses the centres).
    extra : callable(points (q, 3), bound (q,)) -> ndarray (q,), optional
        ``min(bound, exact distance)`` to items kept outside the voxels (a
        mesh's large triangles); the result is the smaller of the two.
    """

    def __init__(self, groups, centres, reach, item_distance, tree=None, extra=None):
        self.groups, self.centres, self.reach = groups, centres, reach
        self.item_distance, self.extra = item_distance, extra
        self.tree = cKDTree(centres) if tree is None else tree
        self.max_reach = float(reach.max()) if len(reach) else 0.0
        self.pairs = 0           # item distances evaluated by the last distance() call

    def _voxel_items(self, voxels: np.ndarray):
        """Items of ``voxels`` (p,): (position in ``voxels`` of each item, item indices)."""
        st = self.groups.starts
        counts = st[voxels + 1] - st[voxels]
        owner = np.repeat(np.arange(len(voxels)), counts)
        offset = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        return owner, self.groups.order[st[voxels][owner] + offset]

    def distance(self, points) -> np.ndarray:
        """Exact distance (q,) mm from every row of ``points`` (q, 3) to the nearest item; NaN rows give NaN."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(p), np.nan)
        ok = np.flatnonzero(np.isfinite(p).all(axis=1))
        self.pairs = 0
        for s in range(0, len(ok), _QUERY_BLOCK):
            rows = ok[s:s + _QUERY_BLOCK]
            out[rows] = self._block(p[rows])
        return out

    def _block(self, q: np.ndarray) -> np.ndarray:
        workers = kdtree_workers()
        _, near = self.tree.query(q, k=1, workers=workers)
        owner, items = self._voxel_items(near)
        best = np.full(len(q), np.inf)
        np.minimum.at(best, owner, self.item_distance(q[owner], items))
        if self.extra is not None:
            # only where an outside item may beat the nearest voxel's: the same minimum
            best = self.extra(q, best)
        lists = self.tree.query_ball_point(q, best + self.max_reach, workers=workers)
        n = np.fromiter((len(x) for x in lists), np.int64, len(lists))
        vox = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(n.sum()))
        row = np.repeat(np.arange(len(q)), n)
        gap = np.linalg.norm(q[row] - self.centres[vox], axis=1) - self.reach[vox]
        keep = (gap < best[row]) & (vox != near[row])
        row, vox = row[keep], vox[keep]
        owner, items = self._voxel_items(vox)
        rows = row[owner]
        if len(rows):
            np.minimum.at(best, rows, self.item_distance(q[rows], items, best[rows]))
        self.pairs += len(rows) + len(owner)
        return best


def _point_distance(points: np.ndarray):
    def dist(q, items, bound=None):
        return np.linalg.norm(q - points[items], axis=1)
    return dist


def _triangle_distance(vertices: np.ndarray, faces: np.ndarray, centre: np.ndarray, radius: np.ndarray):
    """Exact point-triangle distances, skipping pairs whose enclosing ball is farther than ``bound``."""
    from ..geometry.triangles import Triangles

    def dist(q, items, bound=None):
        out = np.full(len(q), np.inf)
        rows = np.arange(len(q))
        if bound is not None:
            lower = np.linalg.norm(q - centre[items], axis=1) - radius[items]
            rows = np.flatnonzero(lower < bound)
        if not len(rows):
            return out
        uniq, local = np.unique(items[rows], return_inverse=True)
        tri = Triangles(vertices[faces[uniq]])
        for s in range(0, len(rows), 8192):
            r = rows[s:s + 8192]
            out[r] = tri.distance(q[r], local[s:s + 8192])
        return out
    return dist


# ----------------------------------------------------------------------------
# the reduced scan
# ----------------------------------------------------------------------------
@dataclass
class ReducedScan:
    """A dense scan reduced for fitting, with an exact distance to the whole scan.

    Attributes
    ----------
    points : ndarray (k, 3)
        One point per occupied voxel (mm): the fit's scan points.
    normals : ndarray (k, 3) or None
        Unit normals (a mesh: the voxel's mean triangle normal); None for a
        cloud (estimated by the fit from the reduced points).
    spacing_mm : float
        Voxel edge.
    n_input : int
        Input points (a cloud) or triangles (a mesh).
    kind : str
        ``"cloud"`` or ``"mesh"``.
    index : VoxelIndex
        Exact distances to the input points or triangles.
    tree : cKDTree or None
        Of ``points`` (shared with the fit), when ``index`` uses it.
    large_triangles : int
        Mesh triangles larger than a voxel, sampled for the fit and measured
        outside the voxels.
    """

    points: np.ndarray
    normals: np.ndarray | None
    spacing_mm: float
    n_input: int
    kind: str
    index: VoxelIndex
    tree: cKDTree | None = None
    large_triangles: int = 0

    def report(self) -> dict:
        """What the reduction did, for the fit report (JSON-ready)."""
        what = "points" if self.kind == "cloud" else "triangles"
        return {"reduced": True, "spacing_mm": float(self.spacing_mm), f"input_{what}": int(self.n_input),
                "points_used": int(len(self.points)),
                "method": ("voxel centroids of the points" if self.kind == "cloud" else
                           "voxel centroids of the triangles (area-weighted, large ones sampled)"),
                **({"large_triangles": int(self.large_triangles)} if self.kind == "mesh" else {})}

    def distance(self, points) -> np.ndarray:
        """Exact distance (q,) mm to the whole scan: its nearest point (cloud) or triangle (mesh)."""
        return self.index.distance(points)


def not_reduced(spacing_mm: float, n_input: int, points_used: int, kind: str) -> dict:
    """The report entry of a scan that was not denser than the spacing (JSON-ready)."""
    what = "points" if kind == "cloud" else "triangles"
    return {"reduced": False, "spacing_mm": float(spacing_mm), f"input_{what}": int(n_input),
            "points_used": int(points_used)}


def reduce_scan(scan, spacing_mm: float, force: bool = False) -> ReducedScan | None:
    """Reduce a dense scan to one point per voxel of edge ``spacing_mm``.

    Parameters
    ----------
    scan : Scan
        In mm; a mesh when it has triangles.
    spacing_mm : float
        Voxel edge (mm), e.g. :func:`reduction_spacing`.
    force : bool
        Reduce even a scan with fewer than ``MIN_SCAN_SIZE`` input points
        (or triangles), or fewer than ``MIN_POINTS_PER_VOXEL`` per voxel.

    Returns
    -------
    ReducedScan or None
        None when the scan is small or not denser than the spacing (and not
        ``force``): then fit it as it is.
    """
    if not spacing_mm > 0:
        raise ShapespaceError(f"reduction spacing must be > 0 mm, got {spacing_mm}")
    if not force and len(scan.points if scan.faces is None else scan.faces) < MIN_SCAN_SIZE:
        return None
    if scan.faces is None:
        return _reduce_cloud(scan.points, spacing_mm, force)
    return _reduce_mesh(scan.points, scan.faces, spacing_mm, force)


def _reduce_cloud(points: np.ndarray, h: float, force: bool):
    groups = _group(points, h)
    if not force and len(points) < MIN_POINTS_PER_VOXEL * groups.n_voxels:
        return None
    centres, reach, _ = groups.summarise(points)
    tree = cKDTree(centres)
    index = VoxelIndex(groups, centres, reach, _point_distance(points), tree=tree)
    return ReducedScan(centres, None, h, len(points), "cloud", index, tree)


def _triangle_geometry(vertices, faces):
    """Centres (F, 3), radii (F,) (largest centre-corner distance), cross products (F, 3), in blocks."""
    n = len(faces)
    centre, radius, cross = np.empty((n, 3)), np.empty(n), np.empty((n, 3))
    for s in range(0, n, _BLOCK):
        c = vertices[faces[s:s + _BLOCK]]                       # (b, 3, 3)
        m = c.mean(axis=1)
        centre[s:s + _BLOCK] = m
        radius[s:s + _BLOCK] = np.linalg.norm(c - m[:, None], axis=2).max(axis=1)
        cross[s:s + _BLOCK] = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    return centre, radius, cross


def _large_triangle_samples(vertices, faces, large, area2, h):
    """Area-uniform samples of the triangles ``large`` (about two per h^2): positions, weights, normals."""
    per = np.maximum(np.ceil(0.5 * area2[large] / (h * h)), 1).astype(np.int64)
    owner = np.repeat(large, per)
    share = np.repeat(1.0 / per, per)
    rng = np.random.default_rng(0)
    corners = vertices[faces[owner]]
    r1, r2 = np.sqrt(rng.random(len(owner)))[:, None], rng.random(len(owner))[:, None]
    samples = (1 - r1) * corners[:, 0] + r1 * (1 - r2) * corners[:, 1] + r1 * r2 * corners[:, 2]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return samples, area2[owner] * share, cross * share[:, None]


def _unit(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, length, out=np.zeros_like(v), where=length > 0)


def _reduce_mesh(vertices: np.ndarray, faces: np.ndarray, h: float, force: bool):
    centre, radius, cross = _triangle_geometry(vertices, faces)
    area2 = np.linalg.norm(cross, axis=1)
    small = np.flatnonzero(radius <= h)
    large = np.flatnonzero(radius > h)
    if len(small) == 0:
        return None
    groups = _group(centre[small], h)
    if not force and len(small) < MIN_POINTS_PER_VOXEL * groups.n_voxels:
        return None
    # the fit's points: per voxel, the area-weighted centroid of the small triangles' centres (and of
    # samples of the large ones); normals: the voxel's area-weighted mean triangle normal
    centres, reach, nsum = groups.summarise(centre[small], area2[small], radius[small], cross[small])
    tri_dist = _triangle_distance(vertices, faces[small], centre[small], radius[small])
    if not len(large):
        tree = cKDTree(centres)                 # one tree for the fit and the outputs
        index = VoxelIndex(groups, centres, reach, tri_dist, tree=tree)
        return ReducedScan(centres, _unit(nsum), h, len(faces), "mesh", index, tree)
    from ..geometry.triangles import TriangleDistance
    index = VoxelIndex(groups, centres, reach, tri_dist, extra=TriangleDistance(vertices, faces[large]).distance)
    sp, sw, sn = _large_triangle_samples(vertices, faces, large, area2, h)
    pos = np.concatenate([centre[small], sp])
    fit_groups = _group(pos, h)
    points, _, nsum = fit_groups.summarise(pos, np.concatenate([area2[small], sw]),
                                           values=np.concatenate([cross[small], sn]))
    return ReducedScan(points, _unit(nsum), h, len(faces), "mesh", index, None, large_triangles=len(large))
