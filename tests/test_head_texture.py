"""The scan's colours baked onto the fitted head's UV layout (vertex colours, an OBJ texture)."""
import numpy as np
import pytest

from conftest import shared_data

import shapespace
from shapespace.evaluate.head_completion import held_out_identities, true_head
from shapespace.evaluate.texture_measures import colour_errors, dark_share, flat_share, skin_texels, tile_step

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
def test_baked_colours_match_the_scan(setup, kind, monkeypatch):
    from shapespace.head import texture
    monkeypatch.setattr(texture, "SKIN_GATE", 1e9)        # colour_of is a rainbow, not skin: nothing gated
    tmp, model, asset, truth, landmarks = setup
    scan = _vertex_colour_scan(tmp, asset, truth) if kind == "vertex colours" else _textured_obj_scan(tmp, asset, truth)
    r = shapespace.fit(model, scan, landmarks=landmarks, model_landmarks=NAMES8, units="mm", head=True,
                       texture_size=1024)
    info = r.head.info["texture"]
    assert info["source"] == kind and set(r.head.textures) == {"M_Face", "M_BackHead"}
    assert r.head.textures["M_Face"].shape == (1024, 1024, 3)
    err = _baked_error(r, asset)
    print(f"{kind}: mean colour error per channel {np.round(err, 4)}, baked in {info['seconds']:.2f} s")
    assert np.all(err < 0.04), err
    # no black texels: every texel is scan colour, a neighbour's, the mean, or island padding
    assert r.head.textures["M_Face"].max(axis=2).min() > 10 and r.head.textures["M_BackHead"].max(axis=2).min() > 10
    if kind == "vertex colours":
        assert info["materials"]["M_BackHead"]["share_with_scan_colour"] > 0.5
    else:             # a face-only scan: the back of the head continues the face's skin, not one flat colour
        # (here the "skin" is a rainbow: the fill continues its border's colours, and invents none)
        mask = skin_texels(r.head, "M_BackHead", 1024)
        back = r.head.textures["M_BackHead"][mask].astype(float)
        face = r.head.textures["M_Face"][skin_texels(r.head, "M_Face", 1024)].astype(float)
        lo, hi = np.percentile(face, 1, axis=0), np.percentile(face, 99, axis=0)
        assert np.all(np.median(back, axis=0) >= lo - 5) and np.all(np.median(back, axis=0) <= hi + 5)
        assert flat_share(r.head.textures["M_BackHead"], mask) <= 0.15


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
    g_mtl = (tmp_path / "g.mtl").read_text()         # (the eyes have textures of their own)
    assert not (tmp_path / "g_M_Face.png").exists() and "map_Kd g_M_Face" not in g_mtl
    assert "map_Kd g_M_BackHead" not in g_mtl
    r = shapespace.fit(model, shared_data("scans", "fran", "fran_cut.vtk"), align="auto", head=True)
    assert r.head.textures == {} and r.head.info["texture"].startswith("none: the scan has no colour")


def _save(model, tmp):
    path = tmp / "model.npz"
    if not path.exists():
        shapespace.save_model(model, path)
    return path


# ------------------------------------------------------------------ a two-photograph atlas (UV seams)
@pytest.fixture(scope="module")
def atlas(tmp_path_factory):
    from shapespace.synth.textured import two_photograph_scan
    return two_photograph_scan(tmp_path_factory.mktemp("atlas"), size=768, gap=40)


def test_uvs_are_read_per_corner(atlas):
    """Every triangle's corners keep their own UV: on the seam a vertex has one in each photograph."""
    from shapespace.io.scan_colours import read_scan_colours
    src = read_scan_colours(atlas["obj"])
    assert src.kind == "texture" and len(src.faces) == len(atlas["faces"])
    u = src.corner_uvs[:, :, 0]
    middle = 0.5
    # no triangle reaches across the black gap between the photographs
    assert np.all((u.max(axis=1) < middle) | (u.min(axis=1) > middle))
    # the seam: a corner position with UVs in both photographs
    pos = np.round(src.vertices[src.faces].reshape(-1, 3), 4)
    left = {tuple(p) for p in pos[u.ravel() < middle]}
    right = {tuple(p) for p in pos[u.ravel() > middle]}
    assert len(left & right) == len(atlas["seam_vertices"]) > 50


