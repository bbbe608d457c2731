"""Hypothesis strategies for the fuzzed reader suite (``tests/test_fuzz_readers.py``).

Two kinds of strategies:

* *valid files*: small random meshes, point clouds and landmark sets written
  by the package's own writers and by hand-written variants of every format
  (ASCII and binary PLY with assorted properties, OBJ with materials, UVs,
  normals and polygons, OFF / COFF, ASCII and binary STL, VTK legacy
  POLYDATA in both cell layouts, point lists, landmark files). Each case is a
  :class:`Case`: the bytes of the main file (and its companions) and what a
  reader must return for it.
* *mutations*: truncation, flipped bytes, header counts and numbers replaced
  by huge / negative / NaN values, junk lines, dropped or repeated lines,
  swapped data types and encodings, applied to a valid file's bytes.
"""
from __future__ import annotations

import functools
import json
import re
import struct
from dataclasses import dataclass, field

import numpy as np
from hypothesis import strategies as st

from shapespace.geometry.polygons import fan_triangles

# ----------------------------------------------------------------------------
# the arrays
# ----------------------------------------------------------------------------
#: coordinates exact in float32 (so every writer's precision can be compared bit for bit or to 9 digits)
COORD = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False, width=32)


@dataclass
class Case:
    """One generated file and what reading it must give.

    Attributes
    ----------
    name : str
        The main file's name (its suffix picks the reader).
    data : bytes
        The main file's bytes.
    companions : dict of str to bytes
        Files beside it (an OBJ's ``.mtl`` and texture).
    vertices : ndarray (n, 3) or None
        What the reader returns (file units and order).
    faces : ndarray (F, 3) or None
        Triangles (polygons fan-split); ``(0, 3)`` for a point cloud.
    extra : dict
        Format-specific expectations (landmark names, colours, texture).
    ordered_faces : bool
        Whether the reader keeps the file's triangle order and corner
        rotation (trimesh's loaders triangulate polygons their own way).
    """

    name: str
    data: bytes
    companions: dict = field(default_factory=dict)
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    ordered_faces: bool = True


@st.composite
def vertex_arrays(draw, min_n=1, max_n=20):
    """(n, 3) float64 coordinates, exact in float32."""
    n = draw(st.integers(min_n, max_n))
    flat = draw(st.lists(COORD, min_size=3 * n, max_size=3 * n))
    return np.array(flat, dtype=np.float64).reshape(n, 3)


@st.composite
def polygons(draw, n: int, max_faces=12, max_corners=3):
    """A list of polygons (lists of ``3..max_corners`` vertex indices below ``n``)."""
    if n == 0:
        return []
    count = draw(st.integers(0, max_faces))
    corner = st.integers(0, n - 1)
    return [draw(st.lists(corner, min_size=3, max_size=max_corners)) for _ in range(count)]


def fan(polys) -> np.ndarray:
    """Triangles (F, 3) int64 of polygons fan-split as the package splits them."""
    if not polys:
        return np.zeros((0, 3), dtype=np.int64)
    counts = np.array([len(p) for p in polys], dtype=np.int64)
    return fan_triangles(np.concatenate([np.asarray(p, dtype=np.int64) for p in polys]), counts)


def num(x) -> str:
    """Shortest text that reads back as the same float."""
    return repr(float(x))


# ----------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------
_PLY_NUMPY = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}
#: extra per-vertex properties a PLY may carry: (name, type)
_PLY_EXTRA = [("nx", "float"), ("ny", "float"), ("nz", "float"), ("red", "uchar"), ("green", "uchar"),
              ("blue", "uchar"), ("alpha", "uchar"), ("quality", "float"), ("confidence", "double"),
              ("flags", "int"), ("label", "ushort")]


