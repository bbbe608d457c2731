"""Input checks shared by the geometry and the error measures: arrays of points, triangles and values.

Each returns the array in the dtype the numerics use or raises a one-line
:class:`~shapespace.errors.ShapespaceError` naming the argument.
"""
from __future__ import annotations

import numpy as np

from ..errors import ShapespaceError

__all__ = ["points_array", "faces_array", "values_array"]


def points_array(a, name: str, allow_nan: bool = True) -> np.ndarray:
    """Return ``a`` as a float64 (n, 3) array or raise a one-line error."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapespaceError(f"{name}: not a numeric array") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ShapespaceError(f"{name}: expected shape (n, 3), got {arr.shape}")
    if not allow_nan and not np.isfinite(arr).all():
        raise ShapespaceError(f"{name}: contains NaN or infinite coordinates")
    return arr


def faces_array(faces, n_vertices: int, name: str = "scan_faces") -> np.ndarray:
    """Return ``faces`` as an int64 (F, 3) array of valid vertex indices."""
    try:
        arr = np.asarray(faces)
    except (TypeError, ValueError):
        raise ShapespaceError(f"{name}: not an integer array") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ShapespaceError(f"{name}: expected shape (F, 3), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or np.any(arr != np.round(arr)):
            raise ShapespaceError(f"{name}: indices must be integers")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= n_vertices):
        raise ShapespaceError(
            f"{name}: index out of range [0, {n_vertices - 1}] "
            f"(min {arr.min()}, max {arr.max()})")
    return arr


def values_array(values, name: str = "values") -> np.ndarray:
    """Return ``values`` flattened to float64 (k,)."""
    try:
        return np.asarray(values, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ShapespaceError(f"{name}: not a numeric array") from None

