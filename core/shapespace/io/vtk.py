"""VTK legacy POLYDATA files (ASCII or big-endian BINARY, format versions 2 to 5.1): meshes and
point sets, read in file order."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .files import existing_file, is_number, read_bytes
from .mesh_arrays import checked_mesh, fan_triangles, strip_triangles

__all__ = ["read_vtk"]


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
        except OverflowError:        # an integer beyond 64 bits
            raise ShapespaceError(f"{start_where}: {what}: an integer beyond the 64-bit range") from None
        except ValueError:
            bad = next(t for t in toks if not is_number(t.decode("latin-1"), is_int))
            raise ShapespaceError(
                f"{start_where}: {what}: {bad.decode('latin-1')!r} is not "
                f"{'an integer' if is_int else 'a number'}") from None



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
    if ncell > len(arr):                 # each cell takes one value at least: refuse before allocating
        raise ShapespaceError(f"{path}: {kw}: {ncell} cells announced, the data holds {len(arr)} values")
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
        if arr[at] < 0:
            raise ShapespaceError(f"{path}: {kw}: cell {c} has a negative point count {int(arr[at])}")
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
    p = existing_file(path)
    cur = _VtkCursor(read_bytes(p), p)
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
                polys.append(fan_triangles(conn, counts))
            elif kw == "TRIANGLE_STRIPS":
                strips.append(strip_triangles(conn, counts))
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
    return checked_mesh(p, points, faces)