@st.composite
def ply_cases(draw):
    """A PLY written by hand: any encoding, shuffled properties, polygons, comments, extra elements."""
    v = draw(vertex_arrays())
    n = len(v)
    encoding = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]))
    xyz_type = draw(st.sampled_from(["float", "double", "float32", "float64"]))
    extras = draw(st.lists(st.sampled_from(_PLY_EXTRA), unique_by=lambda e: e[0], max_size=5))
    props = [("x", xyz_type), ("y", xyz_type), ("z", xyz_type)] + extras
    props = draw(st.permutations(props))
    with_faces = draw(st.booleans())
    polys = draw(polygons(n, max_corners=draw(st.sampled_from([3, 3, 4, 6])))) if with_faces else []
    count_type = draw(st.sampled_from(["uchar", "uint8", "int", "ushort"]))
    index_type = draw(st.sampled_from(["int", "uint", "int32", "uint32"]))
    face_extra = draw(st.lists(st.sampled_from([("flags", "int"), ("quality", "float")]),
                               unique_by=lambda e: e[0], max_size=1))
    comments = draw(st.lists(st.sampled_from(["comment made by hand", "obj_info fuzz", "comment"]),
                             max_size=2))
    header = ["ply", f"format {encoding} 1.0", *comments, f"element vertex {n}"]
    header += [f"property {t} {p}" for p, t in props]
    if with_faces:
        header += [f"element face {len(polys)}", f"property list {count_type} {index_type} vertex_indices"]
        header += [f"property {t} {p}" for p, t in face_extra]
    header.append("end_header")
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 16)))
    values = {p: rng.integers(0, 100, n) for p, _ in extras}
    values.update(x=v[:, 0], y=v[:, 1], z=v[:, 2])
    if encoding == "ascii":
        rows = [" ".join(_ply_text(values[p][i], t) for p, t in props) for i in range(n)]
        for poly in polys:
            rows.append(" ".join([str(len(poly)), *map(str, poly), *("7" for _ in face_extra)]))
        body = ("\n".join(rows) + ("\n" if rows else "")).encode("ascii")
    else:
        order = "<" if encoding == "binary_little_endian" else ">"
        rec = np.empty(n, dtype=[(p, order + _PLY_NUMPY[t]) for p, t in props])
        for p, _ in props:
            rec[p] = values[p]
        parts = [rec.tobytes()]
        for poly in polys:
            parts.append(np.array([len(poly)], order + _PLY_NUMPY[count_type]).tobytes())
            parts.append(np.array(poly, order + _PLY_NUMPY[index_type]).tobytes())
            for _, t in face_extra:
                parts.append(np.array([7], order + _PLY_NUMPY[t]).tobytes())
        body = b"".join(parts)
    data = ("\n".join(header) + "\n").encode("ascii") + body
    vx = v.astype(np.float32).astype(np.float64) if xyz_type in ("float", "float32") else v
    uniform = all(len(p) == 3 for p in polys)
    return Case("scan.ply", data, vertices=vx, faces=fan(polys), ordered_faces=uniform)


def _ply_text(value, ptype) -> str:
    if ptype in ("float", "double", "float32", "float64"):
        return num(value)
    return str(int(value))


@st.composite
def ply_writer_cases(draw):
    """A PLY from :func:`shapespace.io.ply.write_ply`: binary, with colours and quality or not."""
    from shapespace.io.ply import write_ply
    v = draw(vertex_arrays())
    f = fan(draw(polygons(len(v))))
    colors = draw(st.sampled_from([None, 3, 4]))
    quality = draw(st.booleans())
    c = None if colors is None else np.arange(len(v) * colors, dtype=np.int64).reshape(-1, colors) % 256
    q = np.linspace(0, 1, len(v)).astype(np.float32) if quality else None
    return Case("scan.ply", writer_bytes(write_ply, ".ply", v, f if len(f) or draw(st.booleans()) else None,
                                         colors=c, quality=q),
                vertices=v, faces=f, extra={"colors": c, "quality": q})


def writer_bytes(writer, suffix, v, f, **kw) -> bytes:
    """The bytes a writer of the package writes for (v, f)."""
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / f"w{suffix}"
        writer(p, v, f, **kw)
        return p.read_bytes()


