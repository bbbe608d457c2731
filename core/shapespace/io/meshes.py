"""Triangle meshes on disk: read OBJ / PLY / OFF / STL / VTK, write PLY.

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
from ..errors import one_line as _one_line
from .atomic import atomic_file

__all__ = ["read_mesh", "read_ply_vertex_data", "write_ply", "error_colors"]

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl", ".vtk")


# ----------------------------------------------------------------------------
# small shared helpers (also used by scans.py and landmarks.py)
# ----------------------------------------------------------------------------
def _existing_file(path) -> Path:
    """Return ``path`` as a Path, or raise if it is not a readable file."""
    p = Path(path)
    if not p.exists():
        raise ShapespaceError(f"{p}: no such file")
    if not p.is_file():
        raise ShapespaceError(f"{p}: not a file")
    return p


def _read_bytes(path: Path) -> bytes:
    """Read a whole file, turning OS errors into one-line errors."""
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ShapespaceError(f"{path}: cannot read ({exc.strerror or _one_line(exc)})") from exc


def _read_text(path: Path) -> str:
    """Read a whole text file (UTF-8, BOM tolerated, bad bytes replaced)."""
    return _read_bytes(path).decode("utf-8-sig", errors="replace")


def _atomic_write(path, data: bytes) -> None:
    """Write ``data`` (bytes) to ``path`` atomically (see :func:`~shapespace.io.atomic.atomic_file`)."""
    with atomic_file(path) as fh:
        fh.write(data)


def _group_index(counts: np.ndarray) -> np.ndarray:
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


def _fan_triangles(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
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
    j = _group_index(ntri)
    return np.stack([flat[first], flat[first + j + 1], flat[first + j + 2]], axis=1)


def _strip_triangles(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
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
    j = _group_index(ntri)
    at = np.repeat(starts, ntri) + j
    a, b, c = flat[at], flat[at + 1], flat[at + 2]
    odd = (j % 2) == 1
    a, b = np.where(odd, b, a), np.where(odd, a, b)
    return np.stack([a, b, c], axis=1)


def _checked(path: Path, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Return (float64 (n,3), int64 (F,3)) arrays, checking face indices."""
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
# OBJ (own parser: trimesh splits vertices at texture seams)
# ----------------------------------------------------------------------------
def _bad_number_line(rows, lines, what: str, path: Path, want: int, cast) -> None:
    """Find and report the first row that cannot be converted (error path)."""
    for row, line in zip(rows, lines):
        if len(row) < want:
            raise ShapespaceError(
                f"{path} line {line}: {what} needs {want} numbers, got {len(row)}")
        for tok in row:
            try:
                cast(tok)
            except ValueError:
                raise ShapespaceError(
                    f"{path} line {line}: {what}: {tok!r} is not a number") from None
    raise ShapespaceError(f"{path}: cannot parse {what} lines")


def _number_rows(rows: list, lines: list, what: str, path: Path) -> np.ndarray:
    """Convert rows of 3 number strings to an (n, 3) float64 array.

    On failure the first offending line is reported by number.
    """
    if not rows:
        return np.zeros((0, 3), dtype=np.float64)
    try:
        arr = np.array(rows, dtype=np.float64)
    except ValueError:
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 3:
        _bad_number_line(rows, lines, what, path, 3, float)
    return arr


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse the ``v`` and ``f`` lines of a Wavefront OBJ file.

    ``f`` entries may be ``i``, ``i/t``, ``i//n`` or ``i/t/n``; negative
    (relative) indices are resolved; polygons are fan-split. Files are
    parsed with array operations (no loop over lines); a file that this
    cannot take as it is (a problem to report by line, line continuations,
    records after leading blanks) goes through :func:`_read_obj_lines`.
    """
    data = _read_bytes(path)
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
    return vertices, _fan_triangles(flat, counts)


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
    vertices = _number_rows(vrows, vlines, "vertex", path)
    if not ftoks:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    counts = np.array(fcounts, dtype=np.int64)
    try:
        raw = np.array(ftoks, dtype=np.int64)
    except ValueError:
        rows = np.split(np.array(ftoks, dtype=object), np.cumsum(counts)[:-1])
        _bad_number_line(rows, flines, "face", path, 3, int)
    nv = np.repeat(np.array(fnv, dtype=np.int64), counts)
    flat = np.where(raw > 0, raw - 1, nv + raw)
    bad = (raw == 0) | (flat < 0) | (flat >= len(vertices))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        face = int(np.searchsorted(np.cumsum(counts), k, side="right"))
        raise ShapespaceError(
            f"{path} line {flines[face]}: face index {ftoks[k]} out of range "
            f"for {len(vertices)} vertices")
    return vertices, _fan_triangles(flat, counts)


# ----------------------------------------------------------------------------
# PLY / OFF / STL through trimesh's format readers (no processing)
# ----------------------------------------------------------------------------
def _kwargs_arrays(kw: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices and faces from a trimesh loader's keyword dict."""
    if "vertices" in kw:
        return np.asarray(kw["vertices"]), kw.get("faces")
    parts = list((kw.get("geometry") or {}).values())
    vs, fs, offset = [], [], 0
    for sub in parts:
        v, f = _kwargs_arrays(sub)
        vs.append(np.asarray(v, dtype=np.float64).reshape(-1, 3))
        if f is not None:
            fs.append(np.asarray(f, dtype=np.int64).reshape(-1, 3) + offset)
        offset += len(vs[-1])
    if not vs:
        return np.zeros((0, 3)), None
    return np.concatenate(vs), (np.concatenate(fs) if fs else None)