def _fit_atlas(setup, scan, texture=True, size=1024):
    tmp, model, asset, truth, _ = setup
    lm = np.array([scan["landmarks"][n] for n in NAMES8])
    return shapespace.fit(model, scan["obj"], landmarks=lm, model_landmarks=NAMES8, units="mm", head=True,
                          texture=texture, texture_size=size)


@pytest.fixture(scope="module")
def atlas_fit(setup, atlas):
    return _fit_atlas(setup, atlas)


def _middle_band(head, size):
    """The face's skin texels (size, size) bool within 3 % of the tile's middle column (the face's midline)."""
    band = skin_texels(head, "M_Face", size)
    band[:, : int(0.47 * size)] = False                      # the face's middle: the seam runs down u = 0.5
    band[:, int(0.53 * size):] = False
    return band


def test_two_photograph_atlas_bakes_without_a_crack(setup, atlas, atlas_fit):
    """The seam down the face's midline gives no dark texels; the face keeps the scan's colours; no flat back."""
    from shapespace.head.texture import bake
    from shapespace.io.scan_colours import read_scan_colours
    r = atlas_fit
    head, size = r.head, 1024
    face = head.textures["M_Face"]
    band = _middle_band(head, size)
    dark = dark_share(face, band)
    errors = colour_errors(head, read_scan_colours(atlas["obj"]), tau=r.settings["tau_mm"])
    back = flat_share(head.textures["M_BackHead"], skin_texels(head, "M_BackHead", size))
    print(f"two-photograph atlas: dark share {dark:.5f} in the face's middle band, {errors}, "
          f"back head flat share {back:.3f}, baked in {head.info['texture']['seconds']:.2f} s")
    assert dark < 1e-3
    assert errors["points"] > 3000 and errors["share_off"] <= 0.005
    assert back <= 0.15
    # one fill over the head: where the face's tile meets the back of the head's, the same colours
    step = tile_step(head)
    print(f"tile step: {step}")
    assert step["mean_abs"] < 9 and step["p90"] < 16 and np.all(np.abs(step["mean_signed"]) < 3)
    # the mouth and eye sockets are the dark inside of the head, not the lips' colour smeared in
    inside = np.asarray(head.textures["M_BackHead"])[_part_texels(head, "M_BackHead", "mouth_socket", size)]
    assert inside.size and inside.max(axis=1).mean() < 90
    # the reading before: one UV per vertex (trimesh's maintain_order=True) makes the seam's triangles reach
    # across the atlas' black gap: the same bake then shows the crack
    import trimesh
    old = trimesh.load(atlas["obj"], process=False, maintain_order=True)
    from shapespace.io.scan_colours import ColourSource
    src = read_scan_colours(atlas["obj"])
    collapsed = ColourSource(np.asarray(old.vertices), np.asarray(old.faces),
                             corner_uvs=np.asarray(old.visual.uv)[np.asarray(old.faces)], image=src.image,
                             kind="texture")
    cracked = bake(head, collapsed, tau=r.settings["tau_mm"], size=size)["images"]["M_Face"]
    print(f"with one UV per vertex: dark share {dark_share(cracked, band):.5f}")
    assert dark_share(cracked, band) > 0.005


def test_an_atlas_without_edge_padding_bakes_without_a_dotted_line(atlas, atlas_fit, tmp_path, monkeypatch):
    """Charts that touch the atlas' black background (no edge padding, the seam's too): no dark dotted line.

    A lookup at a point on a chart's border blends the texels around it, some
    beyond the chart: the black background. The same face with its charts
    unpadded bakes as the padded one does (the lookup pads the charts).
    """
    import dataclasses
    from shapespace.head import colour_lookup
    from shapespace.head.texture import bake
    from shapespace.io.scan_colours import read_scan_colours
    from shapespace.synth.textured import two_photograph_scan
    head, size, tau = atlas_fit.head, 1024, atlas_fit.settings["tau_mm"]
    bare = two_photograph_scan(tmp_path, size=768, gap=40, padding=0)         # the same face and UVs
    src = read_scan_colours(bare["obj"])
    truth = read_scan_colours(atlas["obj"])                                   # its charts padded: the colours
    assert (src.image.max(axis=2) == 0).mean() > 0.3                          # a black background
    band = _middle_band(head, size)

    def measures(images):
        baked = dataclasses.replace(head, textures={**head.textures, **images})
        return dark_share(images["M_Face"], band), colour_errors(baked, truth, tau=tau)

    dark, errors = measures(bake(head, src, tau=tau, size=size)["images"])
    monkeypatch.setattr(colour_lookup, "pad_charts", lambda image, corner_uvs: image)
    dark0, errors0 = measures(bake(head, src, tau=tau, size=size)["images"])
    print(f"unpadded atlas: dark share {dark:.5f} in the face's middle band, {errors['share_off']:.4%} off "
          f"by > 60/255; without padding the charts {dark0:.5f}, {errors0['share_off']:.4%}")
    assert dark < 1e-3 and errors["share_off"] <= 0.005
    assert dark0 > 2e-3 or errors0["share_off"] > 0.005                       # the test can fail