# ----------------------------------------------------------------------------
# OBJ (+ MTL + texture)
# ----------------------------------------------------------------------------
@st.composite
def obj_cases(draw):
    """An OBJ by hand: colours or w on ``v``, ``vt``/``vn``, every corner form, negative indices,
    polygons, groups, materials, comments, CRLF."""
    v = draw(vertex_arrays())
    n = len(v)
    polys = draw(polygons(n, max_corners=draw(st.sampled_from([3, 4, 5]))))
    v_extra = draw(st.sampled_from(["", "w", "rgb"]))
    corner = draw(st.sampled_from(["i", "i/t", "i//n", "i/t/n"]))
    relative = draw(st.booleans())
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    lines = [draw(st.sampled_from(["# fuzzed", "mtllib scan.mtl", "o scan", ""]))]
    for x, y, z in v:
        tail = {"": "", "w": " 1.0", "rgb": " 0.5 0.25 1"}[v_extra]
        lines.append(f"v {num(x)} {num(y)} {num(z)}{tail}")
    lines += [f"vt {i / max(n, 1)} 0.5" for i in range(n)]
    lines += ["vn 0 0 1"] * n
    lines += [draw(st.sampled_from(["g face", "usemtl skin", "s off", "s 1", "# faces"]))]
    for poly in polys:
        idx = [i - n if relative else i + 1 for i in poly]
        lines.append("f " + " ".join(_obj_corner(corner, i) for i in idx))
    data = (eol.join(lines) + eol).encode("ascii")
    return Case("scan.obj", data, vertices=v, faces=fan(polys))


def _obj_corner(form: str, i: int) -> str:
    return form.replace("i", str(i)).replace("t", str(i)).replace("n", str(i))


@st.composite
def obj_writer_cases(draw):
    """An OBJ from :func:`shapespace.io.obj.write_obj` (through trimesh), with colours or not."""
    from shapespace.io.obj import write_obj
    v = draw(vertex_arrays(min_n=3))
    f = fan(draw(polygons(len(v))))
    c = (np.arange(len(v) * 3) % 256).reshape(-1, 3) if draw(st.booleans()) else None
    return Case("scan.obj", writer_bytes(write_obj, ".obj", v, f, colors=c), vertices=v, faces=f)


#: a 4 x 2 RGB PNG (rows top to bottom)
TEXTURE = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]],
                    [[0, 0, 0], [10, 20, 30], [200, 100, 50], [1, 2, 3]]], dtype=np.uint8)


def png_bytes(image: np.ndarray) -> bytes:
    """PNG bytes of an (h, w, 3) uint8 image (Pillow)."""
    import io
    from PIL import Image
    out = io.BytesIO()
    Image.fromarray(image, "RGB").save(out, format="PNG")
    return out.getvalue()


@functools.lru_cache(maxsize=4)
def png_declaring(width: int, height: int, rows: int | None = None) -> bytes:
    """An RGB PNG of ``width x height`` black pixels whose file stays small (one zlib stream).

    The compressed rows are streamed, so building a 12000 x 12000 image needs
    no more memory than one row. ``rows`` < ``height`` leaves the data short
    (a header is all a decompression-bomb check reads).
    """
    import zlib
    row = b"\x00" + b"\x00" * (3 * width)
    comp = zlib.compressobj(9)
    chunks = []
    block = row * max(1, (1 << 20) // len(row))
    per = len(block) // len(row)
    left = height if rows is None else rows
    while left > 0:
        k = min(per, left)
        chunks.append(comp.compress(block[: k * len(row)]))
        left -= k
    chunks.append(comp.flush())

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(chunks)) + chunk(b"IEND", b"")


