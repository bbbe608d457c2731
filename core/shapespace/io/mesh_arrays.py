"""Mesh arrays between files and memory: polygons split into triangles, indices and writer
arguments checked.

Shared by every format module (:mod:`shapespace.io.formats`); errors a user
can cause name the file in one line.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from ..geometry.polygons import fan_triangles, group_index

__all__ = ["group_index", "fan_triangles", "strip_triangles", "checked_mesh",
           "as_array", "vertex_colors", "writer_arrays"]


# ----------------------------------------------------------------------------
# reading: polygons and strips to triangles, face indices checked
# ----------------------------------------------------------------------------
def strip_triangles(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Split triangle strips into triangles with consistent orientation.

    Parameters
    ----------
    flat : ndarray, shape (counts.sum(),), int
        Vertex indices of all strips, one after the other.
    counts : ndarray, shape (S,), int
        Number of vertices of every strip.

    Returns
    -------
    ndarray, shape (sum(max(counts - 2, 0)), 3), int64
        Triangle j of a strip is ``(s[j], s[j+1], s[j+2])`` for even j and
        ``(s[j+1], s[j], s[j+2])`` for odd j.
    """
    flat = np.asarray(flat, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    ntri = np.maximum(counts - 2, 0)
    j = group_index(ntri)
    at = np.repeat(starts, ntri) + j
    a, b, c = flat[at], flat[at + 1], flat[at + 2]
    odd = (j % 2) == 1
    a, b = np.where(odd, b, a), np.where(odd, a, b)
    return np.stack([a, b, c], axis=1)


def checked_mesh(path: Path, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """A reader's arrays as (float64 (n, 3), int64 (F, 3)), face indices checked.

    ``faces`` None (a point cloud) gives an empty (0, 3) array.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if faces is None:
        f = np.zeros((0, 3), dtype=np.int64)
    else:
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        bad = int(f.min()) if f.min() < 0 else int(f.max())
        raise ShapespaceError(
            f"{path}: face index {bad} out of range for {len(v)} vertices")
    return v, f


# ----------------------------------------------------------------------------
# writing: the arguments of a mesh writer converted and checked
# ----------------------------------------------------------------------------
def as_array(path: Path, value, what: str, shape_hint: str, dtype) -> np.ndarray:
    """Convert a writer argument, naming the file on failure."""
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ShapespaceError(f"{path}: {what} must be {shape_hint} ({one_line(exc)})") from exc


def vertex_colors(path: Path, colors, n: int) -> np.ndarray:
    """Validate per-vertex colours: (n, 3|4) integers in 0..255 -> uint8."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise ShapespaceError(f"{path}: colors must have shape ({n}, 3) or ({n}, 4), got {c.shape}")
    if c.dtype == np.uint8:
        return c
    if not np.issubdtype(c.dtype, np.integer) or (c.size and (c.min() < 0 or c.max() > 255)):
        raise ShapespaceError(f"{path}: colors must be uint8 (integers 0-255), got {c.dtype}")
    return c.astype(np.uint8)


def writer_arrays(path: Path, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) float64 and faces (F, 3) int64 (``(0, 3)`` for None) given to a mesh writer."""
    v = as_array(path, vertices, "vertices", "an (n, 3) array", np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapespaceError(f"{path}: vertices must have shape (n, 3), got {v.shape}")
    f = np.empty((0, 3), np.int64) if faces is None else as_array(
        path, faces, "faces", "an (F, 3) integer array", np.int64)
    return v, f
