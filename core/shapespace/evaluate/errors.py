"""Fit error measures (paper Sec. 5.2) and occlusion helpers.

The paper evaluates a fit in three ways: the distance of fitted landmarks to
the scan's landmarks, a dense *surface distance* from every fitted vertex to
the scan, and (in cross validation, where correspondence is known) the
distance of every fitted vertex to its corresponding true vertex. Each gives
one number per point (mm); :func:`error_stats` reduces them to the table
columns (mean, median, std, max) and :func:`cumulative_curve` to the
cumulative error distribution of the paper's Figs. 9 and 10.

The per-point distances and :func:`error_stats` live on the ground floor
(:mod:`shapespace.geometry.point_errors`, and the exact point-to-triangle
:func:`surface_distance` in :mod:`shapespace.geometry.triangles`), where the
fit uses them too; this module re-exports them beside the evaluation's own
measures.

:func:`occlusion_mask`, :func:`crop_half` and :func:`mask_mesh` synthesise the
paper's occlusion conditions (a hole over an eye or the mouth, half a face).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from ..geometry.arrays import faces_array, points_array, values_array
from ..geometry.point_errors import ErrorStats, error_stats, landmark_distance, vertex_to_vertex
from ..geometry.triangles import TriangleDistance, surface_distance

__all__ = [
    "ErrorStats", "error_stats", "surface_distance", "TriangleDistance",
    "vertex_to_vertex", "landmark_distance", "cumulative_curve",
    "fraction_below", "figure_cumulative", "occlusion_mask", "crop_half",
    "mask_mesh",
]


# ----------------------------------------------------------------------------
# cumulative error distribution
# ----------------------------------------------------------------------------
def _finite_sorted(values) -> np.ndarray:
    """Finite values, sorted; raise if there are none."""
    v = values_array(values)
    v = np.sort(v[np.isfinite(v)])
    if v.size == 0:
        raise ShapespaceError("values: no finite errors to summarise")
    return v


def fraction_below(values, mm):
    """Fraction of the finite values that are ``<= mm``.

    Parameters
    ----------
    values : array_like, shape (k,)
        Errors, mm (NaN ignored).
    mm : float or array_like
        Threshold(s), mm.

    Returns
    -------
    float or ndarray
        In [0, 1]; an array shaped like ``mm`` when ``mm`` is an array.
    """
    v = _finite_sorted(values)
    t = np.asarray(mm, dtype=np.float64)
    frac = np.searchsorted(v, t, side="right") / v.size
    return float(frac) if frac.ndim == 0 else frac


def cumulative_curve(values, max_mm=None, n: int = 200):
    """Cumulative error distribution (paper Figs. 9 and 10).

    Parameters
    ----------
    values : array_like, shape (k,)
        Errors, mm (NaN ignored).
    max_mm : float, optional
        Largest threshold; default the largest finite value (1 mm if all
        values are 0).
    n : int
        Number of thresholds, >= 2.

    Returns
    -------
    thresholds : ndarray, shape (n,)
        ``linspace(0, max_mm, n)``, mm.
    fraction : ndarray, shape (n,)
        Fraction of values ``<= threshold``, non-decreasing in [0, 1].
    """
    v = _finite_sorted(values)
    if int(n) != n or n < 2:
        raise ShapespaceError(f"n: need an integer >= 2, got {n}")
    if max_mm is None:
        max_mm = float(v[-1]) if v[-1] > 0 else 1.0
    if not np.isfinite(max_mm) or max_mm <= 0:
        raise ShapespaceError(f"max_mm: need a positive number, got {max_mm}")
    thresholds = np.linspace(0.0, float(max_mm), int(n))
    return thresholds, np.searchsorted(v, thresholds, side="right") / v.size


def figure_cumulative(curves: dict, path, title: str = "", max_mm=None) -> Path:
    """Plot cumulative error curves, one per label, to a PNG.

    Parameters
    ----------
    curves : dict of str -> array_like (k,)
        Errors (mm) per method or condition.
    path : str or Path
        Output ``.png``.
    title : str
        Figure title.
    max_mm : float, optional
        Right end of the x axis; default the largest error over all curves.

    Returns
    -------
    Path
        The written file.
    """
    from ..io.figures import pyplot, save_figure

    if not curves:
        raise ShapespaceError("curves: nothing to plot")
    data = {str(k): _finite_sorted(v) for k, v in curves.items()}
    if max_mm is None:
        max_mm = max(float(v[-1]) for v in data.values()) or 1.0
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    for label, v in data.items():
        t, frac = cumulative_curve(v, max_mm=max_mm)
        ax.plot(t, 100.0 * frac, label=label)
    ax.set_xlabel("error (mm)")
    ax.set_ylabel("points with error <= x (%)")
    ax.set_xlim(0.0, max_mm)
    ax.set_ylim(0.0, 100.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path)
    return Path(path)


# ----------------------------------------------------------------------------
# occlusion helpers
# ----------------------------------------------------------------------------
def occlusion_mask(points, center, radius_mm: float) -> np.ndarray:
    """Points hidden by a spherical occluder (a hole over an eye or the mouth).

    Parameters
    ----------
    points : array_like, shape (m, 3)
        Scan points, mm.
    center : array_like, shape (3,)
        Occluder centre, mm.
    radius_mm : float
        Occluder radius, mm (>= 0).

    Returns
    -------
    ndarray, shape (m,), bool
        True for points within ``radius_mm`` of ``center`` (to remove); keep
        ``~mask``.
    """
    p = points_array(points, "points")
    c = np.asarray(center, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ShapespaceError(f"center: expected 3 finite numbers, got shape {c.shape}")
    if not np.isfinite(radius_mm) or radius_mm < 0:
        raise ShapespaceError(f"radius_mm: need a number >= 0, got {radius_mm}")
    return ((p - c) ** 2).sum(axis=1) <= float(radius_mm) ** 2


def crop_half(points, axis: int = 0, keep: str = "negative", at: float = 0.0) -> np.ndarray:
    """Points on one side of a plane ``x[axis] = at`` (half a face).

    Parameters
    ----------
    points : array_like, shape (m, 3)
        Scan points, mm.
    axis : int
        0, 1 or 2 (x towards the subject's left, y up, z out of the face).
    keep : {'negative', 'positive'}
        Side to keep: ``x[axis] <= at`` or ``x[axis] >= at``.
    at : float
        Plane position, mm.

    Returns
    -------
    ndarray, shape (m,), bool
        True for points to keep.
    """
    p = points_array(points, "points")
    if axis not in (0, 1, 2):
        raise ShapespaceError(f"axis: need 0, 1 or 2, got {axis!r}")
    if keep == "negative":
        return p[:, axis] <= at
    if keep == "positive":
        return p[:, axis] >= at
    raise ShapespaceError(f"keep: need 'negative' or 'positive', got {keep!r}")


def mask_mesh(vertices, faces, keep):
    """The part of a mesh on the kept vertices.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    faces : array_like, shape (F, 3)
    keep : array_like, shape (n,), bool
        Vertices to keep (e.g. ``~occlusion_mask(...)`` or ``crop_half(...)``).

    Returns
    -------
    vertices : ndarray, shape (n', 3)
        Kept vertices, in their original order.
    faces : ndarray, shape (F', 3), int64
        Triangles whose three corners are kept, re-indexed.
    """
    v = points_array(vertices, "vertices")
    f = faces_array(faces, len(v), "faces")
    keep = np.asarray(keep)
    if keep.shape != (len(v),) or keep.dtype != bool:
        raise ShapespaceError(
            f"keep: expected a bool array of shape ({len(v)},), got {keep.dtype} {keep.shape}")
    new_index = np.cumsum(keep) - 1
    kept_faces = f[keep[f].all(axis=1)]
    return v[keep], new_index[kept_faces].astype(np.int64)
