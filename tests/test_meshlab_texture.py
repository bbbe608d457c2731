"""The MeshLab filter bakes the scan layer's texture onto the head layer, as the command line bakes an OBJ's map_Kd.

The scan is a textured OBJ made here: a held-out ICT identity's face whose
texture atlas holds two "photographs" side by side with a black gap between
them (the left half of the face in one, the right half in the other), so the
UVs jump across the gap along the face's midline: the vertices on that seam
have one UV per side (a different ``vt`` per triangle corner).
"""
import numpy as np
import pytest

from conftest import shared_data
from test_meshlab_plugin import pymeshlab  # noqa: F401  (the fixture: the plugin loaded, or skip/fail)

import shapespace

NAMES8 = ["right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_tip",
          "mouth_right", "mouth_left", "chin"]
SIZE = 512                      # the atlas, px
GAP = (0.47, 0.53)              # the black gap between the two photographs, in u
FACE_END = 9409                 # ICT's "face" part: vertices 0..9408


def colour_of(p):
    """The known colour (n, 3) in 0..1 of positions p (n, 3) mm: smooth, different per channel."""
    return 0.5 + 0.4 * np.sin(np.stack([p[:, 0] / 40.0, p[:, 1] / 50.0 + 1.0, p[:, 2] / 30.0 + 2.0], axis=1))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ml_texture")
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=20)
    model = shapespace.PCAModel(n_components=10).fit(ts)
    path = tmp / "head_pca.npz"
    shapespace.save_model(model, path)
    from shapespace.evaluate.head_completion import held_out_identities, true_head
    asset = model.head_
    truth = true_head(asset, held_out_identities(asset, 1, 20, 0)[0])
    landmarks = truth[[asset.face_vertices[model.landmarks_[n]] for n in NAMES8]]
    scan = _atlas_scan(tmp / "scan", asset, truth)
    lm = tmp / "scan_landmarks.csv"
    lm.write_text("".join(f"{n},{a:.6f},{b:.6f},{c:.6f}\n" for n, (a, b, c) in zip(NAMES8, landmarks)))
    return tmp, path, scan, lm


def _atlas_scan(folder, asset, truth):
    """The face as an OBJ with a two-photograph atlas (PNG): UVs per corner, jumping across a black gap."""
    from PIL import Image
    from scipy import ndimage
    from shapespace.head.texture import rasterize
    folder.mkdir()
    tri = asset.triangles()
    tri = tri[(tri < FACE_END).all(axis=1)]
    used = np.unique(tri)
    remap = np.full(len(truth), -1)
    remap[used] = np.arange(len(used))
    v, f = truth[used], remap[tri]
    centre = v.mean(axis=0)
    # a cylindrical map: u 0..0.5 on the right of the face (x < centre), 0.5..1 on the left
    u = np.arctan2(v[:, 0] - centre[0], v[:, 2] - centre[2] + 200.0) / np.pi + 0.5
    w = (v[:, 1] - v[:, 1].min()) / np.ptp(v[:, 1])
    left = v[f].mean(axis=1)[:, 0] >= centre[0]                      # each triangle's photograph
    cu = u[f]                                                         # (F, 3) per corner
    cu = np.where(left[:, None], GAP[1] + (cu - 0.5) / 0.5 * (1 - GAP[1]), cu / 0.5 * GAP[0])
    corner_uv = np.stack([cu, w[f]], axis=2)                          # (F, 3, 2)
    texel = np.stack([corner_uv[:, :, 0] * SIZE - 0.5, (1 - corner_uv[:, :, 1]) * SIZE - 0.5], axis=2)
    idx, t, bary = rasterize(texel, SIZE)
    img = np.zeros((SIZE * SIZE, 3))
    has = np.zeros(SIZE * SIZE, bool)
    img[idx] = colour_of(np.einsum("kc,kcj->kj", bary, v[f[t]]))
    has[idx] = True
    img, has = img.reshape(SIZE, SIZE, 3), has.reshape(SIZE, SIZE)
    cols = (np.arange(SIZE) + 0.5) / SIZE
    for region in (cols < GAP[0], cols > GAP[1]):                     # padding inside each photograph only
        sub = has[:, region]
        _, (iy, ix) = ndimage.distance_transform_edt(~sub, return_indices=True)
        img[:, region] = img[:, region][iy, ix]
    # the gap stays black (zeros) but where a seam triangle's own corners reach into it
    Image.fromarray(np.round(img * 255).astype(np.uint8)).save(folder / "atlas.png")
    (folder / "atlas.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd atlas.png\n")
    k = np.arange(3 * len(f)).reshape(-1, 3) + 1
    lines = ["mtllib atlas.mtl\n"] + [f"v {a:.5f} {b:.5f} {c:.5f}\n" for a, b, c in v]
    lines += [f"vt {a:.6f} {b:.6f}\n" for a, b in corner_uv.reshape(-1, 2)] + ["usemtl skin\n"]
    lines += [f"f {a + 1}/{ka} {b + 1}/{kb} {c + 1}/{kc}\n" for (a, b, c), (ka, kb, kc) in zip(f, k)]
    (folder / "atlas.obj").write_text("".join(lines))
    return folder / "atlas.obj"


