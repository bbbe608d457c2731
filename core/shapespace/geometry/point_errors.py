"""Per-point errors of a fit: distances in correspondence and their summary (paper Sec. 5.2).

:func:`landmark_distance` and :func:`vertex_to_vertex` give one distance per
point (mm); :func:`error_stats` reduces them to the table columns (mean,
median, std, max). The fit's result uses them, and so do the evaluations
(:mod:`shapespace.evaluate.errors` re-exports them).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ShapespaceError
from .arrays import points_array, values_array

__all__ = ["ErrorStats", "error_stats", "vertex_to_vertex", "landmark_distance"]


@dataclass
class ErrorStats:
    """Summary of per-point errors, as in the paper's Tables 2 to 5.

    Attributes
    ----------
    mean, median, std, max : float
        Over the finite values, mm; ``std`` is the population standard
        deviation (ddof=0). NaN when ``n == 0``.
    n : int
        Number of finite values used.
    """

    mean: float
    median: float
    std: float
    max: float
    n: int

    def to_dict(self) -> dict:
        """Plain-Python dict (JSON-ready: NaN becomes ``None``)."""
        def clean(x):
            return None if not np.isfinite(x) else float(x)
        return {"mean": clean(self.mean), "median": clean(self.median),
                "std": clean(self.std), "max": clean(self.max), "n": int(self.n)}


def error_stats(values) -> ErrorStats:
    """Mean, median, std and max of per-point errors, ignoring NaN.

    Parameters
    ----------
    values : array_like, shape (k,)
        Errors (mm); any shape is flattened. NaN and infinite entries (e.g.
        missing landmarks) are left out.

    Returns
    -------
    ErrorStats
        With ``n`` the count of finite values; all statistics NaN if none.
    """
    v = values_array(values)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return ErrorStats(np.nan, np.nan, np.nan, np.nan, 0)
    return ErrorStats(float(v.mean()), float(np.median(v)), float(v.std()),
                      float(v.max()), int(v.size))



def vertex_to_vertex(fitted, truth) -> np.ndarray:
    """Distance between corresponding vertices (paper Fig. 9).

    Parameters
    ----------
    fitted, truth : array_like, shape (n, 3)
        Fitted and true vertex positions (mm), in correspondence by index.

    Returns
    -------
    ndarray, shape (n,)
        Euclidean distances, mm (NaN where either row has a NaN).
    """
    a = points_array(fitted, "fitted")
    b = points_array(truth, "truth")
    if a.shape != b.shape:
        raise ShapespaceError(
            f"fitted has shape {a.shape} but truth has {b.shape}; they must match")
    return np.sqrt(((a - b) ** 2).sum(axis=1))


def landmark_distance(fitted_landmarks, scan_landmarks) -> np.ndarray:
    """Distance of fitted landmarks to the scan's landmarks (paper Sec. 5.2).

    Parameters
    ----------
    fitted_landmarks : array_like, shape (k, 3)
        Landmark positions on the fitted model, mm.
    scan_landmarks : array_like, shape (k, 3)
        Ground-truth landmarks on the scan, mm; a row containing NaN marks a
        landmark missing from that scan.

    Returns
    -------
    ndarray, shape (k,)
        Distances, mm; NaN for missing landmarks (use :func:`error_stats`,
        which ignores them).
    """
    a = points_array(fitted_landmarks, "fitted_landmarks")
    b = points_array(scan_landmarks, "scan_landmarks")
    if a.shape != b.shape:
        raise ShapespaceError(
            f"fitted_landmarks has shape {a.shape} but scan_landmarks has "
            f"{b.shape}; they must match")
    d = np.sqrt(((a - b) ** 2).sum(axis=1))
    d[~(np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1))] = np.nan
    return d

