"""Tests for shapespace.io: meshes, scans, landmarks."""
import json
import os

import numpy as np
import pytest
import trimesh

from conftest import shared_data
from shapespace.errors import ShapespaceError
from shapespace.io import (Scan, error_colors, read_landmarks, read_mesh,
                           read_ply_vertex_data, read_scan, read_vtk,
                           write_landmarks, write_ply)


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------
def grid_mesh(size=200.0, k=4):
    """A k x k vertex grid, ``size`` mm wide with a bump: face-scan sized."""
    u = np.linspace(0.0, size, k)
    x, y = np.meshgrid(u, u)
    z = 0.1 * size * np.sin(x / size * np.pi) * np.sin(y / size * np.pi)
    v = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    i = np.arange(k * k).reshape(k, k)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return v, f


def expect_error(fn, path, *fragments):
    """``fn()`` raises a one-line ShapespaceError naming ``path``."""
    with pytest.raises(ShapespaceError) as info:
        fn()
    msg = str(info.value)
    assert os.path.basename(str(path)) in msg, msg
    assert "\n" not in msg, msg
    for frag in fragments:
        assert frag in msg, msg
    return msg


def write_text(path, text):
    path.write_text(text)
    return path


def vtk_ascii(points, polys=(), strips=(), verts=()):
    """Legacy ASCII VTK polydata text."""
    out = ["# vtk DataFile Version 3.0", "test", "ASCII", "DATASET POLYDATA",
           f"POINTS {len(points)} double"]
    out += [" ".join(repr(float(c)) for c in p) for p in points]
    for kw, cells in (("VERTICES", verts), ("POLYGONS", polys), ("TRIANGLE_STRIPS", strips)):
        if len(cells):
            size = sum(len(c) + 1 for c in cells)
            out.append(f"{kw} {len(cells)} {size}")
            out += [" ".join(str(x) for x in [len(c), *c]) for c in cells]
    out += [f"POINT_DATA {len(points)}", "SCALARS s float 1", "LOOKUP_TABLE default"]
    out += ["0"] * len(points)
    return "\n".join(out) + "\n"


def vtk_binary(points, polys=(), strips=()):
    """Legacy BINARY (big-endian) VTK polydata bytes."""
    pts = np.asarray(points, dtype=">f8")
    out = b"# vtk DataFile Version 3.0\ntest\nBINARY\nDATASET POLYDATA\n"
    out += f"POINTS {len(pts)} double\n".encode() + pts.tobytes() + b"\n"
    for kw, cells in (("POLYGONS", polys), ("TRIANGLE_STRIPS", strips)):
        if len(cells):
            flat = np.concatenate([[len(c), *c] for c in cells]).astype(">i4")
            out += f"{kw} {len(cells)} {len(flat)}\n".encode() + flat.tobytes() + b"\n"
    out += f"CELL_DATA {sum(len(c) for c in (polys, strips))}\n".encode()
    return out


# ----------------------------------------------------------------------------
# read_mesh: vertex order
# ----------------------------------------------------------------------------
OBJ_TRICKY = """# duplicate positions, unreferenced vertices, texture/normal indices, quads
mtllib x.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 1 0 0
v 5 5 5 0.2 0.3 0.4
v 0 0 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
g part
usemtl a
f 1/1/1 2/2/1 3/3/1 4/4/1
f 5/2 3/3 7/1
f 7//1 2//1 4//1
s off
f -7 -6 -5 -4 -3
"""


def test_obj_keeps_vertex_order_and_splits_polygons(tmp_path):
    path = write_text(tmp_path / "tricky.obj", OBJ_TRICKY)
    v, f = read_mesh(path)
    expected = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                         [1, 0, 0], [5, 5, 5], [0, 0, 0]], dtype=float)
    assert v.dtype == np.float64 and f.dtype == np.int64
    np.testing.assert_array_equal(v, expected)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3],            # quad
                                      [4, 2, 6], [6, 1, 3],            # tri, tri
                                      [0, 1, 2], [0, 2, 3], [0, 3, 4]])  # pentagon, relative


def test_tricky_obj_fixture_defeats_plain_trimesh(tmp_path):
    # the same file through plain trimesh (processing on) loses the order;
    # this guards that our reader is the one that is used
    path = write_text(tmp_path / "tricky.obj", OBJ_TRICKY)
    v, _ = read_mesh(path)
    tm = trimesh.load(path, force="mesh")
    assert len(tm.vertices) != len(v) or not np.array_equal(tm.vertices, v)