def _part_texels(head, material, part, size):
    """Texels (size, size) bool of one part's triangles in a material."""
    from shapespace.head.texture import triangle_ids
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    a, b = head.parts[part]
    first = head.polygon_vertices[corners[:, 0]]
    sel = corners[(tri_material == head.material_names.index(material)) & (first >= a) & (first < b)]
    uv = head.uvs[head.polygon_uvs[sel]].astype(np.float64)
    tile = np.floor(np.median(uv[:, :, 0]))
    p = np.stack([(uv[:, :, 0] - tile) * size - 0.5, (1.0 - uv[:, :, 1]) * size - 0.5], axis=2)
    return triangle_ids(p, size) >= 0


HAIR = np.array([0.20, 0.13, 0.09])


def _painted_demo_face(path, hair=True):
    """DemoFace as a PLY with vertex colours: skin, a blue shirt below the collar, dark brown hair on the scalp."""
    from shapespace.io.meshes import read_mesh, write_ply
    v, f = read_mesh(shared_data("scans", "meshmonk", "DemoFace_10K.obj"))
    col = np.array([0.80, 0.60, 0.50]) + 0.04 * np.sin(v[:, [0]] / 25.0) * np.array([1.0, 0.6, 0.5])
    if hair:                           # above the forehead, down to the nape at the back
        on = v[:, 1] > 100 - 0.5 * np.clip(60 - v[:, 2], 0, None)
        col[on] = HAIR + 0.03 * np.sin(v[on][:, [2]] / 7.0)
    shirt = v[:, 1] < -118 + 25 * np.clip((60 - v[:, 2]) / 100, 0, 1)      # below the collar
    col[shirt] = [0.15, 0.25, 0.55]
    write_ply(path, v, f, colors=np.round(col * 255).astype(np.uint8))
    return path


def test_clothing_on_the_neck_is_not_baked_as_skin_and_the_hair_stays(setup, tmp_path, monkeypatch):
    """DemoFace with its shirt painted blue and dark hair: the neck stays skin, the scalp keeps the hair.

    The skin gate applies on the neck only (below the mouth's level): the
    shirt's blue never reaches the neck's skin, while the scalp keeps the
    scan's dark hair where the scan saw it (it is far from the skin's colour
    too). The fill is one over the head: no tone step where the face's tile
    meets the back of the head's.
    """
    from shapespace.head import texture
    from shapespace.head.texture import bake
    from shapespace.io.scan_colours import read_scan_colours
    tmp, model, asset, truth, _ = setup
    path = _painted_demo_face(tmp_path / "painted.ply")
    r = shapespace.fit(model, path, landmarks=shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv"),
                       model_landmarks=["right_eye_inner", "left_eye_inner", "nose_tip", "mouth_right",
                                        "mouth_left"], head=True, texture_size=512)

    def blue(images):
        share = []
        for m in ("M_Face", "M_BackHead"):
            px = images[m][skin_texels(r.head, m, 512)].astype(int)
            share.append(float((px[:, 2] > px[:, 0]).mean()))
        return share

    def hair(images):
        px = images["M_BackHead"][skin_texels(r.head, "M_BackHead", 512)] / 255.0
        return float((np.abs(px - HAIR).max(axis=1) < 0.1).mean())

    images = r.head.textures
    step = tile_step(r.head)
    errors = colour_errors(r.head, read_scan_colours(path), tau=r.settings["tau_mm"])
    print(f"painted DemoFace: blue {blue(images)}, back head in the hair's colour {hair(images):.3f}, "
          f"tile step {step}, face {errors}")
    assert max(blue(images)) < 0.002
    assert r.head.info["texture"]["materials"]["M_BackHead"]["not_skin_nodes"] > 0
    assert hair(images) > 0.2                                   # the scalp's hair (0.0 when gated too)
    # (512 px: the hair's edge near the tiles' border adds to the grain; 34.8 and 143/255 with a fill per tile)
    assert step["mean_abs"] < 15 and step["p90"] < 30 and np.all(np.abs(step["mean_signed"]) < 6)
    assert errors["share_off"] <= 0.005
    # the test can fail: without the skin gate the shirt lies on the neck; gated everywhere the head is bald
    monkeypatch.setattr(texture, "SKIN_GATE", 1e9)
    source = read_scan_colours(path)
    assert max(blue(bake(r.head, source, tau=r.settings["tau_mm"], size=512)["images"])) > 0.01
    monkeypatch.undo()
    monkeypatch.setattr(texture, "NECK_LEVEL", 1e9)
    assert hair(bake(r.head, source, tau=r.settings["tau_mm"], size=512)["images"]) < 0.1          # (0.04)


