"""The robust nearest-neighbour energy (paper Eq. 12) and the scan it measures against.

``E(F) = sum_i min(||f_i - p_NN(i)||^2, tau^2)`` over model vertices ``f_i``
and their nearest scan points ``p_NN(i)``; the truncation at ``tau`` (mm)
makes outliers, occluders and missing data cost a constant.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..align.spin import unoriented_normals
from ..errors import ShapespaceError
from ..threads import kdtree_workers
from ..surface import face_cross, sample_triangles


#: queries of fewer points than this run on one thread
_THREADED_QUERY = 2048


class ScanTarget:
    """Scan points with a KD-tree and normals, counting nearest-neighbour queries.

    Parameters
    ----------
    points : ndarray, shape (m, 3)
        Scan points in the frame where the energy is evaluated (mm).
    normals : ndarray, shape (m, 3), optional
        Unit normals of the scan at the points (estimated by local PCA of
        ``k_normals`` neighbours when None; their sign is irrelevant: the fits
        use them only through products in which it cancels).
    k_normals : int
        Neighbours for normal estimation.
    tree : cKDTree, optional
        A k-d tree of ``points`` already built (shared, not rebuilt).

    Attributes
    ----------
    n_queries : int
        Nearest-neighbour queries answered so far (points queried).
    """

    def __init__(self, points, normals=None, k_normals: int = 12, tree=None):
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ShapespaceError(f"scan must be a non-empty (m, 3) point set, got {points.shape}")
        self.points = points
        self.tree = cKDTree(points) if tree is None else tree
        self._normals = None if normals is None else np.asarray(normals, dtype=np.float64)
        self.k_normals = k_normals
        self.n_queries = 0

    @property
    def normals(self) -> np.ndarray:
        """Unit normals (m, 3), estimated on first use when not given."""
        if self._normals is None:
            self._normals = unoriented_normals(self.points, np.arange(len(self.points)),
                                               k=self.k_normals, tree=self.tree)
        return self._normals

    def nearest(self, x, bound: float = np.inf):
        """Nearest scan point of every row of ``x`` (n, 3).

        Parameters
        ----------
        x : ndarray (n, 3)
        bound : float
            Only neighbours closer than this (mm) are searched for; farther
            rows get an infinite distance and the index ``m`` (the number of
            scan points). Bounded queries are much faster for points far from
            the scan, and exact for the truncated energy when ``bound >= tau``.

        Returns
        -------
        dist2 : ndarray (n,)
            Squared distances, mm^2.
        index : ndarray (n,)
            Index of the nearest scan point.
        """
        # starting threads costs more than it saves on small queries (the local fit's refreshes)
        workers = 1 if len(x) < _THREADED_QUERY else kdtree_workers()
        d, i = self.tree.query(x, k=1, workers=workers, distance_upper_bound=bound)
        self.n_queries += len(x)
        return d * d, i

    def in_frame(self, similarity) -> "ScanTarget":
        """The same scan mapped by ``similarity`` (e.g. into the model frame), sharing this k-d tree.

        Its points and normals are mapped copies; its queries are mapped back
        and answered by this target's tree (distances scaled), so no tree is
        built for the new frame.
        """
        return _FramedTarget(self, similarity)

    def energy(self, x, tau: float, weights=None) -> float:
        """Truncated energy (Eq. 12) of the shape ``x`` (n, 3); mm^2."""
        d2, _ = self.nearest(x, bound=tau)
        t = np.minimum(d2, tau * tau)
        return float(t.sum() if weights is None else (weights * t).sum())

    def residuals(self, x, tau: float):
        """Energy, and the residuals ``f_i - p_NN(i)`` (zero where truncated).

        Returns
        -------
        energy : float
        residual : ndarray (n, 3)
            Gradient of the energy w.r.t. ``x`` is ``2 * residual``.
        d2 : ndarray (n,)
        index : ndarray (n,)
        """
        d2, idx = self.nearest(x, bound=tau)
        inside = d2 < tau * tau
        residual = np.zeros_like(x)
        residual[inside] = x[inside] - self.points[idx[inside]]
        energy = float(np.where(inside, d2, tau * tau).sum())
        return energy, residual, d2, idx


class _FramedTarget(ScanTarget):
    """A :class:`ScanTarget` seen through a similarity, answered by the original's k-d tree."""

    def __init__(self, target: ScanTarget, similarity):
        self.points = similarity.apply(target.points)
        self._normals = None
        self._source, self._similarity = target, similarity
        self.k_normals = target.k_normals
        self.tree = target.tree
        self.n_queries = 0
        self._back = similarity.inverse()
        self._scale = float(similarity.scale)

    @property
    def normals(self) -> np.ndarray:
        """The original's unit normals (estimated there on first use), rotated into this frame."""
        if self._normals is None:
            n = self._similarity.apply_vectors(self._source.normals)
            self._normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return self._normals

    def nearest(self, x, bound: float = np.inf):
        d2, i = super().nearest(self._back.apply(np.asarray(x, dtype=np.float64)), bound / self._scale)
        return d2 * (self._scale * self._scale), i


def scan_points_for_fit(scan, n_samples: int = 80000, rng=0):
    """Points and normals representing a :class:`~shapespace.io.scans.Scan` for fitting.

    A mesh is a surface, not only its vertices: its triangles are sampled
    uniformly by area (``n_samples`` points, plus the vertices) and each sample
    takes its triangle's normal. A point cloud is used as is (normals
    estimated later).

    Returns
    -------
    points : ndarray (m, 3), mm
    normals : ndarray (m, 3) or None
    """
    if scan.faces is None:
        return scan.points, None
    cross = face_cross(scan.points, scan.faces)
    area = np.linalg.norm(cross, axis=1)
    good = area > 0
    if not np.any(good):
        return scan.points, None
    samples, pick = sample_triangles(scan.points, scan.faces[good], n_samples, rng)
    normals = cross[good][pick] / area[good][pick, None]
    vn = scan.normals()
    used = np.zeros(len(scan.points), bool)
    used[scan.faces.ravel()] = True
    points = np.concatenate([samples, scan.points[used]])
    return points, np.concatenate([normals, vn[used]])
