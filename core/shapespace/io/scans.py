"""Scans: a face surface (mesh or point cloud) read from disk, in millimetres.

:func:`read_scan` reads every scan format of :mod:`shapespace.io.formats`:
meshes (PLY, OBJ, OFF, STL, VTK legacy polydata) and point lists (XYZ / TXT
/ PTS / CSV / ASC), drops non-finite points, and converts to millimetres,
inferring the file's unit from the scan size when not given.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from ..geometry.surface import face_cross, sample_triangles, vertex_normals
from . import formats
from .files import existing_file
from .mesh_arrays import checked_mesh
from .vtk import read_vtk

__all__ = ["Scan", "read_scan", "read_vtk", "scan_units", "UNIT_SCALES", "PLAUSIBLE_DIAGONAL_MM"]

#: Millimetres per unit.
UNIT_SCALES = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
#: Bounding-box diagonal (mm) that a face or head scan may plausibly have.
PLAUSIBLE_DIAGONAL_MM = (80.0, 1500.0)
#: Diagonal (mm) of a typical face/head scan; the inferred unit is the one
#: that brings the diagonal closest to it (in ratio) inside the plausible range.
TYPICAL_DIAGONAL_MM = 300.0

#: suffixes :func:`read_scan` reads, and those of point lists among them
SCAN_SUFFIXES = formats.suffixes("read-scan")
POINT_SUFFIXES = tuple(s for f in formats.formats("read-scan") if formats.MESH not in f.holds
                       for s in f.suffixes)


@dataclass
class Scan:
    """A scanned surface in millimetres.

    Attributes
    ----------
    points : ndarray, shape (m, 3), float64
        Points (mesh vertices) in mm, file order, non-finite rows removed.
    faces : ndarray, shape (F, 3), int64, or None
        Triangles into ``points``; ``None`` for a point cloud.
    units : str
        Unit of the file (``'mm'``, ``'cm'`` or ``'m'``).
    scale_to_mm : float
        Factor applied to the file's coordinates (1, 10 or 1000).
    path : str
        The file read.
    units_inferred : bool
        True when ``units`` was guessed from the scan size.
    dropped_points : int
        Points removed while reading because a coordinate was NaN or
        infinite (their faces are removed with them).
    """

    points: np.ndarray
    faces: np.ndarray | None
    units: str
    scale_to_mm: float
    path: str
    units_inferred: bool
    dropped_points: int = 0

    def __post_init__(self):
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        if self.faces is not None:
            self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
            if len(self.faces) == 0:
                self.faces = None

    @classmethod
    def from_arrays(cls, points, faces=None, units=None, name: str = "<array>") -> "Scan":
        """A scan from arrays in memory (a host application's mesh or point cloud).

        Parameters
        ----------
        points : array_like, shape (m, 3)
            Points in the scan's own units.
        faces : array_like of int, shape (F, 3), optional
            Triangles into ``points`` (a mesh is fitted as a surface: its
            triangles are sampled, as for a mesh file).
        units : {'mm', 'cm', 'm'} or None
            Unit of ``points``; None infers it from the size, as for files.
        name : str
            What error messages and the fit report call the scan.

        Returns
        -------
        Scan
            In millimetres; points with NaN or infinite coordinates dropped
            with their triangles (counted in ``dropped_points``).
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ShapespaceError(f"{name}: scan points must have shape (m, 3), got {pts.shape}")
        tris = None
        if faces is not None:
            tris = np.asarray(faces)
            if tris.size == 0:
                tris = None
            elif tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
                raise ShapespaceError(f"{name}: triangles must be (F, 3) integers, got {tris.shape} {tris.dtype}")
            elif tris.min() < 0 or tris.max() >= len(pts):
                raise ShapespaceError(f"{name}: triangle index out of range 0..{len(pts) - 1} "
                                      f"(min {tris.min()}, max {tris.max()})")
        if not np.isfinite(pts).all(axis=1).any():
            raise ShapespaceError(f"{name}: scan has no finite points")
        kept, tris = _drop_nonfinite(Path(str(name)), pts, None if tris is None else tris.astype(np.int64))
        unit = scan_units(name, kept, units)
        scale = UNIT_SCALES[unit]
        return cls(kept * scale, tris, unit, scale, str(name), units is None,
                   dropped_points=len(pts) - len(kept))

    def surface_samples(self, n: int, rng=None) -> np.ndarray:
        """Points spread uniformly (by area) over the scanned surface.

        Parameters
        ----------
        n : int
            Number of samples wanted (> 0).
        rng : numpy.random.Generator or int or None
            Random generator or seed.

        Returns
        -------
        ndarray, shape (n, 3) or (min(n, m), 3), float64
            With faces: n points uniformly distributed over the triangles, in
            mm. Without faces (or zero total area): the points themselves,
            a random subset of n of them when there are more than n.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
            raise ShapespaceError(f"{self.path}: sample count must be a positive integer, got {n!r}")
        rng = np.random.default_rng(rng)
        if self.faces is not None:
            total = np.linalg.norm(face_cross(self.points, self.faces), axis=1).sum()
            if total > 0 and np.isfinite(total):
                return sample_triangles(self.points, self.faces, n, rng)[0]
        if len(self.points) <= n:
            return self.points.copy()
        return self.points[np.sort(rng.choice(len(self.points), size=n, replace=False))]

    def normals(self) -> np.ndarray | None:
        """Area-weighted unit vertex normals.

        Returns
        -------
        ndarray, shape (m, 3), float64, or None
            Unit normals (zero vectors at points no face touches); ``None``
            for a point cloud.
        """
        if self.faces is None:
            return None
        return vertex_normals(self.points, self.faces)


# ----------------------------------------------------------------------------
# units and cleaning
# ----------------------------------------------------------------------------
def _diagonal(points: np.ndarray) -> float:
    # column by column: a reduction over axis 0 of an (n, 3) array is several times slower
    return float(np.linalg.norm([np.ptp(points[:, k]) for k in range(3)]))


def _plausible_units(diag: float) -> list:
    """Units that make a bounding-box diagonal ``diag`` (file units) face-scan sized, most typical first."""
    lo, hi = PLAUSIBLE_DIAGONAL_MM
    fits = [u for u, s in UNIT_SCALES.items() if lo <= diag * s <= hi]
    return sorted(fits, key=lambda u: abs(np.log(diag * UNIT_SCALES[u] / TYPICAL_DIAGONAL_MM)))


def _infer_units(path: Path, points: np.ndarray) -> str:
    """Unit that makes the bounding-box diagonal look like a face scan."""
    diag = _diagonal(points)
    fits = _plausible_units(diag)
    if not fits:
        lo, hi = PLAUSIBLE_DIAGONAL_MM
        raise ShapespaceError(
            f"{path}: cannot infer units: bounding-box diagonal {diag:.4g} (file units) "
            f"is not {lo:g}-{hi:g} mm in any of mm, cm, m; pass units explicitly")
    return fits[0]


def _check_explicit_units(path, points: np.ndarray, unit: str) -> None:
    """Refuse a given unit that makes the scan implausibly sized, naming the unit it looks like."""
    diag = _diagonal(points)
    lo, hi = PLAUSIBLE_DIAGONAL_MM
    if lo <= diag * UNIT_SCALES[unit] <= hi:
        return
    fits = _plausible_units(diag)
    hint = ""
    if fits:
        best = fits[0]
        hint = (f"; it looks like {_UNIT_WORDS[best]} ({diag * UNIT_SCALES[best]:.0f} mm across): "
                f"use units '{best}' (or leave them to be inferred)")
    raise ShapespaceError(
        f"{path}: in units '{unit}' the scan is {diag * UNIT_SCALES[unit]:.4g} mm across (bounding-box "
        f"diagonal), not the {lo:g}-{hi:g} mm of a face or head scan{hint}")


_UNIT_WORDS = {"mm": "millimetres", "cm": "centimetres", "m": "metres"}


def _drop_nonfinite(path: Path, points: np.ndarray, faces: np.ndarray | None):
    """Remove NaN/inf points and the faces that use them."""
    if np.isfinite(points).all():
        return points, faces
    ok = np.isfinite(points).all(axis=1)
    if not ok.any():
        raise ShapespaceError(f"{path}: all {len(points)} points are NaN or infinite")
    if faces is not None and len(faces):
        new_index = np.cumsum(ok) - 1
        faces = new_index[faces[ok[faces].all(axis=1)]]
    return points[ok], faces


def _merge_identical(points: np.ndarray, faces: np.ndarray):
    """Merge bit-identical points (STL corners), keeping first-seen order."""
    uniq, first, inverse = np.unique(points, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return uniq[order], rank[inverse.reshape(-1)][faces]


def _unit_name(path: Path, units) -> str:
    """Validate a user-given unit name."""
    key = str(units).strip().lower()
    if key not in UNIT_SCALES:
        raise ShapespaceError(f"{path}: unknown units {units!r} (use 'mm', 'cm' or 'm')")
    return key



def read_scan(path, units=None) -> Scan:
    """Read a scan and convert it to millimetres.

    Parameters
    ----------
    path : str or Path
        Mesh (``.ply`` incl. point-only PLY, ``.obj``, ``.off``, ``.stl``,
        ``.vtk`` legacy polydata) or point list (``.xyz``, ``.txt``,
        ``.pts``, ``.csv``, ``.asc``: 3+ columns, whitespace or commas,
        ``#`` comments, extra columns ignored): the scan formats of
        :mod:`shapespace.io.formats`.
    units : {'mm', 'cm', 'm'} or None
        Unit of the file. ``None`` infers it from the bounding-box diagonal:
        among the units that put it within ``PLAUSIBLE_DIAGONAL_MM``
        (80-1500 mm), the one closest in ratio to 300 mm.

    Returns
    -------
    Scan
        Points in mm (non-finite points dropped with their faces), faces or
        None, and the unit used (``units_inferred`` says whether guessed).
        STL corners are merged into shared vertices.

    Raises
    ------
    ShapespaceError
        Missing file, unknown format, unparsable content, no points, only
        NaN points, size that fits no unit.
    """
    p = existing_file(path)
    fmt = formats.find(p, "read-scan")
    if fmt is None:
        raise ShapespaceError(f"{p}: unknown scan format {p.suffix.lower() or '(no suffix)'!r} "
                              f"(expected {', '.join(SCAN_SUFFIXES)})")
    pts, faces = checked_mesh(p, *fmt.read(p))
    if len(pts) == 0:
        raise ShapespaceError(f"{p}: no points")
    if fmt.merge_corners and len(faces):
        pts, faces = _merge_identical(pts, faces)
    n_read = len(pts)
    pts, faces = _drop_nonfinite(p, pts, faces)
    unit = scan_units(p, pts, units)
    scale = UNIT_SCALES[unit]
    return Scan(points=pts * scale, faces=faces if len(faces) else None, units=unit,
                scale_to_mm=scale, path=str(p), units_inferred=units is None,
                dropped_points=n_read - len(pts))


def scan_units(path, points: np.ndarray, units=None) -> str:
    """The unit of a scan's coordinates: checked when given, inferred from its size when None.

    Parameters
    ----------
    path : str or Path
        Named in error messages.
    points : ndarray, shape (m, 3)
        Finite points in the file's units.
    units : {'mm', 'cm', 'm'} or None

    Returns
    -------
    str
        ``'mm'``, ``'cm'`` or ``'m'``.

    Raises
    ------
    ShapespaceError
        Unknown unit name; a size that fits no unit; a given unit that makes
        the scan implausibly sized (the message names the unit it looks like).
    """
    if units is None:
        return _infer_units(path, points)
    unit = _unit_name(path, units)
    _check_explicit_units(path, points, unit)
    return unit