def _head_layer(ms, before):
    """The layer the fit added besides the fit layer (the head)."""
    ids = {ms.mesh(i).id() for i in range(ms.mesh_number())}
    head_id = max(ids - before - {ms.current_mesh_id()})
    return next(ms.mesh(i) for i in range(ms.mesh_number()) if ms.mesh(i).id() == head_id)


def _textures(mesh, tmp):
    """A MeshLab layer's textures as arrays: name -> (h, w, 3) uint8."""
    from PIL import Image
    out = {}
    for name, image in mesh.textures().items():
        path = tmp / f"tex_{len(out)}.png"
        image.save(str(path))
        out[name] = np.asarray(Image.open(path).convert("RGB"))
    return out


def _face_errors(head, texture):
    """|baked - true colour| (n, 3) in 0..1 at the head's narrow-face corners, and those corners' x (mm)."""
    from shapespace.io.scan_colours import sample_image
    face_polys = np.flatnonzero(np.asarray(head.material_names)[head.polygon_material] == "M_Face")
    offsets = head.polygon_offsets()
    corners = (offsets[face_polys][:, None] + np.arange(4)).ravel()
    corners = corners[corners < len(head.polygon_vertices)]
    verts = head.polygon_vertices[corners]
    keep = verts < 6706                                   # the fitted narrow face: all seen by the scan
    uv = head.uvs[head.polygon_uvs[corners[keep]]]
    baked = sample_image(texture.astype(np.float64) / 255.0, uv)
    pos = head.vertices[verts[keep]]
    return np.abs(baked - colour_of(pos)), pos[:, 0]


def test_head_layer_gets_the_scan_texture(pymeshlab, setup, tmp_path):  # noqa: F811
    tmp, model, scan, landmarks = setup
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(scan))
    layer = ms.current_mesh()
    assert layer.has_wedge_tex_coord() and layer.texture_number() == 1
    before = {ms.mesh(i).id() for i in range(ms.mesh_number())}
    out = ms.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(landmarks),
                                         head=True)
    assert out["scan_textures"] == 1, out
    head = _head_layer(ms, before)
    assert head.has_wedge_tex_coord() and head.texture_number() == out["head_textures"] >= 2
    got = _textures(head, tmp_path)
    assert all(any(m in n for n in got) for m in ("M_Face", "M_BackHead")), sorted(got)

    # the same bake as the core's from the OBJ itself, with the filter's options (shapespace.fit = shapespace fit)
    r = shapespace.fit(shapespace.load_model(model), scan, landmarks=landmarks, head=True, head_expression="fitted")
    assert r.head.info["texture"]["source"] == "texture"
    for material in ("M_Face", "M_BackHead"):
        mine = next(img for n, img in got.items() if material in n).astype(np.int16)
        core = r.head.textures[material].astype(np.int16)
        assert mine.shape == core.shape == (2048, 2048, 3)
        diff = np.abs(mine - core)
        print(f"{material}: plugin against core, mean |diff| {diff.mean():.4f}, max {diff.max()} (0..255)")
        assert diff.mean() < 0.05 and np.mean(diff.max(axis=2) > 2) < 1e-3, (material, diff.mean())

    # and the bake is the scan's colour, across the atlas' seam too (the face's midline)
    err, x = _face_errors(r.head, next(img for n, img in got.items() if "M_Face" in n))
    centre = np.median(x)
    seam = np.abs(x - centre) < 6.0
    far = err.max(axis=1) > 60 / 255
    print(f"face: mean error {err.mean(axis=0).round(4)}; off by > 60/255: {far.mean():.4%} of all, "
          f"{far[seam].mean():.4%} of {seam.sum()} corners within 6 mm of the seam")
    assert np.all(err.mean(axis=0) < 0.04)
    # a scan read with one UV per vertex collapses the seam: 16 % of the seam's corners were off, 5 % overall;
    # then 2.3 % and 0.63 % (a dotted dark line: lookups at a chart's border blended the atlas' black gap);
    # with the charts' borders padded (head.colour_lookup.pad_charts) 1.0 % and 0.45 %: the issue's 0.5 % bar
    assert far.mean() <= 0.005 and far[seam].mean() <= 0.015


def test_texture_only_in_memory_and_missing(pymeshlab, setup, tmp_path):  # noqa: F811
    """A texture no longer on disk is saved from the layer's image; one MeshLab could not load is not used."""
    import shutil
    tmp, model, scan, landmarks = setup
    for name in ("atlas.obj", "atlas.mtl", "atlas.png"):
        shutil.copy(scan.parent / name, tmp_path / name)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "atlas.obj"))
    (tmp_path / "atlas.png").unlink()                    # the image lives only in the layer now
    out = ms.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(landmarks),
                                         head=True)
    assert out["scan_textures"] == 1 and out["head_textures"] >= 2
    # loaded without its texture file: MeshLab's dummy image is no scan colour
    ms2 = pymeshlab.MeshSet()
    ms2.load_new_mesh(str(tmp_path / "atlas.obj"))
    before = {ms2.mesh(i).id() for i in range(ms2.mesh_number())}
    out2 = ms2.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(landmarks),
                                           head=True)
    assert out2["scan_textures"] == 0
    assert not any("M_Face" in n for n in _head_layer(ms2, before).textures())        # no skin baked
