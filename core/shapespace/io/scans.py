"""Scans: a face surface (mesh or point cloud) read from disk, in millimetres.

:func:`read_scan` reads meshes (PLY, OBJ, OFF, STL, VTK legacy polydata) and
point lists (XYZ / TXT / PTS / CSV), drops non-finite points, and converts to
millimetres, inferring the file's unit from the scan size when not given.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from ..geometry.surface import face_cross, sample_triangles, vertex_normals
from .meshes import (_checked, _existing_file, _fan_triangles, _number_rows,
                     _read_bytes, _read_text, _read_obj, _read_with_trimesh,
                     _strip_triangles)

__all__ = ["Scan", "read_scan", "read_vtk", "scan_units", "UNIT_SCALES", "PLAUSIBLE_DIAGONAL_MM"]

#: Millimetres per unit.
UNIT_SCALES = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
#: Bounding-box diagonal (mm) that a face or head scan may plausibly have.
PLAUSIBLE_DIAGONAL_MM = (80.0, 1500.0)
#: Diagonal (mm) of a typical face/head scan; the inferred unit is the one
#: that brings the diagonal closest to it (in ratio) inside the plausible range.
TYPICAL_DIAGONAL_MM = 300.0

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")
POINT_SUFFIXES = (".xyz", ".txt", ".pts", ".csv", ".asc")
SCAN_SUFFIXES = MESH_SUFFIXES + POINT_SUFFIXES + (".vtk",)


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
# VTK legacy polydata
# ----------------------------------------------------------------------------
_VTK_BINARY = {
    "float": ">f4", "double": ">f8", "int": ">i4", "unsigned_int": ">u4",
    "long": ">i8", "unsigned_long": ">u8", "short": ">i2", "unsigned_short": ">u2",
    "char": "i1", "unsigned_char": "u1", "vtktypeint64": ">i8", "vtktypeint32": ">i4",
    "vtktypeuint64": ">u8", "vtktypeuint32": ">u4", "vtkidtype": ">i8",
}
_VTK_CELLS = ("VERTICES", "LINES", "POLYGONS", "TRIANGLE_STRIPS")


class _VtkCursor:
    """Reads keyword lines and ASCII or big-endian binary data blocks."""

    def __init__(self, data: bytes, path: Path):
        self.data, self.path, self.pos, self.binary = data, path, 0, False

    def where(self) -> str:
        """``'<file> line N'`` for the current position."""
        line = self.data.count(b"\n", 0, self.pos) + 1
        return f"{self.path} line {line}"

    def raw_line(self) -> str | None:
        """Next line (may be blank), or None at end of file."""
        if self.pos >= len(self.data):
            return None
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        line = self.data[self.pos:end]
        self.pos = end + 1
        return line.decode("latin-1").strip()

    def line(self) -> str | None:
        """Next non-blank line, or None at end of file."""
        while True:
            line = self.raw_line()
            if line is None or line:
                return line

    def peek(self) -> str | None:
        """Next non-blank line without consuming it."""
        pos = self.pos
        line = self.line()
        self.pos = pos
        return line

    def values(self, count: int, vtk_type: str, what: str) -> np.ndarray:
        """Read ``count`` numbers of VTK type ``vtk_type``."""
        vtk_type = vtk_type.lower()
        if vtk_type not in _VTK_BINARY:
            raise ShapespaceError(f"{self.where()}: {what}: unsupported data type {vtk_type!r}")
        is_int = vtk_type not in ("float", "double")
        if self.binary:
            dtype = np.dtype(_VTK_BINARY[vtk_type])
            if self.pos + count * dtype.itemsize > len(self.data):
                raise ShapespaceError(f"{self.path}: {what}: file ends inside the binary data")
            out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
            self.pos += count * dtype.itemsize
            return out.astype(np.int64 if is_int else np.float64)
        return self._ascii_values(count, is_int, what)

    def _ascii_values(self, count: int, is_int: bool, what: str) -> np.ndarray:
        """Read ``count`` whitespace-separated numbers spanning lines."""
        start_where = self.where()
        chunks, got = [], 0
        while got < count:
            if self.pos >= len(self.data):
                raise ShapespaceError(
                    f"{start_where}: {what}: expected {count} values, file ends after {got}")
            end = self.data.find(b"\n", self.pos)
            end = len(self.data) if end < 0 else end
            toks = self.data[self.pos:end].split()
            self.pos = end + 1
            chunks.append(toks)
            got += len(toks)
        toks = [t for chunk in chunks for t in chunk]
        if got > count:
            raise ShapespaceError(f"{start_where}: {what}: expected {count} values, found {got}")
        try:
            return np.array(toks, dtype=np.float64 if not is_int else np.int64)
        except ValueError:
            bad = next(t for t in toks if not _is_number(t.decode("latin-1"), is_int))
            raise ShapespaceError(
                f"{start_where}: {what}: {bad.decode('latin-1')!r} is not "
                f"{'an integer' if is_int else 'a number'}") from None


def _is_number(tok: str, integer: bool = False) -> bool:
    """True when ``tok`` parses as a float (or an int)."""
    try:
        (int if integer else float)(tok)
    except ValueError:
        return False
    return True


def _ints(cur: _VtkCursor, fields: list, n: int, line: str) -> list:
    """Parse the ``n`` integer fields after a keyword."""
    try:
        vals = [int(x) for x in fields[1:1 + n]]
    except ValueError:
        vals = []
    if len(vals) != n or min(vals) < 0:
        raise ShapespaceError(f"{cur.where()}: malformed line {line!r}")
    return vals


def _vtk_cells(cur: _VtkCursor, kw: str, fields: list, line: str) -> tuple[np.ndarray, np.ndarray]:
    """Read one cell section; return (connectivity, vertex count per cell)."""
    ncell, size = _ints(cur, fields, 2, line)
    nxt = cur.peek()
    if nxt is not None and nxt.upper().startswith("OFFSETS"):      # VTK >= 5.1 layout
        f = cur.line().split()
        offsets = cur.values(ncell, f[1] if len(f) > 1 else "vtktypeint64", f"{kw} OFFSETS")
        f = cur.line() or ""
        f = f.split()
        if not f or f[0].upper() != "CONNECTIVITY":
            raise ShapespaceError(f"{cur.where()}: {kw}: CONNECTIVITY expected after OFFSETS")
        conn = cur.values(size, f[1] if len(f) > 1 else "vtktypeint64", f"{kw} CONNECTIVITY")
        # here the header counts are (number of offsets = cells + 1, connectivity size)
        if ncell == 0:
            if size:
                raise ShapespaceError(f"{cur.path}: {kw}: CONNECTIVITY without OFFSETS")
            return conn, np.zeros(0, dtype=np.int64)
        counts = np.diff(offsets)
        if offsets[0] != 0 or offsets[-1] != size or (counts < 0).any():
            raise ShapespaceError(f"{cur.path}: {kw}: OFFSETS do not match CONNECTIVITY")
        return conn, counts
    arr = cur.values(size, "int", kw)
    return _legacy_cells(cur.path, kw, arr, ncell)


def _legacy_cells(path: Path, kw: str, arr: np.ndarray, ncell: int) -> tuple[np.ndarray, np.ndarray]:
    """Split a legacy ``[k, i1..ik, k, ...]`` cell array."""
    if ncell == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    k = int(arr[0])
    if k > 0 and len(arr) == ncell * (k + 1) and (arr[:: k + 1] == k).all():
        block = arr.reshape(ncell, k + 1)[:, 1:]
        return block.ravel(), np.full(ncell, k, dtype=np.int64)
    counts = np.empty(ncell, dtype=np.int64)
    keep = np.ones(len(arr), dtype=bool)
    at = 0
    for c in range(ncell):
        if at >= len(arr):
            raise ShapespaceError(f"{path}: {kw}: {ncell} cells announced, data ends after {c}")
        counts[c] = arr[at]
        keep[at] = False
        at += int(arr[at]) + 1
    if at != len(arr):
        raise ShapespaceError(f"{path}: {kw}: cell sizes do not add up to {len(arr)} values")
    return arr[keep], counts


def _skip_field(cur: _VtkCursor, fields: list, line: str) -> None:
    """Consume a ``FIELD name n`` block (arrays are not needed)."""
    if len(fields) < 3:
        raise ShapespaceError(f"{cur.where()}: malformed line {line!r}")
    (narr,) = _ints(cur, fields[1:], 1, line)
    for _ in range(narr):
        while (cur.peek() or "").upper().startswith("METADATA"):
            cur.line()
            _skip_metadata(cur)
        head = cur.line()
        parts = (head or "").split()
        if len(parts) < 4:
            raise ShapespaceError(f"{cur.where()}: malformed FIELD array line {head!r}")
        ncomp, ntup = _ints(cur, parts, 2, head)
        cur.values(ncomp * ntup, parts[3], f"FIELD array {parts[0]}")


def _skip_metadata(cur: _VtkCursor) -> None:
    """Consume a METADATA block (ends at a blank line)."""
    while True:
        line = cur.raw_line()
        if line is None or not line:
            return


def read_vtk(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a VTK legacy POLYDATA file (ASCII or big-endian BINARY).

    Parameters
    ----------
    path : str or Path
        ``.vtk`` file, format version 2-5.1 (legacy and OFFSETS/CONNECTIVITY
        cell layouts).

    Returns
    -------
    points : ndarray, shape (n, 3), float64
        ``POINTS`` in file units and order.
    faces : ndarray, shape (F, 3), int64
        ``POLYGONS`` fan-split, then ``TRIANGLE_STRIPS`` split; ``VERTICES``
        and ``LINES`` are skipped, point/cell attributes ignored.
    """
    p = _existing_file(path)
    cur = _VtkCursor(_read_bytes(p), p)
    head = cur.raw_line() or ""
    if not head.lower().startswith("# vtk datafile version"):
        raise ShapespaceError(f"{p}: not a VTK legacy file (first line {head[:40]!r})")
    cur.raw_line()  # title
    mode = (cur.line() or "").upper()
    if mode not in ("ASCII", "BINARY"):
        raise ShapespaceError(f"{p} line 3: expected ASCII or BINARY, got {mode[:20]!r}")
    cur.binary = mode == "BINARY"
    dataset = (cur.line() or "").split()
    if len(dataset) < 2 or dataset[0].upper() != "DATASET":
        raise ShapespaceError(f"{cur.where()}: expected 'DATASET POLYDATA'")
    if dataset[1].upper() != "POLYDATA":
        raise ShapespaceError(f"{p}: only DATASET POLYDATA is supported, got {dataset[1]}")
    points = None
    polys, strips = [], []
    while True:
        line = cur.line()
        if line is None:
            break
        fields = line.split()
        kw = fields[0].upper()
        if kw == "POINTS":
            (n,) = _ints(cur, fields, 1, line)
            if len(fields) < 3:
                raise ShapespaceError(f"{cur.where()}: POINTS line needs a data type")
            points = cur.values(3 * n, fields[2], "POINTS").reshape(n, 3)
        elif kw in _VTK_CELLS:
            conn, counts = _vtk_cells(cur, kw, fields, line)
            if kw == "POLYGONS":
                polys.append(_fan_triangles(conn, counts))
            elif kw == "TRIANGLE_STRIPS":
                strips.append(_strip_triangles(conn, counts))
        elif kw == "FIELD":
            _skip_field(cur, fields, line)
        elif kw == "METADATA":
            _skip_metadata(cur)
        elif kw in ("POINT_DATA", "CELL_DATA"):
            break
        else:
            raise ShapespaceError(f"{cur.where()}: unexpected keyword {fields[0][:30]!r}")
    if points is None:
        raise ShapespaceError(f"{p}: no POINTS section")
    tris = polys + strips
    faces = np.concatenate(tris) if tris else np.zeros((0, 3), dtype=np.int64)
    return _checked(p, points, faces)