@st.composite
def textured_obj_cases(draw):
    """An OBJ with one UV per vertex, its ``.mtl`` and a PNG texture (what ``fit --head`` bakes from)."""
    v = draw(vertex_arrays(min_n=3, max_n=12))
    n = len(v)
    polys = draw(polygons(n, max_faces=8))
    polys = polys or [[0, 1, 2]]
    uv = np.array(draw(st.lists(st.tuples(st.floats(0, 1, width=32), st.floats(0, 1, width=32)),
                                min_size=n, max_size=n)), dtype=np.float64)
    lines = ["mtllib scan.mtl"] + [f"v {num(x)} {num(y)} {num(z)}" for x, y, z in v]
    lines += [f"vt {num(a)} {num(b)}" for a, b in uv] + ["usemtl skin"]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in p) for p in polys]
    mtl = "newmtl skin\nKa 1 1 1\nKd 1 1 1\nmap_Kd scan.png\n"
    return Case("scan.obj", ("\n".join(lines) + "\n").encode(), vertices=v, faces=fan(polys),
                companions={"scan.mtl": mtl.encode(), "scan.png": png_bytes(TEXTURE)},
                extra={"uv": uv, "image": TEXTURE})


@st.composite
def textured_glb_cases(draw):
    """A glTF binary with one textured mesh (trimesh's exporter), as a scan's colour source."""
    import io as _io
    import trimesh
    from PIL import Image
    case = draw(textured_obj_cases())
    n = len(case.vertices)
    faces = np.concatenate([case.faces, [[i % n, (i + 1) % n, (i + 2) % n] for i in range(0, n, 3)]])
    visual = trimesh.visual.TextureVisuals(uv=case.extra["uv"], image=Image.fromarray(TEXTURE, "RGB"))
    mesh = trimesh.Trimesh(case.vertices, faces, visual=visual, process=False, validate=False)
    out = _io.BytesIO(mesh.export(file_type="glb"))
    return Case("scan.glb", out.getvalue(), vertices=case.vertices, faces=faces.astype(np.int64),
                extra=dict(case.extra), ordered_faces=True)


# ----------------------------------------------------------------------------
# OFF, STL
# ----------------------------------------------------------------------------
@st.composite
def off_cases(draw):
    """An OFF by hand (comments, blank lines, polygons, COFF colours) or from ``write_off``."""
    from shapespace.io.off import write_off
    v = draw(vertex_arrays())
    n = len(v)
    if draw(st.booleans()):
        f = fan(draw(polygons(n)))
        c = (np.arange(n * 3) % 256).reshape(-1, 3) if draw(st.booleans()) else None
        return Case("scan.off", writer_bytes(write_off, ".off", v, f, colors=c), vertices=v, faces=f)
    polys = draw(polygons(n, max_corners=draw(st.sampled_from([3, 4]))))
    colour = draw(st.booleans())
    lines = ["COFF" if colour else "OFF", "# fuzzed", f"{n} {len(polys)} 0", ""]
    lines += [f"{num(x)} {num(y)} {num(z)}" + (" 255 128 0 255" if colour else "") for x, y, z in v]
    lines += [" ".join([str(len(p)), *map(str, p)]) for p in polys]
    return Case("scan.off", ("\n".join(lines) + "\n").encode(), vertices=v, faces=fan(polys),
                ordered_faces=all(len(p) == 3 for p in polys))


@st.composite
def stl_cases(draw):
    """An STL: binary from ``write_stl``, or ASCII by hand (three corners per triangle)."""
    from shapespace.io.stl import write_stl
    v = draw(vertex_arrays(min_n=3))
    polys = draw(polygons(len(v))) or [[0, 1, 2]]
    f = fan(polys)
    corners = v[f].reshape(-1, 3)
    tri = np.arange(len(corners)).reshape(-1, 3)
    if draw(st.booleans()):
        data = writer_bytes(write_stl, ".stl", v, f)
        return Case("scan.stl", data, vertices=corners.astype(np.float32).astype(np.float64), faces=tri)
    lines = ["solid fuzz"]
    for a, b, c in v[f]:
        lines += ["facet normal 0 0 1", " outer loop", *(f"  vertex {num(p[0])} {num(p[1])} {num(p[2])}"
                                                        for p in (a, b, c)), " endloop", "endfacet"]
    lines.append("endsolid fuzz")
    return Case("scan.stl", ("\n".join(lines) + "\n").encode(), vertices=corners, faces=tri)


