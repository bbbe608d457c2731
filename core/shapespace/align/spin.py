"""Spin images (Johnson & Hebert 1999) and point-cloud helpers for them.

A spin image of an oriented basis point ``(p, n)`` is a 2D histogram of its
neighbours ``x`` within ``support_mm`` over the cylindrical coordinates
``alpha = |(x - p) - beta n|`` (distance from the normal line) and
``beta = (x - p) . n`` (signed height above the tangent plane). It is
invariant to rotation and translation, so it can find corresponding points
between a model and a scan in arbitrary poses (paper, section 4.1).

Spin images count points, so both clouds should have a similar, uniform
density: :func:`voxel_downsample` the inputs to a common spacing first.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from shapespace.errors import ShapespaceError
from shapespace.threads import kdtree_workers


def voxel_downsample(points, voxel_mm: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the one nearest the voxel's mean).

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Points in mm.
    voxel_mm : float
        Edge length of the cubic voxels, mm (> 0).

    Returns
    -------
    ndarray of int, shape (k,)
        Sorted indices into ``points``, roughly ``voxel_mm`` apart.
    """
    pts = np.asarray(points, dtype=np.float64)
    if not voxel_mm > 0:
        raise ShapespaceError(f"voxel_mm must be > 0, got {voxel_mm}")
    keys = np.floor((pts - pts.min(axis=0)) / voxel_mm).astype(np.int64)
    dims = keys.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0 ** 62:
        # one integer per voxel, in the rows' lexicographic order (np.unique on rows is slow)
        _, inv = np.unique((keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2], return_inverse=True)
    else:
        _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    k = int(inv.max()) + 1
    counts = np.bincount(inv, minlength=k).astype(np.float64)
    mean = np.stack([np.bincount(inv, pts[:, i], minlength=k) for i in range(3)], axis=1) / counts[:, None]
    d2 = np.einsum("ij,ij->i", pts - mean[inv], pts - mean[inv])
    order = np.lexsort((d2, inv))
    first = np.ones(len(order), dtype=bool)
    first[1:] = inv[order[1:]] != inv[order[:-1]]
    return np.sort(order[first])


def farthest_point_sampling(points, k: int, start: int = 0) -> np.ndarray:
    """Indices of ``k`` points chosen greedily, each farthest from those chosen.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Points in mm.
    k : int
        Number of samples (clipped to n).
    start : int
        Index of the first sample.

    Returns
    -------
    ndarray of int, shape (min(k, n),)
    """
    pts = np.asarray(points, dtype=np.float64)
    k = int(min(k, len(pts)))
    idx = np.empty(k, dtype=np.int64)
    dist = np.full(len(pts), np.inf)
    cur = int(start)
    for i in range(k):  # loop over samples (a few hundred), vectorised over points
        idx[i] = cur
        diff = pts - pts[cur]
        dist = np.minimum(dist, np.einsum("ij,ij->i", diff, diff))
        cur = int(np.argmax(dist))
    return idx