# ----------------------------------------------------------------------------
# point lists
# ----------------------------------------------------------------------------
def _read_point_text(path: Path) -> np.ndarray:
    """Points from a text file: 3+ columns, whitespace or commas, ``#`` comments.

    Extra columns (normals, colours, intensity) are ignored. The first data
    line is skipped when it is a header (not numbers) or a single integer
    (the point count of ``.pts`` files).
    """
    rows, lines = [], []
    first = True
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if not fields:
            continue
        if first:
            first = False
            count_line = len(fields) == 1 and _is_number(fields[0], integer=True)
            if count_line or not any(_is_number(f) for f in fields[:3]):
                continue
        rows.append(fields[:3])
        lines.append(lineno)
    return _number_rows(rows, lines, "point", path)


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
        ``#`` comments, extra columns ignored).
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
    p = _existing_file(path)
    ext = p.suffix.lower()
    if ext in (".ply", ".off", ".stl"):
        pts, faces = _read_with_trimesh(p, ext[1:].upper())
    elif ext == ".obj":
        pts, faces = _read_obj(p)
    elif ext == ".vtk":
        pts, faces = read_vtk(p)
    elif ext in POINT_SUFFIXES:
        pts, faces = _read_point_text(p), None
    else:
        raise ShapespaceError(
            f"{p}: unknown scan format {ext or '(no suffix)'!r} (expected {', '.join(SCAN_SUFFIXES)})")
    pts, faces = _checked(p, pts, faces)
    if len(pts) == 0:
        raise ShapespaceError(f"{p}: no points")
    if ext == ".stl" and len(faces):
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