# ----------------------------------------------------------------------------
# VTK legacy POLYDATA
# ----------------------------------------------------------------------------
@st.composite
def vtk_cases(draw):
    """VTK legacy POLYDATA, ASCII or BINARY, legacy or OFFSETS/CONNECTIVITY cells, polygons and
    strips, VERTICES / LINES / FIELD / POINT_DATA sections."""
    v = draw(vertex_arrays())
    n = len(v)
    binary = draw(st.booleans())
    modern = draw(st.booleans())
    ptype = draw(st.sampled_from(["float", "double"]))
    polys = draw(polygons(n, max_corners=draw(st.sampled_from([3, 4]))))
    strips = draw(st.lists(st.lists(st.integers(0, n - 1), min_size=3, max_size=5), max_size=3))
    with_lines = draw(st.booleans())
    out = [b"# vtk DataFile Version " + (b"5.1" if modern else b"3.0"), b"fuzzed",
           b"BINARY" if binary else b"ASCII", b"DATASET POLYDATA"]
    out.append(f"POINTS {n} {ptype}".encode())
    out.append(_vtk_block(v.ravel(), ">f4" if ptype == "float" else ">f8", binary))
    sections = [("VERTICES", [[i] for i in range(n)])] if draw(st.booleans()) else []
    if with_lines and n >= 2:
        sections.append(("LINES", [[0, n - 1]]))
    sections += [("POLYGONS", polys)] if polys or draw(st.booleans()) else []
    sections += [("TRIANGLE_STRIPS", strips)] if strips else []
    for kw, cells in sections:
        conn = [i for c in cells for i in c]
        if modern:
            offsets = np.r_[0, np.cumsum([len(c) for c in cells])].astype(np.int64)
            out.append(f"{kw} {len(offsets)} {len(conn)}".encode())
            out.append(b"OFFSETS vtktypeint64")
            out.append(_vtk_block(offsets, ">i8", binary))
            out.append(b"CONNECTIVITY vtktypeint64")
            out.append(_vtk_block(np.array(conn, np.int64), ">i8", binary))
        else:
            flat = [x for c in cells for x in (len(c), *c)]
            out.append(f"{kw} {len(cells)} {len(flat)}".encode())
            out.append(_vtk_block(np.array(flat, np.int64), ">i4", binary))
    if draw(st.booleans()):
        out += [f"POINT_DATA {n}".encode(), b"SCALARS q float 1", b"LOOKUP_TABLE default",
                _vtk_block(np.zeros(n), ">f4", binary)]
    data = b"\n".join(out) + b"\n"
    from shapespace.io.mesh_arrays import strip_triangles
    tris = [fan(polys)]
    if strips:
        tris.append(strip_triangles(np.concatenate([np.array(s) for s in strips]),
                                    np.array([len(s) for s in strips])))
    vx = v.astype(np.float32).astype(np.float64) if ptype == "float" else v
    return Case("scan.vtk", data, vertices=vx, faces=np.concatenate(tris).astype(np.int64))


def _vtk_block(values: np.ndarray, dtype: str, binary: bool) -> bytes:
    if binary:
        return np.asarray(values).astype(dtype).tobytes()
    if dtype.startswith(">f"):
        text = " ".join(num(x) for x in values)
    else:
        text = " ".join(str(int(x)) for x in values)
    return text.encode()