def _trimesh_load(path: Path, kind: str) -> dict:
    """Run one of trimesh's exchange loaders on an open file."""
    from trimesh.exchange import off, ply, stl

    loader = {
        "PLY": lambda fh: ply.load_ply(fh, fix_texture=False, skip_materials=True),
        "OFF": off.load_off,
        "STL": stl.load_stl,
    }[kind]
    try:
        if path.stat().st_size == 0:
            raise ShapespaceError(f"{path}: empty file")
        with open(path, "rb") as fh:
            return loader(fh)
    except ShapespaceError:
        raise
    except OSError as exc:
        raise ShapespaceError(f"{path}: cannot read ({exc.strerror or _one_line(exc)})") from exc
    except Exception as exc:  # trimesh raises anything on malformed input
        raise ShapespaceError(f"{path}: cannot read {kind} file ({_one_line(exc)})") from exc


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _ply_header(data) -> tuple[str, list, int] | None:
    """(format, [(element, count, [(property, type or (count type, item type))])], body offset), or None."""
    end = data.find(b"end_header", 0, 1 << 16)
    if not data.startswith(b"ply") or end < 0:
        return None
    body = data.find(b"\n", end) + 1
    fmt, elements = None, []
    for line in bytes(data[:end]).decode("latin-1").splitlines()[1:]:
        f = line.split()
        if not f or f[0] in ("comment", "obj_info"):
            continue
        if f[0] == "format" and len(f) >= 2:
            fmt = f[1]
        elif f[0] == "element" and len(f) == 3 and f[2].isdigit():
            elements.append((f[1], int(f[2]), []))
        elif f[0] == "property" and elements and len(f) == 3 and f[1] in _PLY_TYPES:
            elements[-1][2].append((f[2], _PLY_TYPES[f[1]]))
        elif (f[0] == "property" and elements and len(f) == 5 and f[1] == "list"
              and f[2] in _PLY_TYPES and f[3] in _PLY_TYPES):
            elements[-1][2].append((f[4], (_PLY_TYPES[f[2]], _PLY_TYPES[f[3]])))
        else:
            return None
    return (fmt, elements, body) if body > 0 else None


def _read_ply_binary(path: Path):
    """Vertices and triangles of a binary PLY by whole-block array reads, or None to use trimesh.

    Takes the common layout: scalar vertex properties with ``x y z``, and
    triangles as one ``vertex_indices`` list of count 3 (plus scalar
    properties) per face; other elements with scalar properties are skipped.
    """
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    parsed = _ply_header(head)
    if parsed is None or parsed[0] not in ("binary_little_endian", "binary_big_endian"):
        return None
    fmt, elements, offset = parsed
    order = "<" if fmt == "binary_little_endian" else ">"
    data = np.memmap(path, dtype=np.uint8, mode="r")
    vertices, faces = None, np.zeros((0, 3), dtype=np.int64)
    for name, count, props in elements:
        fields = []
        for prop, kind in props:
            if isinstance(kind, tuple):
                if name != "face" or prop not in ("vertex_indices", "vertex_index"):
                    return None
                fields += [("__n", order + kind[0]), ("__i", order + kind[1], (3,))]
            else:
                fields.append((prop, order + kind))
        dtype = np.dtype(fields)
        size = count * dtype.itemsize
        if offset + size > len(data):
            return None
        block = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        offset += size
        if name == "vertex":
            if not {"x", "y", "z"} <= set(dtype.names):
                return None
            vertices = np.empty((count, 3), dtype=np.float64)
            for k, axis in enumerate("xyz"):
                vertices[:, k] = block[axis]
        elif name == "face" and "__i" in dtype.names:
            if count and not (block["__n"] == 3).all():
                return None                          # polygons or a variable layout: trimesh
            faces = block["__i"].astype(np.int64)
    if vertices is None or offset != len(data):
        return None
    return vertices, faces