def estimate_normals(points, k: int = 16, orient: str = "propagate", viewpoint=None) -> np.ndarray:
    """Unit normals of a point cloud from PCA of the ``k`` nearest neighbours.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Points in mm (n > k).
    k : int
        Neighbourhood size.
    orient : {"propagate", "centroid", "viewpoint"}
        ``"centroid"``: each normal points away from the cloud's centroid.
        ``"propagate"``: orientation is propagated along a minimum spanning
        tree of the k-NN graph (weights ``1 - |n_i . n_j|``, Hoppe et al.),
        then each connected piece is flipped so that most of its normals point
        away from the centroid; consistent on folded surfaces and
        equivariant under rotation. ``"viewpoint"``: towards ``viewpoint``.
    viewpoint : array_like, shape (3,), optional
        Sensor position (mm) for ``orient="viewpoint"``.

    Returns
    -------
    ndarray, shape (n, 3)
        Unit normals.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) <= k:
        raise ShapespaceError(f"need more than k={k} points to estimate normals, got {len(pts)}")
    tree = cKDTree(pts)
    _, nbr = tree.query(pts, k=k, workers=kdtree_workers())
    normals = _pca_normals(pts, nbr)
    outward = pts - pts.mean(axis=0)
    if orient == "centroid":
        flip = np.einsum("ij,ij->i", normals, outward) < 0
    elif orient == "viewpoint":
        if viewpoint is None:
            raise ShapespaceError("orient='viewpoint' needs a viewpoint")
        flip = np.einsum("ij,ij->i", normals, np.asarray(viewpoint, dtype=np.float64) - pts) < 0
    elif orient == "propagate":
        flip = _propagated_flips(normals, nbr, outward)
    else:
        raise ShapespaceError(f"unknown normal orientation {orient!r}; use 'propagate', 'centroid' or 'viewpoint'")
    normals[flip] *= -1.0
    return normals


def _pca_normals(pts, nbr, weights=None) -> np.ndarray:
    """Unoriented unit normals (p, 3): least-variance direction of each neighbour set nbr (p, k).

    ``weights`` (p, k), optional, weigh the neighbours (weighted mean and covariance).
    """
    p = pts[nbr]
    # covariances as batched (3, k) @ (k, 3) products (faster than the equivalent einsum)
    if weights is None:
        local = p - p.mean(axis=1, keepdims=True)
        cov = np.matmul(local.transpose(0, 2, 1), local)
    else:
        w = weights / weights.sum(axis=1, keepdims=True)
        local = p - np.einsum("nk,nki->ni", w, p)[:, None, :]
        cov = np.matmul((local * w[..., None]).transpose(0, 2, 1), local)
    return np.linalg.eigh(cov)[1][:, :, 0]


def unoriented_normals(points, idx, k: int = 12, tree=None, width: float = np.inf) -> np.ndarray:
    """PCA normals of selected points, sign arbitrary (enough for point-to-plane distances).

    With a finite ``width`` the neighbours are weighted by
    ``exp(-(d / (width h))^2)``, ``h`` the median distance of each point's
    three nearest neighbours (its local spacing): where a sparse cloud folds
    (an eyelid, the lips), the far neighbours of a plain k-neighbour plane
    lie across the fold and tilt it, the near ones do not. Meant for clean
    clouds (``width`` about 1): on a noisy one the near neighbours' plane is
    mostly noise, and a large ``width`` weighs all ``k`` alike.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Point cloud, mm.
    idx : array_like of int, shape (p,)
        Points whose normals are wanted.
    k : int
        Neighbourhood size (clipped to n).
    tree : cKDTree, optional
        Prebuilt tree of ``points``.
    width : float
        Width of the neighbours' Gaussian weights, in local spacings (inf:
        plain PCA, every neighbour alike).

    Returns
    -------
    ndarray, shape (p, 3)
    """
    pts = np.asarray(points, dtype=np.float64)
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    tree = cKDTree(pts) if tree is None else tree
    k = int(min(k, len(pts)))
    d, nbr = tree.query(pts[idx], k=k, workers=kdtree_workers())
    nbr, d = nbr.reshape(len(idx), k), d.reshape(len(idx), k)
    if not np.isfinite(width) or k < 4:
        return _pca_normals(pts, nbr)
    h = float(width) * d[:, 2:3]          # median of the 3 nearest others (distances come sorted)
    return _pca_normals(pts, nbr, np.exp(-(d / np.maximum(h, 1e-12)) ** 2))


def _propagated_flips(normals, nbr, outward) -> np.ndarray:
    """Flip mask (n,) making normals consistent along a k-NN spanning forest."""
    n, k = nbr.shape
    rows = np.repeat(np.arange(n), k - 1)
    cols = nbr[:, 1:].reshape(-1)
    dots = np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols]))
    graph = coo_matrix((1.0 - dots + 1e-6, (rows, cols)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(graph)
    ncomp, labels = connected_components(tree, directed=False)
    # A virtual root (node n) joined to one node per piece gives one BFS for all.
    firsts = np.unique(labels, return_index=True)[1]
    tree = tree.tocoo()
    r = np.concatenate([tree.row, np.full(ncomp, n)])
    c = np.concatenate([tree.col, firsts])
    forest = coo_matrix((np.ones(len(r)), (r, c)), shape=(n + 1, n + 1)).tocsr()
    _, pred = breadth_first_order(forest, n, directed=False, return_predecessors=True)
    parent = pred[:n].copy()
    parent[parent == n] = -9999
    is_root = parent < 0
    parent[is_root] = np.flatnonzero(is_root)
    sign = np.where(np.einsum("ij,ij->i", normals, normals[parent]) < 0, -1.0, 1.0)
    sign[is_root] = 1.0
    # Pointer jumping: sign becomes the product of edge signs up to the root.
    anc = parent
    while np.any(anc != anc[anc]):
        sign = sign * sign[anc]
        anc = anc[anc]
    votes = np.bincount(labels, weights=sign * np.sign(np.einsum("ij,ij->i", normals, outward)), minlength=ncomp)
    return (sign * np.where(votes[labels] < 0, -1.0, 1.0)) < 0


def _ball_pairs(tree: cKDTree, centres, radius: float):
    """Flattened ball query: owner (e,) index into centres, nbr (e,) index into the tree."""
    lists = tree.query_ball_point(centres, r=radius, workers=kdtree_workers(), return_sorted=False)
    lengths = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(centres))
    if lengths.sum() == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    nbr = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])
    return np.repeat(np.arange(len(centres)), lengths), nbr


def support_offset(points, normals, idx, radius_mm: float, tree=None) -> np.ndarray:
    """How one-sided each selected point's neighbourhood is (boundary indicator).

    The tangential offset of the neighbours' centroid from the point,
    divided by ``radius_mm``: about 0 in the interior of a surface, about
    ``4 / (3 pi) = 0.42`` on a straight boundary. Points with a large value
    have truncated spin-image support.

    Parameters
    ----------
    points, normals : ndarray, shape (n, 3)
        Point cloud (mm) and unit normals.
    idx : array_like of int, shape (k,)
        Points to evaluate.
    radius_mm : float
        Neighbourhood radius (e.g. the spin-image support), mm.
    tree : cKDTree, optional
        Prebuilt tree of ``points``.

    Returns
    -------
    ndarray, shape (k,)
    """
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    tree = cKDTree(pts) if tree is None else tree
    owner, nbr = _ball_pairs(tree, pts[idx], radius_mm)
    d = pts[nbr] - pts[idx][owner]
    counts = np.maximum(np.bincount(owner, minlength=len(idx)), 1)
    mean = np.stack([np.bincount(owner, d[:, i], minlength=len(idx)) for i in range(3)], axis=1)
    mean /= counts[:, None]
    n = nrm[idx]
    tangential = mean - np.einsum("ij,ij->i", mean, n)[:, None] * n
    return np.linalg.norm(tangential, axis=1) / radius_mm


def spin_image_shape(support_mm: float, bin_mm: float) -> tuple[int, int]:
    """Shape (n_alpha, n_beta) of spin images for a support radius and bin size."""
    n = int(np.ceil(support_mm / bin_mm))
    return n, 2 * n


def spin_images(points, normals, basis_idx, support_mm: float = 40.0, bin_mm: float = 5.0,
                max_angle_deg: float | None = 60.0, bilinear: bool = True, tree=None) -> np.ndarray:
    """Spin images of selected oriented points.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Point cloud in mm (of roughly uniform density).
    normals : ndarray, shape (n, 3)
        Unit normals of ``points``.
    basis_idx : array_like of int, shape (k,)
        Indices of the basis points whose images are computed.
    support_mm : float
        Radius of the spherical support region (mm).
    bin_mm : float
        Bin size along alpha and beta (mm).
    max_angle_deg : float or None
        Support angle: neighbours whose normal differs from the basis normal
        by more than this are ignored (limits self-occlusion and clutter).
    bilinear : bool
        Spread each point over the 4 nearest bins (smoother, more robust).
    tree : scipy.spatial.cKDTree, optional
        Prebuilt tree of ``points``.

    Returns
    -------
    ndarray, shape (k, n_alpha, n_beta)
        Point counts per bin, alpha = radial distance from the normal line
        (rows, 0 .. support_mm), beta = height above the tangent plane
        (columns, -support_mm .. support_mm).
    """
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    basis = np.asarray(basis_idx, dtype=np.int64).reshape(-1)
    if nrm.shape != pts.shape:
        raise ShapespaceError(f"normals shape {nrm.shape} does not match points shape {pts.shape}")
    if not (support_mm > 0 and bin_mm > 0):
        raise ShapespaceError(f"support_mm and bin_mm must be > 0, got {support_mm} and {bin_mm}")
    na, nb = spin_image_shape(support_mm, bin_mm)
    if len(basis) == 0:
        return np.zeros((0, na, nb))
    tree = cKDTree(pts) if tree is None else tree
    owner, nbr = _ball_pairs(tree, pts[basis], support_mm)
    d = pts[nbr] - pts[basis][owner]
    nb_ = nrm[basis][owner]
    beta = np.einsum("ij,ij->i", d, nb_)
    alpha = np.sqrt(np.maximum(np.einsum("ij,ij->i", d, d) - beta**2, 0.0))
    keep = np.ones(len(nbr), dtype=bool)
    if max_angle_deg is not None:
        keep = np.einsum("ij,ij->i", nrm[nbr], nb_) >= np.cos(np.radians(max_angle_deg))
    fa = alpha[keep] / bin_mm
    fb = (beta[keep] + support_mm) / bin_mm
    owner = owner[keep]
    size = len(basis) * na * nb
    if not bilinear:
        ia = np.minimum(fa.astype(np.int64), na - 1)
        ib = np.clip(fb.astype(np.int64), 0, nb - 1)
        flat = np.bincount((owner * na + ia) * nb + ib, minlength=size)
        return flat.astype(np.float64).reshape(len(basis), na, nb)
    fa = fa - 0.5
    fb = fb - 0.5
    a0 = np.floor(fa)
    b0 = np.floor(fb)
    wa1 = fa - a0
    wb1 = fb - b0
    flat = np.zeros(size)
    for da, wa in ((0, 1.0 - wa1), (1, wa1)):
        ia = np.clip(a0.astype(np.int64) + da, 0, na - 1)
        for db, wb in ((0, 1.0 - wb1), (1, wb1)):
            ib = np.clip(b0.astype(np.int64) + db, 0, nb - 1)
            flat += np.bincount((owner * na + ia) * nb + ib, weights=wa * wb, minlength=size)
    return flat.reshape(len(basis), na, nb)