# ----------------------------------------------------------------------------
# point lists
# ----------------------------------------------------------------------------
@st.composite
def point_list_cases(draw):
    """A point list: any of its suffixes, commas or blanks, header / count line, comments, extra columns."""
    v = draw(vertex_arrays())
    suffix = draw(st.sampled_from([".xyz", ".txt", ".pts", ".csv", ".asc"]))
    sep = draw(st.sampled_from([" ", ",", "\t", ", "]))
    extra_cols = draw(st.integers(0, 3))
    lines = []
    first = draw(st.sampled_from(["none", "header", "count", "comment"]))
    if first == "header":
        lines.append(sep.join(["x", "y", "z", *("c" for _ in range(extra_cols))]))
    elif first == "count":
        lines.append(str(len(v)))
    elif first == "comment":
        lines.append("# points")
    for i, p in enumerate(v):
        row = sep.join([num(x) for x in p] + ["1"] * extra_cols)
        lines.append(row + (" # note" if i == 0 and draw(st.booleans()) else ""))
    return Case("scan" + suffix, ("\n".join(lines) + "\n").encode(), vertices=v,
                faces=np.zeros((0, 3), np.int64))


# ----------------------------------------------------------------------------
# landmarks
# ----------------------------------------------------------------------------
_NAME_CHARS = st.characters(min_codepoint=33, max_codepoint=0x24F, exclude_characters=",#")
NAMES = st.text(_NAME_CHARS, min_size=1, max_size=8)


@st.composite
def landmark_cases(draw):
    """A landmark file from :func:`shapespace.io.landmarks.write_landmarks` (``.pp .json .csv .txt``)."""
    from shapespace.io.landmarks import write_landmarks
    suffix = draw(st.sampled_from([".pp", ".json", ".csv", ".txt"]))
    pts = draw(vertex_arrays(max_n=12))
    named = suffix == ".pp" or draw(st.booleans())
    names = draw(st.lists(NAMES, min_size=len(pts), max_size=len(pts), unique=True)) if named else None
    if names is None and suffix == ".pp":
        names = [str(i) for i in range(1, len(pts) + 1)]
    from hypothesis import assume
    from shapespace.errors import ShapespaceError
    try:
        data = writer_bytes(lambda p, v, f: write_landmarks(p, names, v), suffix, pts, None)
    except ShapespaceError as exc:      # names the format cannot hold (blanks, line separators): refused
        assert "landmark name" in str(exc), exc
        assume(False)
    return Case("marks" + suffix, data, vertices=pts, extra={"names": names})


@st.composite
def landmark_hand_cases(draw):
    """Landmark files by hand: every JSON layout, MeshLab .pp with inactive points, text with a header."""
    pts = draw(vertex_arrays(max_n=10))
    names = draw(st.lists(st.text(st.characters(min_codepoint=97, max_codepoint=122), min_size=1, max_size=6),
                          min_size=len(pts), max_size=len(pts), unique=True))
    layout = draw(st.sampled_from(["dict", "objects", "position", "lists", "wrapped", "pp", "csv-header",
                                   "txt-named"]))
    xyz = [[float(c) for c in p] for p in pts]
    kept_names = names
    if layout == "dict":
        text = json.dumps(dict(zip(names, xyz)))
    elif layout == "objects":
        text = json.dumps([{"name": nm, "x": p[0], "y": p[1], "z": p[2]} for nm, p in zip(names, xyz)])
    elif layout == "position":
        text = json.dumps([{"name": nm, "position": p} for nm, p in zip(names, xyz)])
    elif layout == "lists":
        text, kept_names = json.dumps(xyz), None
    elif layout == "wrapped":
        text = json.dumps({"landmarks": dict(zip(names, xyz)), "units": "mm"})
    elif layout == "pp":
        rows = [f'<point x="{num(p[0])}" y="{num(p[1])}" z="{num(p[2])}" active="1" name="{nm}"/>'
                for nm, p in zip(names, xyz)]
        rows.insert(draw(st.integers(0, len(rows))), '<point x="1" y="2" z="3" active="0" name="_off"/>')
        text = "<!DOCTYPE PickedPoints>\n<PickedPoints>\n" + "\n".join(rows) + "\n</PickedPoints>\n"
    elif layout == "csv-header":
        text = "name,x,y,z\n" + "".join(f"{nm},{','.join(num(c) for c in p)}\n" for nm, p in zip(names, xyz))
    else:
        text = "# landmarks\n" + "".join(f"{nm} {' '.join(num(c) for c in p)}\n" for nm, p in zip(names, xyz))
    suffix = {"pp": ".pp", "csv-header": ".csv", "txt-named": ".txt"}.get(layout, ".json")
    return Case("marks" + suffix, text.encode(), vertices=pts, extra={"names": kept_names})


