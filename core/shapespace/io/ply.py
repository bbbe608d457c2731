"""PLY (Stanford polygon files): meshes and point clouds, read in file order, written binary.

Binary PLYs of the common layout are read by whole-block array reads, any
other PLY (ASCII, polygons, lists) by trimesh's loader. The writer stores
per-vertex colours and a per-vertex ``quality`` (MeshLab's scalar, e.g. a
fitting error in mm).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .atomic import write_bytes_atomic
from .files import existing_file
from .mesh_arrays import as_array, fan_triangles, vertex_colors
from .trimesh_exchange import trimesh_arrays, trimesh_load

__all__ = ["check_declared_sizes", "read_ply", "read_ply_vertex_data", "write_ply"]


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


def _face_block(data, offset: int, count: int, props, order: str):
    """Triangles (polygons fan-split) of a binary ``face`` element and the offset after it, or None.

    Takes one ``vertex_indices`` list among scalar properties. Faces that all
    have the first face's corner count are read by one array read; a mix
    (triangles and quads, as Blender writes) by a walk over the counts, since
    trimesh reads binary lists of one length only. None (trimesh then
    decides) when the layout differs or the data does not fit the file.
    """
    at = [i for i, (_, kind) in enumerate(props) if isinstance(kind, tuple)]
    if len(at) != 1 or props[at[0]][0] not in ("vertex_indices", "vertex_index"):
        return None
    cdt, idt = (np.dtype(order + k) for k in props[at[0]][1])
    pre = sum(np.dtype(k).itemsize for _, k in props[:at[0]])
    fixed = pre + cdt.itemsize + sum(np.dtype(k).itemsize for _, k in props[at[0] + 1:])
    if count == 0:
        return np.zeros((0, 3), dtype=np.int64), offset
    if offset + count * fixed > len(data):
        return None
    k = int(np.frombuffer(data, dtype=cdt, count=1, offset=offset + pre)[0])
    size = fixed + k * idt.itemsize
    if k >= 3 and offset + count * size <= len(data):
        rec = np.dtype({"names": ["n", "i"], "formats": [cdt, (idt, (k,))],
                        "offsets": [pre, pre + cdt.itemsize], "itemsize": size})
        block = np.frombuffer(data, dtype=rec, count=count, offset=offset)
        if (block["n"] == k).all():
            return fan_triangles(block["i"].astype(np.int64).ravel(), np.full(count, k)), offset + count * size
    raw = memoryview(data)
    byteorder, signed = ("little" if order == "<" else "big"), cdt.kind == "i"
    counts, starts, pos = np.empty(count, np.int64), np.empty(count, np.int64), offset
    for j in range(count):                           # mixed corner counts
        c = int.from_bytes(raw[pos + pre:pos + pre + cdt.itemsize], byteorder, signed=signed)
        if c < 3 or pos + fixed + c * idt.itemsize > len(data):
            return None
        counts[j], starts[j] = c, pos + pre + cdt.itemsize
        pos += fixed + c * idt.itemsize
    inside = np.zeros(pos - offset + 1, dtype=np.int8)     # +1 at each list's first byte, -1 after it
    inside[starts - offset] = 1
    inside[starts - offset + counts * idt.itemsize] -= 1
    keep = np.cumsum(inside[:-1], dtype=np.int8).astype(bool)
    idx = np.asarray(data[offset:pos])[keep].view(idt)
    return fan_triangles(idx.astype(np.int64), counts), pos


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
        if name == "face" and any(isinstance(kind, tuple) for _, kind in props):
            got = _face_block(data, offset, count, props, order)
            if got is None:
                return None
            faces, offset = got
            continue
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
    if vertices is None or offset != len(data):
        return None
    return vertices, faces



def _counts(elements) -> str:
    """``1000 vertices and 1996 faces``: an element list's declared counts, in words."""
    plural = {"vertex": "vertices", "face": "faces", "edge": "edges"}
    words = [f"{count} {plural.get(name, name + ' elements') if count != 1 else name}"
             for name, count, _ in elements]
    return " and ".join(words) if words else "no elements"


