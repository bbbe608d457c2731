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
from ..geometry.surface import face_cross, sample_triangles, vertex_normals


#: queries of fewer points than this run on one thread
_THREADED_QUERY = 2048
#: at most this many neighbours for an estimated normal (see ScanTarget.normal_neighbours)
MAX_NORMAL_NEIGHBOURS = 24
#: noise / (spacing / 2) below which a sparse cloud's estimated normals weigh their neighbours by distance
NORMAL_WIDTH_RATIO = 0.35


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
    sparse_mm : float
        A cloud whose point spacing exceeds this (mm) is sparse: its
        estimated normals weigh their neighbours by distance (see
        :meth:`normal_neighbours`). The fit passes the model's vertex
        spacing (:func:`~shapespace.fitting.reduction.reduction_spacing`);
        the default, inf, never weighs.

    Attributes
    ----------
    n_queries : int
        Nearest-neighbour queries answered so far (points queried).
    """

    def __init__(self, points, normals=None, k_normals: int = 12, tree=None, sparse_mm: float = np.inf):
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ShapespaceError(f"scan must be a non-empty (m, 3) point set, got {points.shape}")
        self.points = points
        # sliding-midpoint splits: faster to build than a balanced tree, queries as fast
        self.tree = cKDTree(points, balanced_tree=False) if tree is None else tree
        self._normals = None if normals is None else np.asarray(normals, dtype=np.float64)
        self._estimate_buffer = self._estimated = None     # normals estimated so far (normals_at)
        self.k_normals = k_normals
        self.sparse_mm = float(sparse_mm)
        self.n_queries = 0

    @property
    def normals(self) -> np.ndarray:
        """Unit normals (m, 3), estimated on first use when not given.

        From the ``k_normals`` nearest points, or from more on a noisy cloud
        (:meth:`normal_neighbours`): a plane through a few noisy points
        tilts with the noise. The fits ask :meth:`normals_at` for the points
        they use only.
        """
        if self._normals is None:
            missing = np.arange(len(self.points)) if self._estimated is None else np.flatnonzero(~self._estimated)
            self.normals_at(missing)
            self._normals = self._estimate_buffer
        return self._normals

    def normals_at(self, idx) -> np.ndarray:
        """Unit normals (p, 3) of the scan points ``idx`` (p,), estimated on first use of each.

        A fit touches only the scan points nearest to its vertices (on a
        whole-head cloud about a third of them): estimating the normals of
        those alone, once each, saves most of the estimation.
        """
        idx = np.asarray(idx, dtype=np.int64)
        if self._normals is not None:
            return self._normals[idx]
        if self._estimate_buffer is None:
            self._estimate_buffer = np.zeros((len(self.points), 3))
            self._estimated = np.zeros(len(self.points), dtype=bool)
            self._estimate_params = self._normal_estimate()
        new = np.unique(idx[~self._estimated[idx]])
        if len(new):
            k, width = self._estimate_params
            self._estimate_buffer[new] = unoriented_normals(self.points, new, k=k, tree=self.tree, width=width)
            self._estimated[new] = True
        return self._estimate_buffer[idx]

    def normal_neighbours(self) -> int:
        """Neighbours for estimated normals: ``k_normals``, more where the noise exceeds half the spacing.

        The neighbourhood grows until its radius is about four noise levels
        (:meth:`noise`, :meth:`spacing`), at most ``MAX_NORMAL_NEIGHBOURS``
        points: with 1.5 mm noise on a 1 mm cloud, 12 neighbours span 2 mm
        and their plane is mostly noise.
        """
        return self._normal_estimate()[0]

    def _normal_estimate(self):
        """``(k, width)``: the neighbours of an estimated normal and the width of their weights.

        A clean, sparse cloud (spacing above ``sparse_mm``, sparser than the
        model's vertices; noise under ``NORMAL_WIDTH_RATIO`` half-spacings)
        weighs its neighbours by distance within about one point spacing
        (``unoriented_normals(width=1)``): where a sparse cloud folds, an
        eyelid or the lips, the far neighbours of a plain plane lie across
        the fold and tilt it. Any other cloud weighs its (on a noisy cloud
        larger) neighbourhood all alike. The width is a switch, not a function of the measured
        noise, and the weights use each point's own spacing: an occluder
        beyond tau that shifts the scan's statistics changes no normal.
        """
        k = int(self.k_normals)
        spacing = self.spacing()
        if spacing <= 0 or len(self.points) <= k:
            return k, np.inf
        ratio = self.noise() / (0.5 * spacing)
        k = int(min(max(k, round(k * ratio * ratio)), MAX_NORMAL_NEIGHBOURS, len(self.points)))
        sparse_and_clean = ratio < NORMAL_WIDTH_RATIO and spacing > self.sparse_mm
        return k, 1.0 if sparse_and_clean else np.inf

    def spacing(self, sample: int = 2000, among=None) -> float:
        """Median distance (mm) from a scan point to its nearest other scan point.

        Measured on up to ``sample`` evenly spread points (of ``among``, an
        index array of scan points, when given: e.g. those nearest to a fit,
        so that an occluder far from it changes nothing); not counted as
        queries. Cached for ``among=None``.
        """
        if among is None and getattr(self, "_spacing", None) is not None:
            return self._spacing
        pick = self._spread(sample, among)
        if len(self.points) < 2 or not len(pick):
            value = 0.0
        else:
            d, _ = self.tree.query(self.points[pick], k=2)
            value = float(np.median(d[:, 1]))
        if among is None:
            self._spacing = value
        return value

    def noise(self, sample: int = 800, k: int = 24, among=None) -> float:
        """Robust noise level (mm) of the scan: residual of local quadric fits.

        For up to ``sample`` evenly spread points (of ``among`` when given,
        as :meth:`spacing`), the ``k`` nearest scan points are put in their
        principal frame and fitted by a quadric height field (6 parameters),
        so that curvature is not taken for noise; the median residual RMS
        over the points is returned (about 0 for a scan sampled from its
        triangles). Cached for ``among=None``.
        """
        if among is None and getattr(self, "_noise", None) is not None:
            return self._noise
        pick = self._spread(sample, among)
        if len(self.points) <= k or not len(pick):
            value = 0.0
        else:
            _, nb = self.tree.query(self.points[pick], k=k)
            p = self.points[nb]
            p = p - p.mean(axis=1, keepdims=True)
            # principal frame (batched matmul and 3 x 3 eigh: several times faster than an SVD of
            # the (k, 3) blocks): the least-variance axis is the normal
            _, axes = np.linalg.eigh(np.matmul(p.transpose(0, 2, 1), p))
            local = np.matmul(p, axes)
            z, y, x = local[..., 0], local[..., 1], local[..., 2]
            a = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=2)
            at = a.transpose(0, 2, 1)
            coef = np.linalg.solve(np.matmul(at, a) + 1e-9 * np.eye(6), np.matmul(at, z[..., None]))
            resid = z - np.matmul(a, coef)[..., 0]
            value = float(np.median(np.sqrt((resid ** 2).sum(axis=1) / (k - 6))))
        if among is None:
            self._noise = value
        return value

    def _spread(self, sample, among) -> np.ndarray:
        """Up to ``sample`` evenly spread indices of scan points (of ``among`` when given)."""
        pool = np.arange(len(self.points)) if among is None else np.asarray(among, dtype=np.int64)
        if not len(pool):
            return pool
        return pool[np.linspace(0, len(pool) - 1, min(int(sample), len(pool))).astype(np.int64)]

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
        self.sparse_mm = target.sparse_mm
        self.tree = target.tree
        self.n_queries = 0
        self._back = similarity.inverse()
        self._scale = float(similarity.scale)

    @property
    def normals(self) -> np.ndarray:
        """The original's unit normals (estimated there on first use), rotated into this frame."""
        if self._normals is None:
            self._normals = self._rotate(self._source.normals)
        return self._normals

    def normals_at(self, idx) -> np.ndarray:
        """The original's normals of the points ``idx`` (estimated there on first use), rotated."""
        if self._normals is not None:
            return self._normals[np.asarray(idx, dtype=np.int64)]
        return self._rotate(self._source.normals_at(idx))

    def spacing(self, sample: int = 2000, among=None) -> float:
        """The original's point spacing (:meth:`ScanTarget.spacing`) in this frame's units, mm."""
        return self._source.spacing(sample, among) * self._scale

    def noise(self, sample: int = 800, k: int = 24, among=None) -> float:
        """The original's noise level (:meth:`ScanTarget.noise`) in this frame's units, mm."""
        return self._source.noise(sample, k, among) * self._scale

    def _rotate(self, n):
        n = self._similarity.apply_vectors(n)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def nearest(self, x, bound: float = np.inf):
        d2, i = super().nearest(self._back.apply(np.asarray(x, dtype=np.float64)), bound / self._scale)
        return d2 * (self._scale * self._scale), i


def scan_points_for_fit(scan, n_samples: int | None = None, rng=0):
    """Points and normals representing a :class:`~shapespace.io.scans.Scan` for fitting.

    A mesh is a surface, not only its vertices: its triangles are sampled
    uniformly by area (``n_samples`` points, default
    :attr:`FitOptions.n_scan_samples <shapespace.options.FitOptions>`, plus
    the vertices) and each sample takes its triangle's normal. A point
    cloud is used as is (normals estimated later).

    Returns
    -------
    points : ndarray (m, 3), mm
    normals : ndarray (m, 3) or None
    """
    if scan.faces is None:
        return scan.points, None
    if n_samples is None:
        from ..options import FitOptions
        n_samples = FitOptions.get("n_scan_samples").default
    cross = face_cross(scan.points, scan.faces)
    area = np.linalg.norm(cross, axis=1)
    good = area > 0
    if not np.any(good):
        return scan.points, None
    # the triangles' cross products once: the sampling's areas, the samples' and the vertices' normals
    cross_good = cross[good]
    samples, pick = sample_triangles(scan.points, scan.faces[good], n_samples, rng, cross=cross_good)
    normals = cross_good[pick] / area[good][pick, None]
    vn = vertex_normals(scan.points, scan.faces, cross=cross)
    used = np.zeros(len(scan.points), bool)
    used[scan.faces.ravel()] = True
    points = np.concatenate([samples, scan.points[used]])
    return points, np.concatenate([normals, vn[used]])
