"""STL: triangle meshes (three corners of its own per triangle), read and written by trimesh.

A scan read from STL has its bit-identical corners merged into shared
vertices (:func:`shapespace.io.scans.read_scan`); :func:`read_stl` itself
keeps them as the file has them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .atomic import write_bytes_atomic
from .mesh_arrays import writer_arrays
from .trimesh_exchange import trimesh_arrays, trimesh_export

__all__ = ["read_stl", "write_stl"]


def read_stl(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices (three per triangle, unmerged, file order) and triangles of an STL file."""
    return trimesh_arrays(path, "STL")


def write_stl(path, vertices, faces=None, colors=None, quality=None) -> None:
    """Write a binary STL through trimesh, atomically (triangles only: no colours, no quality).

    Raises
    ------
    ShapespaceError
        No faces (STL cannot store a point cloud), bad arrays.
    """
    from .formats import cloud_writers
    p = Path(path)
    v, f = writer_arrays(p, vertices, faces)
    if len(f) == 0:
        raise ShapespaceError(f"{p}: STL stores triangles only; a point cloud needs {cloud_writers()}")
    write_bytes_atomic(p, trimesh_export(p, v, f, None, "stl"))
