"""The scan's colours baked onto the fitted head's UV layout (vertex colours, an OBJ texture)."""
import numpy as np
import pytest

from conftest import shared_data

import shapespace
from shapespace.evaluate.head_completion import held_out_identities, true_head

NAMES8 = ["right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_tip",
          "mouth_right", "mouth_left", "chin"]


def colour_of(p):
    """The known colour (n, 3) in 0..1 of positions p (n, 3) mm: smooth, different per channel."""
    return 0.5 + 0.4 * np.sin(np.stack([p[:, 0] / 40.0, p[:, 1] / 50.0 + 1.0, p[:, 2] / 30.0 + 2.0], axis=1))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("texture")
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=40)
    model = shapespace.PCAModel(n_components=20).fit(ts)
    asset = model.head_
    truth = true_head(asset, held_out_identities(asset, 1, 40, 0)[0])
    landmarks = truth[[asset.face_vertices[model.landmarks_[n]] for n in NAMES8]]
    return tmp, model, asset, truth, landmarks


def _skin_mesh(asset, truth, parts):
    tri = asset.triangles()
    mask = asset.part_mask(parts)
    tri = tri[mask[tri].all(axis=1)]
    used = np.unique(tri)
    remap = np.full(len(truth), -1)
    remap[used] = np.arange(len(used))
    return truth[used], remap[tri]


def _vertex_colour_scan(tmp, asset, truth):
    from shapespace.io.meshes import write_ply
    v, f = _skin_mesh(asset, truth, ("face", "head_and_neck"))
    path = tmp / "coloured.ply"
    write_ply(path, v, f, colors=np.round(colour_of(v) * 255).astype(np.uint8))
    return path


def _textured_obj_scan(tmp, asset, truth, size=512):
    """The face as an OBJ with a cylindrical UV map and a PNG texture painted with colour_of."""
    from PIL import Image
    from scipy import ndimage
    from shapespace.head.texture import rasterize
    v, f = _skin_mesh(asset, truth, ("face",))
    centre = v.mean(axis=0)
    u = np.arctan2(v[:, 0] - centre[0], v[:, 2] - centre[2] + 200.0) / np.pi + 0.5
    w = (v[:, 1] - v[:, 1].min()) / np.ptp(v[:, 1])
    uv = np.stack([u, w], axis=1)
    texel = np.stack([uv[f][:, :, 0] * size - 0.5, (1 - uv[f][:, :, 1]) * size - 0.5], axis=2)
    idx, tri, bary = rasterize(texel, size)
    img = np.zeros((size * size, 3))
    has = np.zeros(size * size, bool)
    img[idx] = colour_of(np.einsum("kc,kcj->kj", bary, v[f[tri]]))
    has[idx] = True
    _, (iy, ix) = ndimage.distance_transform_edt(~has.reshape(size, size), return_indices=True)
    img = img.reshape(size, size, 3)[iy, ix]
    Image.fromarray(np.round(img * 255).astype(np.uint8)).save(tmp / "face_tex.png")
    (tmp / "face.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd face_tex.png\n")
    lines = ["mtllib face.mtl\n"] + [f"v {a:.5f} {b:.5f} {c:.5f}\n" for a, b, c in v]
    lines += [f"vt {a:.6f} {b:.6f}\n" for a, b in uv] + ["usemtl skin\n"]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\n" for a, b, c in f]
    (tmp / "face.obj").write_text("".join(lines))
    return tmp / "face.obj"


def _baked_error(result, asset):
    """Mean absolute error per channel of the baked texture at the covered face vertices' UVs."""
    from shapespace.io.scan_colours import sample_image
    head = result.head
    face_polys = np.flatnonzero(np.asarray(head.material_names)[head.polygon_material] == "M_Face")
    offsets = head.polygon_offsets()
    corners = (offsets[face_polys][:, None] + np.arange(4)).ravel()
    corners = corners[corners < len(head.polygon_vertices)]
    verts = head.polygon_vertices[corners]
    keep = verts < 6706                                   # the fitted narrow face, covered by both scans
    uv = head.uvs[head.polygon_uvs[corners[keep]]]
    baked = sample_image(head.textures["M_Face"].astype(np.float64) / 255.0, uv)
    return np.abs(baked - colour_of(head.vertices[verts[keep]])).mean(axis=0)


@pytest.mark.parametrize("kind", ["vertex colours", "texture"])
def test_baked_colours_match_the_scan(setup, kind):
    tmp, model, asset, truth, landmarks = setup
    scan = _vertex_colour_scan(tmp, asset, truth) if kind == "vertex colours" else _textured_obj_scan(tmp, asset, truth)
    r = shapespace.fit(model, scan, landmarks=landmarks, model_landmarks=NAMES8, units="mm", head=True,
                       texture_size=1024)
    info = r.head.info["texture"]
    assert info["source"] == kind and set(r.head.textures) == {"M_Face", "M_BackHead"}
    assert r.head.textures["M_Face"].shape == (1024, 1024, 3)
    err = _baked_error(r, asset)
    print(f"{kind}: mean colour error per channel {np.round(err, 4)}, baked in {info['seconds']:.2f} s "
          f"(query {info['query_size']} px)")
    assert np.all(err < 0.04), err
    # no black texels: every texel is scan colour, a neighbour's, the mean, or island padding
    assert r.head.textures["M_Face"].max(axis=2).min() > 10 and r.head.textures["M_BackHead"].max(axis=2).min() > 10
    if kind == "vertex colours":
        assert info["materials"]["M_BackHead"]["share_with_scan_colour"] > 0.5
    else:                                  # a face-only scan: the back of the head takes the face's mean colour
        mean = np.round(np.asarray(info["mean_colour"]) * 255)
        back = r.head.textures["M_BackHead"].reshape(-1, 3).astype(float)
        assert np.median(np.abs(back - mean).max(axis=1)) <= 2


def test_texture_files_and_no_colour(setup, tmp_path):
    tmp, model, asset, truth, landmarks = setup
    from shapespace.cli import main
    scan = _vertex_colour_scan(tmp, asset, truth)
    assert main(["fit", "--align", "auto", str(_save(model, tmp)), str(scan), "-o", str(tmp_path / "f.ply"),
                 "--head", str(tmp_path / "h.obj"), "--texture-size", "256"]) == 0
    mtl = (tmp_path / "h.mtl").read_text()
    assert "map_Kd h_M_Face.png" in mtl and "map_Kd h_M_BackHead.png" in mtl
    from PIL import Image
    assert Image.open(tmp_path / "h_M_Face.png").size == (256, 256)
    import trimesh
    loaded = trimesh.load(tmp_path / "h.obj")
    geoms = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    assert any(getattr(g.visual.material, "image", None) is not None for g in geoms)
    # --no-texture and a scan without colour: no PNG, and the report says why
    assert main(["fit", "--align", "auto", str(_save(model, tmp)), str(scan), "-o", str(tmp_path / "g.ply"),
                 "--head", str(tmp_path / "g.obj"), "--no-texture"]) == 0
    assert not (tmp_path / "g_M_Face.png").exists() and "map_Kd" not in (tmp_path / "g.mtl").read_text()
    r = shapespace.fit(model, shared_data("scans", "fran", "fran_cut.vtk"), align="auto", head=True)
    assert r.head.textures == {} and r.head.info["texture"].startswith("none: the scan has no colour")


def _save(model, tmp):
    path = tmp / "model.npz"
    if not path.exists():
        shapespace.save_model(model, path)
    return path
