"""Robust iterative closest point (ICP) refinement of a similarity.

Each iteration pairs every moved source point with its nearest target point,
drops pairs farther than ``tau_mm`` (the truncation of the paper's Eq. 12),
keeps the ``trim`` fraction of the closest remaining pairs (trimmed ICP,
Chetverikov et al.), optionally drops pairs whose normals disagree or that
are not mutual nearest neighbours, and re-estimates the similarity: by a
linearised point-to-plane step (default; a few iterations suffice) or by the
closed-form point-to-point fit (slow to converge, biased by the target's
sampling). Since
the source is matched to the target, extra target surface (hair, neck,
shoulders) is ignored unless it lies within ``tau_mm`` of the source.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from shapespace.align.similarity import (Similarity, _as_points, axis_angle_matrix, fit_similarity,
                                         rotation_angle_deg)
from shapespace.align.spin import unoriented_normals
from shapespace.errors import ShapespaceError
from shapespace.options import DEFAULT_TAU_MM
from shapespace.threads import kdtree_workers


def _select_pairs(moved, dist, j, tau_mm, trim, moved_normals, target_normals, max_normal_deg,
                  reciprocal_tree, target):
    """Mask (n,) of the source points whose nearest-target pair is kept."""
    keep = np.isfinite(dist) & (dist <= tau_mm)
    if moved_normals is not None and target_normals is not None:
        jj = np.where(keep, j, 0)
        cosang = np.einsum("ij,ij->i", moved_normals, target_normals[jj])
        keep &= cosang >= np.cos(np.radians(max_normal_deg))
    if reciprocal_tree is not None:
        idx = np.flatnonzero(keep)
        _, back = reciprocal_tree.query(target[j[idx]], workers=kdtree_workers())
        keep[idx[back != idx]] = False
    if trim < 1.0 and np.count_nonzero(keep) > 3:
        idx = np.flatnonzero(keep)
        n_keep = max(3, int(np.ceil(trim * len(idx))))
        cut = np.partition(dist[idx], n_keep - 1)[n_keep - 1]
        keep &= dist <= cut
    return keep


class _LazyNormals:
    """Target normals estimated by PCA only where nearest-neighbour pairs need them."""

    def __init__(self, points, tree, k: int = 12):
        self.points, self.tree, self.k = points, tree, k
        self.cache = np.full(points.shape, np.nan)

    def __getitem__(self, idx):
        missing = np.unique(idx[np.isnan(self.cache[idx, 0])])
        if len(missing):
            self.cache[missing] = unoriented_normals(self.points, missing, self.k, self.tree)
        return self.cache[idx]


def _plane_step(x, y, n, scale: bool, damping: float = 1e-6) -> Similarity:
    """Linearised point-to-plane update (a Similarity) moving x (k,3) onto planes (y, n)."""
    c = x.mean(axis=0)
    xc = x - c
    cols = [np.cross(xc, n), n]
    if scale:
        cols.append(np.einsum("ij,ij->i", xc, n)[:, None])
    jac = np.hstack(cols)
    r = -np.einsum("ij,ij->i", x - y, n)
    lhs = jac.T @ jac
    lhs += damping * np.trace(lhs) / len(lhs) * np.eye(len(lhs))
    p = np.linalg.solve(lhs, jac.T @ r)
    w, t = p[:3], p[3:6]
    ds = float(p[6]) if scale else 0.0
    ang = float(np.linalg.norm(w))
    rot = axis_angle_matrix(w, ang) if ang > 1e-15 else np.eye(3)
    s = 1.0 + ds
    if s <= 0:
        raise ShapespaceError("point-to-plane ICP step gave a non-positive scale")
    return Similarity(s, rot, c + t - s * rot @ c)


def icp(source, target, init: Similarity | None = None, *, scale: bool = True, max_iter: int = 50,
        trim: float = 0.9, tau_mm: float = DEFAULT_TAU_MM, method: str = "plane", source_normals=None,
        target_normals=None, max_normal_deg: float = 60.0, reciprocal: bool = False,
        tol_deg: float = 1e-2, tol_mm: float = 1e-2, target_tree: cKDTree | None = None,
        min_pairs: int = 10, workers: int | None = None):
    """Refine a similarity mapping ``source`` onto ``target`` by robust ICP.

    Parameters
    ----------
    source : array_like, shape (n, 3)
        Points to move (the model), mm.
    target : array_like, shape (m, 3)
        Fixed points (the scan), mm.
    init : Similarity, optional
        Starting transform (identity if None).
    scale : bool
        Estimate a uniform scale too.
    max_iter : int
        Maximum iterations.
    trim : float in (0, 1]
        Fraction of the pairs within ``tau_mm`` that are kept (the closest).
    tau_mm : float
        Pairs farther apart than this are ignored, mm.
    method : {"plane", "point"}
        Point-to-plane (linearised Gauss-Newton steps; converges in far
        fewer iterations and is not biased by the target's sampling; uses
        ``target_normals`` or, when None, PCA normals of the 12 nearest
        target points, estimated only where needed) or point-to-point
        (closed-form similarity on the pairs). ``"auto"`` is ``"plane"``.
    source_normals, target_normals : array_like, shape (n, 3) and (m, 3), optional
        Consistently oriented unit normals. With both, pairs whose normals
        differ by more than ``max_normal_deg`` are dropped.
    reciprocal : bool
        Keep only mutual nearest neighbours.
    tol_deg, tol_mm : float
        Stop when one iteration changes the rotation by less than ``tol_deg``
        degrees and moves every source point by less than ``tol_mm``
        (bounded via the source's bounding radius); or after 5 successive
        steps below 3 times these (a limit cycle of switching nearest
        neighbours).
    target_tree : cKDTree, optional
        Prebuilt tree of ``target``.
    min_pairs : int
        Fewer kept pairs than this raises.
    workers : int, optional
        Threads of the nearest-neighbour queries (``-1``: all cores; ``1``
        is faster for a few hundred source points); default
        :func:`shapespace.threads.kdtree_workers`.

    Returns
    -------
    Similarity
        Refined transform.
    dict
        ``iterations``, ``converged`` (bool), ``stop`` ("tolerance",
        "stalled" or "max_iter"), ``rms_mm`` (of kept pairs), ``median_mm``,
        ``n_pairs``, ``inlier_fraction`` (kept pairs / n).

    Raises
    ------
    ShapespaceError
        Bad arguments, or fewer than ``min_pairs`` pairs within ``tau_mm``
        (the initial pose is too far off).
    """
    src, dst, sn, tn = _icp_inputs(source, target, source_normals, target_normals, trim, tau_mm,
                                   method)
    tree = cKDTree(dst) if target_tree is None else target_tree
    workers = kdtree_workers() if workers is None else int(workers)
    plane_normals = tn if tn is not None else _LazyNormals(dst, tree)
    cur = Similarity.identity() if init is None else init
    radius = float(np.linalg.norm(src - src.mean(axis=0), axis=1).max())
    stop = "max_iter"
    small = 0
    it = 0
    for it in range(1, max_iter + 1):
        moved = cur.apply(src)
        dist, j = tree.query(moved, distance_upper_bound=tau_mm, workers=workers)
        back = cKDTree(moved) if reciprocal else None
        mn = None if sn is None else cur.apply_vectors(sn)
        keep = _select_pairs(moved, dist, j, tau_mm, trim, mn, tn, max_normal_deg, back, dst)
        if np.count_nonzero(keep) < max(3, min_pairs):
            raise ShapespaceError(
                f"ICP kept {np.count_nonzero(keep)} point pairs within tau_mm={tau_mm:g}; "
                "the initial alignment is too far off"
            )
        if method == "point":
            new = fit_similarity(src[keep], dst[j[keep]], scale=scale)
        else:
            new = _plane_step(moved[keep], dst[j[keep]], plane_normals[j[keep]], scale).compose(cur)
        d_rot, d_pos = _step_size(cur, new, src, radius)
        cur = new
        if d_rot < tol_deg and d_pos < tol_mm:
            stop = "tolerance"
            break
        small = small + 1 if (d_rot < 3 * tol_deg and d_pos < 3 * tol_mm) else 0
        if small >= 5:
            stop = "stalled"
            break
    info = _final_pairs_info(cur, src, dst, sn, tn, tree, tau_mm, trim, max_normal_deg, workers)
    return cur, {"iterations": it, "converged": stop != "max_iter", "stop": stop, **info}


def _icp_inputs(source, target, source_normals, target_normals, trim, tau_mm, method):
    """Checked ICP inputs: source (n, 3), target (m, 3) and their normals (or None), float64."""
    src = _as_points(source, "ICP source points")
    dst = _as_points(target, "ICP target points")
    if not 0.0 < trim <= 1.0:
        raise ShapespaceError(f"trim must be in (0, 1], got {trim}")
    if not tau_mm > 0:
        raise ShapespaceError(f"tau_mm must be > 0, got {tau_mm}")
    if method not in ("auto", "point", "plane"):
        raise ShapespaceError(f"unknown ICP method {method!r}; use 'auto', 'point' or 'plane'")
    if len(dst) < 3:
        raise ShapespaceError(f"ICP target has {len(dst)} points; need at least 3")
    sn = None if source_normals is None else np.asarray(source_normals, dtype=np.float64)
    tn = None if target_normals is None else np.asarray(target_normals, dtype=np.float64)
    if tn is not None and tn.shape != dst.shape:
        raise ShapespaceError(f"target_normals shape {tn.shape} does not match target shape {dst.shape}")
    return src, dst, sn, tn


def _step_size(cur: Similarity, new: Similarity, src, radius: float):
    """Rotation change (deg) and a bound of the largest source point move (mm) from cur to new."""
    d_rot = rotation_angle_deg(cur.rotation, new.rotation)
    d_pos = np.linalg.norm(new.apply(src.mean(axis=0)) - cur.apply(src.mean(axis=0)))
    d_pos += abs(new.scale - cur.scale) * radius + np.radians(d_rot) * radius * cur.scale
    return d_rot, d_pos


def _final_pairs_info(cur, src, dst, sn, tn, tree, tau_mm, trim, max_normal_deg, workers) -> dict:
    """``rms_mm``, ``median_mm``, ``n_pairs`` and ``inlier_fraction`` of the pairs kept at ``cur``."""
    moved = cur.apply(src)
    dist, j = tree.query(moved, distance_upper_bound=tau_mm, workers=workers)
    mn = None if sn is None else cur.apply_vectors(sn)
    keep = _select_pairs(moved, dist, j, tau_mm, trim, mn, tn, max_normal_deg, None, dst)
    d = dist[keep]
    return {
        "rms_mm": float(np.sqrt(np.mean(d**2))) if len(d) else float("nan"),
        "median_mm": float(np.median(d)) if len(d) else float("nan"),
        "n_pairs": int(len(d)),
        "inlier_fraction": float(len(d) / len(src)),
    }