def _read_with_trimesh(path: Path, kind: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices (file order) and faces of a PLY, OFF or STL file (binary PLY read by array reads)."""
    if kind == "PLY":
        try:
            fast = _read_ply_binary(path)
        except (OSError, ValueError):
            fast = None
        if fast is not None:
            return fast
    v, f = _kwargs_arrays(_trimesh_load(path, kind))
    if f is not None and np.asarray(f).size:
        f = np.asarray(f)
        if f.ndim != 2 or f.shape[1] != 3:
            # ragged polygon lists that trimesh did not triangulate
            polys = [np.asarray(p, dtype=np.int64).ravel() for p in f]
            counts = np.array([len(p) for p in polys], dtype=np.int64)
            f = _fan_triangles(np.concatenate(polys), counts)
    return v, f


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a mesh, keeping the vertex order of the file.

    Parameters
    ----------
    path : str or Path
        ``.obj`` (own parser; texture/normal indices ignored), ``.ply``
        (ASCII or binary), ``.off``, ``.stl`` (three vertices per triangle,
        unmerged) or ``.vtk`` (legacy polydata).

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
    p = _existing_file(path)
    ext = p.suffix.lower()
    if ext == ".obj":
        v, f = _read_obj(p)
    elif ext in (".ply", ".off", ".stl"):
        v, f = _read_with_trimesh(p, ext[1:].upper())
    elif ext == ".vtk":
        from .scans import read_vtk

        v, f = read_vtk(p)
    else:
        raise ShapespaceError(
            f"{p}: unknown mesh format {ext or '(no suffix)'!r} "
            f"(expected {', '.join(MESH_SUFFIXES)})")
    v, f = _checked(p, v, f)
    if len(v) == 0:
        raise ShapespaceError(f"{p}: no vertices")
    return v, f


def read_ply_vertex_data(path) -> dict[str, np.ndarray]:
    """Every per-vertex property of a PLY file, by property name.

    Parameters
    ----------
    path : str or Path
        A ``.ply`` file (ASCII or binary).

    Returns
    -------
    dict of str to ndarray, each shape (n,)
        E.g. ``'x'``, ``'y'``, ``'z'``, ``'red'``, ``'quality'``, in the
        file's dtypes and vertex order.
    """
    p = _existing_file(path)
    kw = _trimesh_load(p, "PLY")
    raw = kw.get("metadata", {}).get("_ply_raw", {})
    data = raw.get("vertex", {}).get("data")
    if data is None:
        raise ShapespaceError(f"{p}: no vertices")
    if isinstance(data, dict):
        return {k: np.asarray(v) for k, v in data.items()}
    return {k: np.asarray(data[k]) for k in data.dtype.names}


# ----------------------------------------------------------------------------
# PLY writer
# ----------------------------------------------------------------------------
def _as_array(path: Path, value, what: str, shape_hint: str, dtype) -> np.ndarray:
    """Convert a writer argument, naming the file on failure."""
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ShapespaceError(f"{path}: {what} must be {shape_hint} ({_one_line(exc)})") from exc


def _ply_colors(path: Path, colors, n: int) -> np.ndarray:
    """Validate per-vertex colours: (n,3|4) integers in 0..255 -> uint8."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise ShapespaceError(f"{path}: colors must have shape ({n}, 3) or ({n}, 4), got {c.shape}")
    if c.dtype == np.uint8:
        return c
    if not np.issubdtype(c.dtype, np.integer) or (c.size and (c.min() < 0 or c.max() > 255)):
        raise ShapespaceError(f"{path}: colors must be uint8 (integers 0-255), got {c.dtype}")
    return c.astype(np.uint8)


def write_ply(path, vertices, faces=None, colors=None, quality=None) -> None:
    """Write a binary little-endian PLY mesh or point cloud (atomically).

    Parameters
    ----------
    path : str or Path
        Destination ``.ply`` file; its folder must exist.
    vertices : array_like, shape (n, 3)
        Vertex positions (mm), stored as ``double``.
    faces : array_like, shape (F, 3), int, optional
        Triangles (0-based); ``None`` writes a point cloud.
    colors : array_like, shape (n, 3) or (n, 4), uint8, optional
        Per-vertex RGB or RGBA (``red green blue [alpha]`` properties).
    quality : array_like, shape (n,), float, optional
        Per-vertex scalar stored as ``float quality`` (MeshLab's per-vertex
        quality, e.g. a fitting error in mm).

    Raises
    ------
    ShapespaceError
        Bad shapes, face indices out of range, unwritable destination.
    """
    p = Path(path)
    v = _as_array(p, vertices, "vertices", "an (n, 3) array", np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapespaceError(f"{p}: vertices must have shape (n, 3), got {v.shape}")
    n = len(v)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    props = ["property double x", "property double y", "property double z"]
    c = None if colors is None else _ply_colors(p, colors, n)
    if c is not None:
        names = ["red", "green", "blue", "alpha"][: c.shape[1]]
        fields += [(k, "u1") for k in names]
        props += [f"property uchar {k}" for k in names]
    q = None
    if quality is not None:
        q = _as_array(p, quality, "quality", "an (n,) array of numbers", np.float32)
        if q.shape != (n,):
            raise ShapespaceError(f"{p}: quality must have shape ({n},), got {q.shape}")
        fields.append(("quality", "<f4"))
        props.append("property float quality")
    vert = np.empty(n, dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if c is not None:
        for i, k in enumerate(["red", "green", "blue", "alpha"][: c.shape[1]]):
            vert[k] = c[:, i]
    if q is not None:
        vert["quality"] = q

    header = ["ply", "format binary_little_endian 1.0", "comment written by shapespace",
              f"element vertex {n}", *props]
    body = [vert.tobytes()]
    if faces is not None:
        f = _as_array(p, faces, "faces", "an (F, 3) integer array", np.int64)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ShapespaceError(f"{p}: faces must have shape (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= n):
            raise ShapespaceError(f"{p}: face index out of range for {n} vertices")
        rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rec["n"] = 3
        rec["i"] = f
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
        body.append(rec.tobytes())
    header.append("end_header")
    _atomic_write(p, ("\n".join(header) + "\n").encode("ascii") + b"".join(body))


#: Mesh formats :func:`write_mesh` writes, by file suffix.
MESH_OUTPUT_SUFFIXES = (".ply", ".obj", ".off", ".stl")


def check_mesh_output(path) -> Path:
    """Refuse an output file name whose suffix is not a mesh format :func:`write_mesh` writes.

    Returns
    -------
    Path
    """
    p = Path(path)
    if p.is_dir():
        raise ShapespaceError(f"{p}: is a folder, expected a file name")
    if p.suffix.lower() not in MESH_OUTPUT_SUFFIXES:
        raise ShapespaceError(
            f"{p}: cannot write a mesh as {p.suffix or '(no suffix)'!r}; use one of "
            f"{', '.join(MESH_OUTPUT_SUFFIXES)} (PLY keeps per-vertex distance and colours)")
    return p


def write_mesh(path, vertices, faces=None, colors=None, quality=None, fmt=None) -> None:
    """Write a mesh in the format its suffix names (atomically).

    PLY is written by :func:`write_ply` (with per-vertex colours and
    quality); OBJ (with per-vertex colours) and STL by trimesh, which keeps
    the vertex order (STL stores triangles only, and needs faces); OFF here,
    as COFF when there are colours (trimesh's OFF writer drops them).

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
        Overrides the suffix (used when writing to a staging file).
    """
    p = Path(path)
    kind = (fmt or check_mesh_output(p).suffix.lower().lstrip(".")).lower()
    if kind == "ply":
        write_ply(p, vertices, faces, colors=colors, quality=quality)
        return
    import trimesh
    v = _as_array(p, vertices, "vertices", "an (n, 3) array", np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapespaceError(f"{p}: vertices must have shape (n, 3), got {v.shape}")
    f = np.empty((0, 3), np.int64) if faces is None else _as_array(p, faces, "faces", "an (F, 3) integer array", np.int64)
    if kind == "stl" and len(f) == 0:
        raise ShapespaceError(f"{p}: STL stores triangles only; a point cloud needs .ply, .obj or .off")
    if kind == "off":
        _atomic_write(p, _off_bytes(v, f, None if colors is None else _ply_colors(p, colors, len(v))))
        return
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False)
    if colors is not None and kind != "stl":
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_ply_colors(p, colors, len(v)))
    kwargs = {"include_normals": False, "include_texture": False} if kind == "obj" else {}
    data = mesh.export(file_type=kind, **kwargs)
    _atomic_write(p, data.encode("utf-8") if isinstance(data, str) else data)


def _off_bytes(v: np.ndarray, f: np.ndarray, colors) -> bytes:
    """ASCII OFF (COFF with RGBA per vertex when ``colors`` is given)."""
    lines = [("COFF" if colors is not None else "OFF"), f"{len(v)} {len(f)} 0"]
    if colors is not None:
        rgba = colors if colors.shape[1] == 4 else np.column_stack([colors, np.full(len(v), 255, np.uint8)])
        lines += [f"{x:.9g} {y:.9g} {z:.9g} {r} {g} {b} {a}" for (x, y, z), (r, g, b, a) in zip(v, rgba)]
    else:
        lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    return ("\n".join(lines) + "\n").encode("ascii")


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