def test_bench_fit_head_reports_times_and_texture_measures(setup, tmp_path, capsys):
    """``bench fit --head``: the head and texture seconds against the fit stage, and both texture measures."""
    import json
    from shapespace.cli import main
    tmp, model, *_ = setup
    out = tmp_path / "bench.json"
    assert main(["bench", "fit", str(_save(model, tmp)), "--head", "--repeat", "1", "--texture-size", "512",
                 "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "x the fit stage (512 px)" in printed and "one flat colour" in printed
    row = json.loads(out.read_text())[0]["head"]
    assert row["texture_size"] == 512 and row["head_s"] > 0 and row["texture_s"] > 0
    assert row["head_and_texture_over_fit"] == pytest.approx((row["head_s"] + row["texture_s"]) / row["fit_stage_s"])
    assert row["back_head_flat_share"] <= 0.15 and row["face_colour_errors"]["share_off"] <= 0.005


def _plane_source(size=200.0, step=2.0):
    """A flat square mesh (z = 0, mm) whose vertex colours are its positions scaled to 0..1 (x, y) and 0.5."""
    from shapespace.io.scan_colours import ColourSource
    n = int(size / step) + 1
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    q = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)).ravel()
    f = np.concatenate([np.stack([q, q + 1, q + n], 1), np.stack([q + 1, q + n + 1, q + n], 1)])
    colours = np.stack([v[:, 0] / size, v[:, 1] / size, np.full(n * n, 0.5)], axis=1)
    return ColourSource(vertices=v, faces=f, vertex_colours=colours)


def test_colour_lookup_far_from_the_surface_searches_fewer_samples_and_stays_close():
    """Near the surface the tiers change nothing (the nearest of all samples, as with one tree); farther off
    (coarser tiers) the point found is within half the distance of the nearest one; beyond the
    distance asked for, nothing."""
    import copy
    from shapespace.head.colour_lookup import ColourLookup
    source = _plane_source()
    lookup = ColourLookup(source, spacing=0.5)
    assert len(lookup.tiers) >= 3 and lookup.tiers[0][1].n >= 4 * lookup.tiers[1][1].n
    one_tree = copy.copy(lookup)
    one_tree.tiers = lookup.tiers[:1]
    rng = np.random.default_rng(1)
    feet = np.column_stack([rng.uniform(20, 180, (4000, 2)), np.zeros(4000)])
    for height in (0.3, 0.6, 3.0, 6.0, 9.5):
        hit, coords = lookup.find(feet + [0, 0, height], 10.0)
        assert hit.all(), height
        lateral = np.linalg.norm(coords[:, :2] * 200.0 - feet[:, :2], axis=1)
        exact = np.linalg.norm(one_tree.find(feet + [0, 0, height], 10.0)[1][:, :2] * 200.0 - feet[:, :2], axis=1)
        print(f"{height:.2f} mm off the plane: lateral error median {np.median(lateral):.3f}, max {lateral.max():.3f}"
              f" mm (one tree: {np.median(exact):.3f}, {exact.max():.3f})")
        if height < lookup.tiers[0][2]:
            assert np.array_equal(lateral, exact)
        else:
            assert np.median(lateral) < height / 10 and lateral.max() < height / 2
    assert not lookup.find(feet[:100] + [0, 0, 10.5], 10.0)[0].any()


