"""Issue 33, the scan readers: colourless clouds, bounded textures, honest texture warnings, PLY sizes.

- a point cloud PLY without colours gives a head with the flat skin materials (no traceback);
- a texture is read in uint8, reduced to what the bake can use, and a decompression bomb is refused
  on its header;
- a texture or material library that cannot be read is one warning line naming it and why, and the
  summary and report say the colours were not read (not "baked into 2 textures");
- a PLY whose header declares other sizes than its body holds is refused with one line before
  anything is allocated; trimesh's warnings and log lines stay off stderr.
"""
import json
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from conftest import err_line, shared_data

import shapespace
from shapespace.errors import ShapespaceError
from shapespace.io import scan_colours
from shapespace.io.scan_colours import read_scan_colours, sample_image, texture_array

# a small textured surface: a 20 x 20 grid, 100 mm across, UVs over the whole image
_N = 20


def _grid():
    x, y = np.meshgrid(np.linspace(0, 1, _N), np.linspace(0, 1, _N))
    v = np.stack([x.ravel() * 100, y.ravel() * 100, 10 * np.sin(3 * x.ravel())], axis=1)
    uv = np.stack([x.ravel(), y.ravel()], axis=1)
    q = np.arange(_N * _N).reshape(_N, _N)[:-1, :-1].ravel()
    f = np.concatenate([np.stack([q, q + 1, q + _N + 1], 1), np.stack([q, q + _N + 1, q + _N], 1)])
    return v, uv, f


def _textured_obj(folder, map_kd="tex.png", mtl=True, image=(40, 30)):
    """face.obj + face.mtl naming ``map_kd``; a (w, h) RGB PNG written as tex.png when ``image``."""
    folder.mkdir(parents=True, exist_ok=True)
    v, uv, f = _grid()
    lines = ["mtllib face.mtl"] + [f"v {a:.4f} {b:.4f} {c:.4f}" for a, b, c in v]
    lines += [f"vt {a:.5f} {b:.5f}" for a, b in uv] + ["usemtl skin"]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    (folder / "face.obj").write_text("\n".join(lines) + "\n")
    if mtl:
        (folder / "face.mtl").write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {map_kd}\n")
    if image:
        w, h = image
        rgb = np.zeros((h, w, 3), np.uint8)
        rgb[..., 0] = np.linspace(0, 255, w)[None, :]
        rgb[..., 1] = 90
        Image.fromarray(rgb).save(folder / "tex.png")
    return folder / "face.obj"


