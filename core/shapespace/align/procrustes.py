"""Generalized Procrustes analysis (paper Sec. 3).

Removes rotation, translation and (optionally) uniform scale from a set of
shapes in correspondence by iteratively aligning every shape to the current
mean and recomputing the mean.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ShapespaceError


@dataclass
class ProcrustesResult:
    """Outcome of :func:`generalized_procrustes`.

    Attributes
    ----------
    aligned : ndarray, shape (T, n, 3)
        Shapes after alignment: ``aligned[i] = scales[i] * shapes[i] @ rotations[i].T + translations[i]``.
    mean : ndarray, shape (n, 3)
        Mean of the aligned shapes, its centroid at the average centroid of
        the input shapes, oriented like the first shape and (with scale
        alignment) of the same centroid size as the first shape.
    rotations : ndarray, shape (T, 3, 3)
    translations : ndarray, shape (T, 3)
    scales : ndarray, shape (T,)
        Per-shape uniform scale (all ones when ``scale=False``).
    n_iter : int
        Iterations used.
    converged : bool
        Whether the mean moved less than ``tol`` (relative rms) at the end.
    """

    aligned: np.ndarray
    mean: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    scales: np.ndarray
    n_iter: int
    converged: bool


def batch_rotations(sources: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Optimal proper rotations aligning centred ``sources`` onto centred ``target``.

    Parameters
    ----------
    sources : ndarray, shape (T, n, 3), centred.
    target : ndarray, shape (n, 3), centred.

    Returns
    -------
    ndarray, shape (T, 3, 3)
        ``R[i]`` minimising ``||sources[i] @ R[i].T - target||``.
    """
    cov = np.einsum("tni,nj->tji", sources, target)  # (T, 3, 3): target^T source
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones((len(d), 3))
    fix[:, 2] = d
    return (u * fix[:, None, :]) @ vt


def generalized_procrustes(shapes, scale: bool = True, tol: float = 1e-9,
                           max_iter: int = 100) -> ProcrustesResult:
    """Align shapes in correspondence by generalized Procrustes analysis.

    Parameters
    ----------
    shapes : array_like, shape (T, n, 3)
        Shapes in correspondence (any length unit).
    scale : bool
        Also remove uniform scale (the paper's default). Scales are chosen so
        that the mean keeps the centroid size of the first shape, so the
        aligned shapes stay in the input unit.
    tol : float
        Stop when the mean changes by less than ``tol`` times its rms radius.
    max_iter : int
        Iteration limit.

    Returns
    -------
    ProcrustesResult
    """
    x = np.asarray(shapes, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[0] < 1 or x.shape[1] < 3:
        raise ShapespaceError(f"procrustes: shapes must have shape (T, n>=3, 3), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ShapespaceError("procrustes: shapes contain NaN or infinite values")
    centroids = x.mean(axis=1)
    xc = x - centroids[:, None, :]
    sizes = np.sqrt((xc ** 2).sum(axis=(1, 2)))
    if np.any(sizes <= 0):
        raise ShapespaceError("procrustes: a shape has all its vertices at one point")
    ref_size = sizes[0]
    mean = xc[0].copy()
    rotations = np.tile(np.eye(3), (len(x), 1, 1))
    scales = np.ones(len(x))
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        rotations = batch_rotations(xc, mean)
        rotated = np.einsum("tnj,tij->tni", xc, rotations)
        if scale:
            # least-squares scale of each rotated shape onto the mean
            scales = np.einsum("tni,ni->t", rotated, mean) / sizes ** 2
        aligned = rotated * scales[:, None, None]
        new_mean = aligned.mean(axis=0)
        if scale:
            new_mean *= ref_size / np.sqrt((new_mean ** 2).sum())
        change = np.sqrt(((new_mean - mean) ** 2).sum() / (mean ** 2).sum())
        mean = new_mean
        if change < tol:
            converged = True
            break
    rotations = batch_rotations(xc, mean)
    rotated = np.einsum("tnj,tij->tni", xc, rotations)
    if scale:
        scales = np.einsum("tni,ni->t", rotated, mean) / sizes ** 2
    # place the aligned set where the input set was on average, so that the
    # model frame is the training data's frame (not only its orientation)
    offset = centroids.mean(axis=0)
    aligned = rotated * scales[:, None, None] + offset
    translations = offset - scales[:, None] * np.einsum("tij,tj->ti", rotations, centroids)
    return ProcrustesResult(aligned, aligned.mean(axis=0), rotations, translations,
                            scales, n_iter, converged)