def test_colour_samples_within_a_box_keep_the_density():
    source = _plane_source()
    every, _ = source.samples(n=100_000)
    lo, hi = np.array([50.0, 50.0, -1.0]), np.array([70.0, 90.0, 1.0])
    pts, col = source.samples(n=100_000, bounds=(lo, hi))
    inside = lambda p: ((p >= lo) & (p <= hi)).all(axis=1)
    assert len(pts) == len(col) and np.allclose(col[:, :2] * 200.0, pts[:, :2])
    assert ((pts >= lo - 2.0) & (pts <= hi + 2.0)).all()             # the box's triangles only (2 mm ones)
    assert abs(inside(pts).sum() / inside(every).sum() - 1.0) < 0.1


def test_thread_map_keeps_order_and_follows_the_workers_setting():
    import threading
    from shapespace import threads
    names = []
    fn = lambda x: (names.append(threading.current_thread().name), x * x)[1]
    assert threads.thread_map(fn, range(6)) == [0, 1, 4, 9, 16, 25]
    threads.set_kdtree_workers(1)
    try:
        names.clear()
        assert threads.thread_map(fn, range(3)) == [0, 1, 4]
        assert set(names) == {threading.current_thread().name}
    finally:
        threads.set_kdtree_workers(None)


def test_the_bake_is_the_same_in_threads_and_in_one(setup, atlas, atlas_fit):
    """The tiles bake in threads (the kd-tree workers setting); with one thread the texture is the same texels."""
    from shapespace import threads
    from shapespace.head.texture import bake
    from shapespace.io.scan_colours import read_scan_colours
    src, tau = read_scan_colours(atlas["obj"]), atlas_fit.settings["tau_mm"]
    many = bake(atlas_fit.head, src, tau=tau, size=512)
    threads.set_kdtree_workers(1)
    try:
        one = bake(atlas_fit.head, src, tau=tau, size=512)
    finally:
        threads.set_kdtree_workers(None)
    assert set(many["images"]) == set(one["images"]) == {"M_Face", "M_BackHead"}
    for name in many["images"]:
        assert np.array_equal(many["images"][name], one["images"][name]), name


def test_coarser_nodes_with_halved_border_cells_bake_the_texture_of_finer_nodes(setup, atlas, atlas_fit, monkeypatch):
    """Nodes 8 texels apart (2048 px's spacing, here at 1024 px), the cells at the seen colours' border and at the
    atlas' seam halved: the face's texels within a few levels of nodes 4 texels apart, no crack, the same share
    seen; the halving does work (new nodes looked up, fewer texels each looked up on its own)."""
    from shapespace.head import texture
    from shapespace.io.scan_colours import read_scan_colours
    src, tau, size = read_scan_colours(atlas["obj"]), atlas_fit.settings["tau_mm"], 1024
    fine = atlas_fit.head.info["texture"]                          # the fixture's bake: 1024 px, nodes 4 apart
    assert fine["node_step"] == 4 and texture.node_step(2048) == 8 and texture.node_step(4096) == 16
    monkeypatch.setattr(texture, "NODES", 128)
    coarse = texture.bake(atlas_fit.head, src, tau=tau, size=size)
    monkeypatch.setattr(texture, "MIN_REFINED", 8)                 # the same nodes, no halving
    unhalved = texture.bake(atlas_fit.head, src, tau=tau, size=size)["info"]["materials"]["M_Face"]
    info = coarse["info"]["materials"]["M_Face"]
    assert coarse["info"]["node_step"] == 8 and info["refined_nodes"] > 500
    assert info["own_lookups"] < 0.75 * unhalved["own_lookups"]
    # the face the scan saw, against the scan's own colours: as close with either spacing
    from dataclasses import replace
    errors = {name: colour_errors(replace(atlas_fit.head, textures=images), src, tau=tau)
              for name, images in (("4", atlas_fit.head.textures), ("8", coarse["images"]))}
    print(f"nodes 8 apart against 4: {errors}; own lookups {info['own_lookups']} (unhalved "
          f"{unhalved['own_lookups']}), new nodes {info['refined_nodes']}")
    assert errors["8"]["points"] > 3000 and errors["8"]["share_off"] <= 0.005
    assert errors["8"]["median"] <= errors["4"]["median"] + 1 / 255 and errors["8"]["p99"] <= errors["4"]["p99"] + 4 / 255
    assert abs(info["share_with_scan_colour"] - fine["materials"]["M_Face"]["share_with_scan_colour"]) < 0.01
    assert dark_share(coarse["images"]["M_Face"], _middle_band(atlas_fit.head, size)) < 1e-3
