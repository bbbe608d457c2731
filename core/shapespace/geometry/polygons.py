"""Polygons as index arrays: group positions and triangle fans (used by the file readers and the head asset)."""
from __future__ import annotations

import numpy as np

__all__ = ["group_index", "fan_triangles"]


def group_index(counts: np.ndarray) -> np.ndarray:
    """Position of every element inside its group.

    Parameters
    ----------
    counts : ndarray, shape (g,), int
        Group sizes (may contain zeros).

    Returns
    -------
    ndarray, shape (counts.sum(),), int64
        ``[0, 1, .., counts[0]-1, 0, 1, .., counts[1]-1, ...]``.
    """
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    starts = np.cumsum(counts) - counts
    return np.arange(total, dtype=np.int64) - np.repeat(starts, counts)


def fan_triangles(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Split polygons into triangle fans.

    Parameters
    ----------
    flat : ndarray, shape (counts.sum(),), int
        Vertex indices of all polygons, one after the other.
    counts : ndarray, shape (P,), int
        Number of vertices of every polygon; polygons with fewer than 3
        vertices give no triangle.

    Returns
    -------
    ndarray, shape (sum(max(counts - 2, 0)), 3), int64
        Triangles ``(p0, p[j+1], p[j+2])``; polygon order is kept.
    """
    flat = np.asarray(flat, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    ntri = np.maximum(counts - 2, 0)
    first = np.repeat(starts, ntri)
    j = group_index(ntri)
    return np.stack([flat[first], flat[first + j + 1], flat[first + j + 2]], axis=1)