def test_ict_neutral_obj_in_file_order():
    path = shared_data("ict-facekit", "FaceXModel", "generic_neutral_mesh.obj")
    direct = np.array([ln.split()[1:4] for ln in path.read_text().splitlines()
                       if ln.startswith("v ")], dtype=float)
    v, f = read_mesh(path)
    assert v.shape == (26719, 3)
    np.testing.assert_array_equal(v, direct)
    assert f.shape[1] == 3 and f.min() >= 0 and f.max() < len(v)
    assert len(f) > 26384  # quads were split


def test_ascii_ply_and_off_keep_order(tmp_path):
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0], [9, 9, 9]], float)
    ply = ["ply", "format ascii 1.0", "element vertex 6", "property float x",
           "property float y", "property float z", "element face 2",
           "property list uchar int vertex_indices", "end_header"]
    ply += [" ".join(str(c) for c in p) for p in verts]
    ply += ["4 0 1 2 3", "3 4 2 0"]
    v, f = read_mesh(write_text(tmp_path / "a.ply", "\n".join(ply) + "\n"))
    np.testing.assert_array_equal(v, verts)
    assert sorted(map(tuple, f)) == sorted([(0, 1, 2), (2, 3, 0), (4, 2, 0)])

    # per-face texture coordinates must not split vertices at seams
    uv = ply[:8] + ["property list uchar float texcoord", "end_header"]
    uv += [" ".join(str(c) for c in p) for p in verts]
    uv += ["3 0 1 2 6 0 0 1 0 1 1", "3 4 2 0 6 0.5 0 1 1 0 0", "3 0 2 3 6 0.9 0.9 0.8 0.8 0.7 0.7"]
    uv[6] = "element face 3"
    v, f = read_mesh(write_text(tmp_path / "uv.ply", "\n".join(uv) + "\n"))
    np.testing.assert_array_equal(v, verts)
    np.testing.assert_array_equal(f, [[0, 1, 2], [4, 2, 0], [0, 2, 3]])

    off = ["OFF", "6 2 0"] + [" ".join(str(c) for c in p) for p in verts] + ["4 0 1 2 3", "3 4 2 0"]
    v, f = read_mesh(write_text(tmp_path / "a.off", "\n".join(off) + "\n"))
    np.testing.assert_array_equal(v, verts)
    assert len(f) == 3 and f.max() == 4


def test_stl_reads_three_vertices_per_triangle(tmp_path):
    v, f = grid_mesh()
    path = tmp_path / "g.stl"
    path.write_bytes(trimesh.Trimesh(v, f, process=False).export(file_type="stl"))
    sv, sf = read_mesh(path)
    assert sv.shape == (3 * len(f), 3)
    np.testing.assert_allclose(sv[sf], v[f], atol=1e-4)  # float32 in STL


def test_read_mesh_vtk(tmp_path):
    v, f = grid_mesh()
    path = write_text(tmp_path / "g.vtk", vtk_ascii(v, polys=f))
    mv, mf = read_mesh(path)
    np.testing.assert_array_equal(mv, v)
    np.testing.assert_array_equal(mf, f)


# ----------------------------------------------------------------------------
# write_ply
# ----------------------------------------------------------------------------
def test_write_ply_round_trip(tmp_path):
    v, f = grid_mesh()
    v = v + 1e-7  # not float32-exact: double precision must survive
    rgb = np.random.default_rng(0).integers(0, 256, (len(v), 3)).astype(np.uint8)
    q = np.linspace(0.0, 3.5, len(v))
    path = tmp_path / "out.ply"
    write_ply(path, v, f, colors=rgb, quality=q)
    head = path.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in head and "property float quality" in head
    rv, rf = read_mesh(path)
    np.testing.assert_array_equal(rv, v)
    np.testing.assert_array_equal(rf, f)
    data = read_ply_vertex_data(path)
    np.testing.assert_allclose(data["quality"], q, rtol=1e-6)
    np.testing.assert_array_equal(np.column_stack([data[k] for k in ("red", "green", "blue")]), rgb)
    tm = trimesh.load(path, process=False)
    np.testing.assert_array_equal(tm.visual.vertex_colors[:, :3], rgb)
    assert [p for p in os.listdir(tmp_path)] == ["out.ply"]  # no temp file left


def test_write_ply_rgba_point_cloud(tmp_path):
    v, _ = grid_mesh()
    rgba = np.tile(np.array([[10, 20, 30, 40]], np.uint8), (len(v), 1))
    path = tmp_path / "cloud.ply"
    write_ply(path, v, colors=rgba)
    rv, rf = read_mesh(path)
    np.testing.assert_array_equal(rv, v)
    assert rf.shape == (0, 3)
    assert (read_ply_vertex_data(path)["alpha"] == 40).all()
    scan = read_scan(path)
    assert scan.faces is None and scan.units == "mm"