@st.composite
def ljson_cases(draw):
    """A menpo LJSON (versions 1, 2, 3) with the iBUG 68 labels, or one-point labels."""
    from shapespace.io.landmarks import IBUG68_LABELS
    version = draw(st.sampled_from([1, 2, 3]))
    ibug = draw(st.booleans())
    if ibug:
        pts = draw(vertex_arrays(min_n=68, max_n=68))
        labels = [(lb, list(range(s, s + c))) for lb, (s, c) in IBUG68_LABELS.items()]
        names = [str(i) for i in range(68)]
    else:
        pts = draw(vertex_arrays(max_n=8))
        names = draw(st.lists(st.text(st.characters(min_codepoint=97, max_codepoint=122), min_size=1,
                                      max_size=6), min_size=len(pts), max_size=len(pts), unique=True))
        labels = [(nm, [i]) for i, nm in enumerate(names)]
    points = [[float(x) for x in p] for p in pts]
    if version == 1:
        obj = {"version": 1, "groups": [{"label": lb, "landmarks": [{"point": points[i]} for i in idx]}
                                        for lb, idx in labels]}
    else:
        group = {"landmarks": {"points": points, "connectivity": []},
                 "labels": [{"label": lb, "mask": idx} for lb, idx in labels]}
        obj = dict(group, version=2) if version == 2 else {"version": 3, "groups": {"face_ibug_68": group}}
    return Case("marks.ljson", json.dumps(obj).encode(), vertices=pts, extra={"names": names})


# ----------------------------------------------------------------------------
# mutations of a file's bytes
# ----------------------------------------------------------------------------
#: what a number of a header or a text body is replaced with
BAD_NUMBERS = [b"0", b"-1", b"1", b"2", b"-2147483648", b"2147483647", b"2147483648", b"4294967296",
               b"1099511627776", b"9223372036854775807", b"9223372036854775808", b"-9223372036854775809",
               b"99999999999999999999999", b"nan", b"NaN", b"inf", b"-inf", b"1e308", b"1e309", b"-0",
               b"0.5", b"3.7e2", b"0x10", b"abc", b"", b"1,5"]
#: lines inserted at line boundaries
JUNK_LINES = [b"", b"   ", b"nan nan nan", b"1e309 0 0", b"-1 -1 -1", b"f 1 2 99999", b"f 0 0 0", b"v 1 2",
              b"v a b c", b"3 0 1 99999999", b"4 0 1 2", b"element vertex 1000000000000",
              b"element face -1", b"property float x", b"property list uchar int vertex_indices",
              b"end_header", b"POINTS 1000000000000 float", b"POLYGONS 5 -3", b"OFF", b"facet normal",
              b"endsolid", b"\x00\xff\xfe\x80", "\u00e9\u00e8 caf\u00e9".encode(), b"\xc3\x28",
              b"<point x=\"1\"/>", b"{\"a\": [1, 2]}", b"]]]", b"# comment", b"mtllib ../../etc/passwd",
              b"usemtl nowhere", b"vt 0.5", b"vn", b"o", b"g", b"\\"]
