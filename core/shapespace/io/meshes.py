"""Triangle meshes on disk: read in any registered mesh format, written in the format the suffix names.

The formats (OBJ, PLY, OFF, STL, VTK legacy to read; PLY, OBJ, OFF, STL to
write) are records of :mod:`shapespace.io.formats`, each with its module.
Vertices come back in exactly the order the file lists them (no merging,
splitting or reordering), because registered shapes are in correspondence by
vertex index. Polygons are fan-split into triangles, each polygon's
triangles kept together in file order.

Every problem a user can cause (missing file, unknown format, bad numbers,
out-of-range face indices) raises :class:`~shapespace.errors.ShapespaceError`
with one line that names the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from . import formats
from .files import existing_file
from .mesh_arrays import checked_mesh
from .ply import read_ply_vertex_data, write_ply

__all__ = ["read_mesh", "read_ply_vertex_data", "write_ply", "write_mesh", "check_mesh_output",
           "error_colors"]

#: suffixes :func:`read_mesh` reads
MESH_SUFFIXES = formats.suffixes("read-mesh")
#: suffixes :func:`write_mesh` writes
MESH_OUTPUT_SUFFIXES = formats.suffixes("write-mesh")


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a mesh, keeping the vertex order of the file.

    Parameters
    ----------
    path : str or Path
        ``.obj`` (own parser; texture/normal indices ignored), ``.ply``
        (ASCII or binary), ``.off``, ``.stl`` (three vertices per triangle,
        unmerged) or ``.vtk`` (legacy polydata): the formats of
        :mod:`shapespace.io.formats` that hold meshes.

    Returns
    -------
    vertices : ndarray, shape (n, 3), float64
        Vertex positions in file units, in file order, nothing merged or
        dropped (unreferenced vertices included).
    faces : ndarray, shape (F, 3), int64
        Triangles (0-based). Polygons are fan-split; ``(0, 3)`` for a point
        cloud.

    Raises
    ------
    ShapespaceError
        Missing file, unknown suffix, unparsable content, no vertices,
        face indices out of range.
    """
    p = existing_file(path)
    fmt = formats.find(p, "read-mesh")
    if fmt is None:
        raise ShapespaceError(
            f"{p}: unknown mesh format {p.suffix.lower() or '(no suffix)'!r} "
            f"(expected {', '.join(MESH_SUFFIXES)})")
    v, f = checked_mesh(p, *fmt.read(p))
    if len(v) == 0:
        raise ShapespaceError(f"{p}: no vertices")
    return v, f


def check_mesh_output(path) -> Path:
    """Refuse an output file name whose suffix is not a mesh format :func:`write_mesh` writes.

    Returns
    -------
    Path
    """
    p = Path(path)
    if p.is_dir():
        raise ShapespaceError(f"{p}: is a folder, expected a file name")
    if formats.find(p, "write-mesh") is None:
        raise ShapespaceError(
            f"{p}: cannot write a mesh as {p.suffix or '(no suffix)'!r}; use one of "
            f"{', '.join(MESH_OUTPUT_SUFFIXES)} (PLY keeps per-vertex distance and colours)")
    return p


def write_mesh(path, vertices, faces=None, colors=None, quality=None, fmt=None) -> None:
    """Write a mesh in the format its suffix names (atomically).

    PLY keeps per-vertex colours and quality; OBJ (through trimesh, vertex
    order kept) and OFF (COFF) per-vertex colours; STL triangles only (it
    needs faces). The writers are the formats' (:mod:`shapespace.io.formats`).

    Parameters
    ----------
    path : str or Path
        Destination; its suffix (or ``fmt``) picks the format.
    vertices : array_like, shape (n, 3)
    faces : array_like, shape (F, 3), int, optional
    colors : array_like, shape (n, 3) or (n, 4), uint8, optional
    quality : array_like, shape (n,), optional
        Stored by PLY only.
    fmt : {"ply", "obj", "off", "stl"}, optional
        A format name that overrides the suffix (used when writing to a staging file).
    """
    p = Path(path)
    if fmt:
        record = formats.named(fmt, "write-mesh", p)
    else:
        record = formats.find(check_mesh_output(p), "write-mesh")
    record.write(p, vertices, faces, colors=colors, quality=quality)


# ----------------------------------------------------------------------------
# colour map for per-vertex errors
# ----------------------------------------------------------------------------
# Anchor colours of a blue -> cyan -> green -> yellow -> red ramp with roughly
# even lightness steps (chosen by hand for this package); linearly interpolated.
_RAMP = np.array([
    [40, 30, 120],
    [45, 90, 220],
    [30, 160, 235],
    [35, 210, 180],
    [110, 230, 90],
    [200, 225, 50],
    [250, 180, 40],
    [240, 100, 30],
    [190, 25, 25],
], dtype=np.float64)
_MISSING_COLOR = np.array([128, 128, 128], dtype=np.uint8)


def error_colors(values, vmax=None) -> np.ndarray:
    """Map per-vertex distances to colours, blue (0) to red (``vmax``).

    Parameters
    ----------
    values : array_like, shape (n,)
        Non-negative values, e.g. distances in mm. Values below 0 map to the
        first colour, above ``vmax`` to the last; NaN/inf become grey.
    vmax : float, optional
        Value shown as full red. Default: the largest finite value (1 if
        there is none or it is 0). Pass one ``vmax`` to compare maps.

    Returns
    -------
    ndarray, shape (n, 3), uint8
        RGB colours, e.g. for :func:`write_ply`.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ShapespaceError(f"error_colors: values must have shape (n,), got {v.shape}")
    finite = np.isfinite(v)
    if vmax is None:
        vmax = float(v[finite].max()) if finite.any() else 1.0
        vmax = vmax if vmax > 0 else 1.0
    elif not (np.isfinite(vmax) and vmax > 0):
        raise ShapespaceError(f"error_colors: vmax must be a positive number, got {vmax}")
    t = np.clip(np.where(finite, v, 0.0) / vmax, 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(np.int64), len(_RAMP) - 2)
    w = (t - i)[:, None]
    rgb = np.rint(_RAMP[i] * (1.0 - w) + _RAMP[i + 1] * w).astype(np.uint8)
    rgb[~finite] = _MISSING_COLOR
    return rgb