def _png_header_only(path, w, h):
    """A PNG that declares w x h RGB pixels and holds almost nothing (a decompression bomb's header)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


# ---------------------------------------------------------------------------------------------
# item 0: a colourless point cloud
# ---------------------------------------------------------------------------------------------
def test_colourless_clouds_have_no_colour(tmp_path, capfd):
    import trimesh
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 50
    trimesh.PointCloud(pts).export(tmp_path / "cloud.ply")          # element vertex N: x y z only
    (tmp_path / "cloud.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in pts))
    for name in ("cloud.ply", "cloud.obj"):
        warnings = []
        assert read_scan_colours(tmp_path / name, warnings=warnings) is None and warnings == []
    assert capfd.readouterr().err == ""


def test_colours_leave_out_non_finite_points_and_bad_faces(tmp_path):
    from shapespace.io.ply import write_ply
    v, _, f = _grid()
    v[5] = np.nan
    cols = np.full((len(v), 3), 200, np.uint8)
    write_ply(tmp_path / "cloud.ply", v, colors=cols)
    src = read_scan_colours(tmp_path / "cloud.ply")
    assert src.vertices.shape == (len(v) - 1, 3) and np.isfinite(src.vertices).all()
    assert src.vertex_colours.shape == (len(v) - 1, 3) and np.allclose(src.vertex_colours, 200 / 255)
    write_ply(tmp_path / "mesh.ply", v, f, colors=cols)
    src = read_scan_colours(tmp_path / "mesh.ply")
    assert np.isfinite(src.vertices).all() and src.faces.max() < len(src.vertices)
    assert len(src.faces) == len(f) - np.isin(f, 5).any(axis=1).sum()
    pts, col = src.samples(n=1000)
    assert np.isfinite(pts).all() and np.isfinite(col).all()


# ---------------------------------------------------------------------------------------------
# item 3: textures read in uint8, bounded to what the bake uses; bombs refused on their header
# ---------------------------------------------------------------------------------------------
def test_texture_read_in_uint8_and_reduced(tmp_path, monkeypatch):
    source = read_scan_colours(_textured_obj(tmp_path / "a", image=(400, 300)))
    assert source.kind == "texture" and source.image.dtype == np.uint8 and source.image.shape == (300, 400, 3)
    assert source.warnings == []
    # lookups give 0..1 whatever the image's dtype
    uv = np.random.default_rng(1).random((50, 2))
    assert np.allclose(sample_image(source.image, uv), sample_image(source.image / 255.0, uv))
    monkeypatch.setattr(scan_colours, "TEXTURE_READ_PIXELS", 10_000)
    small = read_scan_colours(tmp_path / "a" / "face.obj").image
    assert small.dtype == np.uint8 and small.shape == (75, 100, 3)           # reduced by 4
    # the reduced image keeps the picture: the red ramp along x, green 90
    assert abs(int(small[0, -1, 0]) - 250) < 8 and np.all(small[..., 1] == 90)
    # a JPEG is decoded at a reduced scale, then reduced to the bound
    rgb = np.full((1200, 1600, 3), 128, np.uint8)
    Image.fromarray(rgb).save(tmp_path / "big.jpg", quality=90)
    with Image.open(tmp_path / "big.jpg") as img:
        arr = texture_array(img, max_pixels=20_000)
    assert arr.dtype == np.uint8 and arr.shape[0] * arr.shape[1] <= 20_000 and abs(arr.mean() - 128) < 3


def test_decompression_bombs_refused_on_their_header(tmp_path, monkeypatch):
    obj = _textured_obj(tmp_path / "bomb", image=None)
    _png_header_only(tmp_path / "bomb" / "tex.png", 20_000, 20_000)      # 400 megapixels, 100 bytes
    warnings = []
    assert read_scan_colours(obj, warnings=warnings) is None
    assert len(warnings) == 1 and "tex.png: texture not read: 400000000 pixels" in warnings[0], warnings
    assert "decompression bomb" in warnings[0]
    # under Pillow's own limit, over ours: refused by ours, naming the size
    _png_header_only(tmp_path / "bomb" / "tex.png", 400, 300)
    monkeypatch.setattr(scan_colours, "TEXTURE_PIXEL_LIMIT", 100_000)
    warnings = []
    assert read_scan_colours(obj, warnings=warnings) is None
    assert warnings and "400 x 300 pixels, over the limit of 0.1 megapixels" in warnings[0], warnings


# ---------------------------------------------------------------------------------------------
# item 7 and 13: what cannot be read is said, one line each, naming the file and why
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case, expected", [
    ("outside", "../tex.png: texture not read: outside the scan's folder"),
    ("missing", "gone.png: texture not read: not found"),
    ("not an image", "tex.png: texture not read: not an image that Pillow reads"),
    ("truncated", "tex.png: texture not read: cannot be decoded"),
    ("no mtl", "face.mtl: material library not read: not found"),
])
def test_unreadable_textures_are_said(tmp_path, capfd, case, expected):
    folder = tmp_path / "scan"
    if case == "outside":
        _textured_obj(tmp_path, image=(40, 30))                    # tex.png beside, outside the folder
        obj = _textured_obj(folder, map_kd="../tex.png", image=None)
    elif case == "missing":
        obj = _textured_obj(folder, map_kd="gone.png", image=None)
    elif case == "not an image":
        obj = _textured_obj(folder, image=None)
        (folder / "tex.png").write_text("hello\n")
    elif case == "truncated":
        obj = _textured_obj(folder, image=(400, 300))
        data = (folder / "tex.png").read_bytes()
        (folder / "tex.png").write_bytes(data[: len(data) // 2])
    else:
        obj = _textured_obj(folder, mtl=False)
    warnings = []
    # no texture read: none of the material's flat colour (Kd 1 1 1) or trimesh's grey placeholder either
    assert read_scan_colours(obj, warnings=warnings) is None
    assert len(warnings) == 1 and warnings[0].startswith(str(folder)) and expected in warnings[0], warnings
    assert capfd.readouterr().err == ""                          # trimesh's warnings and logs kept off


def test_a_ply_texture_that_cannot_be_read_logs_nothing(tmp_path, capfd):
    v, uv, f = _grid()
    header = ["ply", "format ascii 1.0", "comment TextureFile gone.png", f"element vertex {len(v)}",
              "property float x", "property float y", "property float z", "property float s",
              "property float t", f"element face {len(f)}", "property list uchar int vertex_indices",
              "end_header"]
    rows = [f"{a} {b} {c} {s} {t}" for (a, b, c), (s, t) in zip(v, uv)] + [f"3 {a} {b} {c}" for a, b, c in f]
    (tmp_path / "tex.ply").write_text("\n".join(header + rows) + "\n")
    warnings = []
    assert read_scan_colours(tmp_path / "tex.ply", warnings=warnings) is None
    assert warnings == [f"{tmp_path / 'gone.png'}: texture not read: not found"]
    assert capfd.readouterr().err == ""                          # trimesh logs a traceback otherwise


# ---------------------------------------------------------------------------------------------
# item 5: PLY sizes declared against what the file holds
# ---------------------------------------------------------------------------------------------
def _ascii_ply(path, v, f, declared=None, newline="\n", tail="\n"):
    n = len(v) if declared is None else declared
    header = ["ply", "format ascii 1.0", f"element vertex {n}", "property float x", "property float y",
              "property float z", f"element face {len(f)}", "property list uchar int vertex_indices",
              "end_header"]
    rows = [f"{a:.4f} {b:.4f} {c:.4f}" for a, b, c in v] + [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_bytes((newline.join(header + rows) + tail).encode())
    return path


def test_ascii_ply_declaring_other_counts_refused(tmp_path):
    from shapespace.io.scans import read_scan
    v, _, f = _grid()
    bad = _ascii_ply(tmp_path / "more.ply", v, f, declared=len(v) + 50)
    for read in (read_scan, read_scan_colours):
        with pytest.raises(ShapespaceError) as exc:
            read(bad)
        msg = str(exc.value)
        assert "\n" not in msg and msg.startswith(str(bad)), msg
        assert (f"declares {len(v) + 50} vertices and {len(f)} faces ({len(v) + 50 + len(f)} rows), "
                f"the ASCII body holds {len(v) + len(f)} rows") in msg
    with pytest.raises(ShapespaceError, match="declares 300 vertices"):
        read_scan(_ascii_ply(tmp_path / "fewer.ply", v, f, declared=300))
    # good ASCII PLYs still read: CRLF, trailing blank lines
    for name, kw in [("crlf.ply", {"newline": "\r\n"}), ("trail.ply", {"tail": "\n\n  \n"})]:
        scan = read_scan(_ascii_ply(tmp_path / name, v, f, **kw), units="mm")
        assert scan.points.shape == (len(v), 3) and scan.faces.shape == f.shape
    with pytest.raises(ShapespaceError, match="blank line"):
        text = (tmp_path / "trail.ply").read_text().replace("\n3 ", "\n\n3 ", 1)
        (tmp_path / "gap.ply").write_text(text)
        read_scan(tmp_path / "gap.ply")


def test_cli_refuses_an_ascii_ply_declaring_more(tmp_path, capsys, cli_models):
    from shapespace.cli import main
    v, _, f = _grid()
    bad = _ascii_ply(tmp_path / "more.ply", v, f, declared=len(v) + 50)
    assert main(["fit", str(cli_models[0]), str(bad), "-o", str(tmp_path / "o.ply"), "--units", "mm"]) != 0
    assert "the ASCII body holds" in err_line(capsys) and not (tmp_path / "o.ply").exists()


@pytest.mark.parametrize("declared", [10 ** 12, 2 ** 62])
def test_binary_ply_sizes_checked_before_allocating(tmp_path, declared):
    import trimesh
    from shapespace.io.ply import read_ply_vertex_data
    from shapespace.io.scans import read_scan
    v, _, f = _grid()
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "ok.ply")
    data = (tmp_path / "ok.ply").read_bytes()
    for name, old, new in [("verts.ply", b"element vertex 400", b"element vertex %d" % declared),
                           ("faces.ply", b"element face 722", b"element face %d" % declared)]:
        assert old in data
        (tmp_path / name).write_bytes(data.replace(old, new))
        for read in (read_scan, read_scan_colours, read_ply_vertex_data):
            with pytest.raises(ShapespaceError, match="bytes after its header") as exc:
                read(tmp_path / name)
            assert str(exc.value).startswith(str(tmp_path / name)) and "\n" not in str(exc.value)
    assert read_scan(tmp_path / "ok.ply", units="mm").points.shape == (400, 3)


# ---------------------------------------------------------------------------------------------
# the head: a colourless cloud and an unreadable texture through fit --head (ICT head model)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def head_setup(tmp_path_factory):
    from shapespace.evaluate.head_completion import held_out_identities, true_head
    from test_head_texture import _skin_mesh
    tmp = tmp_path_factory.mktemp("readers_head")
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=40)
    model = shapespace.PCAModel(n_components=20).fit(ts)
    shapespace.save_model(model, tmp / "model.npz")
    asset = model.head_
    truth = true_head(asset, held_out_identities(asset, 1, 40, 0)[0])
    return tmp, model, asset, truth, _skin_mesh


def _fit_head(tmp, scan, out, capsys):
    from shapespace.cli import main
    capsys.readouterr()
    rc = main(["fit", "--align", "auto", str(tmp / "model.npz"), str(scan), "-o", str(out / "f.ply"),
               "--head", str(out / "h.obj"), "--report", str(out / "r.json"), "--texture-size", "64"])
    captured = capsys.readouterr()
    return rc, captured, json.loads((out / "r.json").read_text())


def test_fit_head_on_a_colourless_cloud(head_setup, tmp_path, capsys):
    import trimesh
    tmp, model, asset, truth, skin_mesh = head_setup
    v, _ = skin_mesh(asset, truth, ("face", "head_and_neck"))
    trimesh.PointCloud(v).export(tmp_path / "cloud.ply")
    rc, captured, report = _fit_head(tmp, tmp_path / "cloud.ply", tmp_path, capsys)
    assert rc == 0 and captured.err.count("shapespace:") == 0, captured.err
    assert "no texture: the scan has no colour ->" in captured.out
    assert report["head"]["texture"].startswith("none: the scan has no colour")
    assert not _skin_textures(tmp_path) and not _skin_maps(tmp_path / "h.mtl")


def test_fit_head_with_an_unreadable_texture_says_so(head_setup, tmp_path, capsys):
    tmp, model, asset, truth, skin_mesh = head_setup
    from shapespace.io.obj import read_obj
    v, f = skin_mesh(asset, truth, ("face",))
    folder = tmp_path / "scan"
    folder.mkdir()
    lines = ["mtllib face.mtl"] + [f"v {a:.4f} {b:.4f} {c:.4f}" for a, b, c in v]
    lines += [f"vt {(a - v[:, 0].min()) / np.ptp(v[:, 0]):.5f} {(b - v[:, 1].min()) / np.ptp(v[:, 1]):.5f}"
              for a, b, _ in v] + ["usemtl skin"]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    (folder / "face.obj").write_text("\n".join(lines) + "\n")
    (folder / "face.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd ../tex.png\n")
    Image.new("RGB", (64, 64), (200, 150, 120)).save(tmp_path / "tex.png")
    assert read_obj(folder / "face.obj")[0].shape == v.shape
    rc, captured, report = _fit_head(tmp, folder / "face.obj", tmp_path, capsys)
    assert rc == 0
    warning = f"shapespace: warning: {folder / '../tex.png'}: texture not read: outside the scan's folder\n"
    assert captured.err == warning, captured.err
    assert "no texture: the scan's colours could not be read ->" in captured.out
    assert "baked" not in captured.out
    assert report["head"]["texture"] == ("none: the scan's colours could not be read "
                                         f"({folder / '../tex.png'}: texture not read: outside the scan's folder)")
    assert not _skin_textures(tmp_path)
    # the API (the texture stage reads the colours itself): the same line in the head's report
    r = shapespace.fit(model, folder / "face.obj", align="auto", head=True, texture_size=64)
    assert r.head.textures == {} and r.head.info["texture"] == report["head"]["texture"]


def _skin_textures(folder) -> list:
    """The baked skin PNGs beside a head ``h.*`` (the eyes' procedural textures are always written)."""
    return sorted(p.name for m in ("M_Face", "M_BackHead") for p in folder.glob(f"h_{m}.png"))


def _skin_maps(mtl) -> list:
    """The skin materials of an MTL that name a texture (``map_Kd``)."""
    found, current = [], None
    for line in mtl.read_text().splitlines():
        words = line.split()
        if words[:1] == ["newmtl"]:
            current = words[1]
        elif words[:1] == ["map_Kd"] and current in ("M_Face", "M_BackHead"):
            found.append(current)
    return found