def test_write_ply_is_atomic(tmp_path, monkeypatch):
    v, f = grid_mesh()
    path = tmp_path / "keep.ply"
    path.write_bytes(b"old contents")

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    expect_error(lambda: write_ply(path, v, f), path, "cannot write")
    assert path.read_bytes() == b"old contents"
    assert os.listdir(tmp_path) == ["keep.ply"]


@pytest.mark.parametrize("kwargs, fragment", [
    ({"vertices": np.zeros((4, 2))}, "vertices"),
    ({"faces": np.array([[0, 1, 99]])}, "out of range"),
    ({"colors": np.zeros((16, 2), np.uint8)}, "colors"),
    ({"colors": np.full((16, 3), 300)}, "colors"),
    ({"quality": np.zeros(3)}, "quality"),
])
def test_write_ply_bad_arguments(tmp_path, kwargs, fragment):
    v, f = grid_mesh()
    args = {"vertices": v, "faces": f, **kwargs}
    path = tmp_path / "bad.ply"
    expect_error(lambda: write_ply(path, **args), path, fragment)
    assert not path.exists()


def test_write_ply_missing_folder(tmp_path):
    path = tmp_path / "nope" / "x.ply"
    expect_error(lambda: write_ply(path, np.zeros((1, 3))), path, "does not exist")


def test_error_colors():
    c = error_colors(np.array([0.0, 1.0, 2.0, 4.0, 8.0, np.nan]), vmax=4.0)
    assert c.shape == (6, 3) and c.dtype == np.uint8
    assert c[0, 2] > c[0, 0]          # low: blue
    assert c[3, 0] > c[3, 2]          # vmax: red
    np.testing.assert_array_equal(c[3], c[4])  # clipped above vmax
    np.testing.assert_array_equal(c[5], [128, 128, 128])
    assert len({tuple(x) for x in c[:4]}) == 4
    d = error_colors(np.array([0.0, 2.0, 4.0]))  # default vmax = max
    np.testing.assert_array_equal(d, c[[0, 2, 3]])
    with pytest.raises(ShapespaceError):
        error_colors(np.zeros((2, 2)))


# ----------------------------------------------------------------------------
# read_scan: formats
# ----------------------------------------------------------------------------
def write_all_formats(folder, v, f):
    """The same mesh / points in every supported scan format."""
    paths = {}
    tm = trimesh.Trimesh(v, f, process=False)
    for ext in ("obj", "off"):
        paths[ext] = folder / f"s.{ext}"
        paths[ext].write_text(tm.export(file_type=ext))
    paths["ply"] = folder / "s.ply"
    write_ply(paths["ply"], v, f)
    paths["stl"] = folder / "s.stl"
    paths["stl"].write_bytes(tm.export(file_type="stl"))
    rows = [" ".join(repr(c) for c in p) for p in v.tolist()]
    paths["xyz"] = write_text(folder / "s.xyz", "\n".join(r + " 0 0 1" for r in rows) + "\n")
    paths["txt"] = write_text(folder / "s.txt", "# x y z\n" + "\n".join(rows) + "\n")
    paths["pts"] = write_text(folder / "s.pts", f"{len(v)}\n" + "\n".join(r + " 7 255 0 0" for r in rows))
    paths["csv"] = write_text(folder / "s.csv", "x,y,z,r\n" + "\n".join(r.replace(" ", ",") + ",1" for r in rows))
    paths["vtk"] = write_text(folder / "s.vtk", vtk_ascii(v, polys=f, verts=[[0], [1]]))
    paths["bin.vtk"] = folder / "s_bin.vtk"
    paths["bin.vtk"].write_bytes(vtk_binary(v, polys=f))
    return paths


def test_every_scan_format_gives_the_same_points(tmp_path):
    v, f = grid_mesh()
    for key, path in write_all_formats(tmp_path, v, f).items():
        scan = read_scan(path)
        assert isinstance(scan, Scan)
        assert scan.units == "mm" and scan.scale_to_mm == 1.0 and scan.units_inferred, key
        assert scan.path == str(path)
        if key == "stl":  # float32 corners, merged back into shared vertices
            assert scan.points.shape == v.shape
            np.testing.assert_allclose(scan.points[scan.faces], v[f], atol=1e-4)
            continue
        atol = 1e-6 if key in ("obj", "off") else 1e-9  # trimesh writes 8 decimals
        np.testing.assert_allclose(scan.points, v, rtol=1e-12, atol=atol, err_msg=key)
        if key in ("xyz", "txt", "pts", "csv"):
            assert scan.faces is None, key
        else:
            assert sorted(map(tuple, np.sort(scan.faces, axis=1))) == \
                sorted(map(tuple, np.sort(f, axis=1))), key


