"""Wavefront OBJ: meshes read with the vertex order of the file, meshes written with vertex colours.

Own parser, because trimesh splits vertices at texture seams; ``f`` entries
may be ``i``, ``i/t``, ``i//n`` or ``i/t/n``, polygons are fan-split. The
writer is trimesh's (vertex order kept, no normals or texture).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .atomic import write_bytes_atomic
from .files import bad_number_line, is_number, number_rows, read_bytes
from .mesh_arrays import fan_triangles, writer_arrays
from .trimesh_exchange import trimesh_export

__all__ = ["read_obj", "write_obj"]


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse the ``v`` and ``f`` lines of a Wavefront OBJ file.

    ``f`` entries may be ``i``, ``i/t``, ``i//n`` or ``i/t/n``; negative
    (relative) indices are resolved; polygons are fan-split. Files are
    parsed with array operations (no loop over lines); a file that this
    cannot take as it is (a problem to report by line, line continuations,
    records after leading blanks) goes through :func:`_read_obj_lines`.
    """
    data = read_bytes(path)
    fast = _read_obj_arrays(data)
    if fast is not None:
        return fast
    return _read_obj_lines(path, data.decode("utf-8-sig", errors="replace"))


#: byte -> is it a blank (space, tab, carriage return, newline)
_BLANK = np.zeros(256, dtype=bool)
_BLANK[[32, 9, 13, 10]] = True


def _record_bytes(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, keep: np.ndarray) -> list:
    """For each kind of record, the bytes of its lines after the keyword (newlines kept), as one array.

    ``keep`` (lines,) holds 0 for lines to skip and k > 0 for records of kind k.
    """
    code = np.repeat(keep.astype(np.uint8), ends - starts + 1)[:len(buf)]
    code[starts] = 0                             # the keyword character
    return [buf[code == k] for k in range(1, int(keep.max(initial=0)) + 1)]


def _token_starts(b: np.ndarray) -> np.ndarray:
    """Positions (int64) where a whitespace-separated token starts in ``b`` (which starts with a blank)."""
    ws = _BLANK[b]
    return np.flatnonzero(~ws[1:] & ws[:-1]) + 1


def _numbers(blob: np.ndarray, dtype, count: int):
    """``count`` numbers parsed from whitespace-separated text, or None when it is not exactly that."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            out = np.fromstring(blob.tobytes(), dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            return None
    return out if len(out) == count else None


def _drop_after_slash(b: np.ndarray) -> np.ndarray:
    """``b`` with every face corner's ``/t/n`` part blanked (in blocks that end at newlines)."""
    if not (b == 47).any():
        return b
    out = b.copy()
    nl = np.flatnonzero(b == 10)
    cuts = np.r_[0, nl[np.searchsorted(nl, np.arange(1 << 23, len(b), 1 << 23))] + 1, len(b)]
    for a, e in zip(cuts[:-1], cuts[1:]):
        seg = out[a:e]
        idx = np.arange(len(seg), dtype=np.int32)
        last_ws = np.maximum.accumulate(np.where(_BLANK[seg], idx, -1))
        last_slash = np.maximum.accumulate(np.where(seg == 47, idx, -1))
        seg[last_slash > last_ws] = 32
    return out