#: words of headers swapped for one another (data types, encodings)
SWAPS = [(b"float", b"double"), (b"double", b"float"), (b"float", b"uchar"), (b"uchar", b"int"),
         (b"int", b"uchar"), (b"int", b"short"), (b"uchar", b"double"), (b"float", b"list"),
         (b"ascii", b"binary_little_endian"), (b"binary_little_endian", b"ascii"),
         (b"binary_little_endian", b"binary_big_endian"), (b"binary_big_endian", b"binary_little_endian"),
         (b"ASCII", b"BINARY"), (b"BINARY", b"ASCII"), (b"vertex_indices", b"vertex_index"),
         (b"vertex", b"face"), (b"face", b"vertex"), (b"POLYGONS", b"TRIANGLE_STRIPS"),
         (b"POINTS", b"VERTICES"), (b"vtktypeint64", b"float"), (b"OFF", b"COFF"), (b"COFF", b"OFF"),
         (b"solid", b"SOLID"), (b"vertex", b"vertice"), (b"landmarks", b"landmark"), (b"points", b"point"),
         (b"\"x\"", b"\"q\""), (b"version", b"versio"), (b"mask", b"masks"), (b"label", b"labels"),
         (b"active=\"1\"", b"active=\"0\""), (b"map_Kd", b"map_kd"), (b"scan.png", b"missing.png"),
         (b"scan.png", b"../../../etc/passwd")]
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _truncate(data: bytes, at: float) -> bytes:
    return data[: int(at * len(data))]


def _flip(data: bytes, at: float, xor: int) -> bytes:
    if not data:
        return data
    i = min(int(at * len(data)), len(data) - 1)
    return data[:i] + bytes([data[i] ^ xor]) + data[i + 1:]


def _line_starts(data: bytes) -> list:
    return [0] + [m.end() for m in re.finditer(rb"\n", data)]


def _insert_line(data: bytes, at: float, line: bytes) -> bytes:
    starts = _line_starts(data)
    i = starts[min(int(at * len(starts)), len(starts) - 1)]
    return data[:i] + line + b"\n" + data[i:]


def _line_op(data: bytes, at: float, repeat: bool) -> bytes:
    starts = _line_starts(data) + [len(data)]
    k = min(int(at * (len(starts) - 1)), len(starts) - 2)
    a, b = starts[k], starts[k + 1]
    return data[:b] + data[a:b] + data[b:] if repeat else data[:a] + data[b:]


def _number(data: bytes, at: float, new: bytes, head_only: bool) -> bytes:
    """Replace one number token (of the first 4 KB when ``head_only``: a header's counts and types)."""
    region = data[:4096] if head_only else data
    found = list(_NUMBER.finditer(region))
    if not found:
        return data
    m = found[min(int(at * len(found)), len(found) - 1)]
    return data[:m.start()] + new + data[m.end():]


def _swap(data: bytes, pair, at: float) -> bytes:
    old, new = pair
    spots = [m.start() for m in re.finditer(re.escape(old), data)]
    if not spots:
        return data
    i = spots[min(int(at * len(spots)), len(spots) - 1)]
    return data[:i] + new + data[i + len(old):]


_AT = st.floats(0, 1, exclude_max=True)
MUTATION = st.one_of(
    st.tuples(st.just("truncate"), _AT),
    st.tuples(st.just("flip"), _AT, st.integers(1, 255)),
    st.tuples(st.just("insert"), _AT, st.sampled_from(JUNK_LINES)),
    st.tuples(st.just("delete"), _AT),
    st.tuples(st.just("repeat"), _AT),
    st.tuples(st.just("header-number"), _AT, st.sampled_from(BAD_NUMBERS)),
    st.tuples(st.just("number"), _AT, st.sampled_from(BAD_NUMBERS)),
    st.tuples(st.just("swap"), st.sampled_from(SWAPS), _AT),
)
MUTATIONS = st.lists(MUTATION, min_size=1, max_size=3)


def mutate(data: bytes, mutations) -> bytes:
    """``data`` with ``mutations`` (drawn from :data:`MUTATIONS`) applied in order."""
    for op, *args in mutations:
        if op == "truncate":
            data = _truncate(data, *args)
        elif op == "flip":
            data = _flip(data, *args)
        elif op == "insert":
            data = _insert_line(data, args[0], args[1])
        elif op in ("delete", "repeat"):
            data = _line_op(data, args[0], op == "repeat")
        elif op in ("header-number", "number"):
            data = _number(data, args[0], args[1], op == "header-number")
        elif op == "swap":
            data = _swap(data, args[0], args[1])
    return data