def test_vtk_polygons_and_strips_ascii_and_binary(tmp_path):
    pts = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0], [2, 1, 0]], float) * 100
    polys = [[0, 2, 3, 1]]
    strips = [[0, 1, 2, 3, 4, 5]]
    expected = [[0, 2, 3], [0, 3, 1],                               # quad fan
                [0, 1, 2], [2, 1, 3], [2, 3, 4], [4, 3, 5]]         # strip, alternating
    for path in (write_text(tmp_path / "a.vtk", vtk_ascii(pts, polys, strips, verts=[[5]])),
                 tmp_path / "b.vtk"):
        if path.name == "b.vtk":
            path.write_bytes(vtk_binary(pts, polys, strips))
        v, f = read_vtk(path)
        np.testing.assert_array_equal(v, pts)
        np.testing.assert_array_equal(f, expected)


def test_vtk_51_offsets_layout(tmp_path):
    text = """# vtk DataFile Version 5.1
vtk output
ASCII
DATASET POLYDATA
FIELD FieldData 1
TIME 1 1 double
0.5
POINTS 4 float
0 0 0 100 0 0 100 100 0
0 100 0
METADATA
INFORMATION 0

POLYGONS 3 7
OFFSETS vtktypeint64
0 3 7
CONNECTIVITY vtktypeint64
0 1 2 0 1 2 3
"""
    v, f = read_vtk(write_text(tmp_path / "new.vtk", text))
    assert v.shape == (4, 3)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 1, 2], [0, 2, 3]])


def test_fran_is_metres():
    path = shared_data("scans", "fran", "fran_cut.vtk")
    scan = read_scan(path)
    assert scan.units == "m" and scan.scale_to_mm == 1000.0 and scan.units_inferred
    assert scan.points.shape == (2205, 3)
    assert scan.faces is not None and scan.faces.max() < 2205
    diag = np.linalg.norm(np.ptp(scan.points, axis=0))
    assert 150 < diag < 400


def test_demoface_is_mm():
    path = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    scan = read_scan(path)
    assert scan.units == "mm" and scan.scale_to_mm == 1.0
    assert scan.points.shape == (10000, 3) and scan.faces is not None
    direct = np.array([ln.split()[1:4] for ln in path.read_text().splitlines()
                       if ln.startswith("v ")], dtype=float)
    np.testing.assert_array_equal(scan.points, direct)


# ----------------------------------------------------------------------------
# units
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("unit, scale", [("mm", 1.0), ("cm", 10.0), ("m", 1000.0)])
def test_unit_inference_gives_same_mm_points(tmp_path, unit, scale):
    v, f = grid_mesh()
    path = tmp_path / f"scan_{unit}.ply"
    write_ply(path, v / scale, f)
    scan = read_scan(path)
    assert scan.units == unit and scan.scale_to_mm == scale and scan.units_inferred
    np.testing.assert_allclose(scan.points, v, rtol=1e-12, atol=1e-9)
    given = read_scan(path, units=unit)
    assert not given.units_inferred
    np.testing.assert_allclose(given.points, v, rtol=1e-12, atol=1e-9)


def test_explicit_units_override_inference(tmp_path):
    v, f = grid_mesh(size=80.0)           # 113 mm across in mm (inferred), 1.1 m in cm: both plausible
    path = tmp_path / "s.ply"
    write_ply(path, v, f)
    assert read_scan(path).units == "mm"
    scan = read_scan(path, units="cm")
    assert scan.units == "cm" and not scan.units_inferred
    np.testing.assert_allclose(scan.points, v * 10)
    expect_error(lambda: read_scan(path, units="inch"), path, "inch")


def test_wrong_explicit_units_name_the_likely_unit(tmp_path):
    v, f = grid_mesh()                    # 283 mm across: a metre scan read as mm is 0.28 mm across
    path = tmp_path / "s.ply"
    write_ply(path, v / 1000.0, f)
    expect_error(lambda: read_scan(path, units="mm"), path, "looks like metres", "units 'm'")
    write_ply(path, v, f)
    expect_error(lambda: read_scan(path, units="cm"), path, "looks like millimetres", "units 'mm'")


@pytest.mark.parametrize("size", [0.05, 3.0, 5e5])
def test_implausible_size_is_an_error(tmp_path, size):
    v, f = grid_mesh(size=size)
    path = tmp_path / "odd.ply"
    write_ply(path, v, f)
    expect_error(lambda: read_scan(path), path, "diagonal")