def _body_rows(path: Path, start: int) -> tuple[int, int]:
    """(rows, blank lines among them) of an ASCII PLY body from byte ``start``: its lines up to the
    last non-blank one, counted block by block (the file is not held whole)."""
    import re
    end = path.stat().st_size
    with open(path, "rb") as fh:
        while end > start:                          # trailing blanks (and newlines) are no rows
            fh.seek(max(start, end - (1 << 16)))
            tail = fh.read(end - max(start, end - (1 << 16)))
            end -= len(tail) - len(tail.rstrip())
            if tail.rstrip():
                break
        fh.seek(start)
        first = fh.read(min(end - start, 1 << 16))
        sep = b"\r" if b"\n" not in first and b"\r" in first else b"\n"   # old Mac line ends
        blank = re.compile(rb"(?m)^[ \t\r\f\v]*\n" if sep == b"\n" else rb"(?:^|(?<=\r))[ \t\f\v]*\r")
        fh.seek(start)
        rows = blanks = 0
        left, carry = end - start, b""
        while left > 0:
            chunk = fh.read(min(left, 1 << 24))
            left -= len(chunk)
            block = carry + chunk
            cut = block.rfind(sep) + 1 if left > 0 else len(block)
            done, carry = block[:cut], block[cut:]
            rows += done.count(sep)
            blanks += len(blank.findall(done))
    return rows + (1 if end > start else 0), blanks    # the last row ends at ``end``, unterminated


def check_declared_sizes(path) -> None:
    """Refuse a PLY whose header declares more (or, in ASCII, other) data than the file holds.

    Runs on the header and the file's size (a binary body) or its line count
    (an ASCII body) before anything is allocated or parsed: a binary body must
    hold at least the declared elements' fixed-size parts (lists counted
    empty), an ASCII body exactly one line per declared element, no blank
    line among them. A header this module does not parse is left to trimesh.

    Raises
    ------
    ShapespaceError
        One line naming the file, the declared counts and what the file holds.
    """
    p = Path(path)
    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
    parsed = _ply_header(head)
    if parsed is None:
        return
    fmt, elements, body = parsed
    if fmt == "ascii":
        rows, blanks = _body_rows(p, body)
        declared = sum(count for _, count, _ in elements)
        if blanks:
            raise ShapespaceError(f"{p}: {blanks} blank line(s) among the rows of the ASCII body "
                                  f"(one line per element: {_counts(elements)})")
        if rows != declared:
            raise ShapespaceError(f"{p}: the PLY header declares {_counts(elements)} ({declared} rows), "
                                  f"the ASCII body holds {rows} rows")
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        need = 0
        for _, count, props in elements:
            row = sum(np.dtype(kind[0] if isinstance(kind, tuple) else kind).itemsize for _, kind in props)
            need += count * row
        held = p.stat().st_size - body
        if need > held:
            raise ShapespaceError(f"{p}: the PLY header declares {_counts(elements)} (at least {need} bytes), "
                                  f"the file holds {held} bytes after its header")


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices (file order) and faces of a PLY file (binary PLY read by array reads, else trimesh).

    The header's declared sizes are checked against the file first
    (:func:`check_declared_sizes`).
    """
    check_declared_sizes(path)
    try:
        fast = _read_ply_binary(path)
    except (OSError, ValueError):
        fast = None
    if fast is not None:
        return fast
    return trimesh_arrays(path, "PLY")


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
    p = existing_file(path)
    check_declared_sizes(p)
    kw = trimesh_load(p, "PLY")
    raw = kw.get("metadata", {}).get("_ply_raw", {})
    data = raw.get("vertex", {}).get("data")
    if data is None:
        raise ShapespaceError(f"{p}: no vertices")
    if isinstance(data, dict):
        return {k: np.asarray(v) for k, v in data.items()}
    return {k: np.asarray(data[k]) for k in data.dtype.names}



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
    v = as_array(p, vertices, "vertices", "an (n, 3) array", np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapespaceError(f"{p}: vertices must have shape (n, 3), got {v.shape}")
    n = len(v)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    props = ["property double x", "property double y", "property double z"]
    c = None if colors is None else vertex_colors(p, colors, n)
    if c is not None:
        names = ["red", "green", "blue", "alpha"][: c.shape[1]]
        fields += [(k, "u1") for k in names]
        props += [f"property uchar {k}" for k in names]
    q = None
    if quality is not None:
        q = as_array(p, quality, "quality", "an (n,) array of numbers", np.float32)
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
        f = as_array(p, faces, "faces", "an (F, 3) integer array", np.int64)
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
    write_bytes_atomic(p, ("\n".join(header) + "\n").encode("ascii") + b"".join(body))