def _read_obj_arrays(data: bytes):
    """Vertices and triangles of an OBJ file by array operations, or None to use the line parser."""
    if b"\\\n" in data or b"\\\r\n" in data:
        return None
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    buf = np.frombuffer(data, dtype=np.uint8)
    n = len(buf)
    if n == 0:
        return None
    nl = np.flatnonzero(buf == 10)
    starts = np.r_[0, nl + 1]
    ends = np.r_[nl, n]
    keep = starts < n
    starts, ends = starts[keep], ends[keep]
    first = buf[starts]
    second = buf[np.minimum(starts + 1, n - 1)]
    second = np.where(starts + 1 < n, second, 10)
    if ((first == 32) | (first == 9)).any():
        return None                              # records may follow leading blanks: the line parser
    record = (second == 32) | (second == 9)
    is_v, is_f = record & (first == ord("v")), record & (first == ord("f"))
    nv_lines, nf_lines = int(is_v.sum()), int(is_f.sum())
    kinds = _record_bytes(buf, starts, ends, is_v.astype(np.uint8) + 2 * is_f.astype(np.uint8))
    vb, fb = (kinds + [np.zeros(0, np.uint8)] * 2)[:2]
    vtok = _token_starts(np.r_[np.uint8(32), vb])
    if len(vtok) == 3 * nv_lines:
        vertices = _numbers(vb, np.float64, 3 * nv_lines)
        if vertices is None:
            return None
        vertices = vertices.reshape(-1, 3)
    else:                                        # extra columns (w, colours): the first three of each
        import io
        try:
            vertices = np.loadtxt(io.BytesIO(vb.tobytes()), usecols=(0, 1, 2), dtype=np.float64, ndmin=2)
        except ValueError:
            return None
        if len(vertices) != nv_lines:
            return None
    if nf_lines == 0:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    fb = _drop_after_slash(fb)
    ftok = _token_starts(np.r_[np.uint8(32), fb]) - 1
    counts = np.bincount(np.searchsorted(np.flatnonzero(fb == 10), ftok), minlength=nf_lines)[:nf_lines]
    raw = _numbers(fb, np.int64, len(ftok))
    if raw is None or len(counts) != nf_lines or counts.sum() != len(raw) or (counts < 3).any():
        return None
    # relative (negative) indices count back from the vertices defined before the face
    before = np.searchsorted(starts[is_v], starts[is_f])
    flat = np.where(raw > 0, raw - 1, np.repeat(before, counts) + raw)
    if ((raw == 0) | (flat < 0) | (flat >= len(vertices))).any():
        return None
    return vertices, fan_triangles(flat, counts)


def _read_obj_lines(path: Path, text: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse an OBJ file line by line (the reference; names the line of every problem)."""
    text = text.replace("\\\n", " ")
    vrows, vlines = [], []
    ftoks, fcounts, flines, fnv = [], [], [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        key = parts[0]
        if key == "v":
            vrows.append(parts[1:4])
            vlines.append(lineno)
        elif key == "f":
            corners = [p.split("/", 1)[0] for p in parts[1:]]
            if len(corners) < 3:
                raise ShapespaceError(
                    f"{path} line {lineno}: face needs 3 or more vertices, got {len(corners)}")
            ftoks.extend(corners)
            fcounts.append(len(corners))
            flines.append(lineno)
            fnv.append(len(vrows))
    vertices = number_rows(vrows, vlines, "vertex", path)
    if not ftoks:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    counts = np.array(fcounts, dtype=np.int64)
    try:
        raw = np.array(ftoks, dtype=np.int64)
    except ValueError:
        rows = np.split(np.array(ftoks, dtype=object), np.cumsum(counts)[:-1])
        bad_number_line(rows, flines, "face", path, 3, int)
    except OverflowError:                    # an index beyond 64-bit integers
        k = next(i for i, t in enumerate(ftoks) if not (is_number(t, True) and -2 ** 63 <= int(t) < 2 ** 63))
        face = int(np.searchsorted(np.cumsum(counts), k, side="right"))
        raise ShapespaceError(f"{path} line {flines[face]}: face index {ftoks[k]} out of range "
                              f"for {len(vertices)} vertices") from None
    nv = np.repeat(np.array(fnv, dtype=np.int64), counts)
    flat = np.where(raw > 0, raw - 1, nv + raw)
    bad = (raw == 0) | (flat < 0) | (flat >= len(vertices))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        face = int(np.searchsorted(np.cumsum(counts), k, side="right"))
        raise ShapespaceError(
            f"{path} line {flines[face]}: face index {ftoks[k]} out of range "
            f"for {len(vertices)} vertices")
    return vertices, fan_triangles(flat, counts)



def write_obj(path, vertices, faces=None, colors=None, quality=None) -> None:
    """Write an OBJ mesh (``v x y z r g b`` with colours) through trimesh, atomically.

    Parameters
    ----------
    path : str or Path
    vertices : array_like, shape (n, 3)
    faces : array_like, shape (F, 3), int, optional
    colors : array_like, shape (n, 3) or (n, 4), uint8, optional
    quality : array_like, shape (n,), optional
        Not stored (OBJ has no per-vertex scalar).
    """
    p = Path(path)
    v, f = writer_arrays(p, vertices, faces)
    data = trimesh_export(p, v, f, colors, "obj", include_normals=False, include_texture=False)
    if len(f) == 0:                 # trimesh writes an empty "f " line for a point cloud: unreadable
        data = data.replace(b"\nf \n", b"\n")
    write_bytes_atomic(p, data)