# ----------------------------------------------------------------------------
# Scan methods
# ----------------------------------------------------------------------------
def test_surface_samples_uniform_by_area():
    # a 100 x 100 square and a 100 x 300 rectangle side by side, z = 0
    pts = np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0],
                    [200, 0, 0], [500, 0, 0], [500, 100, 0], [200, 100, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    scan = Scan(pts, faces, "mm", 1.0, "mem", False)
    s = scan.surface_samples(20000, np.random.default_rng(1))
    assert s.shape == (20000, 3)
    assert np.all(s[:, 2] == 0) and s[:, 1].min() >= 0 and s[:, 1].max() <= 100
    in_square = s[:, 0] <= 100
    assert np.all((s[:, 0] <= 100) | (s[:, 0] >= 200))
    assert abs(in_square.mean() - 0.25) < 0.02
    # uniform inside the square: both triangles, mean at the centre
    np.testing.assert_allclose(s[in_square, :2].mean(axis=0), [50, 50], atol=2.0)
    np.testing.assert_array_equal(s, scan.surface_samples(20000, np.random.default_rng(1)))


def test_surface_samples_point_cloud():
    pts = np.arange(30, dtype=float).reshape(10, 3)
    scan = Scan(pts, None, "mm", 1.0, "mem", False)
    sub = scan.surface_samples(4, 0)
    assert sub.shape == (4, 3)
    assert len({tuple(p) for p in sub}) == 4 and all(tuple(p) in {tuple(q) for q in pts} for p in sub)
    np.testing.assert_array_equal(scan.surface_samples(50, 0), pts)
    assert scan.normals() is None
    with pytest.raises(ShapespaceError):
        scan.surface_samples(0)


def test_normals_of_flat_grid():
    v, f = grid_mesh()
    v[:, 2] = 0
    n = Scan(v, f, "mm", 1.0, "mem", False).normals()
    np.testing.assert_allclose(np.abs(n), np.tile([0, 0, 1.0], (len(v), 1)), atol=1e-12)


def test_nan_points_are_dropped_with_their_faces(tmp_path):
    v, f = grid_mesh()
    v[5] = np.nan
    path = tmp_path / "holes.ply"
    write_ply(path, v, f)
    scan = read_scan(path)
    keep = np.ones(len(v), bool)
    keep[5] = False
    np.testing.assert_array_equal(scan.points, v[keep])
    assert len(scan.faces) == np.sum(~(f == 5).any(axis=1))
    np.testing.assert_array_equal(scan.points[scan.faces],
                                  v[f[~(f == 5).any(axis=1)]])


# ----------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------
def bad_scan_files(folder):
    """(path, message fragment) of broken files."""
    v, f = grid_mesh()
    nan_path = folder / "allnan.ply"
    write_ply(nan_path, np.full((4, 3), np.nan), [[0, 1, 2]])
    vtk_good = vtk_ascii(v, polys=f)
    cases = [
        (folder / "missing.ply", "no such file"),
        (write_text(folder / "empty.xyz", "# nothing\n\n"), "no points"),
        (write_text(folder / "empty.obj", "# no vertices\n"), "no points"),
        (write_text(folder / "empty.ply", ""), "empty file"),
        (write_text(folder / "notply.ply", "solid x\nendsolid\n"), "cannot read PLY"),
        (write_text(folder / "words.xyz", "hello world foo\nthis is text\n"), "line 2"),
        (write_text(folder / "short.txt", "1 2 3\n4 5\n"), "line 2"),
        (write_text(folder / "strange.abc", "1 2 3\n"), "unknown scan format"),
        (nan_path, "NaN"),
        (write_text(folder / "badv.obj", "v 1 2 3\nv 1 x 3\nf 1 2 1\n"), "line 2"),
        (write_text(folder / "badf.obj", "v 1 2 3\nv 1 2 3\nv 4 5 6\nf 1 2 9\n"), "line 4"),
        (write_text(folder / "short.vtk", vtk_good[: len(vtk_good) // 3]), "file ends"),
        (write_text(folder / "nothdr.vtk", "hello\n"), "not a VTK"),
        (write_text(folder / "grid.vtk", vtk_good.replace("POLYDATA", "STRUCTURED_GRID")), "POLYDATA"),
        (write_text(folder / "idx.vtk", vtk_ascii(v, polys=[[0, 1, 999]])), "out of range"),
        (write_text(folder / "nonnum.vtk", vtk_good.replace("POINTS 16 double\n0.0", "POINTS 16 double\nabc")), "abc"),
    ]
    (folder / "dir.ply").mkdir()
    cases.append((folder / "dir.ply", "not a file"))
    garbage = folder / "garbage.ply"
    garbage.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n"
                        b"property float x\nproperty float y\nproperty float z\nend_header\n\x00\x01")
    cases.append((garbage, "declares 100 vertices (at least 1200 bytes), the file holds 2 bytes"))
    return cases


def test_bad_scans_raise_one_line_errors_naming_the_file(tmp_path):
    for path, fragment in bad_scan_files(tmp_path):
        expect_error(lambda: read_scan(path), path, fragment)


def test_bad_meshes_raise_one_line_errors_naming_the_file(tmp_path):
    for path, _ in bad_scan_files(tmp_path):
        if path.suffix in (".xyz", ".txt") or path.name == "allnan.ply":
            continue
        expect_error(lambda: read_mesh(path), path)


def test_binary_vtk_truncated(tmp_path):
    v, f = grid_mesh()
    data = vtk_binary(v, polys=f)
    path = tmp_path / "cut.vtk"
    path.write_bytes(data[:150])
    expect_error(lambda: read_scan(path), path, "binary")


# ----------------------------------------------------------------------------
# landmarks
# ----------------------------------------------------------------------------
NAMES = ["eye_r_inner", "eye_l_inner", "nose tip", "mouth_r", "mouth_l"]
POINTS = np.array([[-5.7554, 60.053, 77.29], [35.544, 57.879, 72.679],
                   [15.981, 29.622, 119.73], [-10.103, -13.851, 92.776],
                   [45.325, -16.024, 89.936]])


@pytest.mark.parametrize("ext", [".pp", ".json", ".csv", ".txt"])
def test_landmarks_round_trip(tmp_path, ext):
    names = NAMES if ext != ".txt" else [n.replace(" ", "_") for n in NAMES]
    path = tmp_path / f"lm{ext}"
    write_landmarks(path, names, POINTS)
    got_names, got = read_landmarks(path)
    assert got_names == names
    np.testing.assert_array_equal(got, POINTS)
    assert os.listdir(tmp_path) == [path.name]


@pytest.mark.parametrize("ext", [".json", ".csv", ".txt"])
def test_unnamed_landmarks_round_trip(tmp_path, ext):
    path = tmp_path / f"lm{ext}"
    write_landmarks(path, None, POINTS)
    got_names, got = read_landmarks(path)
    assert got_names is None
    np.testing.assert_array_equal(got, POINTS)


def test_unnamed_pp_gets_numbers(tmp_path):
    path = tmp_path / "lm.pp"
    write_landmarks(path, None, POINTS)
    names, got = read_landmarks(path)
    assert names == ["1", "2", "3", "4", "5"]
    np.testing.assert_array_equal(got, POINTS)


def test_landmark_text_variants(tmp_path):
    cases = {
        "a.txt": ("1 2 3\n4 5 6\n", None),
        "b.txt": ("# comment\n1,2,3  # trailing\n\n4, 5, 6\n", None),
        "c.csv": ("name,x,y,z\nnose,1,2,3\nchin,4,5,6\n", ["nose", "chin"]),
        "d.csv": ("nose,1,2,3\nleft eye,4,5,6\n", ["nose", "left eye"]),
        "e.txt": ("nose 1 2 3\nchin\t4 5 6\n", ["nose", "chin"]),
        "f.csv": ("x,y,z\n1,2,3\n4,5,6\n", None),
    }
    for fname, (text, names) in cases.items():
        got_names, pts = read_landmarks(write_text(tmp_path / fname, text))
        assert got_names == names, fname
        np.testing.assert_array_equal(pts, [[1, 2, 3], [4, 5, 6]])


def test_landmark_json_variants(tmp_path):
    layouts = [
        {"nose": [1, 2, 3], "chin": [4, 5, 6]},
        [{"name": "nose", "x": 1, "y": 2, "z": 3}, {"name": "chin", "x": 4, "y": 5, "z": 6}],
        {"units": "mm", "landmarks": {"nose": [1, 2, 3], "chin": [4, 5, 6]}},
        {"landmarks": [{"name": "nose", "x": 1, "y": 2, "z": 3},
                       {"name": "chin", "position": [4, 5, 6]}]},
    ]
    for i, obj in enumerate(layouts):
        names, pts = read_landmarks(write_text(tmp_path / f"{i}.json", json.dumps(obj)))
        assert names == ["nose", "chin"], obj
        np.testing.assert_array_equal(pts, [[1, 2, 3], [4, 5, 6]])
    names, pts = read_landmarks(write_text(tmp_path / "l.json", "[[1, 2, 3], [4, 5, 6]]"))
    assert names is None and pts.shape == (2, 3)


def test_pp_skips_inactive_points(tmp_path):
    text = """<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData><DataFileName name="face.ply"/></DocumentData>
 <point x="1" y="2" z="3" active="1" name="nose"/>
 <point x="9" y="9" z="9" active="0" name="off"/>
 <point x="4" y="5" z="6" active="1" name="chin"/>
</PickedPoints>
"""
    names, pts = read_landmarks(write_text(tmp_path / "p.pp", text))
    assert names == ["nose", "chin"]
    np.testing.assert_array_equal(pts, [[1, 2, 3], [4, 5, 6]])


def test_demoface_landmarks():
    names, pts = read_landmarks(shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv"))
    assert names is None
    assert pts.shape == (5, 3) and pts.dtype == np.float64
    np.testing.assert_allclose(pts[2], [15.981, 29.622, 119.73])


@pytest.mark.parametrize("fname, text, fragment", [
    ("cols.txt", "1 2 3\n4 5\n", "line 2"),
    ("cols5.csv", "a,1,2,3,4\n", "line 1"),
    ("mixed.csv", "nose,1,2,3\n4,5,6\n", "line 2"),
    ("word.txt", "1 2 3\n1 two 3\n", "line 2"),
    ("nan.csv", "a,1,2,3\nb,nan,2,3\n", "line 2"),
    ("empty.txt", "# only a comment\n", "no landmarks"),
    ("dup.csv", "nose,1,2,3\nchin,1,2,3\nnose,4,5,6\n", "line 3"),
    ("bad.json", '{"nose": [1, 2,]}', "invalid JSON"),
    ("short.json", '{"nose": [1, 2]}', "nose"),
    ("nan.json", '{"nose": [1, NaN, 3]}', "nose"),
    ("str.json", '[{"name": "a", "x": 1, "y": "b", "z": 3}]', "not a number"),
    ("dup.json", '[{"name": "a", "x": 1, "y": 2, "z": 3}, {"name": "a", "x": 1, "y": 2, "z": 3}]',
     "duplicate"),
    ("empty.json", "[]", "no landmarks"),
    ("bad.pp", "<PickedPoints><point x='1'", "invalid XML"),
    ("word.pp", "<PickedPoints><point x='1' y='q' z='3' name='n'/></PickedPoints>", "'n'"),
    ("none.pp", "<PickedPoints></PickedPoints>", "no landmarks"),
])
def test_bad_landmarks(tmp_path, fname, text, fragment):
    path = write_text(tmp_path / fname, text)
    expect_error(lambda: read_landmarks(path), path, fragment)


def test_missing_landmark_file(tmp_path):
    path = tmp_path / "absent.csv"
    expect_error(lambda: read_landmarks(path), path, "no such file")


@pytest.mark.parametrize("fname, names, points, fragment", [
    ("a.xyz", None, POINTS, "unknown landmark format"),
    ("a.csv", ["a", "a", "b", "c", "d"], POINTS, "duplicate"),
    ("a.csv", ["a"], POINTS, "names"),
    ("a.json", None, POINTS[:, :2], "shape"),
    ("a.txt", None, np.array([[1, np.nan, 3]]), "NaN"),
    ("a.csv", ["x,y", "b", "c", "d", "e"], POINTS, "x,y"),
    ("a.txt", NAMES, POINTS, "nose tip"),
])
def test_write_landmarks_bad_input(tmp_path, fname, names, points, fragment):
    path = tmp_path / fname
    expect_error(lambda: write_landmarks(path, names, points), path, fragment)
    assert not path.exists()


def test_scan_from_arrays_mesh_in_metres():
    """A host's mesh: units inferred, a NaN point dropped with its triangles, bad triangles refused."""
    from shapespace.io.scans import Scan
    from shapespace import synth
    verts, faces = synth.face(synth.random_identity(np.random.default_rng(0)))
    pts = verts / 1000.0
    pts[5] = np.nan
    scan = Scan.from_arrays(pts, faces, name="'Head'")
    assert scan.units == "m" and scan.units_inferred and scan.scale_to_mm == 1000.0
    assert scan.dropped_points == 1 and len(scan.points) == len(verts) - 1
    assert len(scan.faces) == int((~np.any(faces == 5, axis=1)).sum())
    np.testing.assert_allclose(scan.points[:5], verts[:5])
    assert Scan.from_arrays(verts, None, units="mm").faces is None
    with pytest.raises(ShapespaceError, match="'Head': triangle index out of range"):
        Scan.from_arrays(verts, faces + len(verts), name="'Head'")
    with pytest.raises(ShapespaceError, match="triangles must be"):
        Scan.from_arrays(verts, faces.astype(float))
    with pytest.raises(ShapespaceError, match="shape \\(m, 3\\)"):
        Scan.from_arrays(verts[:, :2])
    with pytest.raises(ShapespaceError, match="no finite points"):
        Scan.from_arrays(np.full((4, 3), np.nan))


# ------------------------------------------------------------------ menpo LJSON
IBUG68 = [("jaw", 0, 17), ("left_eyebrow", 17, 5), ("right_eyebrow", 22, 5), ("nose", 27, 9),
          ("left_eye", 36, 6), ("right_eye", 42, 6), ("mouth", 48, 20)]


def _ljson_v2(points68, order):
    """An LJSON v2 document of 68 iBUG points stored in ``order`` (file position k holds point order[k])."""
    pos = {mp: k for k, mp in enumerate(order)}
    return {"version": 2, "labels": [{"label": lb, "mask": [pos[a + k] for k in range(n)]} for lb, a, n in IBUG68],
            "landmarks": {"points": [list(points68[i]) for i in order], "connectivity": [[0, 1]]}}


def test_ljson_ibug68_by_labels_not_position(tmp_path):
    """menpo's LJSON (versions 1, 2, 3): the iBUG 68 labels give the Multi-PIE numbers wherever the points are.

    As in menpo, the k-th point of a label is its k-th point in file order.
    """
    pts = np.random.default_rng(0).normal(size=(68, 3)) * 40
    order = list(range(48, 68)) + list(range(27, 48)) + list(range(0, 27))      # mouth first, then nose, ...
    v2 = _ljson_v2(pts, order)
    v1 = {"version": 1, "groups": [{"label": lb, "connectivity": [],
                                    "landmarks": [{"point": list(pts[a + k])} for k in range(n)]}
                                   for lb, a, n in IBUG68[::-1]]}
    v3 = {"version": 3, "groups": {"face_ibug_68": v2}}
    for name, doc in (("v1", v1), ("v2", v2), ("v3", v3)):
        path = write_text(tmp_path / f"{name}.ljson", json.dumps(doc))
        names, got = read_landmarks(path)
        assert sorted(names, key=int) == [str(i) for i in range(68)], name
        by_name = dict(zip(names, got))
        np.testing.assert_allclose([by_name[str(i)] for i in range(68)], pts, err_msg=name)


def test_ljson_missing_points_and_named_labels(tmp_path):
    pts = np.random.default_rng(1).normal(size=(68, 3)) * 40
    doc = _ljson_v2(pts, list(range(68)))
    doc["landmarks"]["points"][30] = [None, None, None]             # not annotated: skipped
    names, got = read_landmarks(write_text(tmp_path / "gap.ljson", json.dumps(doc)))
    assert len(names) == 67 and "30" not in names
    named = {"version": 2, "labels": [{"label": "nose_tip", "mask": [1]}, {"label": "chin", "mask": [0]}],
             "landmarks": {"points": [[0, -60, 5], [0, 0, 30]]}}
    names, got = read_landmarks(write_text(tmp_path / "named.ljson", json.dumps(named)))
    assert names == ["chin", "nose_tip"] and got[1].tolist() == [0, 0, 30]


def test_ljson_fit_like_multipie(tmp_path, ict_npz):
    """An ICT face's 68 landmarks as a menpo LJSON file fit as the Multi-PIE CSV does."""
    import shapespace
    ts = shapespace.load_training_set(ict_npz, samples=31, seed=0)
    model = shapespace.PCAModel(n_components=10).fit(ts.subset(np.arange(30)))
    face = ts.shapes[30]
    pts = face[[ts.landmarks[str(i)] for i in range(68)]]
    # the labels' blocks in reverse order (mouth first); within a label, points keep their file order (menpo)
    order = [a + k for _, a, n in IBUG68[::-1] for k in range(n)]
    ljson = write_text(tmp_path / "face.ljson", json.dumps(_ljson_v2(pts, order)))
    result = shapespace.fit(model, face, landmarks=ljson)
    assert result.quality["verdict"] == "ok", result.quality["reasons"]
    assert result.settings["alignment"]["landmarks"][:2] == ["48", "49"]


@pytest.mark.parametrize("fname, doc, fragment", [
    ("2d.ljson", {"version": 2, "labels": [{"label": "a", "mask": [0]}], "landmarks": {"points": [[1, 2]]}},
     "2D point"),
    ("labels.ljson", {"version": 2, "labels": [{"label": "all", "mask": [0, 1]}],
                      "landmarks": {"points": [[1, 2, 3], [4, 5, 6]]}}, "cannot tell which landmarks"),
    ("count.ljson", {"version": 2, "labels": [{"label": "jaw", "mask": [0, 1]}],
                     "landmarks": {"points": [[1, 2, 3], [4, 5, 6]]}}, "label 'jaw' has 2 points"),
    ("version.ljson", {"version": 7}, "LJSON version 7 is not 1, 2 or 3"),
    ("keys.ljson", {"version": 2, "labels": []}, "not LJSON version 2 (missing or bad 'landmarks')"),
])
def test_bad_ljson(tmp_path, fname, doc, fragment):
    path = write_text(tmp_path / fname, json.dumps(doc))
    expect_error(lambda: read_landmarks(path), path, fragment)


def test_unsupported_landmark_suffix(tmp_path):
    """A suffix no reader knows gets one line listing the supported ones (not a parse error of line 1)."""
    path = write_text(tmp_path / "lm.xyz", "x y z\n1 2 3\n")
    expect_error(lambda: read_landmarks(path), path,
                 "unsupported landmark file type .xyz (supported: .pp, .json, .ljson, .csv, .txt)")
